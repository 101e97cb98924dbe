//! UDP ingest: authenticated datagrams in, frames to the pipeline, acks out.
//!
//! Sans-IO in the middle, a thin task around it. [`Ingest`] owns each gateway's key and
//! receive window (sequence bookkeeping and duplicate detection,
//! `belfry_uplink::ReceiveWindow`) and decides about one datagram at a time:
//! [`Ingest::handle`] takes the bytes and the time and returns the frames and the ack to send,
//! or the [`DropReason`]; it reads no clock and touches no socket, so its decisions are unit
//! tested. Every datagram is checked in the codec's order (size, header, gateway, MAC, then
//! frames). Authentic datagrams are acknowledged (also when their frames were refused, so the
//! gateway does not resend the same bad bytes forever). Frames whose time is far from the
//! server's clock are dropped and counted: a gateway with a broken clock must not write
//! tracks into another day.
//!
//! **Refusals are reported.** An acknowledged frame is never resent, so a refused one would
//! be lost without the gateway knowing. Every frame of an accepted datagram that ingest
//! refuses (`time_future`, `time_past`, all frames of a `bad_frame` datagram) is counted in
//! the gateway's receive window, per session, and from the first one on every ack goes out
//! twice: the extended form with the count and the latest reason, then the short form
//! (`docs/protocol.md`, "Ack datagram"; an older gateway understands only the second). The
//! count lives in the window, so it is checkpointed with it and a datagram is counted exactly
//! when the window accepts it: journal replay at start recounts exactly the records after the
//! checkpoint, judged against the receive time recorded with them (the same `now` the live
//! decision used). Drops inside the trackers (`late`, `unknown_anchor`, `bad_range`) are not
//! refusals: those frames were accepted, journaled and stored; the trackers decide about them
//! later, after the ack.
//!
//! [`run`] owns the UDP socket: it reads the clock once per datagram, hands the datagram to
//! [`Ingest::handle`], passes each accepted datagram and its ack to the frame journal
//! ([`crate::journal`]), which sends the ack only once the datagram is on disk, routes the
//! frames and counts: anything refused by its [`DropReason::label`] in
//! `belfry_datagrams_dropped_total{reason=..}`, logged at most once per second per reason, so
//! a flood of garbage cannot flood the log either.
//!
//! **Backpressure.** Routing waits while a pipeline worker's queue is full, and the journal
//! channel waits while the disk is behind: ingest then reads no datagrams, acknowledges
//! nothing, and the gateways keep their data and resend it (`docs/protocol.md`,
//! "Reliability"). Nothing ingest acknowledged is dropped by a full queue.
//!
//! **Checkpoints and recovery.** Every `checkpoint_every`, ingest takes a checkpoint: its
//! receive windows and the journal position go to the store writer, and a barrier into every
//! worker's queue. At start, [`recover`] runs the journal records after the last stored
//! checkpoint through the same [`Ingest::handle`] with their recorded receive times, so the
//! windows and the routed frames are those of the run that crashed.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use belfry_proto::codec::{self, DecodeError, GatewayKey, RefusalReason};
use belfry_proto::time::now_unix_s;
use belfry_proto::{Frame, GatewayId};
use belfry_uplink::{ReceiveWindow, Verdict};
use tokio::net::UdpSocket;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use crate::journal::{Append, Record};
use crate::metrics::{
    BACKPRESSURE_SECONDS_TOTAL, CATCHUP_SECONDS, DATAGRAMS_DROPPED_TOTAL, DATAGRAMS_RECEIVED_TOTAL,
    FRAMES_DROPPED_TOTAL, FRAMES_RECEIVED_TOTAL, JOURNAL_REPLAYED_TOTAL, REASON,
};
use crate::pipeline::Pipeline;
use crate::store::{CheckpointPart, WriteItem};

/// Receive buffer asked of the kernel: measured here, the default 208 KB lost ~5 % of
/// datagrams under a blast, 4 MB lost none.
pub const RECV_BUFFER_BYTES: usize = 4 << 20;

/// Binds the ingest socket with a large receive buffer.
///
/// # Errors
/// The address cannot be bound.
pub fn bind(addr: SocketAddr) -> std::io::Result<UdpSocket> {
    let domain = if addr.is_ipv4() {
        socket2::Domain::IPV4
    } else {
        socket2::Domain::IPV6
    };
    let sock = socket2::Socket::new(domain, socket2::Type::DGRAM, Some(socket2::Protocol::UDP))?;
    if let Err(e) = sock.set_recv_buffer_size(RECV_BUFFER_BYTES) {
        tracing::warn!(error = %e, "could not enlarge the UDP receive buffer");
    }
    sock.set_nonblocking(true)?;
    sock.bind(&addr.into())?;
    let got = sock.recv_buffer_size().unwrap_or(0);
    if got < RECV_BUFFER_BYTES {
        tracing::warn!(
            asked = RECV_BUFFER_BYTES,
            got,
            "UDP receive buffer is smaller than asked (raise net.core.rmem_max)"
        );
    }
    UdpSocket::from_std(sock.into())
}

/// What the server knows about one gateway.
#[derive(Debug)]
pub struct GatewayState {
    key: GatewayKey,
    window: ReceiveWindow,
    /// Counters shared with the HTTP status endpoint.
    pub counters: Arc<GatewayCounters>,
}

/// Per-gateway counters, readable by the HTTP layer.
#[derive(Debug, Default)]
pub struct GatewayCounters {
    /// Authentic datagrams accepted.
    pub datagrams: AtomicU64,
    /// Frames accepted from it.
    pub frames: AtomicU64,
    /// Duplicate datagrams.
    pub duplicates: AtomicU64,
    /// Datagrams refused after authentication (stale session, out of window, bad frames).
    pub refused: AtomicU64,
    /// Frames of accepted datagrams refused (bad frames, time out of bounds).
    pub frames_refused: AtomicU64,
    /// Unix time of the last authentic datagram, in milliseconds (0: never).
    pub last_seen_ms: AtomicU64,
    /// The gateway's current session.
    pub session: AtomicU64,
    /// Highest sequence acknowledged.
    pub acked: AtomicU64,
}

