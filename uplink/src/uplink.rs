//! The reliable uplink: frames in, authenticated datagrams out, resent until acknowledged.
//!
//! [`Uplink`] is the gateway side of `docs/protocol.md` as a sans-IO state machine: it owns
//! the open datagram being filled, the queue of sealed datagrams not yet sent, and the
//! in-flight datagrams (sent, not yet acknowledged) with their retransmission timers. Time
//! is an argument (`now`), bytes in and out are return values. It has no socket, no clock and
//! no runtime: the gateway's `belfry_gateway::uplink::run` (one tokio UDP socket, one task,
//! one owner) and the load generator's paced sending thread (`belfry-loadgen`) drive the same
//! state machine, and the tests below drive it in virtual time over a lossy link.
//!
//! Policy, with the protocol's reasons:
//! - **Batching**: a datagram is sent when full (1,400 bytes) or when its first frame has
//!   waited `max_delay` (default 10 ms), whichever comes first.
//! - **Flow control**: `seq − floor < MAX_IN_FLIGHT` (65); beyond it datagrams wait in the
//!   queue.
//! - **Retransmission**: a datagram unacknowledged for `max(3 × smoothed RTT, rto_min)` is
//!   resent byte for byte, the timer doubling up to `rto_max`. RTT samples come only from
//!   datagrams sent once (Karn's rule). After a timeout, until an ack makes progress, only
//!   the oldest datagram is resent (a probe) and nothing newer is sent: a restarted server
//!   must see the oldest data first, because its trackers drop frames older than ones they
//!   have already processed. When an ack advances after such a silence, every in-flight timer
//!   is reset to the base timeout, so the rest follows in order at once. When an ack shows
//!   later datagrams received while an earlier one is missing, the missing one is resent at
//!   most once per RTT.
//! - **Bounded buffer**: open + queued + in-flight bytes are kept under `buffer_bytes`; when
//!   a push would exceed it, the oldest datagram (in flight or queued) is abandoned and its
//!   frames counted as dropped. That raises the floor, so the server stops waiting for it.
//!
//! - **Refusals**: an ack may report how many frames of the session the server refused
//!   (acknowledged, so never resent, but not used: a time too far from its clock, a bad
//!   frame). The highest count seen is kept in [`UplinkCounters::frames_refused`], for the
//!   shell to report.
//!
//! For a caller that keeps its own durable copy of the frames (the gateway's on-disk spool),
//! [`Uplink::released_prefix`] says how many of the frames pushed so far, counted from the
//! first, are settled (acknowledged, abandoned or refused): datagrams hold consecutive pushes,
//! so that is one number, and everything below it may be forgotten.

use std::collections::{BTreeMap, VecDeque};
use std::num::NonZeroU64;
use std::time::{Duration, Instant};

use belfry_proto::codec::{
    self, DatagramBuilder, GatewayKey, MAX_IN_FLIGHT, PushError, RefusalReason,
};
use belfry_proto::{Frame, GatewayId};
use serde::Serialize;

/// Tunables of the uplink.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UplinkConfig {
    /// Longest a frame waits for its datagram to fill before it is sent anyway.
    pub max_delay: Duration,
    /// Bound of what is held for resending (open, queued and in-flight datagrams), bytes.
    pub buffer_bytes: usize,
    /// Smallest retransmission timeout.
    pub rto_min: Duration,
    /// Largest retransmission timeout (the backoff stops doubling here).
    pub rto_max: Duration,
}

/// 10 ms: well below one epoch of the fastest tags (100 Hz) and far above loopback and LAN
/// round trips, so batching costs little latency and saves many datagrams.
pub const DEFAULT_MAX_DELAY: Duration = Duration::from_millis(10);
/// 32 MiB. The 56-tag demo warehouse sends 1,564 frames/s (23-25 bytes each in a datagram):
/// this holds about 14 minutes of an outage, far beyond the 60 s the gateway promises.
pub const DEFAULT_BUFFER_BYTES: usize = 32 << 20;

impl Default for UplinkConfig {
    fn default() -> Self {
        Self {
            max_delay: DEFAULT_MAX_DELAY,
            buffer_bytes: DEFAULT_BUFFER_BYTES,
            rto_min: Duration::from_millis(100),
            // The protocol suggests up to 5 s; 1 s bounds how long a recovered server waits
            // for the first resend, at the cost of at most 65 datagrams a second while it is
            // down.
            rto_max: Duration::from_secs(1),
        }
    }
}

