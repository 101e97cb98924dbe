//! `/api/v1/tags`: the tag list, a tag's latest position, and its stored track.

use axum::Json;
use axum::extract::State;
use axum::response::{IntoResponse, Response};
use belfry_proto::TagId;
use belfry_proto::api::{
    self, ErrorBody, PositionResponse, TRACK_CSV_HEADER, TagSummary, TrackFormat, TrackPage,
    TrackQuery, TrackRow,
};
pub use belfry_proto::api::{DEFAULT_TRACK_LIMIT, MAX_TRACK_LIMIT};
use belfry_proto::ids::validate_id;

use super::{ApiContext, ApiError, Path, Query};
use crate::store::{PositionRow, TagRow};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

/// The router of this resource.
pub fn router() -> OpenApiRouter<ApiContext> {
    OpenApiRouter::default()
        .routes(routes!(list))
        .routes(routes!(position))
        .routes(routes!(track))
}

/// List the tags.
///
/// Every tag with its latest position: those tracked by this process and those known only
/// from the database (e.g. after a restart), sorted by id. A tag with a registry entry
/// (`/api/v1/tags/{id}/info`) also has its `name`, `kind`, `group` and `colour` (each left
/// out when not set); a registered tag never seen is not listed (it has no position:
/// `GET /api/v1/registry` lists every entry).
#[utoipa::path(
    get,
    path = "/api/v1/tags",
    operation_id = "list_tags",
    tag = "tags",
    security(("bearer" = [])),
    responses(
        (status = 200, description = "Every known tag, sorted by id", body = Vec<TagSummary>),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 500, description = "The database failed", body = ErrorBody),
        (status = 503, description = "Not answered within `server.request_timeout_s`",
            body = ErrorBody),
    )
)]
async fn list(State(ctx): State<ApiContext>) -> Result<Json<Vec<TagSummary>>, ApiError> {
    let mut out: Vec<TagSummary> = ctx
        .pipeline
        .latest
        .all()
        .iter()
        .map(|e| TagSummary {
            id: e.tag.clone(),
            t: e.t,
            x: e.x,
            y: e.y,
            z: e.z,
            status: e.status,
            name: None,
            kind: None,
            group: None,
            colour: None,
        })
        .collect();
    // Tags known from before a restart, not yet seen by this process.
    let live: std::collections::HashSet<String> = out.iter().map(|s| s.id.to_string()).collect();
    for row in ctx.store.tags().await? {
        if live.contains(&row.id) {
            continue;
        }
        match stored_summary(row) {
            Ok(s) => out.push(s),
            Err(e) => tracing::warn!(error = %e, "skipping a stored tag"),
        }
    }
    // A tag that has fallen silent has no epoch that could mark it lost: judge its last
    // estimate's age against the server's clock instead.
    let lost_after_s = ctx.facility.lock().await.tracking.lost_after_s;
    let now = belfry_proto::time::now_unix_s();
    for s in &mut out {
        if now - s.t > lost_after_s {
            s.status = api::Status::Lost;
        }
    }
    // What the registry says about each (few tags have an entry; none is listed for it).
    let mut registry: std::collections::HashMap<String, belfry_proto::api::RegistryEntry> = ctx
        .store
        .registry()
        .await?
        .into_iter()
        .map(|e| (e.id.to_string(), e))
        .collect();
    for s in &mut out {
        if let Some(e) = registry.remove(s.id.as_str()) {
            s.name = e.name;
            s.kind = e.kind;
            s.group = e.group;
            s.colour = e.colour;
        }
    }
    out.sort_by(|a, b| a.id.cmp(&b.id));
    Ok(Json(out))
}

/// A tag's stored bookkeeping as a summary; fails only on a database row that this server
/// did not write (an invalid id or status).
fn stored_summary(row: TagRow) -> anyhow::Result<TagSummary> {
    Ok(TagSummary {
        id: TagId::new(&row.id).map_err(|e| anyhow::anyhow!("stored tag {:?}: {e}", row.id))?,
        t: row.last_seen_t,
        x: row.x,
        y: row.y,
        z: row.z,
        status: row.status.parse()?,
        name: None,
        kind: None,
        group: None,
        colour: None,
    })
}

fn check_id(id: &str) -> Result<(), ApiError> {
    validate_id(id).map_err(|e| ApiError::BadRequest(format!("tag id: {e}")))
}

