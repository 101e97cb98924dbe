//! The paced sending thread: the generated epochs, through the gateways' own uplink, onto
//! loopback UDP.
//!
//! Each simulated gateway is a non-blocking `std` UDP socket driving a
//! [`belfry_uplink::Uplink`], the same sans-IO state machine the real gateway runs (batching,
//! `MAX_IN_FLIGHT`, acks, resends with Karn's rule and probing, the bounded buffer), so the
//! benchmark measures the uplink that is deployed. One thread drives every gateway in slices
//! (1 ms by default): read the acks, generate the frames that are due, seal the open
//! datagrams, transmit what the uplink releases, sleep to the next slice. A tokio task would
//! add its scheduler's jitter to the pacing; a thread that sleeps to absolute deadlines does
//! not drift.
//!
//! **Epochs stay whole.** An epoch that does not fit the open datagram whole starts a new one:
//! the server closes the previous epoch on this epoch's first frame, and the latency is
//! measured from the send time of the datagram with the epoch's last frame, so both must be
//! one datagram. Datagrams leave the uplink in push order, so an epoch has gone out once the
//! uplink's unsent frames are all newer than its last one ([`Uplink::unsent_frames`]).

use std::collections::VecDeque;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use belfry_proto::codec::{GatewayKey, MAX_DATAGRAM_BYTES, MAX_IN_FLIGHT};
use belfry_proto::{Body, Frame, GatewayId};
use belfry_uplink::{Uplink, UplinkConfig, session_now};

use crate::LoadgenArgs;
use crate::report::SenderReport;
use crate::schedule::Shared;
use crate::world::World;

/// Generated frames the uplink may hold unsent (waiting for the in-flight window), in
/// seconds of load; beyond it the oldest are abandoned and counted, as a gateway would.
const QUEUE_SECONDS: f64 = 5.0;
/// How long the uplink keeps resending after the last epoch before it gives up.
pub(crate) const DRAIN_TIMEOUT: Duration = Duration::from_secs(5);
/// The retransmission timeout doubles at each resend up to this.
const RTO_MAX: Duration = Duration::from_secs(3);

/// Encoded length of a `range` frame (`docs/protocol.md`: 19 + tag + anchor bytes).
pub(crate) fn range_frame_len(f: &Frame) -> usize {
    19 + f.tag.as_str().len() + f.anchor().map_or(0, |a| a.as_str().len())
}

/// The uplink's tunables for this load: `--resend-ms` is the smallest retransmission timeout
/// (on loopback the smoothed RTT is far below it, so it is the timeout), and the buffer holds
/// `QUEUE_SECONDS` of this gateway's share of the load (at least 1,000 frames) plus a full
/// in-flight window. With a burst it holds the whole burst on top: a server that
/// backpressures makes the gateways keep what it has not acknowledged, and the run checks that
/// nothing of it was abandoned.
pub(crate) fn uplink_config(args: &SenderArgs, world: &World, gateways: usize) -> UplinkConfig {
    let frames_per_s = args.tags as f64 * args.rate_hz * args.anchors as f64;
    let burst_frames = args.burst_tags as f64 * args.rate_hz * args.anchors as f64 * args.burst_s;
    let queue_frames = ((frames_per_s * (QUEUE_SECONDS + args.burst_s) + burst_frames)
        / gateways as f64)
        .max(1_000.0) as usize;
    let tag_len = world.tags.first().map_or(0, |t| t.as_str().len());
    let anchor_len = world
        .anchors
        .iter()
        .map(|(a, _)| a.as_str().len())
        .max()
        .unwrap_or(0);
    let frame_bytes = 19 + tag_len + anchor_len;
    UplinkConfig {
        // Every slice seals what it generated, so a frame waits at most one slice anyway.
        max_delay: Duration::from_secs_f64(args.slice_ms / 1e3),
        buffer_bytes: queue_frames * frame_bytes + MAX_IN_FLIGHT as usize * MAX_DATAGRAM_BYTES,
        rto_min: Duration::from_millis(args.resend_ms.max(1)),
        rto_max: RTO_MAX,
    }
}

/// One simulated gateway: its socket, and the uplink it drives.
#[derive(Debug)]
pub(crate) struct Gateway {
    socket: UdpSocket,
    pub(crate) up: Uplink,
    /// Frames pushed so far: the index after the newest frame.
    pushed: u64,
    /// Epochs not sent yet, oldest first: (index after the epoch's last frame, tag, epoch).
    pending: VecDeque<(u64, u32, u64)>,
    /// The key, to read acks for the ack latency.
    key: GatewayKey,
    /// First transmission time of every datagram not yet acknowledged, by seq.
    first_sent: std::collections::BTreeMap<u64, Instant>,
    /// First transmission -> first ack covering it, µs: what the gateway waits.
    pub(crate) ack_latency: crate::latency::Latency,
}

