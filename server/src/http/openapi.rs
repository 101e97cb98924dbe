//! The OpenAPI document of the HTTP API, served at `GET /api/v1/openapi.json`.
//!
//! Every handler carries a `#[utoipa::path(...)]` attribute (path, method, parameters, bodies,
//! responses, security), and the resource files add their handlers to a `utoipa-axum`
//! [`OpenApiRouter`] with its `routes!` macro, which takes the path and the methods from
//! that attribute: the axum route and the document's path item come from the same place, so
//! a handler cannot be served anywhere but where it is documented, nor documented without
//! being served. This module owns what is not a path: [`ApiDoc`] (the info, the schemas of
//! the API's types, the tags and the security schemes) and [`document`], which joins it with
//! the paths of the routers; `super::router` builds the document once from the very routers
//! it serves and hands it to `openapi_json` as a request extension. This module imports no
//! resource file and no resource file imports it. Its tests check that exactly the routes
//! behind the authentication layer declare a security requirement and that the error
//! responses are documented with [`ErrorBody`].
//!
//! The body and query types are `belfry_proto::api`'s (the `openapi` feature derives their
//! schemas), the very types the handlers serialise (an estimate, an anchor, a geometry
//! report): there is no mirror to keep in step.

use std::sync::{Arc, OnceLock};

use axum::Extension;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use belfry_proto::api::{
    Anchor, ErrorBody, Estimate, Event, EventKind, EventPage, Fate, GatewayStatus, GeometryGrid,
    GeometryPoint, HealthBody, HealthStatus, ImportSummary, PositionResponse, RangeReport, Ranging,
    RegistryEntry, RegistryImport, RegistryRow, ReportFormat, Status, StoreHealthBody,
    StreamMessage, StreamNotice, TagInfo, TagSummary, TrackFormat, TrackPage, TrackRow, TwrFormula,
    Zone, ZoneBody, ZoneTimeBy, ZoneTimeReport, ZoneTimeRow,
};
use bytes::Bytes;
use utoipa::OpenApi;
use utoipa::openapi::security::{ApiKey, ApiKeyValue, HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::{ApiContext, ApiError};

/// Name of the `Authorization: Bearer <token>` security scheme in the document.
pub const BEARER: &str = "bearer";
/// Name of the `?token=` security scheme (the WebSocket) in the document.
pub const QUERY_TOKEN: &str = "token";

/// What the document holds besides its paths: the info, the API's schemas, the tags and
/// (through `SecuritySchemes`) the security schemes.
#[derive(Debug, OpenApi)]
#[openapi(
    info(
        title = "Belfry HTTP API",
        description = "The REST and WebSocket API of belfryd, the Belfry indoor localization \
            server. Times in bodies are Unix seconds; time parameters (`from`, `to`) also take RFC \
            3339, a date, `now`, `today`, `yesterday` or a span before now (`-15m`), see the \
            `Time` schema. Lengths are metres. With tokens configured (`[auth]`), \
            every `/api` call needs `Authorization: Bearer <token>` (the WebSocket may pass \
            `?token=` instead); read-only tokens may only `GET`. Errors are \
            `{\"error\": \"...\"}` with a fitting status. See docs/api.md."
    ),
    servers(
        (url = "/", description = "This server: the paths are relative to the address the \
            document was fetched from (a reverse proxy's, if any)")
    ),
    components(schemas(
        belfry_proto::time::When,
        belfry_proto::api::AnchorError,
        TagSummary,
        Estimate,
        PositionResponse,
        RangeReport,
        Status,
        Fate,
        TrackPage,
        TrackRow,
        TrackFormat,
        TagInfo,
        Zone,
        ZoneBody,
        ZoneTimeBy,
        ZoneTimeReport,
        ZoneTimeRow,
        ReportFormat,
        Event,
        EventKind,
        EventPage,
        RegistryEntry,
        RegistryRow,
        RegistryImport,
        ImportSummary,
        StreamMessage,
        StreamNotice,
        Anchor,
        Ranging,
        TwrFormula,
        GeometryPoint,
        GeometryGrid,
        GatewayStatus,
        HealthBody,
        HealthStatus,
        StoreHealthBody,
        ErrorBody,
    )),
    modifiers(&SecuritySchemes),
    tags(
        (name = "tags", description = "Tags: latest positions and stored tracks"),
        (name = "registry", description = "The tag registry: what the facility says about a \
            tag (name, kind, group, colour, metadata)"),
        (name = "anchors", description = "The anchor layout, changed without a restart"),
        (name = "zones", description = "Zones of the floor and the events of tags in them \
            (enter, exit, dwell, lost, found)"),
        (name = "geometry", description = "Geometry quality of the anchor layout"),
        (name = "stream", description = "Live estimates over a WebSocket"),
        (name = "floorplan", description = "The floor plan image under the dashboard's map"),
        (name = "system", description = "Health, metrics, gateways and this document"),
        (name = "dashboard", description = "The web dashboard (no token: the page's own API \
            calls carry it)"),
    )
)]
pub struct ApiDoc;