/// What the uplink has done since it started.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct UplinkCounters {
    /// Frames accepted into the buffer.
    pub frames_in: u64,
    /// Frames refused by the encoder (implausible values; the parser should have caught them).
    pub frames_invalid: u64,
    /// Frames in datagrams sent at least once.
    pub frames_sent: u64,
    /// Frames in datagrams the server acknowledged.
    pub frames_acked: u64,
    /// Frames abandoned because the buffer was full.
    pub frames_dropped: u64,
    /// Datagrams sent for the first time.
    pub datagrams_sent: u64,
    /// Datagrams sent again.
    pub datagrams_resent: u64,
    /// Datagrams the server acknowledged.
    pub datagrams_acked: u64,
    /// Datagrams abandoned because the buffer was full.
    pub datagrams_dropped: u64,
    /// Authentic acks received.
    pub acks: u64,
    /// Datagrams received that are not an authentic ack of this session.
    pub bad_acks: u64,
    /// Frames held now (open, queued, in flight).
    pub frames_buffered: u64,
    /// Bytes held now.
    pub bytes_buffered: u64,
    /// Smoothed round-trip time, microseconds (0: no sample yet).
    pub srtt_us: u64,
    /// Frames the server acknowledged but refused (part of `frames_acked`; a time too far
    /// from its clock, a bad frame): the highest count an ack of this session reported.
    /// Acknowledged, they are not resent: they are lost, and this is how the gateway knows.
    pub frames_refused: u64,
    /// The reason the server gave for the latest of them (`null`: none refused, or a server
    /// that does not report refusals).
    pub refused_reason: Option<RefusalReason>,
}

#[derive(Debug)]
struct Sealed {
    builder: DatagramBuilder,
    bytes: usize,
    /// Push index of its first frame (see [`Uplink::released_prefix`]).
    first: u64,
}

#[derive(Debug)]
struct InFlight {
    bytes: Vec<u8>,
    frames: u64,
    first_sent: Instant,
    last_sent: Instant,
    rto: Duration,
    resent: bool,
    /// An ack showed it missing below a received datagram: resend at the next poll.
    fast: bool,
    /// Push index of its first frame.
    first: u64,
}

/// The gateway's half of the protocol; see the module docs.
#[derive(Debug)]
pub struct Uplink {
    gateway: GatewayId,
    session: u64,
    key: GatewayKey,
    config: UplinkConfig,
    /// The datagram being filled, when its first frame arrived and that frame's push index.
    open: Option<(DatagramBuilder, Instant, u64)>,
    queue: VecDeque<Sealed>,
    in_flight: BTreeMap<u64, InFlight>,
    next_seq: u64,
    /// Calls of [`push`](Self::push) so far, refused frames included: the push index of the
    /// next frame.
    pushed: u64,
    srtt: Option<Duration>,
    /// Set when a timer fired with nothing acknowledged since: the next progress resets the
    /// timers (the server is back).
    stalled: bool,
    /// Bytes and frames of the queued and in-flight datagrams, kept as they change: the bound
    /// is checked at every push, and summing a long outage's queue each time would cost
    /// O(queue) per frame.
    pub(crate) closed_bytes: usize,
    pub(crate) closed_frames: u64,
    /// Frames of the queued datagrams alone (sealed, never sent), kept the same way: a caller
    /// that needs to know which frames have gone out asks for it after every transmit.
    pub(crate) queued_frames: u64,
    counters: UplinkCounters,
}

impl Uplink {
    /// A fresh session. `session` must exceed every earlier session of this gateway id (the
    /// start time in microseconds: [`session_now`]).
    #[must_use]
    pub fn new(gateway: GatewayId, session: u64, key: GatewayKey, config: UplinkConfig) -> Self {
        Self {
            gateway,
            session,
            key,
            config,
            open: None,
            queue: VecDeque::new(),
            in_flight: BTreeMap::new(),
            next_seq: 1,
            pushed: 0,
            srtt: None,
            stalled: false,
            closed_bytes: 0,
            closed_frames: 0,
            queued_frames: 0,
            counters: UplinkCounters::default(),
        }
    }

    /// This run's session.
    #[must_use]
    pub fn session(&self) -> u64 {
        self.session
    }

