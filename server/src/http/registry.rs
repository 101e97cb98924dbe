//! The tag registry: `/api/v1/tags/{id}/info` (one tag's entry: read, create or replace,
//! delete) and `/api/v1/registry` (every entry; a bulk import, all or nothing).
//!
//! An entry says what a tag is ("Forklift 3", kind `robot`, group `hall-a`, colour, free
//! metadata); tags need none to be tracked, and an entry needs no tag ever seen. The bodies
//! are `belfry_proto::api::registry`'s types, whose `TagInfo::validate` is the one set of
//! rules (422 with its message); the tag list (`tags.rs`) shows each tag's name, kind, group
//! and colour from here.

use std::collections::HashMap;

use axum::Json;
use axum::extract::DefaultBodyLimit;
use axum::extract::State;
use axum::extract::rejection::JsonRejection;
use axum::http::StatusCode;
use axum::response::IntoResponse;
use belfry_proto::TagId;
use belfry_proto::api::{
    ErrorBody, ImportSummary, MAX_IMPORT_ROWS, RegistryEntry, RegistryImport, RegistryRow, TagInfo,
};
use belfry_proto::time::now_unix_s;

use super::{ApiContext, ApiError, Path};
use utoipa_axum::router::{OpenApiRouter, UtoipaMethodRouterExt};
use utoipa_axum::routes;

/// The largest body of a bulk import, bytes: 10,000 rows of a few hundred bytes each with
/// room to spare; a single entry's body has axum's default limit (2 MB).
pub const MAX_IMPORT_BYTES: usize = 8 * 1024 * 1024;

/// The most row errors one refused import names (the count of the rest follows).
const MAX_REPORTED_ROW_ERRORS: usize = 20;

/// The router of this resource.
pub fn router() -> OpenApiRouter<ApiContext> {
    OpenApiRouter::default()
        .routes(routes!(get_info, put_info, delete_info))
        .routes(routes!(list, import).layer(DefaultBodyLimit::max(MAX_IMPORT_BYTES)))
}

/// The tag id of the path, checked as everywhere in the API (400).
fn tag_id(id: &str) -> Result<TagId, ApiError> {
    TagId::new(id).map_err(|e| ApiError::BadRequest(format!("tag id: {e}")))
}

/// A JSON body's rejection as an API error: 413 over the size limit, else 400 (not JSON, not
/// of the shape, an unknown key, no `Content-Type: application/json`).
fn body_error(e: &JsonRejection, limit: &str) -> ApiError {
    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::TooLarge(format!("the body is over {limit}: {}", e.body_text()))
    } else {
        ApiError::BadRequest(e.body_text())
    }
}

/// A tag's registry entry.
#[utoipa::path(
    get,
    path = "/api/v1/tags/{id}/info",
    operation_id = "get_tag_info",
    tag = "registry",
    security(("bearer" = [])),
    params(("id" = TagId, Path, description = "The tag")),
    responses(
        (status = 200, description = "The tag's entry", body = RegistryEntry),
        (status = 400, description = "The id is not a valid tag id", body = ErrorBody),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 404, description = "The tag has no entry (it may still be tracked)",
            body = ErrorBody),
        (status = 500, description = "The database failed", body = ErrorBody),
        (status = 503, description = "Not answered within `server.request_timeout_s`",
            body = ErrorBody),
    )
)]
async fn get_info(
    State(ctx): State<ApiContext>,
    Path(id): Path<String>,
) -> Result<Json<RegistryEntry>, ApiError> {
    let id = tag_id(&id)?;
    ctx.store
        .tag_info(id.as_str())
        .await?
        .map(Json)
        .ok_or_else(|| ApiError::NotFound(format!("tag {:?} has no registry entry", id.as_str())))
}