/// Ingest settings.
#[derive(Debug, Clone, Copy)]
pub struct IngestOptions {
    /// Frames more than this far in the future of the server's clock are dropped, s.
    pub max_future_s: f64,
    /// Frames older than this are dropped, s.
    pub max_age_s: f64,
}

impl Default for IngestOptions {
    fn default() -> Self {
        Self {
            max_future_s: 60.0,
            max_age_s: 3600.0,
        }
    }
}

/// Builds the gateway table from the facility's `[[gateways]]`.
///
/// # Errors
/// A key that is not valid hex of an acceptable length (validated config never has one).
pub fn gateways(
    list: &[belfry_core::config::GatewayConfig],
) -> anyhow::Result<HashMap<GatewayId, GatewayState>> {
    list.iter()
        .map(|g| {
            let key = GatewayKey::from_hex(&g.key_hex)
                .map_err(|e| anyhow::anyhow!("gateway {}: key_hex: {e}", g.id))?;
            Ok((
                g.id.clone(),
                GatewayState {
                    key,
                    window: ReceiveWindow::default(),
                    counters: Arc::new(GatewayCounters::default()),
                },
            ))
        })
        .collect()
}

/// Why a datagram was dropped. [`DropReason::label`] is the `reason` label of
/// `belfry_datagrams_dropped_total` and of the drop log; the labels are part of the
/// operations contract (`docs/operations.md`, `docs/protocol.md`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DropReason {
    /// It does not decode, or its MAC does not match (forged, corrupted, wrong key), or (then
    /// acknowledged) a frame of an authentic datagram is bad: the codec's reason.
    #[error(transparent)]
    Decode(DecodeError),
    /// Its gateway id is not in the facility's `[[gateways]]`.
    #[error("unknown gateway {0}")]
    UnknownGateway(GatewayId),
    /// Authentic, but from a session older than the gateway's current one (a replay, or a
    /// straggler from before a restart). Not acknowledged.
    #[error("stale session")]
    StaleSession,
    /// Authentic, but too far ahead of what is acknowledged to be remembered; the gateway
    /// resends it later. Answered with the ack of what is known, its frames dropped.
    #[error("sequence out of the receive window")]
    OutOfWindow,
    /// Authentic and already received (a resend whose ack was lost, or a network duplicate):
    /// acknowledged again, its frames dropped.
    #[error("duplicate datagram")]
    Duplicate,
}

impl DropReason {
    /// The stable label for metrics and logs.
    #[must_use]
    pub fn label(&self) -> &'static str {
        match self {
            Self::Decode(e) => e.reason(),
            Self::UnknownGateway(_) => "unknown_gateway",
            Self::StaleSession => "stale_session",
            Self::OutOfWindow => "out_of_window",
            Self::Duplicate => "duplicate",
        }
    }
}

/// What to do with an accepted (authentic) datagram.
#[derive(Debug, Default, PartialEq)]
pub struct Handled {
    /// Its frames within the accepted time range, for the pipeline.
    pub frames: Vec<Frame>,
    /// The acks to send back to the sender, in this order: once frames of the session were
    /// refused, the ack extended with the refusal report; then always the ack in its short
    /// form. Empty: nothing to acknowledge. The extended one goes first so that a gateway
    /// which stops as soon as everything is acknowledged has the final count when it stops.
    pub acks: Vec<Vec<u8>>,
    /// Authentic and answered, yet refused as a whole (`duplicate`, `bad_frame`,
    /// `out_of_window`): to be counted as dropped; `frames` is empty then.
    pub refused: Option<DropReason>,
    /// New in its window (its frames accepted, or refused as bad): it must be journaled
    /// before its ack leaves, and re-handled after a crash.
    pub journal: bool,
    /// Frames dropped because their time is too far in the future of `now`.
    pub frames_time_future: u64,
    /// Frames dropped because their time is too far in the past of `now`.
    pub frames_time_past: u64,
    /// Frames of a `bad_frame` datagram (the count it declares), all dropped.
    pub frames_bad: u64,
}

/// The acks for `window`'s state, as [`Handled::acks`] describes them.
fn encode_acks(
    window: &ReceiveWindow,
    gateway: &GatewayId,
    key: &GatewayKey,
    counters: &GatewayCounters,
) -> Vec<Vec<u8>> {
    let Some(ack) = window.ack(gateway.clone()) else {
        return Vec::new();
    };
    counters.acked.store(ack.cumulative, Ordering::Relaxed);
    let mut out = Vec::with_capacity(2);
    if ack.refusals.is_some() {
        out.push(codec::encode_ack(&ack, key));
    }
    let short = codec::Ack {
        refusals: None,
        ..ack
    };
    out.push(codec::encode_ack(&short, key));
    out
}

/// The sans-IO ingest state: every gateway's key and receive window, and the time checks.
#[derive(Debug)]
pub struct Ingest {
    gateways: HashMap<GatewayId, GatewayState>,
    opts: IngestOptions,
}

impl Ingest {
    /// Ingest for the gateways of [`gateways`].
    #[must_use]
    pub fn new(gateways: HashMap<GatewayId, GatewayState>, opts: IngestOptions) -> Self {
        Self { gateways, opts }
    }

    /// Every gateway's receive window, as JSON (ingest's part of a checkpoint).
    #[must_use]
    pub fn windows_json(&self) -> String {
        let windows: std::collections::BTreeMap<&GatewayId, &ReceiveWindow> = self
            .gateways
            .iter()
            .map(|(id, g)| (id, &g.window))
            .collect();
        serde_json::to_string(&windows).unwrap_or_else(|_| "{}".to_owned())
    }

