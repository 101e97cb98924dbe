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
    /// `json` (default), `csv` or `geojson`. For CSV and GeoJSON the next page's cursor is
    /// in the `X-Belfry-Next` response header.
    pub format: Option<String>,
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
) -> Result<axum::response::Response, ApiError> {
    use axum::response::IntoResponse;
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
    let format = q.format.as_deref().unwrap_or("json");
    if !matches!(format, "json" | "csv" | "geojson") {
        return Err(ApiError::BadRequest(
            "`format` must be json, csv or geojson".into(),
        ));
    }
    let page = ctx.store.track(&id, from, to, limit, q.after).await?;
    let next = page.next_after_t;
    let mut resp = match format {
        "csv" => (
            [(axum::http::header::CONTENT_TYPE, "text/csv; charset=utf-8")],
            track_csv(&page.rows),
        )
            .into_response(),
        "geojson" => (
            [(axum::http::header::CONTENT_TYPE, "application/geo+json")],
            Json(track_geojson(&id, &page.rows)),
        )
            .into_response(),
        _ => Json(TrackResponse {
            tag: id,
            rows: page.rows,
            next,
        })
        .into_response(),
    };
    if let Some(n) = next
        && let Ok(v) = axum::http::HeaderValue::from_str(&n.to_string())
    {
        resp.headers_mut().insert("x-belfry-next", v);
    }
    Ok(resp)
}

/// A track as CSV: one row per estimate, the covariance's upper triangle in columns.
fn track_csv(rows: &[crate::store::PositionRow]) -> String {
    use std::fmt::Write;
    let mut out =
        String::from("t,x,y,z,status,cov_xx,cov_xy,cov_xz,cov_yy,cov_yz,cov_zz,scale_factor\n");
    for r in rows {
        let c = r.cov;
        let sf = r.scale_factor.map(|v| v.to_string()).unwrap_or_default();
        let _ = writeln!(
            out,
            "{},{},{},{},{},{},{},{},{},{},{},{sf}",
            r.t, r.x, r.y, r.z, r.status, c[0], c[1], c[2], c[3], c[4], c[5]
        );
    }
    out
}

/// A track as GeoJSON: a `LineString` of the path plus one `Point` per estimate. Coordinates
/// are facility metres `[x, y, z]`, not WGS84 longitude and latitude: GIS tools must be told
/// the facility's local projection.
fn track_geojson(tag: &str, rows: &[crate::store::PositionRow]) -> serde_json::Value {
    let line: Vec<[f64; 3]> = rows.iter().map(|r| [r.x, r.y, r.z]).collect();
    let mut features = vec![serde_json::json!({
        "type": "Feature",
        "geometry": { "type": "LineString", "coordinates": line },
        "properties": { "tag": tag, "from": rows.first().map(|r| r.t), "to": rows.last().map(|r| r.t) }
    })];
    features.extend(rows.iter().map(|r| {
        serde_json::json!({
            "type": "Feature",
            "geometry": { "type": "Point", "coordinates": [r.x, r.y, r.z] },
            "properties": { "tag": tag, "t": r.t, "status": r.status, "cov": r.cov }
        })
    }));
    serde_json::json!({ "type": "FeatureCollection", "features": features })
}