/// Adds the two security schemes the authentication layer accepts.
#[derive(Debug)]
struct SecuritySchemes;

impl utoipa::Modify for SecuritySchemes {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            BEARER,
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some(
                        "A read token (GET only) or an admin token (everything) from the \
                         facility file's `[auth]` table. Without `[auth]` the API is open.",
                    ))
                    .build(),
            ),
        );
        components.add_security_scheme(
            QUERY_TOKEN,
            SecurityScheme::ApiKey(ApiKey::Query(ApiKeyValue::with_description(
                "token",
                "The same tokens as `?token=`, for clients that cannot set headers (a \
                 browser's WebSocket).",
            ))),
        );
    }
}

/// The paths of `routers` (their [`OpenApiRouter::into_openapi`] or the second half of
/// `split_for_parts`) joined with [`ApiDoc`]: the whole document.
#[must_use]
pub fn document(
    routers: impl IntoIterator<Item = utoipa::openapi::OpenApi>,
) -> utoipa::openapi::OpenApi {
    let mut doc = ApiDoc::openapi();
    for paths in routers {
        doc.merge(paths);
    }
    doc
}

/// The document as `openapi_json` serves it: built once at start-up from the routers
/// served, serialised at the first request.
pub struct Served {
    /// The document.
    doc: utoipa::openapi::OpenApi,
    /// Its JSON, once serialised.
    json: OnceLock<Bytes>,
}

impl std::fmt::Debug for Served {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Served").finish_non_exhaustive()
    }
}

impl Served {
    /// The request extension that serves `doc`.
    pub fn extension(doc: utoipa::openapi::OpenApi) -> Extension<Arc<Served>> {
        Extension(Arc::new(Served {
            doc,
            json: OnceLock::new(),
        }))
    }
}

/// The router of the document itself (unauthenticated).
pub fn router() -> OpenApiRouter<ApiContext> {
    OpenApiRouter::default().routes(routes!(openapi_json))
}