    /// Restores receive windows saved by [`Ingest::windows_json`]; gateways no longer
    /// configured are ignored. Returns how many were restored.
    ///
    /// # Errors
    /// The text is not such JSON.
    pub fn restore_windows(&mut self, json: &str) -> Result<usize, serde_json::Error> {
        let windows: HashMap<GatewayId, ReceiveWindow> = serde_json::from_str(json)?;
        let mut n = 0;
        for (id, w) in windows {
            if let Some(g) = self.gateways.get_mut(&id) {
                g.counters
                    .session
                    .store(w.session().unwrap_or(0), Ordering::Relaxed);
                g.counters.acked.store(w.cumulative(), Ordering::Relaxed);
                g.window = w;
                n += 1;
            }
        }
        Ok(n)
    }

    /// Verifies and decodes one datagram received at `now` (Unix seconds): the frames to
    /// route and the ack to send, or why it is dropped without an ack.
    ///
    /// # Errors
    /// The [`DropReason`] of a datagram that is not acknowledged.
    pub fn handle(&mut self, bytes: &[u8], now: f64) -> Result<Handled, DropReason> {
        let header = codec::peek_gateway(bytes).map_err(DropReason::Decode)?;
        let Some(gw) = self.gateways.get_mut(&header.gateway) else {
            return Err(DropReason::UnknownGateway(header.gateway));
        };
        let (frames, bad_frames) = match codec::decode_data(bytes, &gw.key) {
            Ok(d) => (d.frames, None),
            // The MAC was good (the header is authentic) but a frame is not: acknowledge the
            // datagram so it is not resent, drop its frames.
            Err(e @ DecodeError::BadFrame { .. }) if e.is_authentic() => (Vec::new(), Some(e)),
            Err(e) => return Err(DropReason::Decode(e)),
        };
        let c = &gw.counters;
        let verdict = gw
            .window
            .on_datagram(header.session, header.seq, header.floor);
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        c.last_seen_ms
            .store((now * 1000.0) as u64, Ordering::Relaxed);
        c.session
            .store(gw.window.session().unwrap_or(0), Ordering::Relaxed);
        match verdict {
            Verdict::Accept => {}
            Verdict::Duplicate => {
                c.duplicates.fetch_add(1, Ordering::Relaxed);
                return Ok(Handled {
                    acks: encode_acks(&gw.window, &header.gateway, &gw.key, c),
                    refused: Some(DropReason::Duplicate),
                    ..Handled::default()
                });
            }
            Verdict::StaleSession => {
                c.refused.fetch_add(1, Ordering::Relaxed);
                return Err(DropReason::StaleSession);
            }
            Verdict::OutOfWindow => {
                // Answered with what is known, so a gateway whose acks were lost learns
                // where the server stands instead of waiting for a timeout.
                c.refused.fetch_add(1, Ordering::Relaxed);
                return Ok(Handled {
                    acks: encode_acks(&gw.window, &header.gateway, &gw.key, c),
                    refused: Some(DropReason::OutOfWindow),
                    ..Handled::default()
                });
            }
        }
        // Accepted: new in the window. Its refused frames are counted now, once, and the
        // acks below already report them.
        c.datagrams.fetch_add(1, Ordering::Relaxed);
        if let Some(e) = bad_frames {
            c.refused.fetch_add(1, Ordering::Relaxed);
            let frames_bad = codec::declared_frames(bytes).map_or(0, u64::from);
            gw.window.on_refused(frames_bad, RefusalReason::BadFrame);
            c.frames_refused.fetch_add(frames_bad, Ordering::Relaxed);
            return Ok(Handled {
                acks: encode_acks(&gw.window, &header.gateway, &gw.key, c),
                refused: Some(DropReason::Decode(e)),
                journal: true,
                frames_bad,
                ..Handled::default()
            });
        }
        let mut handled = Handled {
            journal: true,
            ..Handled::default()
        };
        let opts = &self.opts;
        let mut last = None;
        handled.frames = frames
            .into_iter()
            .filter(|f| {
                if f.t > now + opts.max_future_s {
                    handled.frames_time_future += 1;
                    last = Some(RefusalReason::TimeFuture);
                    false
                } else if f.t < now - opts.max_age_s {
                    handled.frames_time_past += 1;
                    last = Some(RefusalReason::TimePast);
                    false
                } else {
                    true
                }
            })
            .collect();
        if let Some(reason) = last {
            let n = handled.frames_time_future + handled.frames_time_past;
            gw.window.on_refused(n, reason);
            c.frames_refused.fetch_add(n, Ordering::Relaxed);
        }
        handled.acks = encode_acks(&gw.window, &header.gateway, &gw.key, c);
        c.frames
            .fetch_add(handled.frames.len() as u64, Ordering::Relaxed);
        Ok(handled)
    }
}

/// Rate limit for drop logs: at most one line per reason per second, which says how many
/// drops of that reason it stands for (`dropped`, since the previous line of the reason), so
/// that a flood of bad datagrams cannot flood the log and no drop goes unmentioned.
#[derive(Default)]
struct LogLimiter {
    /// Per reason: when its last line was logged, and the drops since then not logged.
    last: HashMap<&'static str, (Instant, u64)>,
}

impl LogLimiter {
    /// `Some(n)`: log a line standing for `n` drops (this one included); `None`: counted
    /// towards the next line.
    fn allow(&mut self, reason: &'static str, now: Instant) -> Option<u64> {
        match self.last.get_mut(reason) {
            Some((t, held)) if now.duration_since(*t) < Duration::from_secs(1) => {
                *held += 1;
                None
            }
            Some((t, held)) => {
                let n = *held + 1;
                (*t, *held) = (now, 0);
                Some(n)
            }
            None => {
                self.last.insert(reason, (now, 0));
                Some(1)
            }
        }
    }
}

/// Whether a drop is routine on a working link (debug) rather than a sign of a
/// misconfigured gateway, another program on the port or an attack (warn): a resent
/// datagram (`duplicate`, its ack was lost), one too old for the receive window, or one of
/// a gateway's previous session (it restarted). Each is counted in
/// `belfry_datagrams_dropped_total` either way.
fn routine_drop(reason: &DropReason) -> bool {
    matches!(
        reason,
        DropReason::Duplicate | DropReason::OutOfWindow | DropReason::StaleSession
    )
}

