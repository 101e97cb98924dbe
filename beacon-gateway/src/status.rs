//! The gateway's own status: `GET /status` (JSON counters) and a periodic log line.
//!
//! Read-only views of [`Stats`]; nothing here changes state. The endpoint is meant for a
//! local health check or a scraper on the gateway host: bind it to loopback unless the LAN
//! is trusted (it reveals counters, never frames or keys).

use std::sync::Arc;
use std::time::Duration;

use axum::Json;
use axum::Router;
use axum::extract::State;
use axum::routing::get;
use tokio_util::sync::CancellationToken;

use crate::stats::{Stats, StatsSnapshot};

async fn status(State(stats): State<Arc<Stats>>) -> Json<StatsSnapshot> {
    Json(stats.snapshot())
}

/// Serves `GET /status` on `listener` until `cancel`.
///
/// # Errors
/// The server fails.
pub async fn serve(
    listener: tokio::net::TcpListener,
    stats: Arc<Stats>,
    cancel: CancellationToken,
) -> std::io::Result<()> {
    let app = Router::new()
        .route("/status", get(status))
        .with_state(stats);
    axum::serve(listener, app)
        .with_graceful_shutdown(async move { cancel.cancelled().await })
        .await
}

/// Logs the counters every `period` until `cancel`.
pub async fn log_every(period: Duration, stats: Arc<Stats>, cancel: CancellationToken) {
    let mut tick = tokio::time::interval(period);
    tick.tick().await;
    loop {
        tokio::select! {
            () = cancel.cancelled() => return,
            _ = tick.tick() => {}
        }
        let s = stats.snapshot();
        let u = s.uplink;
        let spool = s.spool.unwrap_or_default();
        tracing::info!(
            frames_read = s.frames_read,
            malformed = s.malformed,
            stamped = s.frames_stamped,
            reconnects = s.reconnects,
            sent = u.frames_sent,
            acked = u.frames_acked,
            resent = u.datagrams_resent,
            dropped = u.frames_dropped,
            refused = u.frames_refused,
            buffered = u.frames_buffered,
            spooled = spool.frames_held,
            spool_mib = spool.bytes_on_disk as f64 / f64::from(1 << 20),
            evicted = spool.frames_evicted,
            "gateway status"
        );
    }
}