/// The OpenAPI document of this API.
///
/// This document, as JSON. It needs no token.
#[utoipa::path(
    get,
    path = "/api/v1/openapi.json",
    operation_id = "openapi",
    tag = "system",
    responses(
        (status = 200, description = "The OpenAPI 3.1 document", content_type = "application/json",
            body = Object),
        (status = 500, description = "The document could not be serialised", body = ErrorBody),
    )
)]
pub(super) async fn openapi_json(
    Extension(served): Extension<Arc<Served>>,
) -> Result<Response, ApiError> {
    let bytes = match served.json.get() {
        Some(b) => b.clone(),
        None => {
            let v = serde_json::to_vec(&served.doc).map_err(|e| ApiError::Internal(e.into()))?;
            served.json.get_or_init(|| Bytes::from(v)).clone()
        }
    };
    Ok(([(header::CONTENT_TYPE, "application/json")], bytes).into_response())
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeSet;

    use serde_json::Value;

    use super::*;

    /// Keys of a path item that name operations (OpenAPI 3.1 and 3.2).
    const METHODS: [&str; 9] = [
        "get", "put", "post", "delete", "options", "head", "patch", "trace", "query",
    ];

    /// The whole document, as `super::router` builds it.
    fn document() -> Value {
        let (public, api) = super::super::routes();
        let doc = super::document([public.into_openapi(), api.into_openapi()]);
        serde_json::to_value(doc).expect("the document serialises")
    }

    /// `(method, path)` -> operation, for every operation of the document.
    fn operations(doc: &Value) -> Vec<((String, String), Value)> {
        let mut out = Vec::new();
        for (path, item) in doc["paths"].as_object().expect("paths") {
            for (key, op) in item.as_object().expect("path item") {
                assert!(
                    METHODS.contains(&key.as_str())
                        || matches!(key.as_str(), "summary" | "description" | "parameters"),
                    "{path}: unexpected key {key}"
                );
                if METHODS.contains(&key.as_str()) {
                    out.push(((key.clone(), path.clone()), op.clone()));
                }
            }
            assert!(
                item.get("additionalOperations").is_none(),
                "{path}: additionalOperations"
            );
        }
        out
    }

    /// `(method, path)` of every route a router serves: the paths its `routes!` calls added
    /// (`OpenApiRouter` adds the axum route and the path item together).
    fn set(routes: OpenApiRouter<ApiContext>) -> BTreeSet<(String, String)> {
        let paths = serde_json::to_value(routes.into_openapi()).expect("serialises");
        operations(&paths).into_iter().map(|(k, _)| k).collect()
    }

    #[test]
    fn the_document_is_openapi_3_json() {
        let text = document().to_string();
        let doc: Value = serde_json::from_str(&text).expect("parses as JSON");
        assert!(
            doc["openapi"].as_str().is_some_and(|v| v.starts_with("3.")),
            "{}",
            doc["openapi"]
        );
        assert_eq!(doc["info"]["title"], "Belfry HTTP API");
        let schemes = &doc["components"]["securitySchemes"];
        assert_eq!(schemes[BEARER]["type"], "http");
        assert_eq!(schemes[BEARER]["scheme"], "bearer");
        assert_eq!(schemes[QUERY_TOKEN]["type"], "apiKey");
        assert_eq!(schemes[QUERY_TOKEN]["in"], "query");
        assert_eq!(schemes[QUERY_TOKEN]["name"], "token");
    }

    /// The document lists exactly what the routers serve, each route in one group only, and
    /// [`ApiDoc`] adds no path of its own (a route cannot be added without a
    /// `#[utoipa::path]` attribute, which is where its documentation lives; see also
    /// `no_route_bypasses_the_documentation`).
    #[test]
    fn the_document_lists_exactly_the_served_routes() {
        let (public, api) = super::super::routes();
        let (public, api) = (set(public), set(api));
        assert_eq!(
            public.intersection(&api).collect::<Vec<_>>(),
            Vec::<&(String, String)>::new(),
            "a route is both public and authenticated"
        );
        let served: BTreeSet<_> = public.union(&api).cloned().collect();
        assert!(
            serde_json::to_value(ApiDoc::openapi()).unwrap()["paths"]
                .as_object()
                .is_none_or(serde_json::Map::is_empty),
            "ApiDoc lists paths of its own"
        );
        let doc = document();
        let documented: BTreeSet<_> = operations(&doc).into_iter().map(|(k, _)| k).collect();
        assert_eq!(
            documented.difference(&served).collect::<Vec<_>>(),
            Vec::<&(String, String)>::new(),
            "documented but not served"
        );
        assert_eq!(
            served.difference(&documented).collect::<Vec<_>>(),
            Vec::<&(String, String)>::new(),
            "served but not documented"
        );
        // The fixed paths of the design.
        for (m, p) in [
            ("get", "/"),
            ("get", "/api/v1/tags"),
            ("get", "/api/v1/tags/{id}/position"),
            ("get", "/api/v1/tags/{id}/track"),
            ("get", "/api/v1/anchors"),
            ("get", "/api/v1/anchors/{id}"),
            ("put", "/api/v1/anchors/{id}"),
            ("delete", "/api/v1/anchors/{id}"),
            ("get", "/api/v1/stream"),
            ("get", "/healthz"),
            ("get", "/metrics"),
            ("get", "/api/v1/openapi.json"),
        ] {
            assert!(
                served.contains(&(m.to_owned(), p.to_owned())),
                "{m} {p} is not served"
            );
        }
    }

    /// No route is added to an axum `Router` directly anywhere in the server's sources (which
    /// would serve it undocumented): `OpenApiRouter::routes` takes a `routes!(handler)`,
    /// axum's (and `OpenApiRouter`'s pass-through) `route` a string, so a call of `route` on a string literal (also split over lines) is
    /// the tell; `route_service`, `nest` and `nest_service` are never needed. (The patterns
    /// are assembled at run time so that this file does not match itself.)
    #[test]
    fn no_route_bypasses_the_documentation() {
        fn scan(dir: &std::path::Path, found: &mut Vec<String>) {
            let mut entries: Vec<_> = std::fs::read_dir(dir)
                .expect("server sources")
                .map(|e| e.expect("dir entry").path())
                .collect();
            entries.sort();
            for path in entries {
                if path.is_dir() {
                    scan(&path, found);
                    continue;
                }
                if path.extension().is_none_or(|e| e != "rs") {
                    continue;
                }
                let text = std::fs::read_to_string(&path).expect("source");
                let squeezed: String = text.chars().filter(|c| !c.is_whitespace()).collect();
                for tell in ["route(\"", "route_service(", "nest(", "nest_service("] {
                    let tell = format!(".{tell}");
                    if squeezed.contains(&tell) {
                        found.push(format!("{}: {tell}", path.display()));
                    }
                }
            }
        }
        let mut found = Vec::new();
        scan(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src"),
            &mut found,
        );
        assert!(
            found.is_empty(),
            "routes added with axum directly, undocumented: {found:?}; add them with \
             `OpenApiRouter::routes(routes!(handler))` and a `#[utoipa::path]` attribute"
        );
    }

    /// Exactly the routes behind the authentication layer declare a security requirement;
    /// they document 401, writes also 403; every 4xx/5xx response is an `ErrorBody` (but a
    /// degraded `/healthz`'s).
    #[test]
    fn security_and_errors_are_documented_as_served() {
        let (public, api) = super::super::routes();
        let (public, api) = (set(public), set(api));
        let mut ids = BTreeSet::new();
        for ((method, path), op) in operations(&document()) {
            let what = format!("{method} {path}");
            let id = op["operationId"].as_str().expect("operationId").to_owned();
            assert!(ids.insert(id.clone()), "{what}: operationId {id} twice");
            assert!(
                op["tags"].as_array().is_some_and(|t| !t.is_empty()),
                "{what}: no tag"
            );
            assert!(op["summary"].is_string(), "{what}: no summary");
            let security = op.get("security").and_then(Value::as_array);
            let key = (method.clone(), path.clone());
            let responses = op["responses"].as_object().expect("responses");
            if api.contains(&key) {
                let sec = security.unwrap_or_else(|| panic!("{what}: no security"));
                assert!(
                    sec.iter().any(|s| s.get(BEARER).is_some()),
                    "{what}: no bearer security"
                );
                assert!(responses.contains_key("401"), "{what}: no 401");
                if method != "get" {
                    assert!(responses.contains_key("403"), "{what}: no 403");
                }
            } else {
                assert!(public.contains(&key), "{what}: not served");
                assert!(
                    security.is_none_or(Vec::is_empty),
                    "{what}: public but declares security"
                );
                assert!(!responses.contains_key("401"), "{what}: public but 401");
            }
            for (status, resp) in responses {
                if !(status.starts_with('4') || status.starts_with('5')) {
                    continue;
                }
                // The one exception: a degraded `/healthz` still reports its health.
                let want = if what == "get /healthz" && status == "503" {
                    "#/components/schemas/HealthBody"
                } else {
                    "#/components/schemas/ErrorBody"
                };
                let schema = &resp["content"]["application/json"]["schema"]["$ref"];
                assert_eq!(schema, want, "{what} {status}");
            }
        }
    }

    #[test]
    fn every_referenced_schema_is_defined() {
        let doc = document();
        let text = doc.to_string();
        let schemas = doc["components"]["schemas"].as_object().expect("schemas");
        for part in text.split("\"#/components/schemas/").skip(1) {
            let name = part.split('"').next().unwrap_or_default();
            assert!(
                schemas.contains_key(name),
                "{name} is referenced, not defined"
            );
        }
        for name in ["TagId", "AnchorId", "GatewayId"] {
            assert_eq!(
                schemas[name]["pattern"],
                belfry_proto::api::ID_PATTERN,
                "{name}"
            );
        }
    }

    /// The operation `method path` of the document.
    fn operation(doc: &Value, method: &str, path: &str) -> Value {
        doc["paths"][path][method].clone()
    }

    /// The schema of the parameter `name` of an operation.
    fn param_schema(op: &Value, name: &str) -> Value {
        op["parameters"]
            .as_array()
            .expect("parameters")
            .iter()
            .find(|p| p["name"] == name)
            .unwrap_or_else(|| panic!("no parameter {name}"))["schema"]
            .clone()
    }

    /// The document says where the API is: one `servers` entry, relative, so that it holds
    /// behind a proxy and on any port; and the docs page at `/docs` is documented like
    /// every route.
    #[test]
    fn the_document_has_servers_and_the_docs_page() {
        let doc = document();
        assert_eq!(doc["servers"][0]["url"], "/", "{}", doc["servers"]);
        for path in [
            "/docs",
            "/docs/init.js",
            "/docs/swagger-ui-bundle.js",
            "/docs/swagger-ui.css",
        ] {
            assert!(doc["paths"][path]["get"].is_object(), "{path}");
        }
    }

    /// What the server enforces is stated in the document (issue 13: Schemathesis found the
    /// document allowing what the server refuses), so that a client, or a generated one, can
    /// know it; `scripts/schemathesis.sh` checks the whole API against the document, this
    /// test the constraints that once were missing.
    #[test]
    fn the_document_states_what_the_server_enforces() {
        use belfry_proto::api::{BOUNDS_PATTERN, MAX_TRACK_LIMIT, POINT_PATTERN};
        let doc = document();
        let point = operation(&doc, "get", "/api/v1/geometry");
        let grid = operation(&doc, "get", "/api/v1/geometry/grid");
        for op in [&point, &grid] {
            assert_eq!(param_schema(op, "range_error")["exclusiveMinimum"], 0);
        }
        assert_eq!(param_schema(&grid, "step")["exclusiveMinimum"], 0);
        assert_eq!(param_schema(&point, "dims")["minimum"], 2);
        assert_eq!(param_schema(&point, "dims")["maximum"], 3);
        // The very patterns the server checks the text against (`super::super::check_form`).
        assert_eq!(param_schema(&point, "at")["pattern"], POINT_PATTERN);
        assert_eq!(param_schema(&grid, "bounds")["pattern"], BOUNDS_PATTERN);
        let put_plan = operation(&doc, "put", "/api/v1/floorplan");
        assert_eq!(param_schema(&put_plan, "bounds")["pattern"], BOUNDS_PATTERN);

        let track = operation(&doc, "get", "/api/v1/tags/{id}/track");
        // Every time parameter is a `Time`: a string of the very pattern `When::parse`
        // accepts (the server's tests compare the two).
        let time = &doc["components"]["schemas"]["Time"];
        assert_eq!(time["type"], "string");
        assert_eq!(time["pattern"], belfry_proto::time::WHEN_PATTERN);
        for (op, name) in [
            (&track, "from"),
            (&track, "to"),
            (&operation(&doc, "get", "/api/v1/events"), "from"),
            (&operation(&doc, "get", "/api/v1/events"), "to"),
            (&operation(&doc, "get", "/api/v1/reports/zone-time"), "from"),
            (&operation(&doc, "get", "/api/v1/reports/zone-time"), "to"),
        ] {
            let s = serde_json::to_string(&param_schema(op, name)).unwrap();
            assert!(s.contains("#/components/schemas/Time"), "{name}: {s}");
        }
        assert_eq!(param_schema(&track, "limit")["minimum"], 1);
        assert_eq!(param_schema(&track, "limit")["maximum"], MAX_TRACK_LIMIT);
        let format = param_schema(&track, "format");
        let format = serde_json::to_string(&format).unwrap();
        assert!(format.contains("TrackFormat"), "{format}");
        assert_eq!(
            doc["components"]["schemas"]["TrackFormat"]["enum"],
            serde_json::json!(["json", "csv", "geojson"])
        );

        let anchor = &doc["components"]["schemas"]["AnchorBody"];
        assert_eq!(anchor["additionalProperties"], false);
        for key in ["range_variance", "range_error_m", "frequency_hz"] {
            assert_eq!(anchor["properties"][key]["exclusiveMinimum"], 0, "{key}");
        }
        assert_eq!(anchor["properties"]["temperature_c"]["minimum"], -60);
        assert_eq!(anchor["properties"]["temperature_c"]["maximum"], 90);
        let position = &anchor["properties"]["position"];
        assert_eq!(position["minItems"], 3);
        assert_eq!(position["maxItems"], 3);
        assert_eq!(position["items"]["minimum"], -1e6);
        assert_eq!(position["items"]["maximum"], 1e6);

        // The floor plan is bytes, in each of the three types.
        for (method, body) in [
            ("put", &put_plan["requestBody"]["content"]),
            (
                "get",
                &operation(&doc, "get", "/api/v1/floorplan")["responses"]["200"]["content"],
            ),
        ] {
            for mime in ["image/png", "image/jpeg", "image/svg+xml"] {
                assert_eq!(
                    body[mime]["schema"]["$ref"], "#/components/schemas/ImageFile",
                    "{method} {mime}"
                );
            }
        }
        let image = &doc["components"]["schemas"]["ImageFile"];
        assert_eq!(image["type"], "string");
        assert_eq!(image["format"], "binary");

        // Each refusal the handlers can answer, documented where it can happen.
        for (method, path, statuses) in [
            ("get", "/api/v1/floorplan", &["400", "401", "404"][..]),
            (
                "put",
                "/api/v1/floorplan",
                &["400", "401", "403", "413", "415"][..],
            ),
            (
                "put",
                "/api/v1/anchors/{id}",
                &["400", "401", "403", "413", "422"][..],
            ),
            (
                "delete",
                "/api/v1/anchors/{id}",
                &["401", "403", "404", "409"][..],
            ),
            ("get", "/api/v1/geometry", &["400", "401", "422"][..]),
            ("get", "/api/v1/geometry/grid", &["400", "401", "422"][..]),
            ("get", "/api/v1/tags/{id}/track", &["400", "401"][..]),
        ] {
            let responses = &operation(&doc, method, path)["responses"];
            for status in statuses {
                assert!(
                    responses.get(*status).is_some(),
                    "{method} {path}: {status} undocumented"
                );
            }
        }
        // A query string or a body that does not deserialise is a 400 (the `Query` and
        // `Json` extractors' rejections), wherever there is one.
        for ((method, path), op) in operations(&doc) {
            let has_query = op["parameters"]
                .as_array()
                .is_some_and(|ps| ps.iter().any(|p| p["in"] == "query"));
            if has_query || op.get("requestBody").is_some() {
                assert!(
                    op["responses"].get("400").is_some(),
                    "{method} {path}: takes input but documents no 400"
                );
            }
        }
    }
}
