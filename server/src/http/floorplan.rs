//! `/api/v1/floorplan`: the floor plan image the dashboard draws under its map.
//!
//! `PUT` takes the image itself as the body (`Content-Type` `image/png`, `image/jpeg` or
//! `image/svg+xml`, checked against the content, at most [`MAX_BYTES`]) and its bounds in
//! metres as a query parameter, and stores it in the database; `GET` serves the uploaded
//! image, or else the facility file's `[floorplan]`, with its bounds in the `X-Belfry-Bounds`
//! header; `DELETE` removes the upload (the configured one, if any, is served again). What a
//! floor plan may be is [`crate::floorplan`]'s; this file maps its errors to statuses.

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{DefaultBodyLimit, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use belfry_proto::api::{
    BOUNDS_HEADER, ErrorBody, FLOORPLAN_SOURCE_HEADER, FloorplanGetQuery, FloorplanQuery,
};

use super::{ApiContext, ApiError, Query};
use crate::floorplan::{Floorplan, FloorplanError, MAX_BYTES, Source};
use utoipa_axum::router::{OpenApiRouter, UtoipaMethodRouterExt};
use utoipa_axum::routes;

/// The router of this resource.
pub fn router() -> OpenApiRouter<ApiContext> {
    OpenApiRouter::default()
        .routes(routes!(get, delete))
        // One byte over the limit lets `Floorplan::check` name the limit in its message;
        // axum's own limit (2 MB by default) would refuse a valid plan with a bare 413.
        .routes(routes!(put).layer(DefaultBodyLimit::max(MAX_BYTES + 1)))
}

impl From<FloorplanError> for ApiError {
    fn from(e: FloorplanError) -> Self {
        match e {
            FloorplanError::TooLarge { .. } => ApiError::TooLarge(e.to_string()),
            FloorplanError::UnsupportedType(_) => ApiError::UnsupportedMediaType(e.to_string()),
            FloorplanError::BadContent(_) | FloorplanError::BadBounds(_) => {
                ApiError::BadRequest(e.to_string())
            }
            FloorplanError::Read { .. } => ApiError::Internal(e.into()),
        }
    }
}

/// An image file as a body: bytes (`format: binary`), what `PUT` takes and `GET` serves. No
/// JSON Schema can say "a PNG": the server checks the content against the declared type.
struct ImageFile;

impl utoipa::PartialSchema for ImageFile {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::schema::{ObjectBuilder, Type};
        use utoipa::openapi::{KnownFormat, SchemaFormat};
        ObjectBuilder::new()
            .schema_type(Type::String)
            .format(Some(SchemaFormat::KnownFormat(KnownFormat::Binary)))
            .description(Some(
                "The image file's bytes: a PNG, JPEG or SVG image of the declared \
                 `Content-Type`, at most 4 MiB",
            ))
            .into()
    }
}

impl utoipa::ToSchema for ImageFile {}

/// The floor plan image.
///
/// The uploaded image, or else the one of the facility file's `[floorplan]` table, as its
/// own media type. `X-Belfry-Bounds` says which rectangle of the facility frame it covers
/// (`xmin,ymin,xmax,ymax`, metres; the image's left edge at `xmin`, its bottom edge at
/// `ymin`), `X-Belfry-Floorplan-Source` whether it was uploaded (`api`) or configured
/// (`config`).
#[utoipa::path(
    get,
    path = "/api/v1/floorplan",
    operation_id = "get_floorplan",
    tag = "floorplan",
    security(("bearer" = [])),
    params(FloorplanGetQuery),
    responses(
        (status = 200, description = "The image",
            content(
                (ImageFile = "image/png"),
                (ImageFile = "image/jpeg"),
                (ImageFile = "image/svg+xml"),
            ),
            headers(
                ("x-belfry-bounds" = String,
                    description = "`xmin,ymin,xmax,ymax` of the facility frame, metres"),
                ("x-belfry-floorplan-source" = String, description = "`api` or `config`"),
            )),
        (status = 204, description = "No floor plan, and `optional=true`"),
        (status = 400, description = "`optional` other than `true` or `false`", body = ErrorBody),
        (status = 304, description = "Unchanged since the `ETag` given in `If-None-Match`"),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 404, description = "No floor plan is configured or uploaded", body = ErrorBody),
        (status = 500, description = "The database failed", body = ErrorBody),
    )
)]
async fn get(
    State(ctx): State<ApiContext>,
    Query(q): Query<FloorplanGetQuery>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let (fp, source) = match ctx.store.floorplan().await? {
        Some(fp) => (fp, Source::Api),
        None => match &ctx.configured_floorplan {
            Some(fp) => ((**fp).clone(), Source::Config),
            None if q.optional == Some(true) => return Ok(StatusCode::NO_CONTENT.into_response()),
            None => {
                return Err(ApiError::NotFound(
                    "no floor plan: configure [floorplan] in the facility file or PUT one".into(),
                ));
            }
        },
    };
    // Changes with every upload (its time) and between an upload and the configured plan.
    let etag = format!(
        "\"{}-{:x}-{}\"",
        source.as_str(),
        fp.updated_t.to_bits(),
        fp.image.len()
    );
    let etag = HeaderValue::from_str(&etag).ok();
    if let (Some(tag), Some(seen)) = (&etag, headers.get(header::IF_NONE_MATCH))
        && seen == tag
    {
        let mut resp = StatusCode::NOT_MODIFIED.into_response();
        resp.headers_mut().insert(header::ETAG, tag.clone());
        return Ok(resp);
    }
    let mut resp = fp.image.clone().into_response();
    let h = resp.headers_mut();
    if let Some(tag) = etag {
        h.insert(header::ETAG, tag);
    }
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static(fp.image_type.mime()),
    );
    // An uploaded SVG could carry script: never let a browser run it or guess another type,
    // even when someone opens this URL directly (the dashboard draws it as an <img>, where
    // scripts never run anyway).
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static("default-src 'none'; style-src 'unsafe-inline'; img-src data:"),
    );
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    if let Ok(v) = HeaderValue::from_str(&fp.bounds_text()) {
        h.insert(BOUNDS_HEADER, v);
    }
    h.insert(
        FLOORPLAN_SOURCE_HEADER,
        HeaderValue::from_static(source.as_str()),
    );
    Ok(resp)
}