/// A tag's latest position.
///
/// The latest estimate when this process has tracked the tag (the same JSON as the
/// WebSocket stream sends), otherwise its last stored position (a `TagSummary`).
#[utoipa::path(
    get,
    path = "/api/v1/tags/{id}/position",
    operation_id = "tag_position",
    tag = "tags",
    security(("bearer" = [])),
    params(("id" = TagId, Path, description = "The tag")),
    responses(
        (status = 200, description = "The latest estimate, or the last stored summary",
            body = PositionResponse),
        (status = 400, description = "The id is not a valid tag id", body = ErrorBody),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 404, description = "No such tag", body = ErrorBody),
        (status = 500, description = "The database failed", body = ErrorBody),
    )
)]
async fn position(
    State(ctx): State<ApiContext>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    check_id(&id)?;
    // The estimate as the pipeline made it: the same JSON as the stream (see the tests).
    if let Some(e) = ctx.pipeline.latest.get(&id) {
        return Ok(Json(&*e).into_response());
    }
    // Known from before a restart: its last stored row.
    if let Some(row) = ctx.store.tags().await?.into_iter().find(|r| r.id == id) {
        let summary = stored_summary(row).map_err(ApiError::Internal)?;
        return Ok(Json(PositionResponse::Stored(summary)).into_response());
    }
    Err(ApiError::NotFound(format!("unknown tag {id:?}")))
}

/// A tag's stored track, one page at a time.
///
/// Rows in increasing time from `from` to `to`, at most `limit` per page. When more rows
/// follow, the cursor of the next page is the JSON's `next` and the `X-Belfry-Next` header
/// (for every format): pass it as `after=` with the same `from`, `to` and `limit`. An unknown
/// tag has an empty track.
#[utoipa::path(
    get,
    path = "/api/v1/tags/{id}/track",
    operation_id = "tag_track",
    tag = "tags",
    security(("bearer" = [])),
    params(("id" = TagId, Path, description = "The tag"), TrackQuery),
    responses(
        (status = 200, description = "One page of the track",
            content(
                (TrackPage = "application/json"),
                (String = "text/csv"),
                (Object = "application/geo+json"),
            ),
            headers(("x-belfry-next" = f64,
                description = "Cursor of the next page (`after=`); absent on the last page"))),
        (status = 400, description = "An invalid tag id, `from` above `to`, a parameter of \
            the wrong type or out of its range, or an unknown `format`", body = ErrorBody),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 500, description = "The database failed", body = ErrorBody),
    )
)]
async fn track(
    State(ctx): State<ApiContext>,
    Path(id): Path<String>,
    Query(q): Query<TrackQuery>,
) -> Result<Response, ApiError> {
    check_id(&id)?;
    // One clock reading for every relative time of the request.
    let now = belfry_proto::time::now_unix_s();
    let from = q.from.map_or(0.0, |w| w.resolve(now));
    let to = q.to.map_or(f64::MAX, |w| w.resolve(now));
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
    let format = match q.format.as_deref().unwrap_or("json") {
        "json" => TrackFormat::Json,
        "csv" => TrackFormat::Csv,
        "geojson" => TrackFormat::Geojson,
        _ => {
            return Err(ApiError::BadRequest(
                "`format` must be json, csv or geojson".into(),
            ));
        }
    };
    let page = ctx.store.track(&id, from, to, limit, q.after).await?;
    let next = page.next_after_t;
    let mut resp = match format {
        TrackFormat::Csv => (
            [(axum::http::header::CONTENT_TYPE, "text/csv; charset=utf-8")],
            track_csv(&page.rows),
        )
            .into_response(),
        TrackFormat::Geojson => (
            [(axum::http::header::CONTENT_TYPE, "application/geo+json")],
            Json(track_geojson(&id, &page.rows)),
        )
            .into_response(),
        TrackFormat::Json => {
            let tag = TagId::new(&id).map_err(|e| ApiError::BadRequest(format!("tag id: {e}")))?;
            let rows = page
                .rows
                .into_iter()
                .map(track_row)
                .collect::<Result<Vec<_>, _>>()
                .map_err(ApiError::Internal)?;
            Json(TrackPage { tag, rows, next }).into_response()
        }
    };
    if let Some(n) = next
        && let Ok(v) = axum::http::HeaderValue::from_str(&n.to_string())
    {
        resp.headers_mut().insert(api::NEXT_HEADER, v);
    }
    Ok(resp)
}

/// A stored row in the API's form; fails only on a database row that this server did not
/// write (an unknown status, ranges of another shape).
fn track_row(r: PositionRow) -> anyhow::Result<TrackRow> {
    Ok(TrackRow {
        t: r.t,
        x: r.x,
        y: r.y,
        z: r.z,
        cov: r.cov,
        velocity: r.velocity,
        status: r.status.parse()?,
        scale_factor: r.scale_factor,
        snapshot: r.snapshot,
        ranges: serde_json::from_value(r.ranges)?,
    })
}

