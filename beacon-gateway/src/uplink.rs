//! The reliable uplink: frames in, authenticated datagrams out, resent until acknowledged.
//!
//! [`Uplink`] is the gateway side of `docs/protocol.md` as a sans-IO state machine: it owns
//! the open datagram being filled, the queue of sealed datagrams not yet sent, and the
//! in-flight datagrams (sent, not yet acknowledged) with their retransmission timers. Time
//! is an argument (`now`), bytes in and out are return values; [`run`] is the thin async
//! shell around it (one UDP socket, one task, one owner).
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

use std::collections::{BTreeMap, VecDeque};
use std::net::SocketAddr;
use std::num::NonZeroU64;
use std::sync::Arc;
use std::time::{Duration, Instant};

use belfry_proto::codec::{self, DatagramBuilder, GatewayKey, MAX_IN_FLIGHT, PushError};
use belfry_proto::{Frame, GatewayId};
use serde::Serialize;
use tokio::net::UdpSocket;
use tokio::sync::mpsc;

use crate::stats::Stats;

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
}

#[derive(Debug)]
struct Sealed {
    builder: DatagramBuilder,
    bytes: usize,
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
}

/// The gateway's half of the protocol; see the module docs.
#[derive(Debug)]
pub struct Uplink {
    gateway: GatewayId,
    session: u64,
    key: GatewayKey,
    config: UplinkConfig,
    /// The datagram being filled and when its first frame arrived.
    open: Option<(DatagramBuilder, Instant)>,
    queue: VecDeque<Sealed>,
    in_flight: BTreeMap<u64, InFlight>,
    next_seq: u64,
    srtt: Option<Duration>,
    /// Set when a timer fired with nothing acknowledged since: the next progress resets the
    /// timers (the server is back).
    stalled: bool,
    /// Bytes and frames of the queued and in-flight datagrams, kept as they change: the bound
    /// is checked at every push, and summing a long outage's queue each time would cost
    /// O(queue) per frame.
    closed_bytes: usize,
    closed_frames: u64,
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
            srtt: None,
            stalled: false,
            closed_bytes: 0,
            closed_frames: 0,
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
        let open_frames = self.open.as_ref().map_or(0, |(b, _)| b.len() as u64);
        c.frames_buffered = self.closed_frames + open_frames;
        c.bytes_buffered = self.held_bytes() as u64;
        c.srtt_us = self.srtt.map_or(0, |d| d.as_micros() as u64);
        c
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
        let (mut builder, since) = match self.open.take() {
            Some(open) => open,
            None => (
                DatagramBuilder::new(self.gateway.clone(), self.session),
                now,
            ),
        };
        let result = match builder.try_push(frame) {
            Ok(()) => Ok(()),
            Err(PushError::Full) => {
                self.seal(builder);
                builder = DatagramBuilder::new(self.gateway.clone(), self.session);
                builder.try_push(frame)
            }
            Err(e) => Err(e),
        };
        if builder.is_empty() {
            self.open = None;
        } else {
            // A new datagram's clock starts with its first frame.
            let since = if result.is_ok() && builder.len() == 1 {
                now
            } else {
                since
            };
            self.open = Some((builder, since));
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
        if let Some((b, _)) = self.open.take() {
            self.seal(b);
        }
    }

