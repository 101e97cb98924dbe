//! The server's side of the link: which datagrams of each gateway session have arrived, how
//! many of the session's frames the server refused, and the ack that says so.
//!
//! [`ReceiveWindow`] is sans-IO like [`Uplink`](crate::Uplink): the server's ingest task feeds
//! it the header of every authentic datagram and sends the ack it returns. Kept next to the
//! uplink because the two are one protocol (`docs/protocol.md`, "Reliability"): the uplink's
//! tests run against this window, so the ends cannot drift apart.

use std::num::NonZeroU64;

use belfry_proto::GatewayId;
use belfry_proto::codec::{Ack, RefusalReason, Refusals};

/// What the server does with an authentic data datagram, per [`ReceiveWindow::on_datagram`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// New: process its frames.
    Accept,
    /// Already received (a resend whose ack was lost, or a network duplicate): drop it, count
    /// it, acknowledge again.
    Duplicate,
    /// From a session older than the gateway's current one: a replay or a straggler from
    /// before a restart. Drop it, count it, do not acknowledge.
    StaleSession,
    /// More than [`MAX_IN_FLIGHT`](belfry_proto::codec::MAX_IN_FLIGHT) ahead of what is acknowledged, so it cannot be remembered:
    /// drop it (the gateway resends it later) and acknowledge what is known.
    OutOfWindow,
}

/// The server's record of which datagrams of a gateway's current session have arrived; the
/// source of its acks. One per gateway. No clock, no I/O: the ingest task feeds it.
/// Serialisable: the server keeps it across restarts, so that a replayed datagram of an
/// older session or an already seen sequence number is refused after a restart too, and the
/// session's refusal count goes on from where it was (the count is part of the window, not
/// of a counter beside it, because it must be exactly as durable as the window: a datagram is
/// counted when, and only when, the window accepts it).
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ReceiveWindow {
    /// The current session; `None` until the first authentic datagram.
    session: Option<u64>,
    /// Every `seq` up to here was received or abandoned.
    cumulative: u64,
    /// Bit `i` set: `cumulative + 2 + i` received (the same layout as [`Ack::selective`]).
    selective: u64,
    /// Frames of the current session's accepted datagrams that the server refused
    /// ([`Refusals::frames`]). Absent from checkpoints written before the count existed: 0.
    #[serde(default)]
    refused: u64,
    /// The wire code of the latest refusal's reason ([`RefusalReason::code`]; 0: none).
    #[serde(default)]
    last_refusal: u8,
}

impl ReceiveWindow {
    /// A window that has seen nothing.
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// The current session, if any datagram has been seen.
    #[must_use]
    pub fn session(&self) -> Option<u64> {
        self.session
    }

    /// Highest `n` with every `seq` in `1..=n` received or abandoned.
    #[must_use]
    pub fn cumulative(&self) -> u64 {
        self.cumulative
    }

    /// Records an authentic datagram's header and says what to do with it. A greater session
    /// than the current one is a gateway restart and starts a fresh window.
    pub fn on_datagram(&mut self, session: u64, seq: NonZeroU64, floor: NonZeroU64) -> Verdict {
        match self.session {
            Some(current) if session < current => return Verdict::StaleSession,
            Some(current) if session == current => {}
            _ => {
                // A new session starts from nothing, its refusal count included.
                *self = Self {
                    session: Some(session),
                    ..Self::default()
                };
            }
        }
        let seq = seq.get();
        self.advance_to(floor.get().min(seq) - 1);
        if seq <= self.cumulative {
            return Verdict::Duplicate;
        }
        let ahead = seq - self.cumulative;
        if ahead == 1 {
            self.advance_to(seq);
            return Verdict::Accept;
        }
        let bit = ahead - 2;
        if bit >= 64 {
            return Verdict::OutOfWindow;
        }
        if self.selective >> bit & 1 == 1 {
            return Verdict::Duplicate;
        }
        self.selective |= 1 << bit;
        Verdict::Accept
    }

    /// Frames of the current session refused so far, and the reason of the latest.
    #[must_use]
    pub fn refusals(&self) -> Refusals {
        Refusals {
            frames: self.refused,
            last: RefusalReason::from_code(self.last_refusal),
        }
    }

    /// Records that the server refused `frames` frames of the datagram just accepted
    /// ([`Verdict::Accept`]), the last of them for `reason`. Call it only for an accepted
    /// datagram: a duplicate's frames were counted when it was first accepted. Nothing
    /// changes when `frames` is 0.
    pub fn on_refused(&mut self, frames: u64, reason: RefusalReason) {
        if frames == 0 {
            return;
        }
        self.refused = self.refused.saturating_add(frames);
        self.last_refusal = reason.code();
    }

    /// The ack to send for the current session; `None` before any datagram. Once frames of
    /// the session were refused it carries the report ([`Ack::refusals`], the extended
    /// form); before, it is the short form.
    #[must_use]
    pub fn ack(&self, gateway: GatewayId) -> Option<Ack> {
        Some(Ack {
            gateway,
            session: self.session?,
            cumulative: self.cumulative,
            selective: self.selective,
            refusals: (self.refused > 0).then(|| self.refusals()),
        })
    }

    /// Marks every `seq` up to `n` as received and absorbs the run of received ones above it.
    fn advance_to(&mut self, n: u64) {
        if n <= self.cumulative {
            return;
        }
        // Re-base the bitmap from `cumulative + 2 + i` to `n + 1 + i`: a shift by the
        // distance minus one, which keeps the bit for `n + 1`.
        let shift = u32::try_from(n - self.cumulative - 1).unwrap_or(u32::MAX);
        self.selective = self.selective.checked_shr(shift).unwrap_or(0);
        self.cumulative = n;
        loop {
            let next_received = self.selective & 1 == 1;
            // From `cumulative + 1 + i` to `cumulative + 2 + i` ...
            self.selective >>= 1;
            if !next_received {
                break;
            }
            // ... and back, one higher.
            self.cumulative = self.cumulative.saturating_add(1);
        }
    }
}