/// What ingest needs beyond the socket: the journal in front of every ack, the store queue
/// (raw frames and checkpoints) and the checkpoint cadence.
#[derive(Debug)]
pub struct Durable {
    /// The journal committer's queue.
    pub journal: mpsc::Sender<Append>,
    /// Acks the committer released (durable), to send.
    pub acks: mpsc::UnboundedReceiver<(Vec<u8>, SocketAddr)>,
    /// The seq the next journal record gets.
    pub next_seq: u64,
    /// The number of the last checkpoint taken (the next is one more).
    pub checkpoint_number: u64,
    /// How often to take a checkpoint.
    pub checkpoint_every: Duration,
    /// The store queue (checkpoint parts) .
    pub store: mpsc::Sender<WriteItem>,
    /// The store queue for raw frames, with `store_frames = true`.
    pub raw_frames: Option<mpsc::Sender<WriteItem>>,
}

/// Re-runs journal records through `ingest` (their recorded receive times, no acks) and
/// routes their frames, as the run that wrote them did. Returns the number of records.
pub async fn recover(
    ingest: &mut Ingest,
    records: Vec<Record>,
    pipeline: &Pipeline,
    raw_frames: Option<&mpsc::Sender<WriteItem>>,
) -> u64 {
    let mut n = 0;
    for r in records {
        n += 1;
        match ingest.handle(&r.payload, r.now_s) {
            Ok(handled) => {
                count_handled(&handled);
                forward(handled.frames, pipeline, raw_frames).await;
            }
            // The key changed or the gateway was removed since: these frames are lost, and
            // the operator is told.
            Err(reason) => {
                tracing::warn!(seq = r.seq, error = %reason, "journal record no longer accepted");
                metrics::counter!(DATAGRAMS_DROPPED_TOTAL, REASON => reason.label()).increment(1);
            }
        }
    }
    metrics::counter!(JOURNAL_REPLAYED_TOTAL).increment(n);
    n
}

/// Stores the raw frames (if kept) and routes them; returns whether a full queue made it
/// wait.
async fn forward(
    frames: Vec<Frame>,
    pipeline: &Pipeline,
    raw_frames: Option<&mpsc::Sender<WriteItem>>,
) -> bool {
    if frames.is_empty() {
        return false;
    }
    metrics::counter!(FRAMES_RECEIVED_TOTAL).increment(frames.len() as u64);
    let mut waited = false;
    // `store_frames = true`: keep the raw frames for re-processing.
    if let Some(tx) = raw_frames {
        for f in &frames {
            if let Err(mpsc::error::TrySendError::Full(item)) =
                tx.try_send(WriteItem::Frame(f.clone()))
            {
                waited = true;
                let _ = tx.send(item).await;
            }
        }
    }
    waited | pipeline.route(frames).await
}

/// Runs the ingest loop until `cancel`, then takes a last checkpoint.
#[tracing::instrument(name = "ingest", skip_all, fields(addr = ?socket.local_addr().ok()))]
pub async fn run(
    socket: UdpSocket,
    mut ingest: Ingest,
    pipeline: Pipeline,
    mut durable: Durable,
    cancel: CancellationToken,
) {
    let mut buf = vec![0u8; 65_536];
    let mut limiter = LogLimiter::default();
    let mut tick = tokio::time::interval(durable.checkpoint_every.max(Duration::from_millis(100)));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    tick.tick().await; // the first tick is immediate: nothing to checkpoint yet
    // Start of the current backpressure spell, if one is on.
    let mut spell: Option<Instant> = None;
    let mut waited_s = 0.0_f64;
    loop {
        let (len, peer) = tokio::select! {
            biased;
            Some((ack, peer)) = durable.acks.recv() => {
                send_ack(&socket, &ack, peer).await;
                continue;
            }
            () = cancel.cancelled() => break,
            _ = tick.tick() => {
                checkpoint(&ingest, &pipeline, &mut durable).await;
                continue;
            }
            r = socket.recv_from(&mut buf) => match r {
                Ok(x) => x,
                Err(e) => {
                    // ICMP port-unreachable from an earlier ack shows up here on some OSes.
                    tracing::debug!(error = %e, "recv_from");
                    continue;
                }
            },
        };
        let received = Instant::now();
        metrics::counter!(DATAGRAMS_RECEIVED_TOTAL).increment(1);
        // One clock read for the decision and the journal record: a restart re-runs the
        // record with this time, so it must be the time the decision was made with, or a
        // frame at the edge of the time range would be judged differently (and a refusal
        // counted differently) the second time.
        let now = now_unix_s();
        match ingest.handle(&buf[..len], now) {
            Ok(handled) => {
                count_handled(&handled);
                let Handled {
                    frames,
                    acks,
                    journal,
                    ..
                } = handled;
                let record = journal.then(|| (now, buf[..len].to_vec()));
                if record.is_some() {
                    durable.next_seq += 1;
                }
                let append = Append {
                    record,
                    acks: acks.into_iter().map(|a| (a, peer)).collect(),
                    received,
                };
                let mut waited = false;
                if let Err(mpsc::error::TrySendError::Full(append)) =
                    durable.journal.try_send(append)
                {
                    waited = true;
                    if durable.journal.send(append).await.is_err() {
                        break; // the committer is gone: nothing can be promised any more
                    }
                }
                waited |= forward(frames, &pipeline, durable.raw_frames.as_ref()).await;
                if waited {
                    // Counted in whole seconds as they accumulate.
                    waited_s += received.elapsed().as_secs_f64();
                    if waited_s >= 1.0 {
                        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
                        let whole = waited_s.floor() as u64;
                        metrics::counter!(BACKPRESSURE_SECONDS_TOTAL).increment(whole);
                        #[allow(clippy::cast_precision_loss)]
                        let whole_s = whole as f64;
                        waited_s -= whole_s;
                    }
                    spell.get_or_insert(received);
                } else if let Some(start) = spell
                    && pipeline.queue_depth() == 0
                {
                    metrics::gauge!(CATCHUP_SECONDS).set(start.elapsed().as_secs_f64());
                    tracing::info!(
                        seconds = start.elapsed().as_secs_f64(),
                        "backpressure spell over: the backlog is empty"
                    );
                    spell = None;
                }
            }
            Err(reason) => {
                let label = reason.label();
                metrics::counter!(DATAGRAMS_DROPPED_TOTAL, REASON => label).increment(1);
                if routine_drop(&reason) {
                    tracing::debug!(%peer, reason = label, error = %reason, "datagram dropped");
                } else if let Some(dropped) = limiter.allow(label, received) {
                    tracing::warn!(%peer, reason = label, dropped, error = %reason, "datagram dropped");
                }
            }
        }
    }
    // Everything received is routed: the last checkpoint covers all of it, so a restart
    // re-processes nothing and continues every track.
    checkpoint(&ingest, &pipeline, &mut durable).await;
    // Acks of the last datagrams, once the committer has them on disk.
    let Durable {
        journal, mut acks, ..
    } = durable;
    drop(journal);
    while let Ok(Some((ack, peer))) =
        tokio::time::timeout(Duration::from_secs(2), acks.recv()).await
    {
        send_ack(&socket, &ack, peer).await;
    }
}

