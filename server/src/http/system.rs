//! `/healthz`, `/metrics` (both unauthenticated) and `/api/v1/gateways`.

use std::sync::atomic::Ordering;

use axum::Json;
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::IntoResponse;
use belfry_proto::api::{ErrorBody, GatewayStatus, HealthBody, HealthStatus};

use super::ApiContext;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

/// Unauthenticated routes.
pub fn router() -> OpenApiRouter<ApiContext> {
    OpenApiRouter::default()
        .routes(routes!(healthz))
        .routes(routes!(metrics_text))
}

/// Authenticated system routes.
pub fn api_router() -> OpenApiRouter<ApiContext> {
    OpenApiRouter::default().routes(routes!(gateways))
}

/// Health.
///
/// Whether the server works: `ok` (200) or `degraded` (503: the store is failing to write, or
/// the frame journal is, so nothing new is acknowledged; the live API goes on). Needs no
/// token, for load balancers and probes.
#[utoipa::path(
    get,
    path = "/healthz",
    operation_id = "healthz",
    tag = "system",
    responses(
        (status = 200, description = "Healthy", body = HealthBody),
        (status = 503, description = "Degraded: the store or the journal is failing (same body)",
            body = HealthBody),
    )
)]
async fn healthz(State(ctx): State<ApiContext>) -> impl IntoResponse {
    let report = ctx.store_health.report();
    let journal_error = ctx.journal.error();
    let store_ok = report.healthy && journal_error.is_none();
    let q = &ctx.store_queue;
    let body = HealthBody {
        status: if store_ok {
            HealthStatus::Ok
        } else {
            HealthStatus::Degraded
        },
        store: report,
        tags: ctx.pipeline.latest.all().len() as u64,
        queue_depth: ctx.pipeline.queue_depth() as u64,
        store_queue: (q.max_capacity() - q.capacity()) as u64,
        journal_error,
    };
    let status = if store_ok {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (status, Json(body))
}

/// Prometheus metrics.
///
/// Counters and gauges in the Prometheus text format (`belfry_...`). Needs no token.
#[utoipa::path(
    get,
    path = "/metrics",
    operation_id = "metrics",
    tag = "system",
    responses(
        (status = 200, description = "Prometheus text exposition format 0.0.4", body = String,
            content_type = "text/plain; version=0.0.4"),
    )
)]
async fn metrics_text(State(ctx): State<ApiContext>) -> impl IntoResponse {
    metrics::gauge!(crate::metrics::PIPELINE_QUEUE_BATCHES).set(ctx.pipeline.queue_depth() as f64);
    let q = &ctx.store_queue;
    metrics::gauge!(crate::metrics::STORE_QUEUE_ITEMS)
        .set((q.max_capacity() - q.capacity()) as f64);
    metrics::gauge!(crate::metrics::WS_SUBSCRIBERS)
        .set(ctx.pipeline.stream.receiver_count() as f64);
    (
        [(
            axum::http::header::CONTENT_TYPE,
            "text/plain; version=0.0.4",
        )],
        ctx.metrics.render(),
    )
}

/// The gateways.
///
/// Every configured gateway with its counters since the server started, sorted by id.
#[utoipa::path(
    get,
    path = "/api/v1/gateways",
    operation_id = "list_gateways",
    tag = "system",
    security(("bearer" = [])),
    responses(
        (status = 200, description = "Every configured gateway", body = Vec<GatewayStatus>),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
    )
)]
async fn gateways(State(ctx): State<ApiContext>) -> Json<Vec<GatewayStatus>> {
    let mut out: Vec<GatewayStatus> = ctx
        .gateways
        .iter()
        .map(|(id, c)| {
            let ms = c.last_seen_ms.load(Ordering::Relaxed);
            #[allow(clippy::cast_precision_loss)]
            let last_seen_t = (ms > 0).then(|| ms as f64 / 1000.0);
            GatewayStatus {
                id: id.clone(),
                last_seen_t,
                datagrams: c.datagrams.load(Ordering::Relaxed),
                frames: c.frames.load(Ordering::Relaxed),
                duplicates: c.duplicates.load(Ordering::Relaxed),
                refused: c.refused.load(Ordering::Relaxed),
                frames_refused: c.frames_refused.load(Ordering::Relaxed),
                acked: c.acked.load(Ordering::Relaxed),
            }
        })
        .collect();
    out.sort_by(|a, b| a.id.cmp(&b.id));
    Json(out)
}
