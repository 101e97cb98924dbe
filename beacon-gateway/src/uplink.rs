//! The uplink task: the thin async shell that drives [`belfry_uplink::Uplink`] over one UDP
//! socket.
//!
//! The state machine (batching, the in-flight window, acks, resends with Karn's rule,
//! probing, the bounded buffer) is the sans-IO crate `belfry-uplink`, shared with the load
//! generator; this module only owns the socket, the clock, the frame channel and the drain
//! at the end, and reports the counters into [`Stats`] (which depends on the counters' type,
//! never on this module). The state machine's types are re-exported so that callers need
//! only this path.
//!
//! Two ways to run it: [`run`] feeds the uplink straight from the source (memory only: the
//! uplink's bounded buffer is all there is; `replay`, `simulate`, `belfryd demo`), and
//! [`run_spooled`] puts the on-disk [`Spool`] between them: frames from the source are
//! group-committed to the spool on a blocking thread, and the uplink is fed from the spool
//! as it has room (see [`crate::spool`] for the design).
//!
//! Both report what the server refused: an ack may say how many frames of the session the
//! server acknowledged but refused (a time too far from its clock, a bad frame;
//! `docs/protocol.md`, "Ack datagram"). Acknowledged, they are never resent, so they are
//! lost; the uplink keeps the count ([`UplinkCounters::frames_refused`]) and this shell logs a
//! warning the first time and, at most every [`REFUSAL_WARN_INTERVAL`], when it grows
//! ([`RefusalWarning`]). `replay` and `simulate` turn a count above 0 into a failure
//! (`main.rs`).

use std::collections::VecDeque;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use belfry_proto::codec::{GatewayKey, RefusalReason};
use belfry_proto::{Frame, GatewayId};
pub use belfry_uplink::{
    DEFAULT_BUFFER_BYTES, DEFAULT_MAX_DELAY, Uplink, UplinkConfig, UplinkCounters, session_now,
};
use serde::Serialize;
use tokio::net::UdpSocket;
use tokio::sync::mpsc;

use crate::spool::{Job, JobDone, Spool};
use crate::stats::Stats;

/// With the spool, how many frames the uplink holds beyond those in flight (its open and
/// queued datagrams): about 140 full datagrams, so the in-flight window (65) refills at once
/// after an ack, while the rest of a backlog stays on disk.
pub const FEED_AHEAD_FRAMES: u64 = 8_192;
/// A feed-only job is started when the uplink has room for this many frames (or for the
/// whole backlog): fewer, larger reads.
const FEED_CHUNK_FRAMES: u64 = 1_024;
/// Frames read from the source and not yet handed to the spool, at most; beyond it the
/// source's channel fills and the source waits (a disk slower than the source).
const PENDING_MAX: usize = 65_536;
/// With the spool, the uplink's own bound is raised to at least this: what the feed puts in
/// memory ([`FEED_AHEAD_FRAMES`] unsent frames of at most 171 bytes, plus the 65 datagrams in
/// flight) stays under it, so the uplink never abandons a frame the spool still holds. The
/// configured bound (`--buffer-mb`) still caps memory if a disk error makes the spool hand
/// frames over unspooled.
const SPOOLED_MIN_BUFFER_BYTES: usize = 2 << 20;

/// While the server keeps refusing frames, at most one warning per this interval.
pub const REFUSAL_WARN_INTERVAL: Duration = Duration::from_secs(10);

/// What a refusal reason means, for whoever runs the gateway: completes "N frames refused by
/// the server: ...". The limits are the server's (60 s ahead, an hour behind its clock).
#[must_use]
pub fn refusal_cause(reason: Option<RefusalReason>) -> String {
    match reason {
        Some(RefusalReason::TimeFuture) => {
            "timestamps more than 60 s ahead of its clock".to_owned()
        }
        Some(RefusalReason::TimePast) => "timestamps more than an hour behind its clock".to_owned(),
        Some(RefusalReason::BadFrame) => {
            "frames it could not decode (each such datagram is dropped whole)".to_owned()
        }
        Some(RefusalReason::Other(code)) => {
            format!("reason code 0x{code:02x} (a server newer than this gateway)")
        }
        None => "no reason given".to_owned(),
    }
}

