//! `/api/v1/tags`: the tag list, a tag's latest position, and its stored track.

use axum::extract::State;
use axum::routing::get;
use axum::{Json, Router};
use belfry_proto::ids::validate_id;
use serde::{Deserialize, Serialize};

use super::{ApiContext, ApiError, Path, Query};

/// Largest page of a track.
pub const MAX_TRACK_LIMIT: u32 = 10_000;
/// Page size when `limit` is not given.
pub const DEFAULT_TRACK_LIMIT: u32 = 1_000;

/// The router of this resource.
pub fn router() -> Router<ApiContext> {
    Router::new()
        .route("/api/v1/tags", get(list))
        .route("/api/v1/tags/{id}/position", get(position))
        .route("/api/v1/tags/{id}/track", get(track))
}

/// One row of the tag list.
#[derive(Debug, Serialize, Deserialize)]
pub struct TagSummary {
    /// The tag.
    pub id: String,
    /// Time of its last estimate, Unix s.
    pub t: f64,
    /// Last position, metres.
    pub x: f64,
    /// Last position, metres.
    pub y: f64,
    /// Last position, metres.
    pub z: f64,
    /// Last status.
    pub status: String,
}

async fn list(State(ctx): State<ApiContext>) -> Result<Json<Vec<TagSummary>>, ApiError> {
    let mut out: Vec<TagSummary> = ctx
        .pipeline
        .latest
        .all()
        .iter()
        .map(|e| TagSummary {
            id: e.tag.to_string(),
            t: e.t,
            x: e.x,
            y: e.y,
            z: e.z,
            status: status_name(e.status).to_owned(),
        })
        .collect();
    // Tags known from before a restart, not yet seen by this process.
    for row in ctx.store.tags().await? {
        if !out.iter().any(|s| s.id == row.id) {
            out.push(TagSummary {
                id: row.id,
                t: row.last_seen_t,
                x: row.x,
                y: row.y,
                z: row.z,
                status: row.status,
            });
        }
    }
    out.sort_by(|a, b| a.id.cmp(&b.id));
    Ok(Json(out))
}

fn status_name(s: belfry_core::tracker::Status) -> &'static str {
    use belfry_core::tracker::Status;
    match s {
        Status::Ok => "ok",
        Status::DeadReckoning => "dead_reckoning",
        Status::Degraded => "degraded",
        Status::Lost => "lost",
    }
}

fn check_id(id: &str) -> Result<(), ApiError> {
    validate_id(id).map_err(|e| ApiError::BadRequest(format!("tag id: {e}")))
}

async fn position(
    State(ctx): State<ApiContext>,
    Path(id): Path<String>,
) -> Result<axum::response::Response, ApiError> {
    use axum::response::IntoResponse;
    check_id(&id)?;
    if let Some(e) = ctx.pipeline.latest.get(&id) {
        return Ok(Json(&*e).into_response());
    }
    // Known from before a restart: its last stored row.
    if let Some(row) = ctx.store.tags().await?.into_iter().find(|r| r.id == id) {
        return Ok(Json(TagSummary {
            id: row.id,
            t: row.last_seen_t,
            x: row.x,
            y: row.y,
            z: row.z,
            status: row.status,
        })
        .into_response());
    }
    Err(ApiError::NotFound(format!("unknown tag {id:?}")))
}

/// Query of `/track`.
#[derive(Debug, Deserialize)]
pub struct TrackQuery {
    /// Start, Unix s (inclusive); default: the beginning.
    pub from: Option<f64>,
    /// End, Unix s (inclusive); default: no end.
    pub to: Option<f64>,
    /// Rows per page, 1..=10000; default 1000.
    pub limit: Option<u32>,
    /// Cursor: the `next` of the previous page (rows strictly after this time).
    pub after: Option<f64>,
}

/// One page of a track.
#[derive(Debug, Serialize)]
pub struct TrackResponse {
    /// The tag.
    pub tag: String,
    /// Rows in time order.
    pub rows: Vec<crate::store::PositionRow>,
    /// Cursor for the next page (`after=`), absent on the last page.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub next: Option<f64>,
}

async fn track(
    State(ctx): State<ApiContext>,
    Path(id): Path<String>,
    Query(q): Query<TrackQuery>,
) -> Result<Json<TrackResponse>, ApiError> {
    check_id(&id)?;
    let from = q.from.unwrap_or(0.0);
    let to = q.to.unwrap_or(f64::MAX);
    if !from.is_finite() || !to.is_finite() || from > to {
        return Err(ApiError::BadRequest(
            "`from` and `to` must be finite with from <= to".into(),
        ));
    }
    if q.after.is_some_and(|a| !a.is_finite()) {
        return Err(ApiError::BadRequest("`after` must be a finite time".into()));
    }
    let limit = q.limit.unwrap_or(DEFAULT_TRACK_LIMIT);
    if !(1..=MAX_TRACK_LIMIT).contains(&limit) {
        return Err(ApiError::BadRequest(format!(
            "`limit` must be within 1..={MAX_TRACK_LIMIT}"
        )));
    }
    let page = ctx.store.track(&id, from, to, limit, q.after).await?;
    Ok(Json(TrackResponse {
        tag: id,
        rows: page.rows,
        next: page.next_after_t,
    }))
}