    /// The counters, with the buffer figures of now.
    #[must_use]
    pub fn counters(&self) -> UplinkCounters {
        let mut c = self.counters;
        let open_frames = self.open.as_ref().map_or(0, |(b, _, _)| b.len() as u64);
        c.frames_buffered = self.closed_frames + open_frames;
        c.bytes_buffered = self.held_bytes() as u64;
        c.srtt_us = self.srtt.map_or(0, |d| d.as_micros() as u64);
        c
    }

    /// Encoded length of the open datagram (the one being filled), if there is one: a caller
    /// that wants a group of frames in one datagram [`flush`](Self::flush)es first when the
    /// group would not fit.
    #[must_use]
    pub fn open_len(&self) -> Option<usize> {
        self.open.as_ref().map(|(b, _, _)| b.encoded_len())
    }

    /// Frames pushed and not yet sent once: those of the open and the queued datagrams.
    /// Datagrams leave in push order, so after a transmit every frame but the newest
    /// `unsent_frames()` has gone out for the first time (or was abandoned to the bound).
    #[must_use]
    pub fn unsent_frames(&self) -> u64 {
        self.queued_frames + self.open.as_ref().map_or(0, |(b, _, _)| b.len() as u64)
    }

    /// Frames pushed so far ([`push`](Self::push) calls, refused frames included).
    #[must_use]
    pub fn pushed(&self) -> u64 {
        self.pushed
    }

    /// How many of the frames pushed so far, counted from the first, are settled: each was
    /// acknowledged, abandoned to the bound or refused by the encoder, so a caller that keeps
    /// its own copy of the frames (the gateway's spool) may release every frame with a push
    /// index below this. A datagram holds consecutive pushes and datagrams are sealed in push
    /// order, so this is the push index of the first frame of the oldest datagram still held
    /// (or [`pushed`](Self::pushed) when nothing is). A datagram acknowledged selectively
    /// above an older one still in flight does not move it: released frames are a prefix.
    #[must_use]
    pub fn released_prefix(&self) -> u64 {
        if let Some((_, d)) = self.in_flight.first_key_value() {
            return d.first;
        }
        if let Some(s) = self.queue.front() {
            return s.first;
        }
        match &self.open {
            Some((_, _, first)) => *first,
            None => self.pushed,
        }
    }

    /// Sealed datagrams waiting for the in-flight window (or for a probe to be answered).
    #[must_use]
    pub fn queued_datagrams(&self) -> usize {
        self.queue.len()
    }

    /// Datagrams sent and not yet acknowledged.
    #[must_use]
    pub fn in_flight_datagrams(&self) -> usize {
        self.in_flight.len()
    }

    /// Whether nothing is held: everything pushed was acknowledged (or dropped).
    #[must_use]
    pub fn is_idle(&self) -> bool {
        self.open.is_none() && self.queue.is_empty() && self.in_flight.is_empty()
    }

    /// Adds a frame to the open datagram, sealing it when full.
    ///
    /// # Errors
    /// The encoder refuses the frame (an implausible value); it is counted and not kept.
    pub fn push(&mut self, frame: &Frame, now: Instant) -> Result<(), PushError> {
        let index = self.pushed;
        self.pushed += 1;
        let (mut builder, since, first) = match self.open.take() {
            Some(open) => open,
            None => (
                DatagramBuilder::new(self.gateway.clone(), self.session),
                now,
                index,
            ),
        };
        let result = match builder.try_push(frame) {
            Ok(()) => Ok(()),
            Err(PushError::Full) => {
                self.seal(builder, first);
                builder = DatagramBuilder::new(self.gateway.clone(), self.session);
                builder.try_push(frame)
            }
            Err(e) => Err(e),
        };
        if builder.is_empty() {
            self.open = None;
        } else {
            // A new datagram's clock starts with its first frame, and so does its first index.
            let (since, first) = if result.is_ok() && builder.len() == 1 {
                (now, index)
            } else {
                (since, first)
            };
            self.open = Some((builder, since, first));
        }
        match result {
            Ok(()) => {
                self.counters.frames_in += 1;
                self.enforce_bound();
                Ok(())
            }
            Err(e) => {
                self.counters.frames_invalid += 1;
                Err(e)
            }
        }
    }

    /// Seals the open datagram now (the source ended, or a caller wants no more batching).
    pub fn flush(&mut self) {
        if let Some((b, _, first)) = self.open.take() {
            self.seal(b, first);
        }
    }

