//! The writer's health: what `/healthz` reports and the writer task records into.

use belfry_proto::api::StoreHealthBody;
use belfry_proto::time::now_unix_s;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use super::StoreError;
use crate::metrics::STORE_HEALTHY;

/// The writer's health, shared (behind an `Arc`) between the writer task, which reports into
/// it, and `/healthz` and metrics, which read it. Unhealthy from a failed write until the
/// next successful one.
#[derive(Debug, Default)]
pub struct StoreHealth {
    /// Set by a failed write, cleared by a successful one.
    failing: AtomicBool,
    /// Failed write attempts since the last success.
    consecutive_failures: AtomicU64,
    /// Failed write attempts, all time.
    failures: AtomicU64,
    /// Rows given up after the last retry, all time.
    dropped_rows: AtomicU64,
    /// The last error and its time (Unix seconds). A std mutex: held only to clone or swap a
    /// string, never across an await.
    last_error: Mutex<Option<(f64, String)>>,
}

impl StoreHealth {
    /// Whether the last write succeeded (or none failed yet).
    #[must_use]
    pub fn is_healthy(&self) -> bool {
        !self.failing.load(Ordering::Relaxed)
    }

    /// The last error, if any write ever failed.
    #[must_use]
    pub fn last_error(&self) -> Option<String> {
        self.lock_last_error().as_ref().map(|(_, e)| e.clone())
    }

    /// Everything at once, as `/healthz` reports it.
    #[must_use]
    pub fn report(&self) -> StoreHealthBody {
        let last = self.lock_last_error().clone();
        StoreHealthBody {
            healthy: self.is_healthy(),
            consecutive_failures: self.consecutive_failures.load(Ordering::Relaxed),
            failures: self.failures.load(Ordering::Relaxed),
            dropped_rows: self.dropped_rows.load(Ordering::Relaxed),
            last_error_t: last.as_ref().map(|(t, _)| *t),
            last_error: last.map(|(_, e)| e),
        }
    }

    fn lock_last_error(&self) -> std::sync::MutexGuard<'_, Option<(f64, String)>> {
        // A panic while holding this lock leaves a valid Option behind: keep using it.
        self.last_error
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    pub(super) fn record_ok(&self) {
        self.consecutive_failures.store(0, Ordering::Relaxed);
        self.failing.store(false, Ordering::Relaxed);
        metrics::gauge!(STORE_HEALTHY).set(1.0);
    }

    /// Records a failure (the writer's, or the file watch's): unhealthy until a write succeeds.
    pub fn record_failure(&self, e: &StoreError) {
        *self.lock_last_error() = Some((now_unix_s(), e.to_string()));
        self.failures.fetch_add(1, Ordering::Relaxed);
        self.consecutive_failures.fetch_add(1, Ordering::Relaxed);
        self.failing.store(true, Ordering::Relaxed);
        metrics::gauge!(STORE_HEALTHY).set(0.0);
    }

    pub(super) fn record_dropped(&self, rows: u64) {
        self.dropped_rows.fetch_add(rows, Ordering::Relaxed);
    }
}