/// The rate limit of the refusal warning: the first refusal the server reports is logged at
/// once; while the count keeps growing, one line per [`REFUSAL_WARN_INTERVAL`]; at the end,
/// one more line if it grew since the last. Time is an argument, as in the uplink.
#[derive(Debug, Default)]
pub struct RefusalWarning {
    /// The count the last line showed.
    logged: u64,
    /// When that line was logged.
    at: Option<Instant>,
}

impl RefusalWarning {
    /// Whether to log a line now about `counters` (and, if so, records it as logged): the
    /// count grew since the last line, and this is the first line, the interval has passed
    /// since the last one, or `end`.
    pub fn due(&mut self, counters: &UplinkCounters, now: Instant, end: bool) -> bool {
        if counters.frames_refused <= self.logged {
            return false;
        }
        if !end
            && let Some(at) = self.at
            && now.duration_since(at) < REFUSAL_WARN_INTERVAL
        {
            return false;
        }
        self.logged = counters.frames_refused;
        self.at = Some(now);
        true
    }

    /// Logs the warning if it is [`due`](Self::due).
    pub fn check(&mut self, counters: &UplinkCounters, now: Instant, end: bool) {
        if self.due(counters, now, end) {
            let reason = counters.refused_reason;
            tracing::warn!(
                refused = counters.frames_refused,
                reason = reason.map_or("none", RefusalReason::label),
                "{} frames refused by the server so far: {}; acknowledged, so not resent",
                counters.frames_refused,
                refusal_cause(reason),
            );
        }
    }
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
    let socket = connect(settings.server).await?;
    let mut up = Uplink::new(
        settings.gateway.clone(),
        session_now(),
        settings.key.clone(),
        settings.config,
    );
    tracing::info!(gateway = %settings.gateway, server = %settings.server, session = up.session(), "uplink started");
    let mut warning = RefusalWarning::default();
    let mut buf = vec![0_u8; 2048];
    let mut open = true;
    let mut drain_deadline: Option<tokio::time::Instant> = None;
    let drained = loop {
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
            break true;
        }
        let deadline = up.next_deadline().map(tokio::time::Instant::from_std);
        tokio::select! {
            biased;
            () = cancel.cancelled() => break up.is_idle(),
            r = socket.recv(&mut buf) => {
                match r {
                    Ok(n) => {
                        let now = Instant::now();
                        up.on_datagram(&buf[..n], now);
                        warning.check(&up.counters(), now, false);
                    }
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
                break false;
            }
        }
    };
    let counters = up.counters();
    warning.check(&counters, Instant::now(), true);
    stats.set_uplink(counters);
    Ok(UplinkOutcome { counters, drained })
}