async fn send_ack(socket: &UdpSocket, ack: &[u8], peer: SocketAddr) {
    if let Err(e) = socket.send_to(ack, peer).await {
        tracing::debug!(error = %e, %peer, "ack not sent");
    }
}

/// Takes checkpoint number `durable.checkpoint_number + 1`: ingest's part to the store, a
/// barrier to every worker.
async fn checkpoint(ingest: &Ingest, pipeline: &Pipeline, durable: &mut Durable) {
    durable.checkpoint_number += 1;
    let part = CheckpointPart::Ingest {
        number: durable.checkpoint_number,
        journal_seq: durable.next_seq,
        t: now_unix_s(),
        state: ingest.windows_json(),
    };
    let _ = durable.store.send(WriteItem::Checkpoint(part)).await;
    pipeline.barrier(durable.checkpoint_number).await;
}

/// Counts what an accepted datagram lost: the datagram itself when it was refused after the
/// ack, frames outside the time range. (The frames of a `bad_frame` datagram are counted
/// with the datagram, under `belfry_datagrams_dropped_total{reason="bad_frame"}`.)
fn count_handled(h: &Handled) {
    if let Some(reason) = &h.refused {
        metrics::counter!(DATAGRAMS_DROPPED_TOTAL, REASON => reason.label()).increment(1);
    }
    if h.frames_time_future > 0 {
        metrics::counter!(FRAMES_DROPPED_TOTAL, REASON => "time_future")
            .increment(h.frames_time_future);
    }
    if h.frames_time_past > 0 {
        metrics::counter!(FRAMES_DROPPED_TOTAL, REASON => "time_past")
            .increment(h.frames_time_past);
    }
}

#[cfg(test)]
mod tests {
    use std::num::NonZeroU64;

    use belfry_proto::codec::{DatagramBuilder, FrameFault, MAC_LEN};

    use super::*;

    const KEY_HEX: &str = "00112233445566778899aabbccddeeff";
    const NOW: f64 = 1_700_000_000.0;

    /// One line per reason per second, each saying how many drops it stands for; reasons
    /// are limited apart. The instants are given, not read from the clock.
    #[test]
    fn drop_logs_are_limited_and_count_what_they_held_back() {
        let mut l = LogLimiter::default();
        let t0 = Instant::now();
        let at = |ms| t0 + Duration::from_millis(ms);
        assert_eq!(l.allow("bad_mac", at(0)), Some(1));
        assert_eq!(l.allow("bad_mac", at(10)), None);
        assert_eq!(l.allow("truncated", at(20)), Some(1), "another reason");
        assert_eq!(l.allow("bad_mac", at(999)), None);
        // The line after a second stands for itself and the two held back.
        assert_eq!(l.allow("bad_mac", at(1_000)), Some(3));
        assert_eq!(l.allow("bad_mac", at(2_500)), Some(1));
        // Routine drops of a working link are not warnings.
        assert!(routine_drop(&DropReason::Duplicate));
        assert!(routine_drop(&DropReason::StaleSession));
        assert!(!routine_drop(&DropReason::UnknownGateway(
            "G9".parse().unwrap()
        )));
    }

    fn key() -> GatewayKey {
        GatewayKey::from_hex(KEY_HEX).unwrap()
    }

    fn gw(id: &str) -> GatewayId {
        GatewayId::new(id).unwrap()
    }

    /// Ingest knowing gateway G1 (key [`KEY_HEX`]), with the default time range.
    fn ingest() -> Ingest {
        let list = [belfry_core::config::GatewayConfig {
            id: gw("G1"),
            key_hex: KEY_HEX.to_owned(),
        }];
        Ingest::new(gateways(&list).unwrap(), IngestOptions::default())
    }

    fn counters(ingest: &Ingest) -> &GatewayCounters {
        &ingest.gateways[&gw("G1")].counters
    }

    fn range(t: f64) -> Frame {
        Frame::from_json(&format!(
            r#"{{"type":"range","t":{t},"tag":"R1","anchor":"A1","distance_m":3.21}}"#
        ))
        .unwrap()
    }

    fn seq(n: u64) -> NonZeroU64 {
        NonZeroU64::new(n).unwrap()
    }

    /// A data datagram of `gateway` sealed with `key`.
    fn datagram(
        gateway: &str,
        session: u64,
        n: u64,
        floor: u64,
        frames: &[Frame],
        key: &GatewayKey,
    ) -> Vec<u8> {
        let mut b = DatagramBuilder::new(gw(gateway), session);
        for f in frames {
            b.try_push(f).unwrap();
        }
        b.finish(seq(n), seq(floor), key)
    }

