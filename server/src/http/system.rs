//! `/healthz`, `/metrics` and `/api/v1/gateways`.

use std::sync::atomic::Ordering;

use axum::extract::State;
use axum::http::StatusCode;
use axum::response::IntoResponse;
use axum::routing::get;
use axum::{Json, Router};
use serde::Serialize;

use super::ApiContext;

/// Unauthenticated routes.
pub fn router() -> Router<ApiContext> {
    Router::new()
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics_text))
}

/// Authenticated system routes.
pub fn api_router() -> Router<ApiContext> {
    Router::new().route("/api/v1/gateways", get(gateways))
}

async fn healthz(State(ctx): State<ApiContext>) -> impl IntoResponse {
    let report = ctx.store_health.report();
    let store_ok = report.healthy;
    let body = serde_json::json!({
        "status": if store_ok { "ok" } else { "degraded" },
        "store": report,
        "tags": ctx.pipeline.latest.all().len(),
        "queue_depth": ctx.pipeline.queue_depth(),
    });
    let status = if store_ok {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (status, Json(body))
}

async fn metrics_text(State(ctx): State<ApiContext>) -> impl IntoResponse {
    metrics::gauge!("belfry_pipeline_queue_batches").set(ctx.pipeline.queue_depth() as f64);
    metrics::gauge!("belfry_ws_subscribers").set(ctx.pipeline.stream.receiver_count() as f64);
    (
        [(
            axum::http::header::CONTENT_TYPE,
            "text/plain; version=0.0.4",
        )],
        ctx.metrics.render(),
    )
}

/// One gateway's status.
#[derive(Debug, Serialize)]
pub struct GatewayStatus {
    /// The gateway.
    pub id: String,
    /// Unix time of its last authentic datagram (absent: never seen).
    pub last_seen_t: Option<f64>,
    /// Authentic datagrams accepted.
    pub datagrams: u64,
    /// Frames accepted.
    pub frames: u64,
    /// Duplicates dropped.
    pub duplicates: u64,
    /// Datagrams refused after authentication.
    pub refused: u64,
    /// Highest cumulative sequence acknowledged.
    pub acked: u64,
}

async fn gateways(State(ctx): State<ApiContext>) -> Json<Vec<GatewayStatus>> {
    let mut out: Vec<GatewayStatus> = ctx
        .gateways
        .iter()
        .map(|(id, c)| {
            let ms = c.last_seen_ms.load(Ordering::Relaxed);
            #[allow(clippy::cast_precision_loss)]
            let last_seen_t = (ms > 0).then(|| ms as f64 / 1000.0);
            GatewayStatus {
                id: id.to_string(),
                last_seen_t,
                datagrams: c.datagrams.load(Ordering::Relaxed),
                frames: c.frames.load(Ordering::Relaxed),
                duplicates: c.duplicates.load(Ordering::Relaxed),
                refused: c.refused.load(Ordering::Relaxed),
                acked: c.acked.load(Ordering::Relaxed),
            }
        })
        .collect();
    out.sort_by(|a, b| a.id.cmp(&b.id));
    Json(out)
}