/// A UDP socket connected to the server: only the server's datagrams arrive, and `send`
/// needs no address.
async fn connect(server: SocketAddr) -> std::io::Result<UdpSocket> {
    let bind: SocketAddr = if server.is_ipv4() {
        (std::net::Ipv4Addr::UNSPECIFIED, 0).into()
    } else {
        (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
    };
    let socket = UdpSocket::bind(bind).await?;
    socket.connect(server).await?;
    Ok(socket)
}

/// Runs a spool job on a blocking thread (writes and `fdatasync` block).
fn spawn_job(mut spool: Spool, job: Job) -> tokio::task::JoinHandle<(Spool, JobDone)> {
    tokio::task::spawn_blocking(move || {
        let done = spool.run_job(job);
        (spool, done)
    })
}

async fn join_job(
    job: &mut Option<tokio::task::JoinHandle<(Spool, JobDone)>>,
) -> Result<(Spool, JobDone), tokio::task::JoinError> {
    match job {
        Some(h) => h.await,
        None => std::future::pending().await,
    }
}

fn job_panicked(e: &tokio::task::JoinError) -> std::io::Error {
    std::io::Error::other(format!("spool job failed: {e}"))
}

/// [`run`] with the on-disk spool between the source and the uplink: frames are appended to
/// `spool` and group-committed every `commit_interval` (one write and one `fdatasync` per
/// batch, on a blocking thread); the uplink is fed from the spool, committed frames only, as
/// it has room ([`FEED_AHEAD_FRAMES`]); what the server acknowledges is released. Frames the
/// spool held from an earlier run go first. Ends like [`run`]: when `frames` closes and the
/// spool and the uplink are empty (or `drain_timeout` passes), or at `cancel`; either way
/// what the source delivered is committed and the mark synced before it returns, so what is
/// left is sent by the next run.
///
/// # Errors
/// The socket cannot be bound, or a spool job panicked.
pub async fn run_spooled(
    settings: UplinkSettings,
    spool: Spool,
    commit_interval: Duration,
    mut frames: mpsc::Receiver<Frame>,
    stats: Arc<Stats>,
    cancel: tokio_util::sync::CancellationToken,
) -> std::io::Result<UplinkOutcome> {
    let socket = connect(settings.server).await?;
    let mut config = settings.config;
    config.buffer_bytes = config.buffer_bytes.max(SPOOLED_MIN_BUFFER_BYTES);
    let mut up = Uplink::new(
        settings.gateway.clone(),
        session_now(),
        settings.key.clone(),
        config,
    );
    let start = spool.counters();
    tracing::info!(
        gateway = %settings.gateway,
        server = %settings.server,
        session = up.session(),
        spool = %spool.dir().display(),
        recovered = start.frames_recovered,
        "uplink started (spooled)"
    );
    stats.set_spool(start);
    let mut warning = RefusalWarning::default();
    let mut release_to = spool.mark();
    let mut sent_release = release_to;
    let mut backlog = start.frames_backlog;
    let mut spool = Some(spool);
    let mut job: Option<tokio::task::JoinHandle<(Spool, JobDone)>> = None;
    // Frames from the source not yet handed to the spool.
    let mut pending: Vec<Frame> = Vec::new();
    // The spool index of every frame pushed into the uplink and not yet settled, from push
    // index `fed_base` on (`None`: handed over unspooled after a disk error).
    let mut fed: VecDeque<Option<u64>> = VecDeque::new();
    let mut fed_base = 0_u64;
    // Commits are spaced by `commit_interval` (group commit); so are jobs that only release.
    let mut last_commit: Option<tokio::time::Instant> = None;
    let mut last_job: Option<tokio::time::Instant> = None;
    let mut buf = vec![0_u8; 2048];
    let mut open = true;
    let mut drain_deadline: Option<tokio::time::Instant> = None;
    // How it ends: `Some(drained)`.
    let mut ending: Option<bool> = None;
    while ending.is_none() {
        let now = Instant::now();
        while let Some(bytes) = up.poll_transmit(now) {
            // A send error is a loss on the wire: the retransmission timer recovers.
            if let Err(e) = socket.send(&bytes).await {
                tracing::trace!(error = %e, "uplink send failed");
            }
        }
        // What the uplink settled, as spool indices.
        let settled = up.released_prefix();
        while fed_base < settled {
            if let Some(Some(i)) = fed.pop_front() {
                release_to = release_to.max(i + 1);
            }
            fed_base += 1;
        }
        stats.set_uplink(up.counters());

        let mut commit_at = None;
        if job.is_none()
            && let Some(s) = spool.take()
        {
            let tnow = tokio::time::Instant::now();
            let commit_due = last_commit.is_none_or(|t| tnow >= t + commit_interval);
            let release_due = last_job.is_none_or(|t| tnow >= t + commit_interval);
            let room = FEED_AHEAD_FRAMES.saturating_sub(up.unsent_frames());
            let feed = backlog > 0 && room >= FEED_CHUNK_FRAMES.min(backlog);
            let commit =
                !pending.is_empty() && (commit_due || !open || pending.len() >= PENDING_MAX);
            let release = release_to > sent_release && (release_due || !open);
            if commit || feed || release {
                last_job = Some(tnow);
                let append = if commit {
                    last_commit = Some(tnow);
                    std::mem::take(&mut pending)
                } else {
                    Vec::new()
                };
                sent_release = release_to;
                job = Some(spawn_job(
                    s,
                    Job {
                        append,
                        release_to,
                        feed_max: room as usize,
                        sync_mark: false,
                        now: Some(now),
                    },
                ));
            } else {
                spool = Some(s);
                let wake_commit = (!pending.is_empty())
                    .then_some(last_commit)
                    .flatten()
                    .map(|t| t + commit_interval);
                let wake_release = (release_to > sent_release)
                    .then_some(last_job)
                    .flatten()
                    .map(|t| t + commit_interval);
                commit_at = match (wake_commit, wake_release) {
                    (Some(a), Some(b)) => Some(a.min(b)),
                    (a, b) => a.or(b),
                };
            }
        }
        if !open && pending.is_empty() && job.is_none() && backlog == 0 && up.is_idle() {
            ending = Some(true);
            break;
        }
        let deadline = match (
            up.next_deadline().map(tokio::time::Instant::from_std),
            commit_at,
        ) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
        tokio::select! {
            biased;
            () = cancel.cancelled() => ending = Some(false),
            r = socket.recv(&mut buf) => {
                match r {
                    Ok(n) => {
                        let now = Instant::now();
                        up.on_datagram(&buf[..n], now);
                        warning.check(&up.counters(), now, false);
                    }
                    // ECONNREFUSED from an earlier send: the server is not there yet.
                    Err(e) => tracing::trace!(error = %e, "uplink recv failed"),
                }
            }
            r = join_job(&mut job) => {
                job = None;
                let (s, done) = r.map_err(|e| job_panicked(&e))?;
                spool = Some(s);
                backlog = done.counters.frames_backlog;
                stats.set_spool(done.counters);
                let now = Instant::now();
                for (index, f) in done.feed {
                    push_counted(&mut up, &f, now);
                    fed.push_back(index);
                }
            }
            f = frames.recv(), if open && pending.len() < PENDING_MAX => {
                match f {
                    Some(f) => {
                        pending.push(f);
                        while pending.len() < PENDING_MAX {
                            match frames.try_recv() {
                                Ok(f) => pending.push(f),
                                Err(_) => break,
                            }
                        }
                    }
                    None => {
                        open = false;
                        drain_deadline = Some(tokio::time::Instant::now() + settings.drain_timeout);
                    }
                }
            }
            () = sleep_until_opt(deadline) => {}
            () = sleep_until_opt(drain_deadline) => {
                tracing::warn!(
                    held = up.counters().frames_buffered,
                    backlog,
                    "uplink drain timed out: what is left stays in the spool for the next run"
                );
                ending = Some(false);
            }
        }
    }
    // A clean end: the job in progress, then what the source delivered is committed, the
    // settled frames released and the mark synced, so the next run resends only the rest.
    if let Some(h) = job.take() {
        let (s, _) = h.await.map_err(|e| job_panicked(&e))?;
        spool = Some(s);
    }
    let settled = up.released_prefix();
    while fed_base < settled {
        if let Some(Some(i)) = fed.pop_front() {
            release_to = release_to.max(i + 1);
        }
        fed_base += 1;
    }
    if let Some(s) = spool {
        let (_, done) = spawn_job(
            s,
            Job {
                append: pending,
                release_to,
                feed_max: 0,
                sync_mark: true,
                now: Some(Instant::now()),
            },
        )
        .await
        .map_err(|e| job_panicked(&e))?;
        stats.set_spool(done.counters);
    }
    warning.check(&up.counters(), Instant::now(), true);
    stats.set_uplink(up.counters());
    Ok(UplinkOutcome {
        counters: up.counters(),
        drained: ending == Some(true),
    })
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
    use crate::spool::SpoolConfig;
    use belfry_proto::Body;
    use belfry_proto::codec::{decode_data, encode_ack};
    use belfry_uplink::{ReceiveWindow, Verdict};
    use tokio_util::sync::CancellationToken;

    const KEY: &str = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff";

    fn frame(i: u64) -> Frame {
        Frame {
            t: 1_767_225_600.0 + i as f64 * 0.001,
            tag: "T1".parse().unwrap(),
            gateway: None,
            body: Body::Range {
                anchor: "A1".parse().unwrap(),
                distance_m: (i % 1000) as f64 * 0.01,
            },
        }
    }

    /// A server that is down (its socket unread) until `up_at`, then acknowledges like
    /// `belfryd` (a `ReceiveWindow`) until `stop`; returns the `t` of every frame accepted,
    /// in arrival order.
    async fn server(
        sock: UdpSocket,
        up_at: tokio::time::Instant,
        stop: CancellationToken,
    ) -> Vec<f64> {
        let key = GatewayKey::from_hex(KEY).unwrap();
        tokio::time::sleep_until(up_at).await;
        let mut window = ReceiveWindow::new();
        let mut got = Vec::new();
        let mut buf = vec![0_u8; 2048];
        loop {
            let (len, from) = tokio::select! {
                () = stop.cancelled() => return got,
                r = sock.recv_from(&mut buf) => r.unwrap(),
            };
            let d = decode_data(&buf[..len], &key).unwrap();
            let h = &d.header;
            if window.on_datagram(h.session, h.seq, h.floor) == Verdict::Accept {
                got.extend(d.frames.iter().map(|f| f.t));
            }
            let ack = window.ack("G1".parse().unwrap()).unwrap();
            sock.send_to(&encode_ack(&ack, &key), from).await.unwrap();
        }
    }

    /// 20,000 frames while the server is down, with an uplink bound of 64 KiB (about 2,800
    /// frames): with the spool every frame arrives, in order; without it the oldest are
    /// abandoned to the bound.
    async fn outage(spooled: bool) -> (Vec<f64>, UplinkOutcome, Arc<Stats>) {
        let n = 20_000_u64;
        let sock = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        let settings = UplinkSettings {
            server: sock.local_addr().unwrap(),
            gateway: "G1".parse().unwrap(),
            key: GatewayKey::from_hex(KEY).unwrap(),
            config: UplinkConfig {
                buffer_bytes: 64 << 10,
                ..UplinkConfig::default()
            },
            drain_timeout: Duration::from_secs(30),
        };
        let stats = Arc::new(Stats::default());
        let (tx, rx) = mpsc::channel(1024);
        let cancel = CancellationToken::new();
        let task = if spooled {
            let dir = belfry_testkit::temp_dir("uplink-spooled");
            let spool = Spool::open(SpoolConfig::new(dir, 64 << 20)).unwrap();
            tokio::spawn(run_spooled(
                settings,
                spool,
                Duration::from_millis(5),
                rx,
                stats.clone(),
                cancel.clone(),
            ))
        } else {
            tokio::spawn(run(settings, rx, stats.clone(), cancel.clone()))
        };
        let up_at = tokio::time::Instant::now() + Duration::from_millis(1500);
        let stop = CancellationToken::new();
        let server = tokio::spawn(server(sock, up_at, stop.clone()));
        for i in 0..n {
            tx.send(frame(i)).await.unwrap();
        }
        drop(tx);
        let outcome = task.await.unwrap().unwrap();
        stop.cancel();
        let got = server.await.unwrap();
        (got, outcome, stats)
    }

    #[test]
    fn the_refusal_warning_comes_at_once_then_at_most_every_interval_and_at_the_end() {
        let t0 = Instant::now();
        let mut w = RefusalWarning::default();
        let at = |n| UplinkCounters {
            frames_refused: n,
            refused_reason: Some(RefusalReason::TimeFuture),
            ..UplinkCounters::default()
        };
        assert!(!w.due(&at(0), t0, false), "nothing refused");
        assert!(
            !w.due(&at(0), t0, true),
            "nothing refused, at the end either"
        );
        assert!(w.due(&at(3), t0, false), "the first refusal at once");
        assert!(
            !w.due(&at(3), t0 + Duration::from_secs(60), false),
            "no growth"
        );
        let soon = t0 + Duration::from_secs(1);
        assert!(!w.due(&at(9), soon, false), "grew, but too soon");
        assert!(
            w.due(&at(9), t0 + REFUSAL_WARN_INTERVAL, false),
            "grew, later"
        );
        assert!(
            w.due(&at(10), t0 + REFUSAL_WARN_INTERVAL, true),
            "what is left, at the end"
        );
        assert!(!w.due(&at(10), t0 + REFUSAL_WARN_INTERVAL * 3, true));
        assert_eq!(
            refusal_cause(Some(RefusalReason::TimeFuture)),
            "timestamps more than 60 s ahead of its clock"
        );
    }

    /// A server like `belfryd` that refuses every frame later than `limit` (as its future
    /// limit does) and reports the count in its acks, in both forms as it sends them.
    async fn refusing_server(sock: UdpSocket, limit: f64, stop: CancellationToken) {
        let key = GatewayKey::from_hex(KEY).unwrap();
        let mut window = ReceiveWindow::new();
        let mut buf = vec![0_u8; 2048];
        loop {
            let (len, from) = tokio::select! {
                () = stop.cancelled() => return,
                r = sock.recv_from(&mut buf) => r.unwrap(),
            };
            let d = decode_data(&buf[..len], &key).unwrap();
            let h = &d.header;
            if window.on_datagram(h.session, h.seq, h.floor) == Verdict::Accept {
                let refused = d.frames.iter().filter(|f| f.t > limit).count() as u64;
                window.on_refused(refused, RefusalReason::TimeFuture);
            }
            let ack = window.ack("G1".parse().unwrap()).unwrap();
            if ack.refusals.is_some() {
                sock.send_to(&encode_ack(&ack, &key), from).await.unwrap();
            }
            let short = belfry_proto::codec::Ack {
                refusals: None,
                ..ack
            };
            sock.send_to(&encode_ack(&short, &key), from).await.unwrap();
        }
    }

    /// Everything is acknowledged, and the count of what the server refused reaches the
    /// outcome and the status, exactly.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_servers_refusals_reach_the_outcome_and_the_status() {
        let n = 3_000_u64;
        let late = 1_234_u64;
        let sock = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        let settings = UplinkSettings {
            server: sock.local_addr().unwrap(),
            gateway: "G1".parse().unwrap(),
            key: GatewayKey::from_hex(KEY).unwrap(),
            config: UplinkConfig::default(),
            drain_timeout: Duration::from_secs(30),
        };
        let stats = Arc::new(Stats::default());
        let (tx, rx) = mpsc::channel(1024);
        let task = tokio::spawn(run(settings, rx, stats.clone(), CancellationToken::new()));
        let stop = CancellationToken::new();
        let limit = frame(n - late).t - 0.0005;
        let server = tokio::spawn(refusing_server(sock, limit, stop.clone()));
        for i in 0..n {
            tx.send(frame(i)).await.unwrap();
        }
        drop(tx);
        let outcome = task.await.unwrap().unwrap();
        stop.cancel();
        server.await.unwrap();
        assert!(outcome.drained, "{outcome:?}");
        let c = outcome.counters;
        assert_eq!(c.frames_acked, n);
        assert_eq!(
            (c.frames_refused, c.refused_reason),
            (late, Some(RefusalReason::TimeFuture))
        );
        assert_eq!(c.bad_acks, 0, "both forms are understood");
        let status = serde_json::to_value(stats.snapshot()).unwrap();
        assert_eq!(status["uplink"]["frames_refused"], late);
        assert_eq!(status["uplink"]["refused_reason"], "time_future");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn an_outage_longer_than_memory_holds_loses_nothing_with_the_spool() {
        let (got, outcome, stats) = outage(true).await;
        assert!(outcome.drained, "{outcome:?}");
        assert_eq!(outcome.counters.frames_dropped, 0);
        // Every frame once. (In send order too, as far as UDP keeps it: a datagram lost in
        // the test server's socket buffer arrives after its successors when resent.)
        let want: Vec<f64> = (0..20_000).map(|i| frame(i).t).collect();
        let mut sorted = got.clone();
        sorted.sort_by(f64::total_cmp);
        let first_difference = sorted.iter().zip(&want).position(|(a, b)| a != b);
        assert_eq!(
            (got.len(), first_difference),
            (want.len(), None),
            "every frame, once"
        );
        let spool = stats.snapshot().spool.unwrap();
        assert_eq!(
            (spool.frames_spooled, spool.frames_released),
            (20_000, 20_000)
        );
        assert_eq!((spool.frames_held, spool.frames_evicted), (0, 0));
        assert!(spool.commits >= 1);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn without_the_spool_the_same_outage_drops_the_oldest() {
        let (got, outcome, _) = outage(false).await;
        assert!(outcome.drained, "{outcome:?}");
        assert!(outcome.counters.frames_dropped > 10_000, "{outcome:?}");
        // Some of the abandoned datagrams had gone out before the bound took them, and the
        // server read them from its socket buffer: fewer are lost than dropped, but many.
        let mut unique = got.clone();
        unique.sort_by(f64::total_cmp);
        unique.dedup();
        assert!(unique.len() < 15_000, "{} of 20,000 arrived", unique.len());
    }
}
