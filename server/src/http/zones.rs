//! `/api/v1/zones` (list, read, create or replace, delete) and `/api/v1/events` (the events
//! the pipeline's zone engines derived, a page at a time). A zone change is validated,
//! stored, and applied to the running zone engines at once (a tag inside a removed zone gets
//! its `exit`).

use std::sync::Arc;

use axum::Json;
use axum::extract::State;
use axum::extract::rejection::JsonRejection;
use axum::http::StatusCode;
use axum::response::IntoResponse;
use belfry_core::config::validate_zones;
use belfry_proto::api::{
    DEFAULT_EVENT_LIMIT, ErrorBody, EventPage, EventQuery, MAX_EVENT_LIMIT, Zone, ZoneBody,
    ZoneError,
};
use belfry_proto::time::now_unix_s;
use belfry_proto::{TagId, ZoneId};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::{ApiContext, ApiError, Path, Query};
use crate::store::EventFilter;

/// The router of this resource.
pub fn router() -> OpenApiRouter<ApiContext> {
    OpenApiRouter::default()
        .routes(routes!(list))
        .routes(routes!(one, put, delete))
        .routes(routes!(events))
}

/// List the zones.
#[utoipa::path(
    get,
    path = "/api/v1/zones",
    operation_id = "list_zones",
    tag = "zones",
    security(("bearer" = [])),
    responses(
        (status = 200, description = "Every zone", body = Vec<Zone>),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
    )
)]
async fn list(State(ctx): State<ApiContext>) -> Json<Vec<Zone>> {
    Json(ctx.facility.lock().await.zones.clone())
}

/// One zone.
#[utoipa::path(
    get,
    path = "/api/v1/zones/{id}",
    operation_id = "get_zone",
    tag = "zones",
    security(("bearer" = [])),
    params(("id" = ZoneId, Path, description = "The zone")),
    responses(
        (status = 200, description = "The zone", body = Zone),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 404, description = "No such zone", body = ErrorBody),
    )
)]
async fn one(
    State(ctx): State<ApiContext>,
    Path(id): Path<String>,
) -> Result<Json<Zone>, ApiError> {
    ctx.facility
        .lock()
        .await
        .zones
        .iter()
        .find(|z| z.id.as_str() == id)
        .cloned()
        .map(Json)
        .ok_or_else(|| ApiError::NotFound(format!("unknown zone {id:?}")))
}

/// Create or replace a zone.
///
/// The body is the zone's keys of the facility file's `[[zones]]` as JSON (unknown keys are
/// refused); `id` may be left out (it is the path's) or must equal the path's. The polygon
/// must be a simple polygon (no edge crossing or touching another) of at least 0.01 m^2, and
/// `z_min_m <= z_max_m`: what JSON Schema cannot say is refused with 422. Applied to the
/// running zone engines at once. Needs an admin token.
#[utoipa::path(
    put,
    path = "/api/v1/zones/{id}",
    operation_id = "put_zone",
    tag = "zones",
    security(("bearer" = [])),
    params(("id" = ZoneId, Path, description = "The zone")),
    request_body(content = ZoneBody, description = "The zone (`id` optional, else the path's)"),
    responses(
        (status = 200, description = "Replaced; the zone as stored", body = Zone),
        (status = 201, description = "Created; the zone as stored", body = Zone),
        (status = 400, description = "An invalid zone id, not JSON of the zone's shape, an \
            unknown key, or an `id` other than the path's", body = ErrorBody),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 403, description = "A read-only token", body = ErrorBody),
        (status = 413, description = "A body over 2 MB", body = ErrorBody),
        (status = 422, description = "Well-formed but invalid: a polygon that is not simple \
            or too small, `z_min_m` above `z_max_m`", body = ErrorBody),
        (status = 500, description = "The database failed", body = ErrorBody),
        (status = 503, description = "The database stayed locked past its busy timeout",
            body = ErrorBody),
    )
)]
async fn put(
    State(ctx): State<ApiContext>,
    Path(id): Path<String>,
    body: Result<Json<ZoneBody>, JsonRejection>,
) -> Result<impl IntoResponse, ApiError> {
    let id = ZoneId::new(&id).map_err(|e| ApiError::BadRequest(format!("zone id: {e}")))?;
    let Json(body) = body.map_err(|e| {
        if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::TooLarge(format!("the zone body is too large: {}", e.body_text()))
        } else {
            ApiError::BadRequest(e.body_text())
        }
    })?;
    let zone = body.into_zone(id).map_err(|e| match e {
        ZoneError::IdMismatch { .. } => ApiError::BadRequest(e.to_string()),
        e => ApiError::Invalid(e.to_string()),
    })?;
    let mut facility = ctx.facility.lock().await;
    let mut zones = facility.zones.clone();
    let created = match zones.iter_mut().find(|z| z.id == zone.id) {
        Some(slot) => {
            *slot = zone.clone();
            false
        }
        None => {
            zones.push(zone.clone());
            true
        }
    };
    validate_zones(&zones).map_err(|e| ApiError::Invalid(e.to_string()))?;
    ctx.store.put_zone(&zone, now_unix_s()).await?;
    let _ = ctx.pipeline.zones.send(Arc::new(zones.clone()));
    facility.zones = zones;
    let status = if created {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok((status, Json(zone)))
}