/// A track as CSV: one row per estimate, the covariance's upper triangle in columns.
fn track_csv(rows: &[PositionRow]) -> String {
    use std::fmt::Write;
    let mut out = format!("{TRACK_CSV_HEADER}\n");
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
fn track_geojson(tag: &str, rows: &[PositionRow]) -> serde_json::Value {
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

#[cfg(test)]
mod tests {
    use belfry_proto::AnchorId;
    use belfry_proto::api::{Estimate, Fate, RangeReport, Status, StreamMessage};

    use super::*;

    /// Estimates with every optional field present and absent, every status and every fate.
    fn estimates() -> Vec<Estimate> {
        let fates = [Fate::Used, Fate::ReplacedNlos, Fate::Gated];
        let statuses = [
            Status::Ok,
            Status::DeadReckoning,
            Status::Degraded,
            Status::Lost,
        ];
        statuses
            .iter()
            .enumerate()
            .map(|(i, &status)| {
                let odd = i % 2 == 1;
                Estimate {
                    tag: TagId::new("R1").unwrap(),
                    t: 1_767_225_600.0 + 0.1 * i as f64,
                    x: 1.0 / 3.0,
                    y: -2.5e-7,
                    z: 1.25,
                    cov: [0.3, -0.05, 1e-9, 0.31, 0.0, 4.0],
                    velocity: odd.then_some([0.29, 0.0039, -0.0]),
                    status,
                    scale_factor: (!odd).then_some(0.885),
                    snapshot: odd,
                    ranges: fates
                        .iter()
                        .take(i)
                        .enumerate()
                        .map(|(k, &fate)| RangeReport {
                            anchor: AnchorId::new(&format!("A{k}")).unwrap(),
                            measured_m: 2.893 + k as f64,
                            used_m: 2.561 + k as f64,
                            fate,
                            nlos_probability: odd.then_some(0.125 * k as f64),
                        })
                        .collect(),
                }
            })
            .collect()
    }

    /// What `/position` and the stream send (the tracker's `Estimate`) is told apart from the
    /// stream's notices and from a stored summary by the untagged enums that carry it.
    #[test]
    fn estimates_are_stream_positions_and_live_answers() {
        for e in estimates() {
            let sent = serde_json::to_value(&e).unwrap();
            let streamed: StreamMessage = serde_json::from_value(sent.clone()).unwrap();
            assert_eq!(streamed, StreamMessage::Position(e.clone()));
            let live: PositionResponse = serde_json::from_value(sent).unwrap();
            assert_eq!(live, PositionResponse::Estimate(e.clone()));
        }
    }

    /// A stored row converts to a `TrackRow` with the JSON the row itself had.
    #[test]
    fn stored_rows_are_track_rows() {
        for e in estimates() {
            let row = PositionRow {
                t: e.t,
                x: e.x,
                y: e.y,
                z: e.z,
                cov: e.cov,
                velocity: e.velocity,
                status: e.status.as_str().to_owned(),
                scale_factor: e.scale_factor,
                snapshot: e.snapshot,
                ranges: serde_json::to_value(&e.ranges).unwrap(),
            };
            let before = serde_json::to_value(&row).unwrap();
            let converted = serde_json::to_value(track_row(row).unwrap()).unwrap();
            assert_eq!(converted, before);
            // ... which is the estimate without its tag.
            let mut est = serde_json::to_value(&e).unwrap();
            est.as_object_mut().unwrap().remove("tag");
            assert_eq!(converted, est);
        }
    }

    #[test]
    fn rows_the_server_did_not_write_are_errors_not_panics() {
        let mut row = PositionRow {
            t: 1.0,
            x: 0.0,
            y: 0.0,
            z: 0.0,
            cov: [0.0; 6],
            velocity: None,
            status: "running".into(),
            scale_factor: None,
            snapshot: false,
            ranges: serde_json::json!([]),
        };
        assert!(track_row(row.clone()).is_err());
        row.status = "ok".into();
        row.ranges = serde_json::json!([{"anchor": "bad id", "measured_m": 1.0}]);
        assert!(track_row(row).is_err());
        let tag = TagRow {
            id: "bad id".into(),
            first_seen_t: 0.0,
            last_seen_t: 1.0,
            x: 0.0,
            y: 0.0,
            z: 0.0,
            status: "ok".into(),
        };
        assert!(stored_summary(tag).is_err());
    }
}