impl Gateway {
    /// A gateway with a fresh session, its socket connected to `server`.
    ///
    /// # Errors
    /// The socket cannot be bound or connected.
    pub(crate) fn new(
        id: GatewayId,
        key: GatewayKey,
        server: SocketAddr,
        config: UplinkConfig,
    ) -> anyhow::Result<Self> {
        let bind: SocketAddr = if server.is_ipv4() {
            "127.0.0.1:0".parse()?
        } else {
            "[::1]:0".parse()?
        };
        let socket = UdpSocket::bind(bind).context("bind the uplink socket")?;
        // Connected: only the server's datagrams (acks) are received, `send` needs no address.
        socket
            .connect(server)
            .context("connect the uplink socket")?;
        socket.set_nonblocking(true)?;
        // The gateway's start time in µs: greater than any earlier run's, as the protocol asks.
        let up = Uplink::new(id, session_now(), key.clone(), config);
        Ok(Self {
            socket,
            up,
            pushed: 0,
            pending: VecDeque::new(),
            key,
            first_sent: std::collections::BTreeMap::new(),
            ack_latency: crate::latency::Latency::new(),
        })
    }

    /// Appends one epoch's frames, sealing the open datagram first when they would not all
    /// fit into it (see the module docs).
    ///
    /// # Errors
    /// The uplink refuses a generated frame (a bug of the generator).
    pub(crate) fn push_epoch(
        &mut self,
        frames: &[Frame],
        tag: u32,
        k: u64,
        now: Instant,
    ) -> anyhow::Result<()> {
        let need: usize = frames.iter().map(range_frame_len).sum();
        if self
            .up
            .open_len()
            .is_some_and(|len| len + need > MAX_DATAGRAM_BYTES)
        {
            self.up.flush();
        }
        for f in frames {
            self.up.push(f, now).context("generated an invalid frame")?;
        }
        self.pushed += frames.len() as u64;
        self.pending.push_back((self.pushed, tag, k));
        Ok(())
    }

    /// Reads every ack waiting on the socket.
    fn read_acks(&mut self, buf: &mut [u8]) {
        // WouldBlock: nothing more to read; ICMP port unreachable (server gone) and the like:
        // nothing to read now either.
        while let Ok(n) = self.socket.recv(buf) {
            let now = Instant::now();
            self.up.on_datagram(&buf[..n], now);
            // The uplink checks gateway and session; here an authentic ack is enough (one
            // session per run).
            if let Ok(ack) = belfry_proto::codec::decode_ack(&buf[..n], &self.key) {
                let covered: Vec<u64> = self
                    .first_sent
                    .keys()
                    .copied()
                    .take_while(|&s| s <= ack.cumulative + 65)
                    .filter(|&s| ack.covers(s))
                    .collect();
                for s in covered {
                    if let Some(t) = self.first_sent.remove(&s) {
                        self.ack_latency.add(
                            u64::try_from(now.duration_since(t).as_micros()).unwrap_or(u64::MAX),
                        );
                    }
                }
            }
        }
    }

    /// Sends everything the uplink releases now (first transmissions and due resends) and
    /// records the send time of every epoch whose last frame went out.
    pub(crate) fn transmit(&mut self, shared: &Shared, now: Instant) {
        while let Some(bytes) = self.up.poll_transmit(now) {
            if let Ok(h) = belfry_proto::codec::peek_gateway(&bytes) {
                self.first_sent.entry(h.seq.get()).or_insert(now);
            }
            // Frames abandoned to the buffer bound unsent also leave the unsent count; their
            // epochs are recorded with the next datagram (a run that abandons is not
            // loss-free, so its latencies matter less than its counts).
            let released = self.pushed - self.up.unsent_frames();
            if self
                .pending
                .front()
                .is_some_and(|&(end, ..)| end <= released)
            {
                // The send time is taken before the syscall: the server may answer (and a
                // subscriber look the time up) before `send` returns.
                let send_us = shared.now_us();
                while let Some(&(end, tag, k)) = self.pending.front()
                    && end <= released
                {
                    shared.record(tag as usize, k, send_us);
                    self.pending.pop_front();
                }
            }
            // A full socket buffer or an ICMP error: the datagram counts as sent and the
            // retransmission timer recovers it, as for a loss on the wire.
            let _ = self.socket.send(&bytes);
        }
    }

    /// Epochs whose last frame has not gone out yet.
    #[cfg(test)]
    pub(crate) fn pending_epochs(&self) -> usize {
        self.pending.len()
    }
}

/// The arguments the uplink thread needs, owned (the thread outlives the borrow of `args`).
#[derive(Debug, Clone)]
pub(crate) struct SenderArgs {
    /// The steady tags (the first ones); the burst's follow them.
    pub(crate) tags: usize,
    pub(crate) burst_tags: usize,
    pub(crate) burst_s: f64,
    pub(crate) drain: Duration,
    pub(crate) rate_hz: f64,
    pub(crate) anchors: usize,
    pub(crate) duration: f64,
    pub(crate) slice_ms: f64,
    pub(crate) resend_ms: u64,
}