    /// The ack of `h` in its short form (the last), checked to be that form.
    fn ack_of(h: &Handled) -> codec::Ack {
        let ack = codec::decode_ack(h.acks.last().expect("an ack"), &key()).unwrap();
        assert_eq!(ack.refusals, None, "the short form last");
        ack
    }

    /// The refusal report of `h`'s extended ack (the first of two), after checking that it
    /// is the short ack plus the report; `None` when only the short form goes out.
    fn refusals_of(h: &Handled) -> Option<codec::Refusals> {
        let short = ack_of(h);
        match h.acks.as_slice() {
            [_] => None,
            [extended, _] => {
                let ack = codec::decode_ack(extended, &key()).unwrap();
                let report = ack.refusals.expect("the extended form first");
                assert_eq!(
                    codec::Ack {
                        refusals: None,
                        ..ack
                    },
                    short
                );
                Some(report)
            }
            more => panic!("{} acks", more.len()),
        }
    }

    #[test]
    fn an_authentic_datagram_gives_its_frames_and_an_ack() {
        let mut ingest = ingest();
        let frames = [range(NOW - 1.0), range(NOW)];
        let h = ingest
            .handle(&datagram("G1", 7, 1, 1, &frames, &key()), NOW)
            .unwrap();
        assert_eq!(h.refused, None);
        assert_eq!(h.frames.len(), 2);
        assert!(h.frames.iter().all(|f| f.gateway == Some(gw("G1"))));
        assert_eq!((h.frames_time_future, h.frames_time_past), (0, 0));
        let ack = ack_of(&h);
        assert_eq!((ack.gateway, ack.session, ack.cumulative), (gw("G1"), 7, 1));
        let c = counters(&ingest);
        assert_eq!(c.datagrams.load(Ordering::Relaxed), 1);
        assert_eq!(c.frames.load(Ordering::Relaxed), 2);
        assert_eq!(c.acked.load(Ordering::Relaxed), 1);
        assert_eq!(c.session.load(Ordering::Relaxed), 7);
        // The time is the one passed in, not a clock's.
        assert_eq!(
            c.last_seen_ms.load(Ordering::Relaxed),
            1_700_000_000_000,
            "ms of NOW"
        );
    }

    #[test]
    fn a_forged_mac_is_dropped_unacknowledged_and_leaves_no_trace() {
        let mut ingest = ingest();
        let other = GatewayKey::from_hex("ffeeddccbbaa99887766554433221100").unwrap();
        let bytes = datagram("G1", 7, 1, 1, &[range(NOW)], &other);
        let e = ingest.handle(&bytes, NOW).unwrap_err();
        assert_eq!(e, DropReason::Decode(DecodeError::BadMac));
        assert_eq!(e.label(), "bad_mac");
        let c = counters(&ingest);
        assert_eq!(c.datagrams.load(Ordering::Relaxed), 0);
        assert_eq!(c.last_seen_ms.load(Ordering::Relaxed), 0);
        // The window did not move: the genuine datagram with the same seq is accepted.
        let genuine = datagram("G1", 7, 1, 1, &[range(NOW)], &key());
        assert_eq!(ingest.handle(&genuine, NOW).unwrap().frames.len(), 1);
    }

    #[test]
    fn an_unknown_gateway_is_dropped_and_named() {
        let mut ingest = ingest();
        let e = ingest
            .handle(&datagram("G9", 7, 1, 1, &[range(NOW)], &key()), NOW)
            .unwrap_err();
        assert_eq!(e, DropReason::UnknownGateway(gw("G9")));
        assert_eq!(e.label(), "unknown_gateway");
        assert!(e.to_string().contains("G9"), "{e}");
    }

    #[test]
    fn malformed_datagrams_are_dropped_with_the_codecs_reason() {
        let mut ingest = ingest();
        let good = datagram("G1", 7, 1, 1, &[range(NOW)], &key());
        let mut bad_version = good.clone();
        bad_version[0] = 0x7f;
        let mut trailing = good.clone();
        trailing.push(0);
        let cases: [(&[u8], &str); 5] = [
            (&[], "truncated"),
            (&good[..good.len() - 1], "truncated"),
            (&bad_version, "bad_version"),
            (&trailing, "trailing_bytes"),
            (&[0u8; 1_401], "too_large"),
        ];
        for (bytes, label) in cases {
            let e = ingest.handle(bytes, NOW).unwrap_err();
            assert!(matches!(e, DropReason::Decode(_)), "{e:?}");
            assert_eq!(e.label(), label, "{e:?}");
        }
        assert_eq!(counters(&ingest).datagrams.load(Ordering::Relaxed), 0);
    }

    #[test]
    fn a_duplicate_is_acknowledged_again_and_its_frames_dropped() {
        let mut ingest = ingest();
        let bytes = datagram("G1", 7, 1, 1, &[range(NOW)], &key());
        assert_eq!(ingest.handle(&bytes, NOW).unwrap().frames.len(), 1);
        let h = ingest.handle(&bytes, NOW + 0.5).unwrap();
        assert_eq!(h.refused, Some(DropReason::Duplicate));
        assert_eq!(h.refused.as_ref().map(DropReason::label), Some("duplicate"));
        assert!(h.frames.is_empty());
        assert_eq!(ack_of(&h).cumulative, 1);
        let c = counters(&ingest);
        assert_eq!(c.duplicates.load(Ordering::Relaxed), 1);
        assert_eq!(c.datagrams.load(Ordering::Relaxed), 1);
        assert_eq!(c.frames.load(Ordering::Relaxed), 1);
    }