    fn seal(&mut self, builder: DatagramBuilder, first: u64) {
        if !builder.is_empty() {
            let bytes = builder.encoded_len();
            self.closed_bytes += bytes;
            self.closed_frames += builder.len() as u64;
            self.queued_frames += builder.len() as u64;
            self.queue.push_back(Sealed {
                builder,
                bytes,
                first,
            });
        }
    }

    fn floor(&self) -> u64 {
        self.in_flight
            .keys()
            .next()
            .copied()
            .unwrap_or(self.next_seq)
    }

    fn held_bytes(&self) -> usize {
        self.open.as_ref().map_or(0, |(b, _, _)| b.encoded_len()) + self.closed_bytes
    }

    /// The running totals recomputed from scratch (tests check them against each other):
    /// closed bytes, closed frames, queued frames.
    #[cfg(test)]
    pub(crate) fn recount(&self) -> (usize, u64, u64) {
        let q = self.queue.iter().map(|s| (s.bytes, s.builder.len() as u64));
        let f = self.in_flight.values().map(|d| (d.bytes.len(), d.frames));
        let (bytes, frames) = q.chain(f).fold((0, 0), |(b, n), (db, dn)| (b + db, n + dn));
        let queued = self.queue.iter().map(|s| s.builder.len() as u64).sum();
        (bytes, frames, queued)
    }

    /// Bookkeeping for a datagram that leaves the buffer (acknowledged or abandoned).
    fn release(&mut self, bytes: usize, frames: u64) {
        self.closed_bytes -= bytes;
        self.closed_frames -= frames;
    }

    /// Abandons the oldest datagrams until what is held fits the bound. The open datagram is
    /// never abandoned: it holds the newest frames.
    fn enforce_bound(&mut self) {
        while self.held_bytes() > self.config.buffer_bytes {
            let (bytes, frames) = if let Some((_, d)) = self.in_flight.pop_first() {
                (d.bytes.len(), d.frames)
            } else if let Some(s) = self.queue.pop_front() {
                self.queued_frames -= s.builder.len() as u64;
                (s.bytes, s.builder.len() as u64)
            } else {
                break;
            };
            self.release(bytes, frames);
            self.counters.frames_dropped += frames;
            self.counters.datagrams_dropped += 1;
        }
    }

    /// The base retransmission timeout now.
    fn base_rto(&self) -> Duration {
        let rto = self
            .srtt
            .map_or(self.config.rto_min, |s| (s * 3).max(self.config.rto_min));
        rto.min(self.config.rto_max)
    }

    /// The next datagram to put on the wire now, if any: a due resend first (the oldest data
    /// matters most), then a new datagram if the window allows. Call until `None`.
    pub fn poll_transmit(&mut self, now: Instant) -> Option<Vec<u8>> {
        if let Some((_, since, _)) = &self.open
            && now.duration_since(*since) >= self.config.max_delay
        {
            self.flush();
        }
        let max = self.config.rto_max;
        if self.in_flight.is_empty() {
            // Nothing left to probe with (acknowledged, or abandoned to the bound).
            self.stalled = false;
        }
        if self.stalled {
            // No answer since a timeout: the server may be down or restarting. Probe with the
            // oldest datagram alone and send nothing newer, so that whatever the server
            // receives first when it is back is the oldest data: its trackers would drop
            // frames older than ones they have already seen.
            let (_, d) = self.in_flight.first_key_value()?;
            if now.duration_since(d.last_sent) < d.rto {
                return None;
            }
            let (_, d) = self.in_flight.iter_mut().next()?;
            d.rto = (d.rto * 2).min(max);
            d.last_sent = now;
            d.resent = true;
            self.counters.datagrams_resent += 1;
            return Some(d.bytes.clone());
        }
        if let Some(d) = self
            .in_flight
            .values_mut()
            .find(|d| d.fast || now.duration_since(d.last_sent) >= d.rto)
        {
            if d.fast {
                // A known loss, not a silence: no backoff.
                d.fast = false;
            } else {
                d.rto = (d.rto * 2).min(max);
                self.stalled = true;
            }
            d.last_sent = now;
            d.resent = true;
            self.counters.datagrams_resent += 1;
            return Some(d.bytes.clone());
        }
        if self.next_seq - self.floor() >= MAX_IN_FLIGHT {
            return None;
        }
        let sealed = self.queue.pop_front()?;
        let frames = sealed.builder.len() as u64;
        self.queued_frames -= frames;
        let seq = NonZeroU64::new(self.next_seq)?;
        let floor = NonZeroU64::new(self.floor())?;
        let bytes = sealed.builder.finish(seq, floor, &self.key);
        debug_assert_eq!(
            bytes.len(),
            sealed.bytes,
            "encoded_len is what finish returns"
        );
        self.in_flight.insert(
            self.next_seq,
            InFlight {
                bytes: bytes.clone(),
                frames,
                first_sent: now,
                last_sent: now,
                rto: self.base_rto(),
                resent: false,
                fast: false,
                first: sealed.first,
            },
        );
        self.next_seq += 1;
        self.counters.datagrams_sent += 1;
        self.counters.frames_sent += frames;
        Some(bytes)
    }