impl From<&LoadgenArgs> for SenderArgs {
    fn from(a: &LoadgenArgs) -> Self {
        Self {
            tags: a.tags,
            burst_tags: a.burst_tags,
            burst_s: a.burst_s,
            drain: a
                .drain_s
                .map_or(DRAIN_TIMEOUT + Duration::from_secs_f64(a.burst_s), |d| {
                    Duration::from_secs_f64(d)
                }),
            rate_hz: a.rate_hz,
            anchors: a.anchors,
            duration: a.duration,
            slice_ms: a.slice_ms,
            resend_ms: a.resend_ms,
        }
    }
}

/// The sending loop: runs on its own thread, paced in slices, until the load is sent and
/// acknowledged (or `--drain-s` after the last epoch: a burst the server backpressured
/// drains after the load).
///
/// # Errors
/// The uplink refuses a generated frame.
pub(crate) fn send_load(
    args: &SenderArgs,
    world: &World,
    shared: &Shared,
    mut gateways: Vec<Gateway>,
    stop: &AtomicBool,
) -> anyhow::Result<SenderReport> {
    let mut stats = SenderReport::default();
    let slice = Duration::from_secs_f64(args.slice_ms / 1e3);
    let duration = Duration::from_secs_f64(args.duration);
    let tags = world.tags.len() as u64;
    let g = gateways.len();
    let mut frames: Vec<Frame> = Vec::with_capacity(world.anchors.len());
    let mut buf = vec![0u8; 2048];
    // Epoch number n over all tags: tag n % N, epoch n / N, due at n / (N R).
    let mut n: u64 = 0;
    let mut slice_no: u64 = 0;
    let mut generating = true;
    let mut last_epoch_at = shared.start;
    loop {
        let now = Instant::now();
        let elapsed = now.duration_since(shared.start);
        for gw in &mut gateways {
            gw.read_acks(&mut buf);
        }
        if generating {
            let horizon = elapsed.min(duration).as_secs_f64();
            loop {
                let (i, k) = ((n % tags) as usize, n / tags);
                let off = shared.epoch_offset_s(i, k);
                if off > horizon {
                    break;
                }
                if i >= args.tags && off > args.burst_s {
                    // A burst tag after the burst: not sent.
                    n += 1;
                    continue;
                }
                let t = shared.t0_unix + off;
                frames.clear();
                for (j, (anchor, _)) in world.anchors.iter().enumerate() {
                    frames.push(Frame {
                        t,
                        tag: world.tags[i].clone(),
                        gateway: None,
                        body: Body::Range {
                            anchor: anchor.clone(),
                            distance_m: world.distance_m(i, off, j),
                        },
                    });
                }
                gateways[i % g].push_epoch(&frames, i as u32, k, now)?;
                stats.epochs += 1;
                stats.frames_generated += frames.len() as u64;
                n += 1;
            }
            if elapsed >= duration || stop.load(Ordering::Relaxed) {
                generating = false;
                last_epoch_at = now;
            }
        }
        let mut held = false;
        for gw in &mut gateways {
            // End of the slice: nothing waits longer than one slice.
            gw.up.flush();
            gw.transmit(shared, Instant::now());
            let queued = gw.up.queued_datagrams() as u64;
            held |= queued > 0;
            stats.max_queued_datagrams = stats.max_queued_datagrams.max(queued);
        }
        stats.window_full_slices += u64::from(held);
        if !generating
            && (gateways.iter().all(|gw| gw.up.is_idle())
                || now.duration_since(last_epoch_at) >= args.drain
                || stop.load(Ordering::Relaxed))
        {
            stats.drain_s = now.duration_since(last_epoch_at).as_secs_f64();
            break;
        }
        // Sleep to the next slice boundary; a late wake-up is measured, not compensated
        // (the schedule is absolute, so the next slice simply generates more).
        slice_no += 1;
        let due = shared.start + slice * u32::try_from(slice_no).unwrap_or(u32::MAX);
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
        let lag = Instant::now().saturating_duration_since(due);
        stats.max_slice_lag_ms = stats.max_slice_lag_ms.max(lag.as_secs_f64() * 1e3);
    }
    let mut ack_latency = crate::latency::Latency::new();
    for gw in &gateways {
        ack_latency.merge(&gw.ack_latency);
        let c = gw.up.counters();
        stats.frames_sent += c.frames_sent;
        stats.datagrams_sent += c.datagrams_sent;
        stats.datagrams_acked += c.datagrams_acked;
        stats.datagrams_resent += c.datagrams_resent;
        stats.bad_acks += c.bad_acks;
        stats.frames_abandoned += c.frames_dropped + gw.up.unsent_frames();
        stats.unacked_at_end += (gw.up.in_flight_datagrams() + gw.up.queued_datagrams()) as u64;
    }
    stats.frames_per_s = stats.frames_sent as f64 / args.duration;
    stats.ack_latency_ms = ack_latency.report();
    Ok(stats)
}