    #[test]
    fn a_stale_session_is_refused_without_an_ack() {
        let mut ingest = ingest();
        ingest
            .handle(&datagram("G1", 8, 1, 1, &[range(NOW)], &key()), NOW)
            .unwrap();
        // A straggler of the run before the gateway restarted.
        let e = ingest
            .handle(&datagram("G1", 7, 5, 1, &[range(NOW)], &key()), NOW)
            .unwrap_err();
        assert_eq!(e, DropReason::StaleSession);
        assert_eq!(e.label(), "stale_session");
        let c = counters(&ingest);
        assert_eq!(c.refused.load(Ordering::Relaxed), 1);
        assert_eq!(c.session.load(Ordering::Relaxed), 8);
    }

    #[test]
    fn a_sequence_beyond_the_window_is_answered_with_what_is_known() {
        let mut ingest = ingest();
        for n in 1..=3 {
            ingest
                .handle(&datagram("G1", 7, n, 1, &[range(NOW)], &key()), NOW)
                .unwrap();
        }
        let h = ingest
            .handle(&datagram("G1", 7, 100, 1, &[range(NOW)], &key()), NOW)
            .unwrap();
        assert_eq!(h.refused, Some(DropReason::OutOfWindow));
        assert_eq!(
            h.refused.as_ref().map(DropReason::label),
            Some("out_of_window")
        );
        assert!(h.frames.is_empty());
        assert!(!h.journal, "nothing new to journal");
        let ack = ack_of(&h);
        assert_eq!((ack.cumulative, ack.selective), (3, 0), "what is known");
        assert_eq!(counters(&ingest).refused.load(Ordering::Relaxed), 1);
    }

    /// The windows survive a restart: restored from a checkpoint, a replay of an already
    /// seen datagram is a duplicate and one of an older session is stale, as before.
    #[test]
    fn restored_windows_refuse_replays_across_a_restart() {
        let mut before = ingest();
        let first = datagram("G1", 8, 1, 1, &[range(NOW)], &key());
        let older = datagram("G1", 7, 9, 1, &[range(NOW)], &key());
        assert!(before.handle(&first, NOW).unwrap().journal);
        let saved = before.windows_json();

        let mut fresh = ingest();
        assert_eq!(
            fresh.handle(&first, NOW).unwrap().frames.len(),
            1,
            "without it: accepted again"
        );

        let mut after = ingest();
        assert_eq!(after.restore_windows(&saved).unwrap(), 1);
        assert_eq!(counters(&after).session.load(Ordering::Relaxed), 8);
        let h = after.handle(&first, NOW).unwrap();
        assert_eq!(h.refused, Some(DropReason::Duplicate));
        assert!(h.frames.is_empty() && !h.journal);
        assert_eq!(
            after.handle(&older, NOW).unwrap_err(),
            DropReason::StaleSession
        );
        // The next datagram of the session goes on as if nothing happened.
        let next = datagram("G1", 8, 2, 1, &[range(NOW)], &key());
        assert_eq!(after.handle(&next, NOW).unwrap().frames.len(), 1);
        assert!(after.restore_windows("not json").is_err());
    }

    #[test]
    fn an_authentic_datagram_with_a_bad_frame_is_acknowledged_and_dropped() {
        let mut ingest = ingest();
        // One byte after the last frame, inside the declared length and under a valid MAC.
        let good = datagram("G1", 7, 1, 1, &[range(NOW)], &key());
        let mut bytes = good[..good.len() - MAC_LEN].to_vec();
        bytes.push(0);
        let total = u16::try_from(bytes.len() + MAC_LEN).unwrap();
        bytes[2..4].copy_from_slice(&total.to_le_bytes());
        let mac = key().mac(&bytes);
        bytes.extend_from_slice(&mac);

        let h = ingest.handle(&bytes, NOW).unwrap();
        assert_eq!(
            h.refused,
            Some(DropReason::Decode(DecodeError::BadFrame {
                index: 1,
                reason: FrameFault::TrailingBytes(1),
            }))
        );
        assert_eq!(h.refused.as_ref().map(DropReason::label), Some("bad_frame"));
        assert!(h.frames.is_empty());
        assert_eq!(ack_of(&h).cumulative, 1, "acknowledged so it is not resent");
        // ... and its frame (the count it declares) reported refused.
        assert_eq!(h.frames_bad, 1);
        assert_eq!(
            refusals_of(&h),
            Some(codec::Refusals {
                frames: 1,
                last: Some(RefusalReason::BadFrame),
            })
        );
        let c = counters(&ingest);
        assert_eq!(c.datagrams.load(Ordering::Relaxed), 1);
        assert_eq!(c.refused.load(Ordering::Relaxed), 1);
        assert_eq!(c.frames.load(Ordering::Relaxed), 0);
    }

    #[test]
    fn frames_far_from_now_are_dropped_and_counted() {
        let mut ingest = ingest();
        let frames = [
            range(NOW + 61.0),
            range(NOW + 59.0),
            range(NOW - 3_599.0),
            range(NOW - 3_601.0),
            range(NOW - 7_200.0),
        ];
        let h = ingest
            .handle(&datagram("G1", 7, 1, 1, &frames, &key()), NOW)
            .unwrap();
        let kept: Vec<f64> = h.frames.iter().map(|f| f.t).collect();
        assert_eq!(kept, [NOW + 59.0, NOW - 3_599.0]);
        assert_eq!((h.frames_time_future, h.frames_time_past), (1, 2));
        assert_eq!(
            refusals_of(&h),
            Some(codec::Refusals {
                frames: 3,
                last: Some(RefusalReason::TimePast),
            })
        );
        assert_eq!(counters(&ingest).frames.load(Ordering::Relaxed), 2);
    }

