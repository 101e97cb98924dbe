//! `/api/v1/anchors`: list, read, create or replace, delete. A change is validated against the
//! whole facility, stored, and applied to the running trackers without a restart.

use std::sync::Arc;

use axum::extract::State;
use axum::extract::rejection::JsonRejection;
use axum::http::StatusCode;
use axum::response::IntoResponse;
use axum::routing::get;
use axum::{Json, Router};
use belfry_core::config::{AnchorConfig, Facility, validate_anchor};
use belfry_core::tracker::Layout;

use super::{ApiContext, ApiError, Path};

/// The router of this resource.
pub fn router() -> Router<ApiContext> {
    Router::new()
        .route("/api/v1/anchors", get(list))
        .route("/api/v1/anchors/{id}", get(one).put(put).delete(delete))
}

async fn list(State(ctx): State<ApiContext>) -> Json<Vec<AnchorConfig>> {
    Json(ctx.facility.lock().await.anchors.clone())
}

async fn one(
    State(ctx): State<ApiContext>,
    Path(id): Path<String>,
) -> Result<Json<AnchorConfig>, ApiError> {
    ctx.facility
        .lock()
        .await
        .anchor(&id)
        .cloned()
        .map(Json)
        .ok_or_else(|| ApiError::NotFound(format!("unknown anchor {id:?}")))
}

fn now_s() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// Applies a changed facility: store first (so a change that cannot be kept is not applied),
/// then the trackers.
fn publish(ctx: &ApiContext, facility: &Facility) {
    let _ = ctx.pipeline.layout.send(Arc::new(Layout::new(facility)));
}

async fn put(
    State(ctx): State<ApiContext>,
    Path(id): Path<String>,
    body: Result<Json<AnchorConfig>, JsonRejection>,
) -> Result<impl IntoResponse, ApiError> {
    let Json(anchor) = body.map_err(|e| ApiError::BadRequest(e.body_text()))?;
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
    ctx.store.put_anchor(&anchor, now_s()).await?;
    publish(&ctx, &next);
    *facility = next;
    let status = if created {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok((status, Json(anchor)))
}

async fn delete(
    State(ctx): State<ApiContext>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    let mut facility = ctx.facility.lock().await;
    if facility.anchor(&id).is_none() {
        return Err(ApiError::NotFound(format!("unknown anchor {id:?}")));
    }
    let mut next = facility.clone();
    next.anchors.retain(|a| a.id.as_str() != id);
    ctx.store.delete_anchor(&id).await?;
    publish(&ctx, &next);
    *facility = next;
    Ok(StatusCode::NO_CONTENT)
}
