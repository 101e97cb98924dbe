//! `/api/v1/reports/...`: summaries computed from the stored events. Time in zone
//! (`zone-time`): per tag and zone, per zone or per tag, as JSON or CSV.

use axum::Json;
use axum::extract::State;
use axum::response::{IntoResponse, Response};
use belfry_core::zones::{zone_time, zone_time_csv_line};
use belfry_proto::api::{
    ErrorBody, ReportFormat, ZONE_TIME_CSV_HEADER, ZoneTimeQuery, ZoneTimeReport,
};
use belfry_proto::time::now_unix_s;
use belfry_proto::{TagId, ZoneId};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::{ApiContext, ApiError, Query};

/// The default period: the last 24 hours.
const DEFAULT_PERIOD_S: f64 = 86_400.0;

/// The router of this resource.
pub fn router() -> OpenApiRouter<ApiContext> {
    OpenApiRouter::default().routes(routes!(zone_time_report))
}

/// Time in zone over a period.
///
/// Each visit (a tag's `enter` to its `exit`; one still open lasts until `to` or now,
/// whichever is first) counts with its overlap with `[from, to]`; a lost tag keeps its visit
/// (as the zone engine does). `by=tag_zone` (default) gives a row per tag and zone,
/// `by=zone` per zone (tag-seconds, distinct tags), `by=tag` per tag (zone-seconds, distinct
/// zones); rows most time first. `format=csv` gives the same rows as CSV.
#[utoipa::path(
    get,
    path = "/api/v1/reports/zone-time",
    operation_id = "zone_time_report",
    tag = "zones",
    security(("bearer" = [])),
    params(ZoneTimeQuery),
    responses(
        (status = 200, description = "The report",
            content(
                (ZoneTimeReport = "application/json"),
                (String = "text/csv"),
            )),
        (status = 400, description = "`from` above `to`, a non-finite time, an invalid tag \
            or zone id, an unknown `by` or `format`", body = ErrorBody),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 500, description = "The database failed", body = ErrorBody),
    )
)]
async fn zone_time_report(
    State(ctx): State<ApiContext>,
    Query(q): Query<ZoneTimeQuery>,
) -> Result<Response, ApiError> {
    let now = now_unix_s();
    // `now` is also the reading every relative time of the request is resolved with.
    let to = q.to.map_or(now, |w| w.resolve(now));
    let from = q.from.map_or(to - DEFAULT_PERIOD_S, |w| w.resolve(now));
    if !from.is_finite() || !to.is_finite() || from > to {
        return Err(ApiError::BadRequest(
            "`from` and `to` must be finite with from <= to".into(),
        ));
    }
    if let Some(t) = &q.tag {
        TagId::new(t).map_err(|e| ApiError::BadRequest(format!("tag id: {e}")))?;
    }
    if let Some(z) = &q.zone {
        ZoneId::new(z).map_err(|e| ApiError::BadRequest(format!("zone id: {e}")))?;
    }
    let by = q.by.unwrap_or_default();
    let visits = ctx
        .store
        .zone_visits(from, to, q.tag.as_deref(), q.zone.as_deref())
        .await?;
    let rows = zone_time(&visits, from, to, to.min(now), by);
    Ok(match q.format.unwrap_or_default() {
        ReportFormat::Csv => {
            let mut body = format!("{ZONE_TIME_CSV_HEADER}\n");
            for r in &rows {
                body.push_str(&zone_time_csv_line(r));
                body.push('\n');
            }
            (
                [(axum::http::header::CONTENT_TYPE, "text/csv; charset=utf-8")],
                body,
            )
                .into_response()
        }
        ReportFormat::Json => Json(ZoneTimeReport { from, to, by, rows }).into_response(),
    })
}
