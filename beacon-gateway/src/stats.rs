//! The gateway's counters: what its source read and what its uplink did.
//!
//! One [`Stats`] per gateway process, shared by reference: the source task is the only
//! writer of the source counters, the uplink task the only writer of the uplink and spool
//! snapshots;
//! the status endpoint and the periodic log line only read. Atomics (relaxed: each counter
//! is independent and read for display) keep the hot paths lock-free; the uplink snapshot is
//! a small struct behind a mutex written once per uplink loop turn, the spool snapshot one
//! written after every spool job.

use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

use serde::Serialize;

use belfry_uplink::UplinkCounters;

use crate::spool::SpoolCounters;

/// Counters of the source side.
#[derive(Debug, Default)]
pub struct SourceCounters {
    /// Lines (or datagrams' lines) read.
    pub lines: AtomicU64,
    /// Frames parsed and handed to the uplink.
    pub frames: AtomicU64,
    /// Frames without `t`, stamped with the gateway clock on arrival.
    pub stamped: AtomicU64,
    /// Lines that were not a valid frame (counted and skipped).
    pub malformed: AtomicU64,
    /// Overlong lines discarded (part of `malformed`).
    pub too_long: AtomicU64,
    /// Times the source (a serial port) was opened, the first time included.
    pub opens: AtomicU64,
    /// Times the source (a serial port) was reopened after it went away.
    pub reconnects: AtomicU64,
    /// Total time the source was unavailable, milliseconds.
    pub gap_ms: AtomicU64,
    /// Datagrams received (UDP source).
    pub datagrams: AtomicU64,
    /// Datagrams dropped because their sender is not allowed (UDP source).
    pub refused_peers: AtomicU64,
}

/// Everything the gateway counts.
#[derive(Debug, Default)]
pub struct Stats {
    /// The source side.
    pub source: SourceCounters,
    uplink: Mutex<UplinkCounters>,
    spool: Mutex<Option<SpoolCounters>>,
}

/// A point-in-time copy, the body of `GET /status`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct StatsSnapshot {
    /// Lines read.
    pub lines: u64,
    /// Frames parsed and handed to the uplink.
    pub frames_read: u64,
    /// Frames stamped on arrival.
    pub frames_stamped: u64,
    /// Lines refused.
    pub malformed: u64,
    /// Overlong lines discarded.
    pub too_long: u64,
    /// Source (serial port) opened, the first time included.
    pub opens: u64,
    /// Source reopened after going away.
    pub reconnects: u64,
    /// Time the source was unavailable, milliseconds.
    pub gap_ms: u64,
    /// UDP datagrams received by the UDP source.
    pub datagrams_in: u64,
    /// UDP datagrams from senders not allowed, dropped.
    pub refused_peers: u64,
    /// The uplink's counters.
    pub uplink: UplinkCounters,
    /// The spool's counters (`null`: no spool).
    pub spool: Option<SpoolCounters>,
}

fn get(c: &AtomicU64) -> u64 {
    c.load(Ordering::Relaxed)
}

impl SourceCounters {
    /// Adds `n` to a counter.
    pub fn add(c: &AtomicU64, n: u64) {
        c.fetch_add(n, Ordering::Relaxed);
    }
}

impl Stats {
    /// Replaces the uplink snapshot.
    pub fn set_uplink(&self, c: UplinkCounters) {
        if let Ok(mut g) = self.uplink.lock() {
            *g = c;
        }
    }

    /// Replaces the spool snapshot.
    pub fn set_spool(&self, c: SpoolCounters) {
        if let Ok(mut g) = self.spool.lock() {
            *g = Some(c);
        }
    }

    /// A copy of everything.
    #[must_use]
    pub fn snapshot(&self) -> StatsSnapshot {
        let s = &self.source;
        StatsSnapshot {
            lines: get(&s.lines),
            frames_read: get(&s.frames),
            frames_stamped: get(&s.stamped),
            malformed: get(&s.malformed),
            too_long: get(&s.too_long),
            opens: get(&s.opens),
            reconnects: get(&s.reconnects),
            gap_ms: get(&s.gap_ms),
            datagrams_in: get(&s.datagrams),
            refused_peers: get(&s.refused_peers),
            uplink: self.uplink.lock().map(|g| *g).unwrap_or_default(),
            spool: self.spool.lock().map(|g| *g).unwrap_or_default(),
        }
    }
}
