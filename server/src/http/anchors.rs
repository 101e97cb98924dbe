//! `/api/v1/anchors`: list, read, create or replace, delete. A change is validated against the
//! whole facility, stored, and applied to the running trackers without a restart.
//!
//! The bodies are [`Anchor`]s, the facility file's `[[anchors]]` keys as JSON (parsed with
//! its `deny_unknown_fields`, validated by core): the very type the facility holds.

use std::sync::Arc;

use axum::Json;
use axum::extract::State;
use axum::extract::rejection::JsonRejection;
use axum::http::StatusCode;
use axum::response::IntoResponse;
use belfry_core::config::{Facility, validate_anchor};
use belfry_core::tracker::Layout;
use belfry_proto::AnchorId;
use belfry_proto::api::{Anchor, ErrorBody};
use belfry_proto::time::now_unix_s;

use super::{ApiContext, ApiError, Path};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

/// The router of this resource.
pub fn router() -> OpenApiRouter<ApiContext> {
    OpenApiRouter::default()
        .routes(routes!(list))
        .routes(routes!(one, put, delete))
}

/// List the anchors.
///
/// The anchors of the facility as currently configured, in the facility file's order (later
/// additions last).
#[utoipa::path(
    get,
    path = "/api/v1/anchors",
    operation_id = "list_anchors",
    tag = "anchors",
    security(("bearer" = [])),
    responses(
        (status = 200, description = "Every anchor", body = Vec<Anchor>),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
    )
)]
async fn list(State(ctx): State<ApiContext>) -> Json<Vec<Anchor>> {
    Json(ctx.facility.lock().await.anchors.clone())
}

/// One anchor.
#[utoipa::path(
    get,
    path = "/api/v1/anchors/{id}",
    operation_id = "get_anchor",
    tag = "anchors",
    security(("bearer" = [])),
    params(("id" = AnchorId, Path, description = "The anchor")),
    responses(
        (status = 200, description = "The anchor", body = Anchor),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 404, description = "No such anchor", body = ErrorBody),
    )
)]
async fn one(
    State(ctx): State<ApiContext>,
    Path(id): Path<String>,
) -> Result<Json<Anchor>, ApiError> {
    ctx.facility
        .lock()
        .await
        .anchor(&id)
        .cloned()
        .map(Json)
        .ok_or_else(|| ApiError::NotFound(format!("unknown anchor {id:?}")))
}

/// Applies a changed facility: store first (so a change that cannot be kept is not applied),
/// then the trackers.
fn publish(ctx: &ApiContext, facility: &Facility) {
    let _ = ctx.pipeline.layout.send(Arc::new(Layout::new(facility)));
}

/// Create or replace an anchor.
///
/// The body is the anchor's keys of the facility file as JSON (unknown keys are refused); its
/// `id` must be the path's. The changed layout is validated as a whole, stored, and applied
/// to the running trackers at once. Needs an admin token.
#[utoipa::path(
    put,
    path = "/api/v1/anchors/{id}",
    operation_id = "put_anchor",
    tag = "anchors",
    security(("bearer" = [])),
    params(("id" = AnchorId, Path, description = "The anchor")),
    request_body(content = Anchor, description = "The anchor, `id` equal to the path's"),
    responses(
        (status = 200, description = "Replaced; the anchor as stored", body = Anchor),
        (status = 201, description = "Created; the anchor as stored", body = Anchor),
        (status = 400, description = "Not JSON of the anchor's shape, an unknown key, or an \
            `id` other than the path's", body = ErrorBody),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 403, description = "A read-only token", body = ErrorBody),
        (status = 413, description = "A body over 2 MB", body = ErrorBody),
        (status = 422, description = "Well-formed but invalid (e.g. a non-finite position, \
            a layout the facility refuses)", body = ErrorBody),
        (status = 500, description = "The database failed", body = ErrorBody),
    )
)]
async fn put(
    State(ctx): State<ApiContext>,
    Path(id): Path<String>,
    body: Result<Json<Anchor>, JsonRejection>,
) -> Result<impl IntoResponse, ApiError> {
    let Json(anchor) = body.map_err(|e| {
        if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
            // axum's default body limit (2 MB); an anchor is a few hundred bytes.
            ApiError::TooLarge(format!("the anchor body is too large: {}", e.body_text()))
        } else {
            ApiError::BadRequest(e.body_text())
        }
    })?;
    if anchor.id.as_str() != id {
        return Err(ApiError::BadRequest(format!(
            "the body's id {:?} differs from the path's {id:?}",
            anchor.id.as_str()
        )));
    }
    validate_anchor(&anchor, "anchor").map_err(|e| ApiError::Invalid(e.to_string()))?;
    let mut facility = ctx.facility.lock().await;
    let mut next = facility.clone();
    let created = match next.anchors.iter_mut().find(|a| a.id == anchor.id) {
        Some(slot) => {
            *slot = anchor.clone();
            false
        }
        None => {
            next.anchors.push(anchor.clone());
            true
        }
    };
    next.validate()
        .map_err(|e| ApiError::Invalid(e.to_string()))?;
    ctx.store.put_anchor(&anchor, now_unix_s()).await?;
    publish(&ctx, &next);
    *facility = next;
    let status = if created {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok((status, Json(anchor)))
}

/// Delete an anchor.
///
/// Removed from the layout, the database and the running trackers at once. The last anchor
/// cannot be deleted (409): a facility without anchors locates nothing, and a simulated one
/// (`belfryd demo`) would not start again on that database; replace it with `PUT` instead.
/// Needs an admin token.
#[utoipa::path(
    delete,
    path = "/api/v1/anchors/{id}",
    operation_id = "delete_anchor",
    tag = "anchors",
    security(("bearer" = [])),
    params(("id" = AnchorId, Path, description = "The anchor")),
    responses(
        (status = 204, description = "Deleted"),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 403, description = "A read-only token", body = ErrorBody),
        (status = 404, description = "No such anchor", body = ErrorBody),
        (status = 409, description = "The facility's last anchor", body = ErrorBody),
        (status = 422, description = "The layout without it is invalid", body = ErrorBody),
        (status = 500, description = "The database failed", body = ErrorBody),
    )
)]
async fn delete(
    State(ctx): State<ApiContext>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    let mut facility = ctx.facility.lock().await;
    if facility.anchor(&id).is_none() {
        return Err(ApiError::NotFound(format!("unknown anchor {id:?}")));
    }
    if facility.anchors.len() == 1 {
        return Err(ApiError::Conflict(format!(
            "{id:?} is the facility's last anchor: a facility needs at least one (PUT a \
             replacement instead)"
        )));
    }
    let mut next = facility.clone();
    next.anchors.retain(|a| a.id.as_str() != id);
    next.validate()
        .map_err(|e| ApiError::Invalid(e.to_string()))?;
    ctx.store.delete_anchor(&id).await?;
    publish(&ctx, &next);
    *facility = next;
    Ok(StatusCode::NO_CONTENT)
}
