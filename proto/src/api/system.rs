//! Health (`/healthz`), gateway counters (`/api/v1/gateways`) and the error body of every
//! failed request.

use serde::{Deserialize, Serialize};

use crate::GatewayId;

/// One gateway's status (`GET /api/v1/gateways`): counters since the server started.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct GatewayStatus {
    /// The gateway.
    pub id: GatewayId,
    /// Unix time of its last authentic datagram, seconds; `null`: never seen.
    pub last_seen_t: Option<f64>,
    /// Authentic datagrams accepted.
    pub datagrams: u64,
    /// Frames accepted.
    pub frames: u64,
    /// Duplicate datagrams dropped.
    pub duplicates: u64,
    /// Datagrams refused after authentication.
    pub refused: u64,
    /// Frames of accepted datagrams refused since the server started: undecodable frames,
    /// or a time too far in the future or past of the server's clock. Each was reported to
    /// the gateway in the acks (it does not resend them); `docs/operations.md`.
    #[serde(default)]
    pub frames_refused: u64,
    /// Highest cumulative sequence number acknowledged.
    pub acked: u64,
}

/// Overall health in `/healthz`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum HealthStatus {
    /// Everything works (HTTP 200).
    Ok,
    /// The store is failing to write (HTTP 503); tracking and the live API still work.
    Degraded,
}

/// The store writer's health in `/healthz`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct StoreHealthBody {
    /// Whether the last write succeeded (or none failed yet).
    pub healthy: bool,
    /// Failed write attempts since the last success.
    pub consecutive_failures: u64,
    /// Failed write attempts since start.
    pub failures: u64,
    /// Rows given up after the last retry since start.
    pub dropped_rows: u64,
    /// The last write error, also after recovery; `null`: none.
    pub last_error: Option<String>,
    /// When it happened, Unix seconds; `null`: never.
    pub last_error_t: Option<f64>,
}

/// The body of `GET /healthz` (unauthenticated).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct HealthBody {
    /// `ok` (HTTP 200) or `degraded` (HTTP 503: the store or the journal is failing).
    pub status: HealthStatus,
    /// The store writer.
    pub store: StoreHealthBody,
    /// Tags tracked by this process.
    pub tags: u64,
    /// Frame batches queued in front of the pipeline workers.
    pub queue_depth: u64,
    /// Items queued in front of the store writer (estimates, raw frames, checkpoint parts).
    #[serde(default)]
    pub store_queue: u64,
    /// Why the frame journal cannot write (nothing is acknowledged meanwhile); `null` while
    /// it writes.
    #[serde(default)]
    pub journal_error: Option<String>,
}

/// The body of every error response: `{"error": "..."}`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ErrorBody {
    /// What went wrong, for people.
    pub error: String,
}

impl ErrorBody {
    /// An error body with this message.
    #[must_use]
    pub fn new(error: impl Into<String>) -> Self {
        Self {
            error: error.into(),
        }
    }
}