/// Delete a zone.
///
/// Removed from the database and the running zone engines at once: a tag inside it gets an
/// `exit`. Its past events stay. Needs an admin token.
#[utoipa::path(
    delete,
    path = "/api/v1/zones/{id}",
    operation_id = "delete_zone",
    tag = "zones",
    security(("bearer" = [])),
    params(("id" = ZoneId, Path, description = "The zone")),
    responses(
        (status = 204, description = "Deleted"),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 403, description = "A read-only token", body = ErrorBody),
        (status = 404, description = "No such zone", body = ErrorBody),
        (status = 500, description = "The database failed", body = ErrorBody),
        (status = 503, description = "The database stayed locked past its busy timeout",
            body = ErrorBody),
    )
)]
async fn delete(
    State(ctx): State<ApiContext>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    let mut facility = ctx.facility.lock().await;
    if !facility.zones.iter().any(|z| z.id.as_str() == id) {
        return Err(ApiError::NotFound(format!("unknown zone {id:?}")));
    }
    let zones: Vec<Zone> = facility
        .zones
        .iter()
        .filter(|z| z.id.as_str() != id)
        .cloned()
        .collect();
    ctx.store.delete_zone(&id).await?;
    let _ = ctx.pipeline.zones.send(Arc::new(zones.clone()));
    facility.zones = zones;
    Ok(StatusCode::NO_CONTENT)
}

/// Events, one page at a time.
///
/// Zone `enter`, `exit`, `dwell` and tag `lost`, `found` events from `from` to `to`, in the
/// order they were derived (per tag in time order), at most `limit` per page, optionally of
/// one tag, one zone or one kind. When more follow, pass the page's `next` as `after=` with
/// the same filters.
#[utoipa::path(
    get,
    path = "/api/v1/events",
    operation_id = "list_events",
    tag = "zones",
    security(("bearer" = [])),
    params(EventQuery),
    responses(
        (status = 200, description = "One page of events", body = EventPage),
        (status = 400, description = "`from` above `to`, an invalid tag or zone id, an \
            unknown kind, or a parameter of the wrong type or out of its range",
            body = ErrorBody),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 500, description = "The database failed", body = ErrorBody),
    )
)]
async fn events(
    State(ctx): State<ApiContext>,
    Query(q): Query<EventQuery>,
) -> Result<Json<EventPage>, ApiError> {
    // One clock reading for every relative time of the request.
    let now = belfry_proto::time::now_unix_s();
    let from = q.from.map_or(0.0, |w| w.resolve(now));
    let to = q.to.map_or(f64::MAX, |w| w.resolve(now));
    if !from.is_finite() || !to.is_finite() || from > to {
        return Err(ApiError::BadRequest(
            "`from` and `to` must be finite with from <= to".into(),
        ));
    }
    let limit = q.limit.unwrap_or(DEFAULT_EVENT_LIMIT);
    if !(1..=MAX_EVENT_LIMIT).contains(&limit) {
        return Err(ApiError::BadRequest(format!(
            "`limit` must be within 1..={MAX_EVENT_LIMIT}"
        )));
    }
    if q.after.is_some_and(|a| a < 0) {
        return Err(ApiError::BadRequest("`after` must be at least 0".into()));
    }
    if let Some(t) = &q.tag {
        TagId::new(t).map_err(|e| ApiError::BadRequest(format!("tag id: {e}")))?;
    }
    if let Some(z) = &q.zone {
        ZoneId::new(z).map_err(|e| ApiError::BadRequest(format!("zone id: {e}")))?;
    }
    let page = ctx
        .store
        .events(&EventFilter {
            from,
            to,
            tag: q.tag,
            zone: q.zone,
            kinds: q.kind.into_iter().collect(),
            after: q.after,
            limit,
        })
        .await?;
    Ok(Json(EventPage {
        events: page.events,
        next: page.next,
    }))
}