    fn seal(&mut self, builder: DatagramBuilder) {
        if !builder.is_empty() {
            let bytes = builder.encoded_len();
            self.closed_bytes += bytes;
            self.closed_frames += builder.len() as u64;
            self.queue.push_back(Sealed { builder, bytes });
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
        self.open.as_ref().map_or(0, |(b, _)| b.encoded_len()) + self.closed_bytes
    }

    /// The running totals recomputed from scratch (tests check them against each other).
    #[cfg(test)]
    fn recount(&self) -> (usize, u64) {
        let q = self.queue.iter().map(|s| (s.bytes, s.builder.len() as u64));
        let f = self.in_flight.values().map(|d| (d.bytes.len(), d.frames));
        q.chain(f).fold((0, 0), |(b, n), (db, dn)| (b + db, n + dn))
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
        if let Some((_, since)) = &self.open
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
            .map(|(_, since)| *since + self.config.max_delay);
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
/// from one run to the next as the protocol requires.
#[must_use]
pub fn session_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(1, |d| d.as_micros() as u64)
        .max(1)
}

/// Where and how the uplink task sends.
#[derive(Debug, Clone)]
pub struct UplinkSettings {
    /// The server's UDP ingest address.
    pub server: SocketAddr,
    /// This gateway's id (selects the key on the server).
    pub gateway: GatewayId,
    /// The gateway's key.
    pub key: GatewayKey,
    /// Tunables.
    pub config: UplinkConfig,
    /// After the frame channel closes, how long to keep resending before giving up on what
    /// is still unacknowledged.
    pub drain_timeout: Duration,
}

/// How the uplink task ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct UplinkOutcome {
    /// The final counters.
    pub counters: UplinkCounters,
    /// Whether everything was acknowledged (false: the drain timed out or it was cancelled).
    pub drained: bool,
}

/// Runs the uplink until `frames` closes and everything is acknowledged (or `drain_timeout`
/// passes), or until `cancel`. Counters are published to `stats` as it goes.
///
/// # Errors
/// The socket cannot be bound.
pub async fn run(
    settings: UplinkSettings,
    mut frames: mpsc::Receiver<Frame>,
    stats: Arc<Stats>,
    cancel: tokio_util::sync::CancellationToken,
) -> std::io::Result<UplinkOutcome> {
    let bind: SocketAddr = if settings.server.is_ipv4() {
        (std::net::Ipv4Addr::UNSPECIFIED, 0).into()
    } else {
        (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
    };
    let socket = UdpSocket::bind(bind).await?;
    // Connected: only the server's datagrams arrive, and `send` needs no address.
    socket.connect(settings.server).await?;
    let mut up = Uplink::new(
        settings.gateway.clone(),
        session_now(),
        settings.key.clone(),
        settings.config,
    );
    tracing::info!(gateway = %settings.gateway, server = %settings.server, session = up.session(), "uplink started");
    let mut buf = vec![0_u8; 2048];
    let mut open = true;
    let mut drain_deadline: Option<tokio::time::Instant> = None;
    loop {
        let now = Instant::now();
        while let Some(bytes) = up.poll_transmit(now) {
            // Errors (ICMP port unreachable while the server is down, a full socket buffer)
            // are a loss on the wire: the retransmission timer recovers.
            if let Err(e) = socket.send(&bytes).await {
                tracing::trace!(error = %e, "uplink send failed");
            }
        }
        stats.set_uplink(up.counters());
        if !open && up.is_idle() {
            return Ok(UplinkOutcome {
                counters: up.counters(),
                drained: true,
            });
        }
        let deadline = up.next_deadline().map(tokio::time::Instant::from_std);
        tokio::select! {
            biased;
            () = cancel.cancelled() => {
                return Ok(UplinkOutcome { counters: up.counters(), drained: up.is_idle() });
            }
            r = socket.recv(&mut buf) => {
                match r {
                    Ok(n) => up.on_datagram(&buf[..n], Instant::now()),
                    // ECONNREFUSED from an earlier send: the server is not there yet.
                    Err(e) => tracing::trace!(error = %e, "uplink recv failed"),
                }
            }
            f = frames.recv(), if open => {
                match f {
                    Some(f) => {
                        let now = Instant::now();
                        push_counted(&mut up, &f, now);
                        // Take what else is waiting without another trip round the loop.
                        for _ in 0..1024 {
                            match frames.try_recv() {
                                Ok(f) => push_counted(&mut up, &f, now),
                                Err(_) => break,
                            }
                        }
                    }
                    None => {
                        open = false;
                        up.flush();
                        drain_deadline = Some(tokio::time::Instant::now() + settings.drain_timeout);
                    }
                }
            }
            () = sleep_until_opt(deadline) => {}
            () = sleep_until_opt(drain_deadline) => {
                tracing::warn!(held = up.counters().frames_buffered, "uplink drain timed out");
                return Ok(UplinkOutcome { counters: up.counters(), drained: false });
            }
        }
    }
}

fn push_counted(up: &mut Uplink, f: &Frame, now: Instant) {
    if let Err(e) = up.push(f, now) {
        tracing::warn!(error = %e, tag = %f.tag, "frame refused by the encoder");
    }
}

async fn sleep_until_opt(t: Option<tokio::time::Instant>) {
    match t {
        Some(t) => tokio::time::sleep_until(t).await,
        None => std::future::pending().await,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use belfry_proto::Body;
    use belfry_proto::codec::{Ack, ReceiveWindow, Verdict, decode_data, encode_ack};

    const KEY: &str = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff";

    fn key() -> GatewayKey {
        GatewayKey::from_hex(KEY).unwrap()
    }

    fn frame(i: u64) -> Frame {
        Frame {
            t: 1_700_000_000.0 + i as f64 * 0.001,
            tag: "T1".parse().unwrap(),
            gateway: None,
            body: Body::Range {
                anchor: "A1".parse().unwrap(),
                distance_m: (i % 1000) as f64 * 0.01,
            },
        }
    }

    fn uplink(config: UplinkConfig) -> Uplink {
        Uplink::new("G1".parse().unwrap(), 7, key(), config)
    }

    /// The server's side, built from the codec's own window: decodes, judges, acks.
    struct Server {
        window: ReceiveWindow,
        frames: Vec<f64>,
    }

    impl Server {
        fn new() -> Self {
            Self {
                window: ReceiveWindow::new(),
                frames: Vec::new(),
            }
        }
        fn receive(&mut self, bytes: &[u8]) -> Vec<u8> {
            let d = decode_data(bytes, &key()).unwrap();
            let h = &d.header;
            if self.window.on_datagram(h.session, h.seq, h.floor) == Verdict::Accept {
                self.frames.extend(d.frames.iter().map(|f| f.t));
            }
            let ack: Ack = self.window.ack("G1".parse().unwrap()).unwrap();
            encode_ack(&ack, &key())
        }
    }

    fn drain(up: &mut Uplink, now: Instant) -> Vec<Vec<u8>> {
        let out = std::iter::from_fn(|| up.poll_transmit(now)).collect();
        // Every test checks the running totals on every step.
        assert_eq!(up.recount(), (up.closed_bytes, up.closed_frames));
        out
    }

    #[test]
    fn frames_wait_for_max_delay_or_a_full_datagram() {
        let t0 = Instant::now();
        let mut up = uplink(UplinkConfig::default());
        up.push(&frame(0), t0).unwrap();
        assert!(up.poll_transmit(t0 + Duration::from_millis(9)).is_none());
        assert_eq!(up.next_deadline(), Some(t0 + Duration::from_millis(10)));
        let sent = drain(&mut up, t0 + Duration::from_millis(10));
        assert_eq!(sent.len(), 1);
        assert_eq!(decode_data(&sent[0], &key()).unwrap().frames.len(), 1);
        // A burst fills datagrams: 23 bytes per frame with these ids, 1,400 bytes at most.
        let mut up = uplink(UplinkConfig::default());
        for i in 0..200 {
            up.push(&frame(i), t0).unwrap();
        }
        let sent = drain(&mut up, t0);
        assert!(sent.len() >= 3, "full datagrams go at once");
        assert!(sent.iter().all(|d| d.len() <= codec::MAX_DATAGRAM_BYTES));
        let per = decode_data(&sent[0], &key()).unwrap().frames.len();
        // 1400 - (31 + 2 + 32) header, id and MAC = 1335 bytes; 1335 / 23 = 58.
        assert_eq!(per, 58);
    }

    #[test]
    fn a_lossy_link_delivers_every_frame_exactly_once() {
        let t0 = Instant::now();
        let mut up = uplink(UplinkConfig::default());
        let mut server = Server::new();
        let mut now = t0;
        let mut n = 0_u64;
        let mut drop_counter = 0_u32;
        for step in 0..4000 {
            now += Duration::from_millis(1);
            if step < 3000 {
                for _ in 0..5 {
                    up.push(&frame(n), now).unwrap();
                    n += 1;
                }
            }
            for d in drain(&mut up, now) {
                drop_counter += 1;
                // Every third datagram and every fifth ack is lost.
                if drop_counter.is_multiple_of(3) {
                    continue;
                }
                let ack = server.receive(&d);
                if !drop_counter.is_multiple_of(5) {
                    up.on_datagram(&ack, now + Duration::from_micros(200));
                }
            }
        }
        assert!(up.is_idle(), "{:?}", up.counters());
        let mut got = server.frames.clone();
        assert_eq!(got.len() as u64, n, "exactly once");
        got.sort_by(f64::total_cmp);
        got.dedup();
        assert_eq!(got.len() as u64, n);
        let c = up.counters();
        assert_eq!((c.frames_in, c.frames_acked, c.frames_dropped), (n, n, 0));
        assert!(c.datagrams_resent > 0);
    }

    #[test]
    fn an_outage_is_bridged_and_the_first_ack_after_it_resets_the_backoff() {
        let t0 = Instant::now();
        let mut up = uplink(UplinkConfig::default());
        let mut now = t0;
        let mut n = 0;
        // 5 s with the server gone: everything is buffered; in flight at most 65.
        for _ in 0..5000 {
            now += Duration::from_millis(1);
            for _ in 0..3 {
                up.push(&frame(n), now).unwrap();
                n += 1;
            }
            drain(&mut up, now);
        }
        assert!(up.counters().datagrams_sent <= MAX_IN_FLIGHT);
        assert_eq!(up.counters().frames_dropped, 0);
        // The server restarts with no state; the next resend reaches it.
        let mut server = Server::new();
        let mut steps = 0;
        while !up.is_idle() {
            now += Duration::from_millis(1);
            steps += 1;
            assert!(steps < 5000, "did not recover: {:?}", up.counters());
            for d in drain(&mut up, now) {
                let ack = server.receive(&d);
                up.on_datagram(&ack, now);
            }
        }
        assert_eq!(server.frames.len() as u64, n);
        // Recovery: at most one backed-off timer (1 s) and one base timeout, then the window
        // streams at the loop's pace.
        assert!(steps < 1400, "recovered after {steps} ms");
    }

    #[test]
    fn after_an_outage_the_server_sees_the_oldest_data_first() {
        let t0 = Instant::now();
        let mut up = uplink(UplinkConfig::default());
        let mut now = t0;
        let mut n = 0;
        // The server goes away while datagrams trickle out one every 30 ms, so the in-flight
        // ones have different timers (older ones backed off further).
        for _ in 0..2000 {
            now += Duration::from_millis(1);
            up.push(&frame(n), now).unwrap();
            n += 1;
            drain(&mut up, now);
        }
        let mut server = Server::new();
        let mut first_seqs = Vec::new();
        while !up.is_idle() {
            now += Duration::from_millis(1);
            assert!(now - t0 < Duration::from_secs(10));
            for d in drain(&mut up, now) {
                let h = decode_data(&d, &key()).unwrap().header;
                first_seqs.push(h.seq.get());
                let ack = server.receive(&d);
                up.on_datagram(&ack, now);
            }
        }
        // Every datagram the new server got arrived in sequence order.
        let mut sorted = first_seqs.clone();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(first_seqs, sorted);
        let mut got = server.frames.clone();
        let mut want = got.clone();
        want.sort_by(f64::total_cmp);
        assert_eq!(got.len() as u64, n);
        got.dedup();
        assert_eq!(got, want, "frames in time order");
    }

    #[test]
    fn a_full_buffer_drops_the_oldest_and_the_server_skips_them() {
        let t0 = Instant::now();
        let config = UplinkConfig {
            buffer_bytes: 20 * codec::MAX_DATAGRAM_BYTES,
            ..UplinkConfig::default()
        };
        let mut up = uplink(config);
        let mut now = t0;
        let mut n = 0;
        for _ in 0..3000 {
            now += Duration::from_millis(1);
            up.push(&frame(n), now).unwrap();
            n += 1;
            drain(&mut up, now);
        }
        let c = up.counters();
        assert!(c.frames_dropped > 0);
        assert!(c.bytes_buffered as usize <= config.buffer_bytes);
        assert_eq!(c.frames_buffered + c.frames_dropped, n);
        let mut server = Server::new();
        for _ in 0..3000 {
            now += Duration::from_millis(1);
            for d in drain(&mut up, now) {
                let ack = server.receive(&d);
                up.on_datagram(&ack, now);
            }
            if up.is_idle() {
                break;
            }
        }
        assert!(up.is_idle());
        // What the server got is exactly the newest frames: the dropped ones were the oldest.
        let kept = server.frames.len() as u64;
        assert_eq!(kept + c.frames_dropped, n);
        let oldest_kept = server.frames.iter().copied().fold(f64::INFINITY, f64::min);
        assert_eq!(oldest_kept, frame(c.frames_dropped).t);
    }

    #[test]
    fn foreign_and_forged_acks_are_ignored() {
        let t0 = Instant::now();
        let mut up = uplink(UplinkConfig::default());
        up.push(&frame(0), t0).unwrap();
        up.flush();
        drain(&mut up, t0);
        let ack = Ack {
            gateway: "G1".parse().unwrap(),
            session: 6,
            cumulative: 1,
            selective: 0,
        };
        up.on_datagram(&encode_ack(&ack, &key()), t0);
        let other_key = GatewayKey::from_hex(&"ab".repeat(32)).unwrap();
        let ack7 = Ack { session: 7, ..ack };
        up.on_datagram(&encode_ack(&ack7, &other_key), t0);
        up.on_datagram(b"garbage", t0);
        assert_eq!(up.counters().bad_acks, 3);
        assert!(!up.is_idle());
        up.on_datagram(&encode_ack(&ack7, &key()), t0);
        assert!(up.is_idle());
    }
}
