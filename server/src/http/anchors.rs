//! `/api/v1/anchors`: list, read, create or replace, delete. A change is validated against the
//! whole facility, stored, and applied to the running trackers without a restart.
//!
//! The bodies are core's [`AnchorConfig`] (the facility file's keys, parsed with its
//! `deny_unknown_fields` and validated by core), documented as its mirror
//! [`belfry_proto::api::AnchorBody`]; the tests check that the two read each other's JSON.

use std::sync::Arc;

use axum::Json;
use axum::extract::State;
use axum::extract::rejection::JsonRejection;
use axum::http::StatusCode;
use axum::response::IntoResponse;
use belfry_core::config::{AnchorConfig, Facility, validate_anchor};
use belfry_core::tracker::Layout;
use belfry_proto::AnchorId;
use belfry_proto::api::{AnchorBody, ErrorBody};

use super::openapi::Routes;
use super::{ApiContext, ApiError, Path, now_s};

/// The router of this resource.
pub fn router() -> Routes {
    Routes::new()
        .route(__path_list, list)
        .route(__path_one, one)
        .route(__path_put, put)
        .route(__path_delete, delete)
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
        (status = 200, description = "Every anchor", body = Vec<AnchorBody>),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
    )
)]
async fn list(State(ctx): State<ApiContext>) -> Json<Vec<AnchorConfig>> {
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
        (status = 200, description = "The anchor", body = AnchorBody),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 404, description = "No such anchor", body = ErrorBody),
    )
)]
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
    request_body(content = AnchorBody, description = "The anchor, `id` equal to the path's"),
    responses(
        (status = 200, description = "Replaced; the anchor as stored", body = AnchorBody),
        (status = 201, description = "Created; the anchor as stored", body = AnchorBody),
        (status = 400, description = "Not JSON of the anchor's shape, an unknown key, or an \
            `id` other than the path's", body = ErrorBody),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 403, description = "A read-only token", body = ErrorBody),
        (status = 422, description = "Well-formed but invalid (e.g. a non-finite position, \
            a layout the facility refuses)", body = ErrorBody),
        (status = 500, description = "The database failed", body = ErrorBody),
    )
)]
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

/// Delete an anchor.
///
/// Removed from the layout, the database and the running trackers at once. Needs an admin
/// token.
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
    let mut next = facility.clone();
    next.anchors.retain(|a| a.id.as_str() != id);
    ctx.store.delete_anchor(&id).await?;
    publish(&ctx, &next);
    *facility = next;
    Ok(StatusCode::NO_CONTENT)
}

#[cfg(test)]
mod tests {
    use belfry_core::config::{Ranging, TwrFormula};
    use serde_json::Value;

    use super::*;

    fn anchors() -> Vec<AnchorConfig> {
        let base = AnchorConfig {
            id: AnchorId::new("A1").unwrap(),
            position: [0.0, 9.0, 2.75],
            ranging: Ranging::Css,
            range_variance: None,
            range_error_m: None,
            temperature_c: None,
            frequency_hz: None,
            twr_formula: None,
            scale_correction: None,
        };
        let full = |ranging, twr| AnchorConfig {
            ranging,
            range_variance: Some(0.0004),
            range_error_m: Some(0.0137),
            temperature_c: Some(22.5),
            frequency_hz: Some(40_000.0),
            twr_formula: Some(twr),
            scale_correction: Some(false),
            ..base.clone()
        };
        vec![
            base.clone(),
            full(Ranging::Ultrasonic, TwrFormula::Asymmetric),
            full(Ranging::Uwb, TwrFormula::Symmetric),
            full(Ranging::Css, TwrFormula::Symmetric),
        ]
    }

    /// The anchors API serves and parses core's `AnchorConfig`; its documented mirror
    /// `AnchorBody` reads what it writes and writes what it reads (with its
    /// `deny_unknown_fields`), for every key and every enum value.
    #[test]
    fn anchor_configs_are_anchor_bodies() {
        for a in anchors() {
            let served = serde_json::to_value(&a).unwrap();
            let body: AnchorBody = serde_json::from_value(served.clone()).unwrap();
            let written = serde_json::to_value(&body).unwrap();
            assert_eq!(written, served);
            let parsed: AnchorConfig = serde_json::from_value(written).unwrap();
            assert_eq!(parsed, a);
        }
    }

    #[test]
    fn a_put_body_with_an_unknown_key_is_refused_by_core() {
        let mut v: Value = serde_json::to_value(&anchors()[0]).unwrap();
        v["colour"] = Value::from("red");
        assert!(serde_json::from_value::<AnchorConfig>(v).is_err());
    }
}