/// Upload the floor plan.
///
/// The body is the image file itself, its `Content-Type` `image/png`, `image/jpeg` or
/// `image/svg+xml` (checked against the content), at most 4 MiB; `bounds` places it in the
/// facility frame. Replaces any earlier upload and is kept across restarts. Needs an admin
/// token.
#[utoipa::path(
    put,
    path = "/api/v1/floorplan",
    operation_id = "put_floorplan",
    tag = "floorplan",
    security(("bearer" = [])),
    params(FloorplanQuery),
    request_body(description = "The image file, at most 4 MiB: a PNG, JPEG or SVG image, its \
        content of the type its `Content-Type` declares",
        content(
            (ImageFile = "image/png"),
            (ImageFile = "image/jpeg"),
            (ImageFile = "image/svg+xml"),
        )),
    responses(
        (status = 204, description = "Stored"),
        (status = 400, description = "Missing `bounds`, `bounds` not of its pattern or without \
            `xmin < xmax` and `ymin < ymax`, an empty body, or a body that is not an image of \
            its declared type", body = ErrorBody),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 403, description = "A read-only token", body = ErrorBody),
        (status = 413, description = "The image is larger than 4 MiB", body = ErrorBody),
        (status = 415, description = "No `Content-Type`, or none of the accepted image types",
            body = ErrorBody),
        (status = 500, description = "The database failed", body = ErrorBody),
    )
)]
async fn put(
    State(ctx): State<ApiContext>,
    Query(q): Query<FloorplanQuery>,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> Result<StatusCode, ApiError> {
    let declared = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .ok_or_else(|| {
            ApiError::UnsupportedMediaType(
                "a floor plan needs a Content-Type: image/png, image/jpeg or image/svg+xml".into(),
            )
        })?
        .to_owned();
    let body = body.map_err(|e| {
        if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::TooLarge(format!(
                "the floor plan is larger than the limit of {MAX_BYTES} bytes"
            ))
        } else {
            ApiError::BadRequest(e.body_text())
        }
    })?;
    super::check_form(
        &q.bounds,
        belfry_proto::api::BOUNDS_PATTERN,
        belfry_proto::Bounds::FORM,
        "bounds",
    )?;
    let bounds = Floorplan::parse_bounds(&q.bounds)?;
    let fp = Floorplan::check(
        body,
        Some(&declared),
        bounds,
        belfry_proto::time::now_unix_s(),
    )?;
    ctx.store.put_floorplan(&fp).await?;
    tracing::info!(
        content_type = fp.image_type.mime(),
        bytes = fp.image.len(),
        bounds = %fp.bounds_text(),
        "floor plan uploaded"
    );
    Ok(StatusCode::NO_CONTENT)
}

/// Delete the uploaded floor plan.
///
/// The facility file's `[floorplan]`, if any, is served again. Needs an admin token.
#[utoipa::path(
    delete,
    path = "/api/v1/floorplan",
    operation_id = "delete_floorplan",
    tag = "floorplan",
    security(("bearer" = [])),
    responses(
        (status = 204, description = "Deleted"),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 403, description = "A read-only token", body = ErrorBody),
        (status = 404, description = "No floor plan was uploaded", body = ErrorBody),
        (status = 500, description = "The database failed", body = ErrorBody),
    )
)]
async fn delete(State(ctx): State<ApiContext>) -> Result<StatusCode, ApiError> {
    if ctx.store.delete_floorplan().await? {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::NotFound("no floor plan was uploaded".into()))
    }
}