    /// When [`poll_transmit`](Self::poll_transmit) should next be called, if nothing else
    /// happens first: the open datagram's deadline or the earliest retransmission.
    #[must_use]
    pub fn next_deadline(&self) -> Option<Instant> {
        let open = self
            .open
            .as_ref()
            .map(|(_, since, _)| *since + self.config.max_delay);
        let resend = if self.stalled {
            self.in_flight
                .first_key_value()
                .map(|(_, d)| d.last_sent + d.rto)
        } else {
            self.in_flight
                .values()
                .map(|d| {
                    if d.fast {
                        d.last_sent
                    } else {
                        d.last_sent + d.rto
                    }
                })
                .min()
        };
        match (open, resend) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    /// Takes a datagram from the server. Anything that is not an authentic ack of this
    /// gateway's current session is counted and ignored; acks only ever add information, so
    /// an old or reordered one is harmless.
    pub fn on_datagram(&mut self, bytes: &[u8], now: Instant) {
        let ack = match codec::decode_ack(bytes, &self.key) {
            Ok(ack) if ack.gateway == self.gateway && ack.session == self.session => ack,
            _ => {
                self.counters.bad_acks += 1;
                return;
            }
        };
        self.counters.acks += 1;
        // Cumulative on the server: the highest count wins, so a reordered older ack (or the
        // short form that accompanies every extended one) cannot lower it.
        if let Some(r) = ack.refusals
            && r.frames > self.counters.frames_refused
        {
            self.counters.frames_refused = r.frames;
            self.counters.refused_reason = r.last;
        }
        let mut progress = false;
        let rest = self.in_flight.split_off(&ack.cumulative.saturating_add(1));
        for (_, d) in std::mem::replace(&mut self.in_flight, rest) {
            self.acked(&d, now);
            progress = true;
        }
        let mut highest_selective = None;
        for i in 0..64_u64 {
            if ack.selective >> i & 1 == 1 {
                let seq = ack.cumulative.saturating_add(2 + i);
                highest_selective = Some(seq);
                if let Some(d) = self.in_flight.remove(&seq) {
                    self.acked(&d, now);
                    progress = true;
                }
            }
        }
        if self.in_flight.is_empty() {
            self.stalled = false;
        }
        if progress && self.stalled {
            // The server is answering again: resend what it lacks without waiting out the
            // backed-off timers.
            self.stalled = false;
            let base = self.base_rto();
            for d in self.in_flight.values_mut() {
                d.rto = base;
            }
        }
        if let Some(high) = highest_selective {
            // A gap below a received datagram: a loss, not a delay. Resend it now, at most
            // once per RTT.
            let rtt = self.srtt.unwrap_or(self.config.rto_min);
            for (_, d) in self.in_flight.range_mut(..high) {
                if now.duration_since(d.last_sent) >= rtt {
                    d.fast = true;
                }
            }
        }
    }

    fn acked(&mut self, d: &InFlight, now: Instant) {
        self.release(d.bytes.len(), d.frames);
        self.counters.datagrams_acked += 1;
        self.counters.frames_acked += d.frames;
        if !d.resent {
            let sample = now.duration_since(d.first_sent);
            self.srtt = Some(match self.srtt {
                None => sample,
                Some(s) => (s * 7 + sample) / 8,
            });
        }
    }
}

/// A session number for a gateway starting now: the Unix time in microseconds, which grows
/// from one run to the next as the protocol requires. The one clock read of this crate, for
/// the shells: [`Uplink`] itself never calls it.
#[must_use]
pub fn session_now() -> u64 {
    // f64 holds today's Unix time in µs exactly (2^53 µs is 285 years).
    ((belfry_proto::time::now_unix_s() * 1e6) as u64).max(1)
}