    /// Frames beyond the future limit are acknowledged with their count: the short ack, then
    /// the extended one with the session's total so far. A resend of a datagram is not
    /// counted again; a new session starts from nothing; the count survives a restore from
    /// `windows_json` (a checkpoint).
    #[test]
    fn refused_frames_are_reported_in_the_ack_and_survive_a_checkpoint() {
        let mut ingest = ingest();
        let report = |frames, last| {
            Some(codec::Refusals {
                frames,
                last: Some(last),
            })
        };
        let ok = datagram("G1", 7, 1, 1, &[range(NOW), range(NOW + 30.0)], &key());
        let h = ingest.handle(&ok, NOW).unwrap();
        assert_eq!(
            (h.frames.len(), h.acks.len()),
            (2, 1),
            "nothing refused yet"
        );
        assert_eq!(refusals_of(&h), None);

        let future = [range(NOW + 61.0), range(NOW), range(NOW + 7_200.0)];
        let d2 = datagram("G1", 7, 2, 1, &future, &key());
        let h = ingest.handle(&d2, NOW).unwrap();
        assert_eq!(h.frames.len(), 1);
        assert_eq!(h.frames_time_future, 2);
        assert!(h.journal);
        assert_eq!(ack_of(&h).cumulative, 2);
        assert_eq!(refusals_of(&h), report(2, RefusalReason::TimeFuture));

        // The gateway resends it (its acks were lost): acknowledged again, not recounted.
        let h = ingest.handle(&d2, NOW + 1.0).unwrap();
        assert_eq!(h.refused, Some(DropReason::Duplicate));
        assert_eq!(refusals_of(&h), report(2, RefusalReason::TimeFuture));
        // A datagram that refuses nothing still reports the session's total.
        let h = ingest
            .handle(&datagram("G1", 7, 3, 1, &[range(NOW)], &key()), NOW)
            .unwrap();
        assert_eq!(refusals_of(&h), report(2, RefusalReason::TimeFuture));

        let saved = ingest.windows_json();
        let mut after = self::ingest();
        assert_eq!(after.restore_windows(&saved).unwrap(), 1);
        let h = after.handle(&d2, NOW + 2.0).unwrap();
        assert_eq!(h.refused, Some(DropReason::Duplicate));
        assert_eq!(
            refusals_of(&h),
            report(2, RefusalReason::TimeFuture),
            "restored with the window"
        );
        let old = datagram("G1", 7, 4, 1, &[range(NOW - 7_200.0)], &key());
        let h = after.handle(&old, NOW).unwrap();
        assert_eq!(refusals_of(&h), report(3, RefusalReason::TimePast));

        // The gateway restarted: a new session owes nothing of the old one.
        let h = after
            .handle(&datagram("G1", 8, 1, 1, &[range(NOW)], &key()), NOW)
            .unwrap();
        assert_eq!((h.acks.len(), refusals_of(&h)), (1, None));
    }

    /// A crash after a checkpoint: recovery restores the checkpoint's windows and re-handles
    /// the journal records after it with their recorded receive times (what `recover` does),
    /// and ends with the same windows and the same count as the run that crashed: each
    /// refusal counted once, not once per life.
    #[test]
    fn journal_replay_after_a_checkpoint_recounts_refusals_exactly_once() {
        let mut live = ingest();
        let d1 = datagram(
            "G1",
            7,
            1,
            1,
            &[range(NOW + 100.0), range(NOW + 100.5), range(NOW + 101.0)],
            &key(),
        );
        let d2 = datagram(
            "G1",
            7,
            2,
            1,
            &[range(NOW + 1.0), range(NOW + 70.0)],
            &key(),
        );
        let d3 = datagram(
            "G1",
            7,
            3,
            1,
            &[range(NOW - 4_000.0), range(NOW - 3_999.0)],
            &key(),
        );
        assert!(live.handle(&d1, NOW).unwrap().journal);
        let checkpoint = live.windows_json();
        // Journaled after the checkpoint, with the receive time each was judged at. At its
        // time d2's second frame is 69.5 s ahead: refused; judged 10 s later it would not be.
        let journal = [(NOW + 0.5, d2), (NOW + 2.0, d3)];
        let mut last = None;
        for (now, bytes) in &journal {
            let h = live.handle(bytes, *now).unwrap();
            assert!(h.journal);
            last = refusals_of(&h);
        }
        let want = Some(codec::Refusals {
            frames: 3 + 1 + 2,
            last: Some(RefusalReason::TimePast),
        });
        assert_eq!(last, want);

        let mut recovered = ingest();
        recovered.restore_windows(&checkpoint).unwrap();
        for (now, bytes) in &journal {
            assert!(recovered.handle(bytes, *now).unwrap().journal, "re-handled");
        }
        assert_eq!(recovered.windows_json(), live.windows_json());
        // The gateway resends d3, whose ack the crash lost: the total, unchanged.
        let h = recovered.handle(&journal[1].1, NOW + 3.0).unwrap();
        assert_eq!(h.refused, Some(DropReason::Duplicate));
        assert_eq!(refusals_of(&h), want);
    }

    /// The labels are the operations contract: each one is in the table of
    /// `docs/operations.md`.
    #[test]
    fn every_drop_label_is_documented() {
        let doc = include_str!("../../docs/operations.md");
        let row = doc
            .lines()
            .find(|l| l.starts_with("| `belfry_datagrams_dropped_total"))
            .expect("the datagrams_dropped row");
        let id_error = GatewayId::new("").unwrap_err();
        let decode = [
            DecodeError::TooLarge { len: 1_401 },
            DecodeError::Truncated { len: 1, need: 2 },
            DecodeError::TrailingBytes { extra: 1 },
            DecodeError::BadVersion(2),
            DecodeError::BadKind(3),
            DecodeError::BadLength(4),
            DecodeError::BadId(id_error),
            DecodeError::BadSequence("seq 0"),
            DecodeError::BadMac,
            DecodeError::BadFrame {
                index: 0,
                reason: FrameFault::Truncated,
            },
        ];
        let reasons = decode.into_iter().map(DropReason::Decode).chain([
            DropReason::UnknownGateway(gw("G1")),
            DropReason::StaleSession,
            DropReason::OutOfWindow,
            DropReason::Duplicate,
        ]);
        for r in reasons {
            let label = format!("`{}`", r.label());
            assert!(row.contains(&label), "{label} is missing from {row}");
        }
    }
}