/// Create or replace a tag's registry entry.
///
/// The body is the whole entry: a field left out is not set (a replace removes it). Unknown
/// keys are refused (400). `name`: 1-128 characters, no control characters; `kind` and
/// `group`: 1-64 characters from `[A-Za-z0-9._:-]`; `colour`: `#rrggbb`; `metadata`: a JSON
/// object of at most 16 KiB (16384 bytes) as compact JSON; a field breaking its rule is a
/// 422 that names it. The tag need not have been seen. Needs an admin token.
#[utoipa::path(
    put,
    path = "/api/v1/tags/{id}/info",
    operation_id = "put_tag_info",
    tag = "registry",
    security(("bearer" = [])),
    params(("id" = TagId, Path, description = "The tag")),
    request_body(content = TagInfo, description = "The entry"),
    responses(
        (status = 200, description = "Replaced; the entry as stored", body = RegistryEntry),
        (status = 201, description = "Created; the entry as stored", body = RegistryEntry),
        (status = 400, description = "An invalid tag id, or a body that is not JSON of the \
            entry's shape (a field of the wrong type, an unknown key)", body = ErrorBody),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 403, description = "A read-only token", body = ErrorBody),
        (status = 413, description = "A body over 2 MB", body = ErrorBody),
        (status = 422, description = "A field breaks its rule (e.g. a colour that is not \
            `#rrggbb`, metadata over 16 KiB); the message names it", body = ErrorBody),
        (status = 500, description = "The database failed", body = ErrorBody),
        (status = 503, description = "Another process holds the database locked; try again",
            body = ErrorBody),
    )
)]
async fn put_info(
    State(ctx): State<ApiContext>,
    Path(id): Path<String>,
    body: Result<Json<serde_json::Value>, JsonRejection>,
) -> Result<impl IntoResponse, ApiError> {
    let id = tag_id(&id)?;
    let Json(body) = body.map_err(|e| body_error(&e, "2 MB"))?;
    let info: TagInfo = from_object(body).map_err(ApiError::BadRequest)?;
    info.validate()
        .map_err(|e| ApiError::Invalid(e.to_string()))?;
    let t = now_unix_s();
    let created = ctx.store.put_tag_info(&id, &info, t).await?;
    republish_kinds(&ctx).await;
    let status = if created {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok((status, Json(RegistryEntry::new(id, info, t))))
}

/// Delete a tag's registry entry.
///
/// The tag itself (its track, its live position) is not touched. Needs an admin token.
#[utoipa::path(
    delete,
    path = "/api/v1/tags/{id}/info",
    operation_id = "delete_tag_info",
    tag = "registry",
    security(("bearer" = [])),
    params(("id" = TagId, Path, description = "The tag")),
    responses(
        (status = 204, description = "Deleted"),
        (status = 400, description = "The id is not a valid tag id", body = ErrorBody),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 403, description = "A read-only token", body = ErrorBody),
        (status = 404, description = "The tag has no entry", body = ErrorBody),
        (status = 500, description = "The database failed", body = ErrorBody),
        (status = 503, description = "Another process holds the database locked; try again",
            body = ErrorBody),
    )
)]
async fn delete_info(
    State(ctx): State<ApiContext>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    let id = tag_id(&id)?;
    if ctx.store.delete_tag_info(id.as_str()).await? {
        republish_kinds(&ctx).await;
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::NotFound(format!(
            "tag {:?} has no registry entry",
            id.as_str()
        )))
    }
}

/// List the registry.
///
/// Every entry, sorted by tag id: also those of tags never seen (which `GET /api/v1/tags`
/// does not list, having no position to show).
#[utoipa::path(
    get,
    path = "/api/v1/registry",
    operation_id = "list_registry",
    tag = "registry",
    security(("bearer" = [])),
    responses(
        (status = 200, description = "Every entry, sorted by tag id", body = Vec<RegistryEntry>),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 500, description = "The database failed", body = ErrorBody),
        (status = 503, description = "Not answered within `server.request_timeout_s`",
            body = ErrorBody),
    )
)]
async fn list(State(ctx): State<ApiContext>) -> Result<Json<Vec<RegistryEntry>>, ApiError> {
    Ok(Json(ctx.store.registry().await?))
}

