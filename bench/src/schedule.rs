//! The schedule of the load and the send times of recent epochs, shared by the sending thread
//! (the only writer) and the WebSocket subscribers (readers).
//!
//! Tag `i` of `N` measures epoch `k` at `t0 + k/R + i/(N R)`, so a subscriber can tell from
//! an estimate's `tag` and `t` which epoch it is, and look up when the datagram carrying that
//! epoch (and the one closing it) was handed to the kernel.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use crate::world::tag_width;

/// Epochs remembered per tag for the latency lookup: a subscriber must see an estimate
/// within this many periods of its epoch, or the estimate is counted as unmatched.
pub(crate) const RING: usize = 16;
/// Epoch numbers are kept modulo 2^24 in a ring slot, next to 40 bits of microseconds.
const SLOT_TIME_BITS: u32 = 40;

/// The schedule and the send times of recent epochs, shared by the sending thread (writer)
/// and the subscribers (readers). Lock-free: one atomic per (tag, epoch mod RING) slot.
#[derive(Debug)]
pub(crate) struct Shared {
    pub(crate) start: Instant,
    /// Unix time of `start`: epoch `k` of tag `i` has `t = t0 + k/R + i/(N R)`.
    pub(crate) t0_unix: f64,
    period_s: f64,
    tags: usize,
    tag_width: usize,
    /// Epochs after `k` whose first frame closes epoch `k` on the server.
    pub(crate) closing_offset: u64,
    /// Per slot: `(k mod 2^24) << 40 | (send time in µs since start + 1)`; 0 = empty.
    slots: Box<[AtomicU64]>,
}

impl Shared {
    pub(crate) fn new(tags: usize, rate_hz: f64, reorder_window_s: f64) -> Self {
        let start = Instant::now();
        let t0_unix = belfry_proto::time::now_unix_s();
        // The first frame released past epoch k+1's time closes k; with a reorder window w a
        // frame is released once the newest time is w past it.
        let closing_offset = 1 + (reorder_window_s * rate_hz - 1e-9).ceil().max(0.0) as u64;
        Self {
            start,
            t0_unix,
            period_s: 1.0 / rate_hz,
            tags,
            tag_width: tag_width(tags),
            closing_offset,
            slots: (0..tags * RING).map(|_| AtomicU64::new(0)).collect(),
        }
    }

    /// Offset of epoch `k` of tag `i` from the start, seconds.
    pub(crate) fn epoch_offset_s(&self, i: usize, k: u64) -> f64 {
        (k as f64 + i as f64 / self.tags as f64) * self.period_s
    }

    pub(crate) fn now_us(&self) -> u64 {
        self.start.elapsed().as_micros() as u64
    }

    pub(crate) fn record(&self, i: usize, k: u64, send_us: u64) {
        let packed =
            ((k & 0xFF_FFFF) << SLOT_TIME_BITS) | ((send_us + 1) & ((1 << SLOT_TIME_BITS) - 1));
        self.slots[i * RING + (k as usize % RING)].store(packed, Ordering::Release);
    }

    /// When epoch `k` of tag `i` was sent, if the ring still holds it.
    pub(crate) fn sent_us(&self, i: usize, k: u64) -> Option<u64> {
        let v = self.slots[i * RING + (k as usize % RING)].load(Ordering::Acquire);
        (v != 0 && v >> SLOT_TIME_BITS == k & 0xFF_FFFF)
            .then(|| (v & ((1 << SLOT_TIME_BITS) - 1)) - 1)
    }

    /// The tag index of one of our tag ids.
    pub(crate) fn tag_index(&self, tag: &[u8]) -> Option<usize> {
        let digits = tag.strip_prefix(b"T")?;
        if digits.len() != self.tag_width || !digits.iter().all(u8::is_ascii_digit) {
            return None;
        }
        let i: usize = std::str::from_utf8(digits).ok()?.parse().ok()?;
        (i < self.tags).then_some(i)
    }

    /// The epoch of tag `i` with time `t`, if `t` is one of its scheduled times.
    pub(crate) fn epoch_of(&self, i: usize, t: f64) -> Option<u64> {
        let x = (t - self.t0_unix) / self.period_s - i as f64 / self.tags as f64;
        let k = x.round();
        (k >= 0.0 && (x - k).abs() < 0.25).then_some(k as u64)
    }
}