/// Import registry entries.
///
/// Creates or replaces the entry of every row (each a tag `id` and the fields of `PUT
/// /api/v1/tags/{id}/info`, with the same rules), all in one transaction: when any row is
/// refused, nothing is stored and the 422 names every refused row (by its index, from 0, and
/// tag), up to 20 of them. Entries of tags not in the body are kept. At most 10,000 rows,
/// each tag at most once. Needs an admin token. `belfry tags import FILE.csv` sends a CSV
/// file this way.
#[utoipa::path(
    post,
    path = "/api/v1/registry",
    operation_id = "import_registry",
    tag = "registry",
    security(("bearer" = [])),
    request_body(content = RegistryImport, description = "The rows"),
    responses(
        (status = 200, description = "Stored, every row", body = ImportSummary),
        (status = 400, description = "Not a JSON array of rows (a field of the wrong type, \
            an invalid tag id, an unknown key)", body = ErrorBody),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 403, description = "A read-only token", body = ErrorBody),
        (status = 413, description = "A body over 8 MiB", body = ErrorBody),
        (status = 422, description = "A row breaks a rule, a tag is in two rows, or more than \
            10,000 rows; nothing was stored", body = ErrorBody),
        (status = 500, description = "The database failed", body = ErrorBody),
        (status = 503, description = "Another process holds the database locked; try again",
            body = ErrorBody),
    )
)]
async fn import(
    State(ctx): State<ApiContext>,
    body: Result<Json<serde_json::Value>, JsonRejection>,
) -> Result<Json<ImportSummary>, ApiError> {
    let Json(body) = body.map_err(|e| body_error(&e, "8 MiB"))?;
    let serde_json::Value::Array(items) = body else {
        return Err(ApiError::BadRequest(
            "the body must be a JSON array of rows".into(),
        ));
    };
    let rows = items
        .into_iter()
        .enumerate()
        .map(|(i, item)| {
            from_object::<RegistryRow>(item)
                .map(RegistryRow::into_parts)
                .map_err(|e| ApiError::BadRequest(format!("row {i}: {e}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let rows = checked_rows(rows)?;
    let (created, replaced) = ctx.store.import_tag_info(&rows, now_unix_s()).await?;
    republish_kinds(&ctx).await;
    Ok(Json(ImportSummary { created, replaced }))
}

/// Sends the registry's kinds to the pipeline after a change, so the trackers of tags whose
/// kind changed re-match their tracking profile. The change is stored already: a failed
/// read is logged, and the kinds follow at the next change.
async fn republish_kinds(ctx: &ApiContext) {
    match ctx.store.registry().await {
        Ok(entries) => ctx.pipeline.publish_kinds(&entries),
        Err(e) => {
            tracing::warn!(error = %e, "tag registry not re-read: tracking profiles by kind not updated")
        }
    }
}

/// A body's JSON as `T` if it is an object: serde's derived structs also take an array of
/// their fields in order (`[]` would be an empty entry), which the document does not allow.
fn from_object<T: serde::de::DeserializeOwned>(v: serde_json::Value) -> Result<T, String> {
    let Some(map) = v.as_object() else {
        return Err(format!("expected a JSON object, got {}", json_kind(&v)));
    };
    match T::deserialize(&v) {
        Ok(t) => Ok(t),
        Err(e) if e.to_string().starts_with("missing field") => Err(e.to_string()),
        // serde_json's message does not say which key failed: find it by trying each key
        // alone (with the `id` a row needs).
        Err(e) => Err(map
            .iter()
            .find_map(|(k, v)| {
                let mut probe = serde_json::Map::new();
                if let Some(id) = map.get("id") {
                    probe.insert("id".to_owned(), id.clone());
                }
                probe.insert(k.clone(), v.clone());
                T::deserialize(&serde_json::Value::Object(probe))
                    .err()
                    .map(|e| format!("{k}: {e}"))
            })
            .unwrap_or_else(|| e.to_string())),
    }
}

/// What kind of JSON value `v` is, for messages.
fn json_kind(v: &serde_json::Value) -> &'static str {
    match v {
        serde_json::Value::Null => "null",
        serde_json::Value::Bool(_) => "a boolean",
        serde_json::Value::Number(_) => "a number",
        serde_json::Value::String(_) => "a string",
        serde_json::Value::Array(_) => "an array",
        serde_json::Value::Object(_) => "an object",
    }
}

/// The rows of an import if every one is valid and no tag is in two; otherwise a 422 that
/// names the refused rows.
fn checked_rows(rows: Vec<(TagId, TagInfo)>) -> Result<Vec<(TagId, TagInfo)>, ApiError> {
    if rows.len() > MAX_IMPORT_ROWS {
        return Err(ApiError::Invalid(format!(
            "{} rows; at most {MAX_IMPORT_ROWS} in one import",
            rows.len()
        )));
    }
    let mut errors = Vec::new();
    let mut first: HashMap<&str, usize> = HashMap::with_capacity(rows.len());
    for (i, (id, info)) in rows.iter().enumerate() {
        if let Err(e) = info.validate() {
            errors.push(format!("row {i} ({}): {e}", id.as_str()));
        }
        if let Some(j) = first.insert(id.as_str(), i) {
            first.insert(id.as_str(), j);
            errors.push(format!(
                "row {i} ({}): the tag is also in row {j}",
                id.as_str()
            ));
        }
    }
    if errors.is_empty() {
        return Ok(rows);
    }
    let n = errors.len();
    let mut message = errors
        .into_iter()
        .take(MAX_REPORTED_ROW_ERRORS)
        .collect::<Vec<_>>()
        .join("; ");
    if n > MAX_REPORTED_ROW_ERRORS {
        message.push_str(&format!("; and {} more", n - MAX_REPORTED_ROW_ERRORS));
    }
    Err(ApiError::Invalid(format!(
        "nothing imported: {n} refused row(s): {message}"
    )))
}

#[cfg(test)]
mod tests {
    use std::net::SocketAddr;

    use belfry_core::config::Facility;
    use belfry_proto::api::{
        MAX_TAG_METADATA_BYTES, TAG_COLOUR_PATTERN, TAG_NAME_PATTERN, TAG_WORD_PATTERN, TagInfo,
        TagInfoError,
    };
    use proptest::prelude::*;
    use serde_json::{Value, json};
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    use super::*;
    use crate::app::{App, ServeOptions};

    const READ: &str = "read-token-registry";

    /// A fresh directory for one test's database.
    fn test_dir(label: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!(
            "belfry-http-{label}-{}-{}",
            std::process::id(),
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap_or_default()
                .as_nanos()
        ));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }
    const ADMIN: &str = "admin-token-registry";

    /// A real server (`App`) on an ephemeral port with a fresh database, stopped when the
    /// sender is dropped.
    async fn start(dir: &std::path::Path) -> (SocketAddr, tokio::sync::oneshot::Sender<()>) {
        let base = std::fs::read_to_string(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/css-floor.toml"),
        )
        .unwrap();
        let text = format!(
            "{base}\n[server]\nhttp_listen = \"127.0.0.1:0\"\nudp_listen = \"127.0.0.1:0\"\n\n\
             [storage]\npath = \"{}\"\n\n[auth]\nread_tokens = [\"{READ}\"]\n\
             admin_tokens = [\"{ADMIN}\"]\n",
            dir.join("belfry.db").display()
        );
        let facility = Facility::from_toml(&text).unwrap();
        let opts = ServeOptions {
            workers: 1,
            ..ServeOptions::default()
        };
        let app = App::build(facility, opts).await.unwrap();
        let addr = app.http_addr().unwrap();
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        tokio::spawn(app.run_until_stopped(async move {
            let _ = rx.await;
        }));
        (addr, tx)
    }

    /// One HTTP/1.1 request on a connection of its own; the status and the body as JSON
    /// (`Null` when empty).
    async fn call(
        addr: SocketAddr,
        method: &str,
        path: &str,
        token: Option<&str>,
        body: Option<(&str, &str)>,
    ) -> (u16, Value) {
        let mut req = format!("{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n");
        if let Some(t) = token {
            req.push_str(&format!("Authorization: Bearer {t}\r\n"));
        }
        match body {
            Some((content_type, text)) => {
                if !content_type.is_empty() {
                    req.push_str(&format!("Content-Type: {content_type}\r\n"));
                }
                req.push_str(&format!("Content-Length: {}\r\n\r\n{text}", text.len()));
            }
            None => req.push_str("Content-Length: 0\r\n\r\n"),
        }
        let mut conn = tokio::net::TcpStream::connect(addr).await.unwrap();
        conn.write_all(req.as_bytes()).await.unwrap();
        let mut raw = Vec::new();
        conn.read_to_end(&mut raw).await.unwrap();
        let raw = String::from_utf8(raw).unwrap();
        let (head, rest) = raw.split_once("\r\n\r\n").unwrap();
        let status: u16 = head.split(' ').nth(1).unwrap().parse().unwrap();
        // Bodies here are small: hyper sends them with a length, or chunked in one chunk.
        let body = if head
            .to_ascii_lowercase()
            .contains("transfer-encoding: chunked")
        {
            rest.split_once("\r\n")
                .map_or("", |(_, b)| b)
                .rsplit_once("\r\n0\r\n")
                .map_or("", |(b, _)| b)
        } else {
            rest
        };
        let json = if body.is_empty() {
            Value::Null
        } else {
            serde_json::from_str(body).unwrap_or_else(|e| panic!("{method} {path}: {e}: {body:?}"))
        };
        (status, json)
    }

    const JSON: &str = "application/json";

    /// A request (method, path, token, content type and body) and the status and part of the
    /// error message it must get.
    type Case<'a> = (
        &'a str,
        &'a str,
        Option<&'a str>,
        Option<(&'a str, &'a str)>,
        u16,
        &'a str,
    );

    /// Hand-written bad inputs get exactly their documented status, with a message that says
    /// why; the good ones the status of their outcome.
    #[tokio::test]
    async fn each_input_gets_its_status() {
        let dir = test_dir("registry-http");
        let (addr, stop) = start(&dir).await;
        let info = "/api/v1/tags/F3/info";
        let long_id = format!("/api/v1/tags/{}/info", "x".repeat(65));
        let put = |body: &'static str| (JSON, body);
        let cases: Vec<Case<'_>> = vec![
            // Authentication before anything else.
            ("GET", info, None, None, 401, "token"),
            ("PUT", info, Some(READ), Some(put("{}")), 403, "only read"),
            ("DELETE", info, Some(READ), None, 403, "only read"),
            (
                "POST",
                "/api/v1/registry",
                Some(READ),
                Some(put("[]")),
                403,
                "only read",
            ),
            // Nothing registered yet.
            ("GET", info, Some(READ), None, 404, "no registry entry"),
            ("DELETE", info, Some(ADMIN), None, 404, "no registry entry"),
            // The id as everywhere in the API.
            (
                "GET",
                "/api/v1/tags/bad%20id/info",
                Some(READ),
                None,
                400,
                "tag id",
            ),
            (
                "PUT",
                "/api/v1/tags/bad%20id/info",
                Some(ADMIN),
                Some(put("{}")),
                400,
                "tag id",
            ),
            ("DELETE", &long_id, Some(ADMIN), None, 400, "tag id"),
            // Bodies of the wrong shape: 400.
            ("PUT", info, Some(ADMIN), Some(put("not json")), 400, ""),
            ("PUT", info, Some(ADMIN), Some(put("[]")), 400, ""),
            (
                "PUT",
                info,
                Some(ADMIN),
                Some(put(r##"{"color":"#ff0000"}"##)),
                400,
                "color",
            ),
            (
                "PUT",
                info,
                Some(ADMIN),
                Some(put(r#"{"metadata":[1,2]}"#)),
                400,
                "metadata",
            ),
            (
                "PUT",
                info,
                Some(ADMIN),
                Some(put(r#"{"name":7}"#)),
                400,
                "name",
            ),
            (
                "PUT",
                info,
                Some(ADMIN),
                Some(("", "{}")),
                400,
                "Content-Type",
            ),
            (
                "PUT",
                info,
                Some(ADMIN),
                Some(("text/csv", "id\nF3\n")),
                400,
                "Content-Type",
            ),
            // Well-formed but breaking a rule: 422 naming the field.
            (
                "PUT",
                info,
                Some(ADMIN),
                Some(put(r#"{"colour":"red"}"#)),
                422,
                "colour: \"red\" is not #rrggbb",
            ),
            (
                "PUT",
                info,
                Some(ADMIN),
                Some(put(r##"{"colour":"#ff880"}"##)),
                422,
                "colour",
            ),
            (
                "PUT",
                info,
                Some(ADMIN),
                Some(put(r#"{"name":""}"#)),
                422,
                "name: empty",
            ),
            (
                "PUT",
                info,
                Some(ADMIN),
                Some(put(r#"{"name":"a\u0007b"}"#)),
                422,
                "control character",
            ),
            (
                "PUT",
                info,
                Some(ADMIN),
                Some(put(r#"{"kind":"fork lift"}"#)),
                422,
                "kind:",
            ),
            (
                "PUT",
                info,
                Some(ADMIN),
                Some(put(r#"{"group":"hall/a"}"#)),
                422,
                "group:",
            ),
            // Nothing was stored by any of them.
            ("GET", info, Some(READ), None, 404, ""),
            // Create, replace, read, delete.
            (
                "PUT",
                info,
                Some(ADMIN),
                Some(put(
                    r##"{"name":"Forklift 3","kind":"robot","colour":"#ff8800","metadata":{"serial":"FL-0003"}}"##,
                )),
                201,
                "",
            ),
            (
                "PUT",
                info,
                Some(ADMIN),
                Some(put(r#"{"name":"Forklift 3","kind":"robot"}"#)),
                200,
                "",
            ),
            ("GET", info, Some(READ), None, 200, ""),
            ("DELETE", info, Some(ADMIN), None, 204, ""),
            ("GET", info, Some(READ), None, 404, ""),
            // Imports: the shape (400), the rules (422, nothing stored), then a good one.
            (
                "POST",
                "/api/v1/registry",
                Some(ADMIN),
                Some(put("{}")),
                400,
                "",
            ),
            (
                "POST",
                "/api/v1/registry",
                Some(ADMIN),
                Some(put(r#"[{"name":"no id"}]"#)),
                400,
                "id",
            ),
            (
                "POST",
                "/api/v1/registry",
                Some(ADMIN),
                Some(put(r#"[{"id":"bad id"}]"#)),
                400,
                "",
            ),
            (
                "POST",
                "/api/v1/registry",
                Some(ADMIN),
                Some(put(r#"[{"id":"R1","colour":"blue"}]"#)),
                422,
                "row 0 (R1): colour",
            ),
            (
                "POST",
                "/api/v1/registry",
                Some(ADMIN),
                Some(put(r#"[{"id":"R1"},{"id":"R2","kind":"a b"},{"id":"R1"}]"#)),
                422,
                "row 1 (R2): kind",
            ),
            ("GET", "/api/v1/tags/R1/info", Some(READ), None, 404, ""),
            (
                "POST",
                "/api/v1/registry",
                Some(ADMIN),
                Some(put(r#"[{"id":"R1","name":"one"},{"id":"R2"}]"#)),
                200,
                "",
            ),
            ("GET", "/api/v1/registry", None, None, 401, ""),
            ("GET", "/api/v1/registry", Some(READ), None, 200, ""),
        ];
        for (method, path, token, body, want, says) in cases {
            let (status, json) = call(addr, method, path, token, body).await;
            assert_eq!(status, want, "{method} {path} {body:?}: {json}");
            if want >= 400 {
                let msg = json["error"]
                    .as_str()
                    .unwrap_or_else(|| panic!("{method} {path}: {json}"));
                assert!(
                    msg.contains(says),
                    "{method} {path} {body:?}: {msg:?} lacks {says:?}"
                );
            }
        }
        // The duplicate is named with the row it repeats.
        let (_, json) = call(
            addr,
            "POST",
            "/api/v1/registry",
            Some(ADMIN),
            Some((
                JSON,
                r#"[{"id":"R1"},{"id":"R2","kind":"a b"},{"id":"R1"}]"#,
            )),
        )
        .await;
        assert!(
            json["error"]
                .as_str()
                .unwrap()
                .contains("row 2 (R1): the tag is also in row 0"),
            "{json}"
        );
        // Metadata at the limit is taken, a byte over is a 422.
        let sized = |n: usize| json!({"metadata": {"k": "x".repeat(n)}}).to_string();
        let at = sized(MAX_TAG_METADATA_BYTES - 8);
        assert_eq!(
            call(
                addr,
                "PUT",
                "/api/v1/tags/M1/info",
                Some(ADMIN),
                Some((JSON, &at))
            )
            .await
            .0,
            201
        );
        let over = sized(MAX_TAG_METADATA_BYTES - 7);
        let (status, json) = call(
            addr,
            "PUT",
            "/api/v1/tags/M1/info",
            Some(ADMIN),
            Some((JSON, &over)),
        )
        .await;
        assert_eq!(
            (status, json["error"].as_str()),
            (422, Some("metadata: 16385 bytes as JSON, at most 16384"))
        );
        // An import over the row limit.
        let many: Vec<Value> = (0..=MAX_IMPORT_ROWS)
            .map(|i| json!({"id": format!("T{i}")}))
            .collect();
        let many = serde_json::to_string(&many).unwrap();
        let (status, json) = call(
            addr,
            "POST",
            "/api/v1/registry",
            Some(ADMIN),
            Some((JSON, &many)),
        )
        .await;
        assert_eq!(status, 422, "{json}");
        assert!(
            json["error"].as_str().unwrap().contains("at most 10000"),
            "{json}"
        );
        // What was stored, as the answers say.
        let (_, list) = call(addr, "GET", "/api/v1/registry", Some(READ), None).await;
        let ids: Vec<&str> = list
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["id"].as_str().unwrap())
            .collect();
        assert_eq!(ids, ["M1", "R1", "R2"]);
        assert_eq!(list[1]["name"], "one");
        assert_eq!(list[2]["metadata"], json!({}));
        assert!(list[2].get("name").is_none(), "{list}");
        let (status, summary) = call(
            addr,
            "POST",
            "/api/v1/registry",
            Some(ADMIN),
            Some((JSON, r#"[{"id":"R2","kind":"cart"},{"id":"R3"}]"#)),
        )
        .await;
        assert_eq!(
            (status, summary),
            (200, json!({"created": 1, "replaced": 1}))
        );
        // A body over the import limit.
        let huge = format!(
            "[{{\"id\":\"R1\",\"name\":\"{}\"}}]",
            "x".repeat(MAX_IMPORT_BYTES)
        );
        assert_eq!(
            call(
                addr,
                "POST",
                "/api/v1/registry",
                Some(ADMIN),
                Some((JSON, &huge))
            )
            .await
            .0,
            413
        );
        drop(stop);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn import_errors_are_counted_beyond_the_first_twenty() {
        let bad = TagInfo {
            colour: Some("red".into()),
            ..TagInfo::default()
        };
        let rows: Vec<_> = (0..25)
            .map(|i| (TagId::new(&format!("T{i}")).unwrap(), bad.clone()))
            .collect();
        let Err(ApiError::Invalid(msg)) = checked_rows(rows) else {
            panic!("refused")
        };
        assert!(
            msg.starts_with("nothing imported: 25 refused row(s): row 0 (T0): colour"),
            "{msg}"
        );
        assert!(
            msg.contains("row 19 (T19)") && !msg.contains("row 20 (T20)"),
            "{msg}"
        );
        assert!(msg.ends_with("; and 5 more"), "{msg}");
    }

    /// The patterns the document states and the validation the server runs agree.
    fn agree(pattern: &str, value: &str, validate: impl Fn(&str) -> Result<(), TagInfoError>) {
        let re = regex::Regex::new(pattern).unwrap();
        assert_eq!(
            re.is_match(value),
            validate(value).is_ok(),
            "{pattern} vs validation on {value:?}: {:?}",
            validate(value)
        );
    }

    fn name(v: &str) -> Result<(), TagInfoError> {
        TagInfo {
            name: Some(v.into()),
            ..TagInfo::default()
        }
        .validate()
    }
    fn kind(v: &str) -> Result<(), TagInfoError> {
        TagInfo {
            kind: Some(v.into()),
            ..TagInfo::default()
        }
        .validate()
    }
    fn group(v: &str) -> Result<(), TagInfoError> {
        TagInfo {
            group: Some(v.into()),
            ..TagInfo::default()
        }
        .validate()
    }
    fn colour(v: &str) -> Result<(), TagInfoError> {
        TagInfo {
            colour: Some(v.into()),
            ..TagInfo::default()
        }
        .validate()
    }

    #[test]
    fn the_patterns_are_the_validation_on_chosen_values() {
        let long = "é".repeat(128);
        let too_long = "é".repeat(129);
        for v in [
            "Forklift 3",
            "",
            " ",
            "a\tb",
            "a\u{7f}",
            "a\u{85}b",
            "a\u{a0}b",
            "日本",
            &long,
            &too_long,
            "\u{1F600}",
        ] {
            agree(TAG_NAME_PATTERN, v, name);
        }
        let w64 = "w".repeat(64);
        let w65 = "w".repeat(65);
        for v in [
            "robot",
            "",
            "Hall_A.2:east-1",
            "a b",
            "é",
            "a/b",
            &w64,
            &w65,
        ] {
            agree(TAG_WORD_PATTERN, v, kind);
            agree(TAG_WORD_PATTERN, v, group);
        }
        for v in [
            "#ff8800", "#FF8800", "ff8800", "#ff880", "#ff88000", "#gg0000", "", "#ff880\n",
        ] {
            agree(TAG_COLOUR_PATTERN, v, colour);
        }
    }

    proptest! {
        /// What a pattern allows, validation takes; and near misses agree too.
        #[test]
        fn the_patterns_are_the_validation(
            n in proptest::string::string_regex(&TAG_NAME_PATTERN[1..TAG_NAME_PATTERN.len() - 1]).unwrap(),
            w in proptest::string::string_regex(&TAG_WORD_PATTERN[1..TAG_WORD_PATTERN.len() - 1]).unwrap(),
            c in proptest::string::string_regex(&TAG_COLOUR_PATTERN[1..TAG_COLOUR_PATTERN.len() - 1]).unwrap(),
            any_text in "\\PC{0,3}[\\x00-\\x7f\\u{80}-\\u{a0}]{0,2}\\PC{0,3}",
        ) {
            prop_assert!(name(&n).is_ok(), "{n:?}");
            prop_assert!(kind(&w).is_ok() && group(&w).is_ok(), "{w:?}");
            prop_assert!(colour(&c).is_ok(), "{c:?}");
            agree(TAG_NAME_PATTERN, &any_text, name);
            agree(TAG_WORD_PATTERN, &any_text, kind);
            agree(TAG_COLOUR_PATTERN, &any_text, colour);
        }
    }

    /// The document states the registry's rules as the server enforces them.
    #[test]
    fn the_document_states_the_registry_rules() {
        let (public, api) = super::super::routes();
        let doc = super::super::openapi::document([public.into_openapi(), api.into_openapi()]);
        let doc = serde_json::to_value(doc).unwrap();
        let schemas = &doc["components"]["schemas"];
        for schema in ["TagInfo", "RegistryRow"] {
            let s = &schemas[schema];
            assert_eq!(s["additionalProperties"], false, "{schema}");
            let p = &s["properties"];
            assert_eq!(p["name"]["pattern"], TAG_NAME_PATTERN, "{schema}");
            assert_eq!(p["name"]["minLength"], 1);
            assert_eq!(
                p["name"]["maxLength"],
                belfry_proto::api::MAX_TAG_NAME_CHARS
            );
            for word in ["kind", "group"] {
                assert_eq!(p[word]["pattern"], TAG_WORD_PATTERN, "{schema} {word}");
                assert_eq!(p[word]["maxLength"], belfry_proto::api::MAX_TAG_WORD_CHARS);
            }
            assert_eq!(p["colour"]["pattern"], TAG_COLOUR_PATTERN, "{schema}");
            assert_eq!(
                p["metadata"]["type"], "object",
                "{schema}: {}",
                p["metadata"]
            );
        }
        assert_eq!(schemas["RegistryRow"]["required"], json!(["id"]));
        assert_eq!(schemas["RegistryImport"]["maxItems"], MAX_IMPORT_ROWS);
        let put = &doc["paths"]["/api/v1/tags/{id}/info"]["put"];
        for status in [
            "200", "201", "400", "401", "403", "413", "422", "500", "503",
        ] {
            assert!(put["responses"].get(status).is_some(), "PUT info: {status}");
        }
        let import = &doc["paths"]["/api/v1/registry"]["post"];
        for status in ["200", "400", "401", "403", "413", "422", "500", "503"] {
            assert!(
                import["responses"].get(status).is_some(),
                "POST registry: {status}"
            );
        }
        let delete = &doc["paths"]["/api/v1/tags/{id}/info"]["delete"];
        for status in ["204", "400", "401", "403", "404"] {
            assert!(
                delete["responses"].get(status).is_some(),
                "DELETE info: {status}"
            );
        }
    }
}
