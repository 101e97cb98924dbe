//! `belfryd loadgen`: a load generator that drives a running `belfryd serve` the way a fleet of
//! gateways and dashboards would, and reports what the server sustained.
//!
//! This module owns the whole benchmark client side: the synthetic facility (anchors on the
//! perimeter of a square, tags circling inside it, and the facility file that matches them,
//! `--write-facility`), the paced gateway uplink (real authenticated datagrams over UDP,
//! honouring `MAX_IN_FLIGHT` with acks and resends), a minimal WebSocket client for the
//! subscribers (no WebSocket crate is a dependency of the server), the latency measurement, a
//! scrape of the server's `/metrics` before and after, and optionally the server process's
//! CPU time and resident memory from `/proc`. It never touches the server's internals: every
//! figure is what a client can observe, and "without loss" is judged from the server's own
//! counters.
//!
//! **Schedule.** Tag `i` of `N` measures epoch `k` at `t0 + k/R + i/(N R)`: the epochs of all
//! tags are spread evenly in time, so the load is smooth rather than one burst per period.
//! Each epoch is `K` `range` frames, one per anchor, all with the epoch's `t` (the scheduled
//! measurement time, which is "now" to within one time slice). Frames are generated when
//! their time comes, packed into datagrams of at most 1,400 bytes and sent at the end of each
//! slice (1 ms by default), so batching adds at most one slice of delay.
//!
//! **Latency.** Because `t` is a function of `(i, k)`, a subscriber can tell from an estimate's
//! `tag` and `t` which epoch it is, and the sender records, per tag, when the datagram carrying
//! each epoch (an epoch never straddles two datagrams) was handed to the kernel: a small ring
//! of atomics shared with the subscribers. A tracker closes epoch `k` when the first frame of
//! a later epoch is released (with a reorder window of 0, epoch `k + 1`), so two latencies are
//! reported: `latency_ms`, from sending the datagram that closes the epoch to receiving the
//! estimate on the WebSocket (the server's own delay plus loopback and this client's reading:
//! the figure the performance target is about), and `epoch_latency_ms`, from sending the
//! epoch's last frame (which adds the wait for the next epoch, one period). Estimates closed
//! by the server's silence timer (each tag's last epoch) are counted, not timed.

use std::collections::{BTreeMap, VecDeque};
use std::io::ErrorKind;
use std::net::{SocketAddr, UdpSocket};
use std::num::NonZeroU64;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, bail, ensure};
use belfry_core::config::Facility;
use belfry_proto::codec::{self, DatagramBuilder, GatewayKey, MAX_IN_FLIGHT, PushError};
use belfry_proto::{AnchorId, Body, Frame, GatewayId, TagId};
use serde::Serialize;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio::sync::watch;

/// The design document's example key: fine for a loopback benchmark, never for a deployment.
const DEFAULT_KEY_HEX: &str = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff";

/// Anchors hang from a 3 m ceiling; tags are carried at 1 m (`tracking.tag_height_m`).
const ANCHOR_Z_M: f64 = 3.0;
const TAG_Z_M: f64 = 1.0;
/// Tag speed along its circle: walking pace, well inside the ETOA window of the written file.
const TAG_SPEED_MPS: f64 = 0.3;
/// Epochs remembered per tag for the latency lookup: a subscriber must see an estimate
/// within this many periods of its epoch, or the estimate is counted as unmatched.
const RING: usize = 16;
/// Epoch numbers are kept modulo 2^24 in a ring slot, next to 40 bits of microseconds.
const SLOT_TIME_BITS: u32 = 40;
/// Longest a run may be: the benchmark must stop by itself.
const MAX_DURATION_S: f64 = 600.0;
/// Generated frames the uplink may hold unsent (waiting for the in-flight window), in
/// seconds of load; beyond it the oldest are abandoned and counted, as a gateway would.
const QUEUE_SECONDS: f64 = 5.0;
/// How long the uplink keeps resending after the last epoch before it gives up.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(5);
/// Network timeouts of the HTTP and WebSocket clients.
const IO_TIMEOUT: Duration = Duration::from_secs(5);
/// The RFC 6455 example key and its accept value: a fixed key is fine for a client that only
/// talks to a known server, and it spares a SHA-1 implementation.
const WS_KEY: &str = "dGhlIHNhbXBsZSBub25jZQ==";
const WS_ACCEPT: &str = "s3pPLMBiTxaQ9kYGzzhZRbK+xOo=";
/// Largest WebSocket message accepted (an estimate is well under 1 KB).
const WS_MAX_MESSAGE: usize = 1 << 20;

/// Arguments of `belfryd loadgen`.
#[derive(clap::Args, Debug)]
pub struct LoadgenArgs {
    /// The server's UDP ingest address; without it only `--write-facility` is done.
    #[arg(long, value_name = "UDP_ADDR")]
    pub server: Option<SocketAddr>,
    /// The server's HTTP address: WebSocket subscribers and `/metrics` (before and after).
    #[arg(long, value_name = "HTTP_ADDR")]
    pub http: Option<SocketAddr>,
    /// Bearer token for the WebSocket (also written as a read token by --write-facility).
    #[arg(long, default_value = "belfry-loadgen")]
    pub token: String,
    /// Gateway id (with --gateways N > 1: ID-1 .. ID-N).
    #[arg(long, default_value = "G1")]
    pub gateway_id: String,
    /// The gateways' HMAC key, hex.
    #[arg(long, default_value = DEFAULT_KEY_HEX)]
    pub key_hex: String,
    /// Gateways to spread the tags over (each its own socket, session and in-flight window).
    #[arg(long, default_value_t = 1)]
    pub gateways: usize,
    /// Number of tags.
    #[arg(long, default_value_t = 1_000)]
    pub tags: usize,
    /// Epochs per tag per second.
    #[arg(long, default_value_t = 10.0)]
    pub rate_hz: f64,
    /// Anchors, i.e. `range` frames per epoch.
    #[arg(long, default_value_t = 4)]
    pub anchors: usize,
    /// Side of the square facility, metres.
    #[arg(long, default_value_t = 30.0)]
    pub size_m: f64,
    /// Seconds of load (bounded: at most 600).
    #[arg(long, default_value_t = 10.0)]
    pub duration: f64,
    /// WebSocket subscribers reading `/api/v1/stream` (needs --http).
    #[arg(long, default_value_t = 0)]
    pub subscribers: usize,
    /// Pacing slice, milliseconds: frames due are generated and sent once per slice.
    #[arg(long, default_value_t = 1.0)]
    pub slice_ms: f64,
    /// First retransmission timeout of an unacknowledged datagram, milliseconds (doubles at
    /// each resend, up to 3 s).
    #[arg(long, default_value_t = 200)]
    pub resend_ms: u64,
    /// The server's `tracking.reorder_window_s` (to know which epoch closes which); the
    /// written facility uses this value.
    #[arg(long, default_value_t = 0.0)]
    pub reorder_window_s: f64,
    /// Longest wait after the last datagram for the server's estimates and rows, seconds.
    #[arg(long, default_value_t = 15.0)]
    pub settle_s: f64,
    /// The server's process id: report its CPU time and resident memory (Linux `/proc`).
    #[arg(long)]
    pub server_pid: Option<u32>,
    /// Write a facility file matching this load (anchors, gateways, token) and exit unless
    /// --server is given too.
    #[arg(long, value_name = "FILE")]
    pub write_facility: Option<PathBuf>,
    /// `storage.path` of the written facility.
    #[arg(long, default_value = "belfry-loadgen.db")]
    pub db: String,
}

/// What a run did and what the server sustained. Printed as JSON by [`run`].
#[derive(Debug, Serialize)]
pub struct LoadReport {
    /// The facility file written (`--write-facility`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub facility_written: Option<PathBuf>,
    /// The load run; absent when only a facility file was written.
    #[serde(flatten)]
    pub run: Option<RunReport>,
}

/// The results of one load run.
#[derive(Debug, Serialize)]
pub struct RunReport {
    /// The load asked for.
    pub load: LoadSpec,
    /// What the uplink did.
    pub sender: SenderReport,
    /// Estimates the server should have produced: one per epoch sent.
    pub expected_estimates: u64,
    /// Per subscriber.
    pub subscribers: Vec<SubscriberReport>,
    /// Datagram that closes an epoch sent -> its estimate received on the WebSocket, over
    /// every subscriber: the server's delay (plus loopback and this client's reading).
    pub latency_ms: LatencyReport,
    /// The epoch's last frame sent -> its estimate received: adds the wait for the next epoch.
    pub epoch_latency_ms: LatencyReport,
    /// The server's counters, after minus before (absent without --http).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub server: Option<ServerCounters>,
    /// The server process (with --server-pid).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub server_process: Option<ProcessReport>,
    /// This load generator's own CPU time over the run, seconds (it shares the machine).
    pub loadgen_cpu_s: Option<f64>,
    /// Wall time from the first frame to the end of settling, seconds.
    pub wall_s: f64,
    /// Whether every check of "without loss" passed (see `problems`).
    pub loss_free: bool,
    /// Every check that failed, in words.
    pub problems: Vec<String>,
}

/// The load asked for.
#[derive(Debug, Serialize)]
pub struct LoadSpec {
    /// Tags.
    pub tags: usize,
    /// Epochs per tag per second.
    pub rate_hz: f64,
    /// Ranges per epoch.
    pub anchors: usize,
    /// Seconds of load.
    pub duration_s: f64,
    /// Gateways.
    pub gateways: usize,
    /// WebSocket subscribers.
    pub subscribers: usize,
    /// Frames per second asked for: tags * rate * anchors.
    pub frames_per_s: f64,
    /// Positions per second asked for: tags * rate.
    pub positions_per_s: f64,
}

/// What the uplink did, summed over gateways.
#[derive(Debug, Default, Serialize)]
pub struct SenderReport {
    /// Epochs generated.
    pub epochs: u64,
    /// Frames generated.
    pub frames_generated: u64,
    /// Frames sent (first transmissions).
    pub frames_sent: u64,
    /// Frames sent per second of load.
    pub frames_per_s: f64,
    /// Datagrams sent (first transmissions).
    pub datagrams_sent: u64,
    /// Datagrams acknowledged.
    pub datagrams_acked: u64,
    /// Retransmissions.
    pub datagrams_resent: u64,
    /// Datagrams still unacknowledged when the uplink gave up.
    pub unacked_at_end: u64,
    /// Frames abandoned unsent because the in-flight window stayed full too long.
    pub frames_abandoned: u64,
    /// Slices in which the in-flight window (`MAX_IN_FLIGHT`) held a datagram back.
    pub window_full_slices: u64,
    /// Most datagrams waiting for the window at once.
    pub max_queued_datagrams: u64,
    /// Latest the sending loop woke after its slice was due, ms (pacing quality).
    pub max_slice_lag_ms: f64,
    /// Acks that did not decode or were not for us.
    pub bad_acks: u64,
}

/// One subscriber's view of the stream.
#[derive(Debug, Default, Clone, Serialize)]
pub struct SubscriberReport {
    /// Text messages received.
    pub messages: u64,
    /// Of which estimates of this run's tags.
    pub estimates: u64,
    /// Notices (messages with a `type`, such as `lagged`).
    pub notices: u64,
    /// Messages the server reported dropped for this subscriber (`lagged`).
    pub lagged_dropped: u64,
    /// Estimates closed by the server's silence timer rather than a later epoch (each tag's
    /// last epoch at the end of the run; more means a tag went silent mid-run).
    pub closed_by_timer: u64,
    /// Estimates whose epoch could not be matched (unknown tag or time, or too late).
    pub unmatched: u64,
    /// Payload bytes received.
    pub bytes: u64,
    /// Why the subscriber stopped early.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// Latency percentiles, milliseconds (bucket upper edges: 10 µs resolution below 10 ms,
/// 1 ms below 1 s, 100 ms above).
#[derive(Debug, Default, Serialize)]
pub struct LatencyReport {
    /// Samples.
    pub count: u64,
    /// Mean.
    pub mean: f64,
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// 99.9th percentile.
    pub p999: f64,
    /// Largest sample (exact).
    pub max: f64,
    /// Share of the samples at or above 10 ms (exact: a bucket boundary).
    pub share_over_10ms: f64,
}

/// The server's counters over the run (after minus before).
#[derive(Debug, Default, Serialize)]
pub struct ServerCounters {
    /// `belfry_datagrams_received_total`.
    pub datagrams_received: u64,
    /// `belfry_datagrams_dropped_total` by reason (`duplicate` is a resend, not a loss).
    pub datagrams_dropped: BTreeMap<String, u64>,
    /// `belfry_frames_received_total`.
    pub frames_received: u64,
    /// `belfry_frames_dropped_total` by reason.
    pub frames_dropped: BTreeMap<String, u64>,
    /// `belfry_estimates_total`.
    pub estimates: u64,
    /// `belfry_store_rows_written_total{table="positions"}`.
    pub store_rows_written: u64,
    /// `belfry_store_dropped_total` + `belfry_store_rows_dropped_total`.
    pub store_dropped: u64,
    /// `belfry_ws_dropped_total`.
    pub ws_dropped: u64,
    /// Every other `belfry_*_total` series that changed.
    pub other: BTreeMap<String, u64>,
    /// Summaries and gauges after the run (store batch sizes and times, queue depths).
    pub after: BTreeMap<String, f64>,
}

/// The server process over the run, from `/proc`.
#[derive(Debug, Default, Serialize)]
pub struct ProcessReport {
    /// The process id.
    pub pid: u32,
    /// CPU time (user + system) from the first frame to the end of settling, seconds.
    pub cpu_s: f64,
    /// `cpu_s` over the wall time: cores used on average.
    pub cores: f64,
    /// Cores used on average while the uplink was sending (before settling).
    pub load_cores: f64,
    /// CPU per 1,000 positions (estimates the server counted), milliseconds.
    pub cpu_ms_per_1000_positions: Option<f64>,
    /// Largest resident set sampled during the run (every 200 ms), MB.
    pub rss_max_mb: f64,
    /// The kernel's high-water mark of the resident set (`VmHWM`, whole lifetime), MB.
    pub rss_hwm_mb: f64,
}

// ---------------------------------------------------------------------------------------------
// The synthetic facility

/// Anchors and tag motion of the generated load: pure functions of the arguments, so the
/// facility file and the ranges cannot disagree.
#[derive(Debug)]
struct World {
    size_m: f64,
    anchors: Vec<(AnchorId, [f64; 3])>,
    tags: Vec<TagId>,
    /// Per tag: centre x, centre y, radius, angular speed (rad/s), phase (rad).
    motion: Vec<[f64; 5]>,
}

impl World {
    fn new(args: &LoadgenArgs) -> anyhow::Result<Self> {
        let s = args.size_m;
        let perimeter = 4.0 * s;
        let anchors = (0..args.anchors)
            .map(|j| {
                // Evenly along the perimeter from the corner (0, 0): four anchors are the
                // corners, any count is non-collinear.
                let d = perimeter * j as f64 / args.anchors as f64;
                let (x, y) = match (d / s) as u32 {
                    0 => (d, 0.0),
                    1 => (s, d - s),
                    2 => (3.0 * s - d, s),
                    _ => (0.0, 4.0 * s - d),
                };
                let id = AnchorId::new(&format!("A{}", j + 1))?;
                Ok((id, [x, y, ANCHOR_Z_M]))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let width = tag_width(args.tags);
        let tags = (0..args.tags)
            .map(|i| TagId::new(&format!("T{i:0width$}")).map_err(anyhow::Error::from))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let motion = (0..args.tags as u64)
            .map(|i| {
                let u = |n: u64| unit(splitmix64(i.wrapping_mul(8).wrapping_add(n)));
                let r = s * 0.05 * (1.0 + 3.0 * u(2));
                [
                    s * (0.25 + 0.5 * u(0)),
                    s * (0.25 + 0.5 * u(1)),
                    r,
                    TAG_SPEED_MPS / r,
                    std::f64::consts::TAU * u(3),
                ]
            })
            .collect();
        Ok(Self {
            size_m: s,
            anchors,
            tags,
            motion,
        })
    }

    /// The exact distance from tag `i` at `tau` seconds into the run to anchor `j`.
    fn distance_m(&self, i: usize, tau: f64, j: usize) -> f64 {
        let [cx, cy, r, w, phi] = self.motion[i];
        let a = w * tau + phi;
        let (x, y) = (cx + r * a.cos(), cy + r * a.sin());
        let p = self.anchors[j].1;
        ((x - p[0]).powi(2) + (y - p[1]).powi(2) + (TAG_Z_M - p[2]).powi(2)).sqrt()
    }

    /// The facility file the server must run with for this load.
    fn facility_toml(&self, args: &LoadgenArgs, gateways: &[GatewayId]) -> String {
        use std::fmt::Write as _;
        let mut out = String::new();
        let _ = writeln!(
            out,
            "# Written by `belfryd loadgen --write-facility`: {} anchors on the perimeter of a\n\
             # {} m square, matching the ranges loadgen generates with the same --anchors and\n\
             # --size-m. reorder_window_s = {:?} so that the next epoch closes an epoch at once\n\
             # (a reorder window adds its own length to every estimate's delay).\n",
            self.anchors.len(),
            self.size_m,
            args.reorder_window_s,
        );
        for (id, p) in &self.anchors {
            let _ = writeln!(
                out,
                "[[anchors]]\nid = \"{id}\"\nposition = [{:.3}, {:.3}, {:.3}]\nranging = \"uwb\"\n",
                p[0], p[1], p[2]
            );
        }
        let c = self.size_m / 2.0;
        let _ = writeln!(
            out,
            "[tracking]\nmodel = \"position\"\ndims = 2\ntag_height_m = {TAG_Z_M:.1}\n\
             process_noise = 0.05\nrange_variance = 0.01\ninitial_position = [{c:.3}, {c:.3}]\n\
             initial_variance = 100.0\ninit = \"fixed\"\nscale_correction = false\n\
             epoch_window_s = 0.05\nreorder_window_s = {:?}\n\n\
             [tracking.nlos]\nmethod = \"etoa\"\nmax_speed_mps = 1.0\nwindow_factor = 4.0\n\n\
             [server]\nhttp_listen = \"127.0.0.1:0\"\nudp_listen = \"127.0.0.1:0\"\n\n\
             [storage]\npath = {}\n",
            args.reorder_window_s,
            toml_string(&args.db),
        );
        for g in gateways {
            let _ = writeln!(
                out,
                "[[gateways]]\nid = \"{g}\"\nkey_hex = \"{}\"\n",
                args.key_hex
            );
        }
        let _ = writeln!(
            out,
            "[auth]\nread_tokens = [{}]\nadmin_tokens = []",
            toml_string(&args.token)
        );
        out
    }
}

/// Digits of the tag numbers, at least five so ids look alike across runs.
fn tag_width(tags: usize) -> usize {
    tags.saturating_sub(1).to_string().len().max(5)
}

/// A TOML basic string (the token and path come from the command line).
fn toml_string(s: &str) -> String {
    let mut out = String::with_capacity(s.len() + 2);
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c if c.is_control() => out.push_str(&format!("\\u{:04X}", c as u32)),
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

/// A well-mixed 64-bit hash: deterministic per-tag motion without a random-number crate.
fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A hash mapped to [0, 1).
fn unit(h: u64) -> f64 {
    (h >> 11) as f64 / (1u64 << 53) as f64
}

fn gateway_ids(args: &LoadgenArgs) -> anyhow::Result<Vec<GatewayId>> {
    let ids: Vec<String> = if args.gateways == 1 {
        vec![args.gateway_id.clone()]
    } else {
        (1..=args.gateways)
            .map(|j| format!("{}-{j}", args.gateway_id))
            .collect()
    };
    ids.iter()
        .map(|s| GatewayId::new(s).with_context(|| format!("gateway id {s:?}")))
        .collect()
}

// ---------------------------------------------------------------------------------------------
// Shared between the uplink and the subscribers

/// The schedule and the send times of recent epochs, shared by the sending thread (writer)
/// and the subscribers (readers). Lock-free: one atomic per (tag, epoch mod RING) slot.
#[derive(Debug)]
struct Shared {
    start: Instant,
    /// Unix time of `start`: epoch `k` of tag `i` has `t = t0 + k/R + i/(N R)`.
    t0_unix: f64,
    period_s: f64,
    tags: usize,
    tag_width: usize,
    /// Epochs after `k` whose first frame closes epoch `k` on the server.
    closing_offset: u64,
    /// Per slot: `(k mod 2^24) << 40 | (send time in µs since start + 1)`; 0 = empty.
    slots: Box<[AtomicU64]>,
}

impl Shared {
    fn new(tags: usize, rate_hz: f64, reorder_window_s: f64) -> Self {
        let start = Instant::now();
        let t0_unix = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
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
    fn epoch_offset_s(&self, i: usize, k: u64) -> f64 {
        (k as f64 + i as f64 / self.tags as f64) * self.period_s
    }

    fn now_us(&self) -> u64 {
        self.start.elapsed().as_micros() as u64
    }

    fn record(&self, i: usize, k: u64, send_us: u64) {
        let packed =
            ((k & 0xFF_FFFF) << SLOT_TIME_BITS) | ((send_us + 1) & ((1 << SLOT_TIME_BITS) - 1));
        self.slots[i * RING + (k as usize % RING)].store(packed, Ordering::Release);
    }

    /// When epoch `k` of tag `i` was sent, if the ring still holds it.
    fn sent_us(&self, i: usize, k: u64) -> Option<u64> {
        let v = self.slots[i * RING + (k as usize % RING)].load(Ordering::Acquire);
        (v != 0 && v >> SLOT_TIME_BITS == k & 0xFF_FFFF)
            .then(|| (v & ((1 << SLOT_TIME_BITS) - 1)) - 1)
    }

    /// The tag index of one of our tag ids.
    fn tag_index(&self, tag: &[u8]) -> Option<usize> {
        let digits = tag.strip_prefix(b"T")?;
        if digits.len() != self.tag_width || !digits.iter().all(u8::is_ascii_digit) {
            return None;
        }
        let i: usize = std::str::from_utf8(digits).ok()?.parse().ok()?;
        (i < self.tags).then_some(i)
    }

    /// The epoch of tag `i` with time `t`, if `t` is one of its scheduled times.
    fn epoch_of(&self, i: usize, t: f64) -> Option<u64> {
        let x = (t - self.t0_unix) / self.period_s - i as f64 / self.tags as f64;
        let k = x.round();
        (k >= 0.0 && (x - k).abs() < 0.25).then_some(k as u64)
    }
}

// ---------------------------------------------------------------------------------------------
// The uplink

/// A datagram's frames waiting for the in-flight window.
#[derive(Debug)]
struct Queued {
    builder: DatagramBuilder,
    /// `(tag, epoch)` whose last frame is in this datagram: their send time is recorded when
    /// it goes out.
    epochs: Vec<(u32, u64)>,
}

#[derive(Debug)]
struct InFlight {
    bytes: Vec<u8>,
    last_sent: Instant,
    rto: Duration,
}

/// Encoded length of a `range` frame (`docs/protocol.md`: 19 + tag + anchor bytes).
fn range_frame_len(f: &Frame) -> usize {
    19 + f.tag.as_str().len() + f.anchor().map_or(0, |a| a.as_str().len())
}

/// One simulated gateway: its socket, session, send queue and in-flight window.
#[derive(Debug)]
struct Uplink {
    id: GatewayId,
    session: u64,
    key: GatewayKey,
    socket: UdpSocket,
    open: Option<Queued>,
    queue: VecDeque<Queued>,
    queued_frames: u64,
    next_seq: u64,
    in_flight: BTreeMap<u64, InFlight>,
}

impl Uplink {
    fn new(id: GatewayId, key: GatewayKey, server: SocketAddr) -> anyhow::Result<Self> {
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
        let session = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(1, |d| d.as_micros() as u64);
        Ok(Self {
            id,
            session,
            key,
            socket,
            open: None,
            queue: VecDeque::new(),
            queued_frames: 0,
            next_seq: 1,
            in_flight: BTreeMap::new(),
        })
    }

    fn new_datagram(&self) -> Queued {
        Queued {
            builder: DatagramBuilder::new(self.id.clone(), self.session),
            epochs: Vec::with_capacity(16),
        }
    }

    /// Appends one epoch's frames, starting a new datagram whenever one is full.
    ///
    /// An epoch that does not fit the open datagram whole starts a new one: the server closes
    /// the previous epoch on this epoch's first frame, and the latency is measured from the
    /// send time recorded for the datagram with its last frame, so both must be one datagram.
    fn push_epoch(&mut self, frames: &[Frame], tag: u32, k: u64) -> anyhow::Result<()> {
        let need: usize = frames.iter().map(range_frame_len).sum();
        if let Some(open) = self.open.take() {
            if open.builder.encoded_len() + need > codec::MAX_DATAGRAM_BYTES {
                self.seal(open);
            } else {
                self.open = Some(open);
            }
        }
        for f in frames {
            let mut open = match self.open.take() {
                Some(q) => q,
                None => self.new_datagram(),
            };
            match open.builder.try_push(f) {
                Ok(()) => {}
                Err(PushError::Full) => {
                    self.seal(open);
                    open = self.new_datagram();
                    open.builder
                        .try_push(f)
                        .context("a frame does not fit an empty datagram")?;
                }
                Err(e) => return Err(e).context("generated an invalid frame"),
            }
            self.open = Some(open);
        }
        if let Some(open) = &mut self.open {
            open.epochs.push((tag, k));
        }
        Ok(())
    }

    fn seal(&mut self, q: Queued) {
        if !q.builder.is_empty() {
            self.queued_frames += q.builder.len() as u64;
            self.queue.push_back(q);
        }
    }

    /// Queues the open datagram (end of a slice: nothing waits longer than one slice).
    fn flush(&mut self) {
        if let Some(q) = self.open.take() {
            self.seal(q);
        }
    }

    fn floor(&self) -> u64 {
        self.in_flight
            .keys()
            .next()
            .copied()
            .unwrap_or(self.next_seq)
    }

    /// Reads every ack waiting on the socket.
    fn read_acks(&mut self, buf: &mut [u8], stats: &mut SenderReport) {
        loop {
            let n = match self.socket.recv(buf) {
                Ok(n) => n,
                Err(e) if e.kind() == ErrorKind::WouldBlock => return,
                // ICMP port unreachable (server gone) and the like: nothing to read now.
                Err(_) => return,
            };
            let Ok(ack) = codec::decode_ack(&buf[..n], &self.key) else {
                stats.bad_acks += 1;
                continue;
            };
            if ack.gateway != self.id || ack.session != self.session {
                stats.bad_acks += 1;
                continue;
            }
            let rest = self
                .in_flight
                .split_off(&(ack.cumulative.saturating_add(1)));
            stats.datagrams_acked += self.in_flight.len() as u64;
            self.in_flight = rest;
            for i in 0..64 {
                if ack.selective >> i & 1 == 1
                    && self
                        .in_flight
                        .remove(&(ack.cumulative.saturating_add(2 + i)))
                        .is_some()
                {
                    stats.datagrams_acked += 1;
                }
            }
        }
    }

    /// Sends queued datagrams while the window allows; returns whether it held one back.
    fn send_queued(&mut self, shared: &Shared, stats: &mut SenderReport) -> bool {
        while let Some(q) = self.queue.front() {
            if self.next_seq - self.floor() >= MAX_IN_FLIGHT {
                return true;
            }
            let frames = q.builder.len() as u64;
            let Some(q) = self.queue.pop_front() else {
                break;
            };
            self.queued_frames -= frames;
            let (Some(seq), Some(floor)) = (
                NonZeroU64::new(self.next_seq),
                NonZeroU64::new(self.floor()),
            ) else {
                break;
            };
            let bytes = q.builder.finish(seq, floor, &self.key);
            // The send time is taken before the syscall: the server may answer (and a
            // subscriber look the time up) before `send` returns.
            let now = Instant::now();
            let send_us = now.duration_since(shared.start).as_micros() as u64;
            for &(tag, k) in &q.epochs {
                shared.record(tag as usize, k, send_us);
            }
            // A full socket buffer or an ICMP error: the datagram counts as sent and the
            // retransmission timer recovers it, as for a loss on the wire.
            let _ = self.socket.send(&bytes);
            stats.datagrams_sent += 1;
            stats.frames_sent += frames;
            self.in_flight.insert(
                self.next_seq,
                InFlight {
                    bytes,
                    last_sent: now,
                    rto: Duration::ZERO,
                },
            );
            self.next_seq += 1;
        }
        false
    }

    fn resend_due(&mut self, base_rto: Duration, stats: &mut SenderReport) {
        let now = Instant::now();
        for f in self.in_flight.values_mut() {
            let rto = if f.rto.is_zero() { base_rto } else { f.rto };
            if now.duration_since(f.last_sent) >= rto {
                let _ = self.socket.send(&f.bytes);
                f.last_sent = now;
                f.rto = (rto * 2).min(Duration::from_secs(3));
                stats.datagrams_resent += 1;
            }
        }
    }

    /// Abandons the oldest unsent datagrams beyond `limit` frames (a full gateway buffer).
    fn abandon_over(&mut self, limit: u64, stats: &mut SenderReport) {
        while self.queued_frames > limit {
            let Some(q) = self.queue.pop_front() else {
                break;
            };
            let n = q.builder.len() as u64;
            self.queued_frames -= n;
            stats.frames_abandoned += n;
        }
    }

    fn idle(&self) -> bool {
        self.open.is_none() && self.queue.is_empty() && self.in_flight.is_empty()
    }
}

/// The sending loop: runs on its own thread, paced in slices, until the load is sent and
/// acknowledged (or `DRAIN_TIMEOUT` after the last epoch).
fn send_load(
    args: &SenderArgs,
    world: &World,
    shared: &Shared,
    mut uplinks: Vec<Uplink>,
    stop: &AtomicBool,
) -> anyhow::Result<SenderReport> {
    let mut stats = SenderReport::default();
    let slice = Duration::from_secs_f64(args.slice_ms / 1e3);
    let duration = Duration::from_secs_f64(args.duration);
    let base_rto = Duration::from_millis(args.resend_ms.max(1));
    let tags = world.tags.len() as u64;
    let g = uplinks.len();
    let frames_per_s = args.tags as f64 * args.rate_hz * args.anchors as f64;
    let queue_limit = (frames_per_s * QUEUE_SECONDS / g as f64).max(1_000.0) as u64;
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
        for u in &mut uplinks {
            u.read_acks(&mut buf, &mut stats);
        }
        if generating {
            let horizon = elapsed.min(duration).as_secs_f64();
            loop {
                let (i, k) = ((n % tags) as usize, n / tags);
                let off = shared.epoch_offset_s(i, k);
                if off > horizon {
                    break;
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
                uplinks[i % g].push_epoch(&frames, i as u32, k)?;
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
        for u in &mut uplinks {
            u.flush();
            held |= u.send_queued(shared, &mut stats);
            u.resend_due(base_rto, &mut stats);
            u.abandon_over(queue_limit, &mut stats);
            stats.max_queued_datagrams = stats.max_queued_datagrams.max(u.queue.len() as u64);
        }
        stats.window_full_slices += u64::from(held);
        if !generating
            && (uplinks.iter().all(Uplink::idle)
                || now.duration_since(last_epoch_at) >= DRAIN_TIMEOUT
                || stop.load(Ordering::Relaxed))
        {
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
    for u in &uplinks {
        stats.unacked_at_end += u.in_flight.len() as u64;
        stats.frames_abandoned += u.queued_frames;
        stats.unacked_at_end += u.queue.len() as u64;
    }
    stats.frames_per_s = stats.frames_sent as f64 / args.duration;
    Ok(stats)
}

// ---------------------------------------------------------------------------------------------
// Latency histogram

const HIST_FINE: u64 = 10_000; // µs, 10 µs buckets below
const HIST_MID: u64 = 1_000_000; // µs, 1 ms buckets below
const HIST_BUCKETS: usize = 1_000 + 990 + 100;

/// A fixed-bucket latency histogram: millions of samples in 17 KB.
#[derive(Debug, Clone)]
struct Histogram {
    counts: Vec<u64>,
    n: u64,
    sum_us: u128,
    max_us: u64,
}

impl Histogram {
    fn new() -> Self {
        Self {
            counts: vec![0; HIST_BUCKETS],
            n: 0,
            sum_us: 0,
            max_us: 0,
        }
    }

    fn bucket(us: u64) -> usize {
        let b = if us < HIST_FINE {
            us / 10
        } else if us < HIST_MID {
            1_000 + (us - HIST_FINE) / 1_000
        } else {
            1_990 + (us - HIST_MID) / 100_000
        };
        (b as usize).min(HIST_BUCKETS - 1)
    }

    fn upper_us(b: usize) -> u64 {
        let b = b as u64;
        if b < 1_000 {
            (b + 1) * 10
        } else if b < 1_990 {
            HIST_FINE + (b - 999) * 1_000
        } else {
            HIST_MID + (b - 1_989) * 100_000
        }
    }

    fn add(&mut self, us: u64) {
        self.counts[Self::bucket(us)] += 1;
        self.n += 1;
        self.sum_us += u128::from(us);
        self.max_us = self.max_us.max(us);
    }

    fn merge(&mut self, other: &Histogram) {
        for (a, b) in self.counts.iter_mut().zip(&other.counts) {
            *a += b;
        }
        self.n += other.n;
        self.sum_us += other.sum_us;
        self.max_us = self.max_us.max(other.max_us);
    }

    fn quantile_ms(&self, q: f64) -> f64 {
        if self.n == 0 {
            return 0.0;
        }
        let rank = ((q * self.n as f64).ceil() as u64).clamp(1, self.n);
        let mut seen = 0;
        for (b, c) in self.counts.iter().enumerate() {
            seen += c;
            if seen >= rank {
                return Self::upper_us(b).min(self.max_us) as f64 / 1e3;
            }
        }
        self.max_us as f64 / 1e3
    }

    fn report(&self) -> LatencyReport {
        LatencyReport {
            count: self.n,
            mean: if self.n == 0 {
                0.0
            } else {
                self.sum_us as f64 / self.n as f64 / 1e3
            },
            p50: self.quantile_ms(0.50),
            p90: self.quantile_ms(0.90),
            p99: self.quantile_ms(0.99),
            p999: self.quantile_ms(0.999),
            max: self.max_us as f64 / 1e3,
            share_over_10ms: if self.n == 0 {
                0.0
            } else {
                self.counts[Self::bucket(HIST_FINE)..].iter().sum::<u64>() as f64 / self.n as f64
            },
        }
    }
}

// ---------------------------------------------------------------------------------------------
// WebSocket subscribers

/// One subscriber's counts and histograms.
#[derive(Debug)]
struct SubscriberResult {
    report: SubscriberReport,
    latency: Histogram,
    epoch_latency: Histogram,
}

/// Finds `needle` in `hay`.
fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// The `tag` and `t` of an estimate: the first two fields the server writes, read without a
/// JSON parser (hundreds of thousands of messages a second share a core with the server).
fn tag_and_t(msg: &[u8]) -> Option<(&[u8], f64)> {
    const TAG: &[u8] = b"\"tag\":\"";
    const T: &[u8] = b"\"t\":";
    let head = &msg[..msg.len().min(256)];
    let a = find(head, TAG)? + TAG.len();
    let len = head[a..].iter().position(|&c| c == b'"')?;
    let tag = &head[a..a + len];
    let rest = &head[a + len..];
    let b = find(rest, T)? + T.len();
    let end = rest[b..].iter().position(|&c| c == b',' || c == b'}')?;
    let t: f64 = std::str::from_utf8(&rest[b..b + end]).ok()?.parse().ok()?;
    Some((tag, t))
}

/// `{"type":"lagged","dropped":N}`: the server's note that it dropped N messages.
fn lagged(msg: &[u8]) -> Option<u64> {
    const DROPPED: &[u8] = b"\"dropped\":";
    find(msg, b"\"type\":\"lagged\"")?;
    let rest = &msg[find(msg, DROPPED)? + DROPPED.len()..];
    let end = rest.iter().position(|&c| c == b',' || c == b'}')?;
    std::str::from_utf8(&rest[..end]).ok()?.trim().parse().ok()
}

impl SubscriberResult {
    fn on_message(&mut self, msg: &[u8], recv_us: u64, shared: &Shared) {
        let r = &mut self.report;
        r.messages += 1;
        r.bytes += msg.len() as u64;
        // Notices have a `type`; estimates do not (`belfry_proto::api::StreamMessage`).
        if msg.starts_with(b"{\"type\":") {
            r.lagged_dropped += lagged(msg).unwrap_or(0);
            r.notices += 1;
            return;
        }
        let Some((i, k)) = tag_and_t(msg)
            .and_then(|(tag, t)| shared.tag_index(tag).map(|i| (i, t)))
            .and_then(|(i, t)| shared.epoch_of(i, t).map(|k| (i, k)))
        else {
            r.unmatched += 1;
            return;
        };
        r.estimates += 1;
        match shared.sent_us(i, k + shared.closing_offset) {
            Some(closed_at) if closed_at <= recv_us => {
                self.latency.add(recv_us - closed_at);
                match shared.sent_us(i, k) {
                    Some(sent) if sent <= recv_us => self.epoch_latency.add(recv_us - sent),
                    _ => r.unmatched += 1,
                }
            }
            // The closing epoch was not sent yet (or is out of the ring): the server's
            // silence timer closed this one (every tag's last epoch), or we are too late.
            _ => r.closed_by_timer += 1,
        }
    }
}

/// A WebSocket frame header: `(header length, payload length, fin, opcode)`, `None` when more
/// bytes are needed.
fn ws_header(b: &[u8]) -> anyhow::Result<Option<(usize, usize, bool, u8)>> {
    if b.len() < 2 {
        return Ok(None);
    }
    let fin = b[0] & 0x80 != 0;
    let opcode = b[0] & 0x0F;
    ensure!(b[1] & 0x80 == 0, "the server sent a masked frame");
    let (hlen, len) = match b[1] & 0x7F {
        126 => {
            let Some(x) = b.get(2..4) else {
                return Ok(None);
            };
            (4, u64::from(u16::from_be_bytes([x[0], x[1]])))
        }
        127 => {
            let Some(x) = b.get(2..10) else {
                return Ok(None);
            };
            let mut a = [0u8; 8];
            a.copy_from_slice(x);
            (10, u64::from_be_bytes(a))
        }
        n => (2, u64::from(n)),
    };
    ensure!(
        len <= WS_MAX_MESSAGE as u64,
        "a WebSocket frame of {len} bytes"
    );
    Ok(Some((hlen, len as usize, fin, opcode)))
}

/// A masked client frame (clients must mask; the key need not be secret for a benchmark).
fn ws_client_frame(opcode: u8, payload: &[u8]) -> Vec<u8> {
    let mask = [0x5a, 0x17, 0xc3, 0x9e];
    let mut out = Vec::with_capacity(payload.len() + 6);
    out.push(0x80 | opcode);
    // Control frames carry at most 125 bytes.
    out.push(0x80 | payload.len().min(125) as u8);
    out.extend_from_slice(&mask);
    out.extend(
        payload
            .iter()
            .take(125)
            .enumerate()
            .map(|(i, b)| b ^ mask[i % 4]),
    );
    out
}

/// Connects and upgrades; returns the stream and any bytes read past the handshake.
async fn ws_connect(http: SocketAddr, token: &str) -> anyhow::Result<(TcpStream, Vec<u8>)> {
    let mut s = tokio::time::timeout(IO_TIMEOUT, TcpStream::connect(http))
        .await
        .context("WebSocket connect timed out")?
        .with_context(|| format!("WebSocket connect to {http}"))?;
    s.set_nodelay(true)?;
    let req = format!(
        "GET /api/v1/stream HTTP/1.1\r\nHost: {http}\r\nUpgrade: websocket\r\n\
         Connection: Upgrade\r\nSec-WebSocket-Key: {WS_KEY}\r\nSec-WebSocket-Version: 13\r\n\
         Authorization: Bearer {token}\r\n\r\n"
    );
    s.write_all(req.as_bytes()).await?;
    let mut buf = Vec::with_capacity(4096);
    let head_end = tokio::time::timeout(IO_TIMEOUT, async {
        loop {
            if let Some(p) = find(&buf, b"\r\n\r\n") {
                return Ok(p + 4);
            }
            ensure!(buf.len() < 16 * 1024, "handshake response too long");
            let mut chunk = [0u8; 4096];
            let n = s.read(&mut chunk).await?;
            ensure!(n > 0, "connection closed during the WebSocket handshake");
            buf.extend_from_slice(&chunk[..n]);
        }
    })
    .await
    .context("WebSocket handshake timed out")??;
    let head = String::from_utf8_lossy(&buf[..head_end]);
    let status = head.lines().next().unwrap_or_default();
    ensure!(
        status.split_whitespace().nth(1) == Some("101"),
        "WebSocket upgrade refused: {status}"
    );
    ensure!(
        head.lines().any(|l| {
            l.split_once(':').is_some_and(|(k, v)| {
                k.trim().eq_ignore_ascii_case("sec-websocket-accept") && v.trim() == WS_ACCEPT
            })
        }),
        "WebSocket upgrade without the right Sec-WebSocket-Accept"
    );
    Ok((s, buf[head_end..].to_vec()))
}

/// Reads the stream until `stop`, the server's close, or an error.
async fn subscriber(
    http: SocketAddr,
    token: String,
    shared: Arc<Shared>,
    mut stop: watch::Receiver<bool>,
    ready: tokio::sync::mpsc::Sender<anyhow::Result<()>>,
) -> SubscriberResult {
    let mut res = SubscriberResult {
        report: SubscriberReport::default(),
        latency: Histogram::new(),
        epoch_latency: Histogram::new(),
    };
    let (mut s, leftover) = match ws_connect(http, &token).await {
        Ok(x) => {
            let _ = ready.send(Ok(())).await;
            x
        }
        Err(e) => {
            res.report.error = Some(format!("{e:#}"));
            let _ = ready.send(Err(e)).await;
            return res;
        }
    };
    drop(ready);
    if let Err(e) = read_stream(&mut s, leftover, &shared, &mut stop, &mut res).await {
        res.report.error = Some(format!("{e:#}"));
    }
    let _ = tokio::time::timeout(Duration::from_millis(200), async {
        s.write_all(&ws_client_frame(0x8, &1000u16.to_be_bytes()))
            .await
    })
    .await;
    res
}

async fn read_stream(
    s: &mut TcpStream,
    leftover: Vec<u8>,
    shared: &Shared,
    stop: &mut watch::Receiver<bool>,
    res: &mut SubscriberResult,
) -> anyhow::Result<()> {
    let mut buf = vec![0u8; 256 * 1024];
    let (mut start, mut end) = (0usize, leftover.len());
    buf[..end].copy_from_slice(&leftover);
    // A fragmented message being reassembled (the server does not fragment; handled anyway).
    let mut partial: Option<Vec<u8>> = None;
    let mut recv_us = shared.now_us();
    loop {
        // Parse every complete frame in the buffer.
        while let Some((hlen, len, fin, opcode)) = ws_header(&buf[start..end])? {
            if end - start < hlen + len {
                break;
            }
            let payload = &buf[start + hlen..start + hlen + len];
            match opcode {
                0x1 | 0x2 if fin => res.on_message(payload, recv_us, shared),
                0x1 | 0x2 => partial = Some(payload.to_vec()),
                0x0 => {
                    let Some(p) = partial.as_mut() else {
                        bail!("a continuation frame without a message");
                    };
                    p.extend_from_slice(payload);
                    ensure!(p.len() <= WS_MAX_MESSAGE, "a WebSocket message too large");
                    if fin && let Some(p) = partial.take() {
                        res.on_message(&p, recv_us, shared);
                    }
                }
                0x8 => return Ok(()),
                0x9 => {
                    let pong = ws_client_frame(0xA, payload);
                    s.write_all(&pong).await?;
                }
                _ => {}
            }
            start += hlen + len;
        }
        if start == end {
            (start, end) = (0, 0);
        } else if start > buf.len() / 2 || end == buf.len() {
            buf.copy_within(start..end, 0);
            (start, end) = (0, end - start);
        }
        if end == buf.len() {
            let grown = (buf.len() * 2).min(WS_MAX_MESSAGE + 16);
            ensure!(
                grown > buf.len(),
                "a WebSocket frame larger than the buffer"
            );
            buf.resize(grown, 0);
        }
        tokio::select! {
            r = s.read(&mut buf[end..]) => {
                let n = r.context("WebSocket read")?;
                if n == 0 {
                    bail!("the server closed the connection without a close frame");
                }
                // One time stamp per read: the messages of one read arrived together.
                recv_us = shared.now_us();
                end += n;
            }
            _ = stop.changed() => return Ok(()),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// /metrics and /proc

/// `GET path` over HTTP/1.1, the body as text.
async fn http_get(http: SocketAddr, path: &str) -> anyhow::Result<String> {
    let fut = async {
        let mut s = TcpStream::connect(http).await?;
        let req = format!("GET {path} HTTP/1.1\r\nHost: {http}\r\nConnection: close\r\n\r\n");
        s.write_all(req.as_bytes()).await?;
        let mut raw = Vec::new();
        s.read_to_end(&mut raw).await?;
        anyhow::Ok(raw)
    };
    let raw = tokio::time::timeout(IO_TIMEOUT, fut)
        .await
        .with_context(|| format!("GET {path} timed out"))?
        .with_context(|| format!("GET http://{http}{path}"))?;
    let split = find(&raw, b"\r\n\r\n").context("HTTP response without a header end")?;
    let head = String::from_utf8_lossy(&raw[..split]);
    let status = head.lines().next().unwrap_or_default();
    ensure!(
        status.split_whitespace().nth(1) == Some("200"),
        "GET {path}: {status}"
    );
    let body = &raw[split + 4..];
    let chunked = head.lines().any(|l| {
        l.split_once(':').is_some_and(|(k, v)| {
            k.trim().eq_ignore_ascii_case("transfer-encoding") && v.trim() == "chunked"
        })
    });
    let body = if chunked {
        dechunk(body)?
    } else {
        body.to_vec()
    };
    String::from_utf8(body).context("response body is not UTF-8")
}

/// Decodes a chunked HTTP body.
fn dechunk(mut b: &[u8]) -> anyhow::Result<Vec<u8>> {
    let mut out = Vec::new();
    loop {
        let line = find(b, b"\r\n").context("bad chunked body")?;
        let size_text = std::str::from_utf8(&b[..line])?;
        let size_text = size_text.split(';').next().unwrap_or_default().trim();
        let size = usize::from_str_radix(size_text, 16).context("bad chunk size")?;
        b = &b[line + 2..];
        if size == 0 {
            return Ok(out);
        }
        ensure!(b.len() >= size + 2, "truncated chunked body");
        out.extend_from_slice(&b[..size]);
        b = &b[size + 2..];
    }
}

/// Prometheus text: series (name with labels) -> value; comments skipped.
fn parse_metrics(text: &str) -> BTreeMap<String, f64> {
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .filter_map(|l| {
            let (series, value) = l.rsplit_once(' ')?;
            Some((series.trim().to_owned(), value.trim().parse().ok()?))
        })
        .collect()
}

async fn scrape(http: SocketAddr) -> anyhow::Result<BTreeMap<String, f64>> {
    Ok(parse_metrics(&http_get(http, "/metrics").await?))
}

/// The value of the `reason` label of a series.
fn reason_label(series: &str) -> String {
    series
        .split_once("reason=\"")
        .and_then(|(_, r)| r.split_once('"'))
        .map_or_else(|| "unlabelled".to_owned(), |(r, _)| r.to_owned())
}

fn counter_deltas(before: &BTreeMap<String, f64>, after: &BTreeMap<String, f64>) -> ServerCounters {
    let mut c = ServerCounters::default();
    for (series, &v) in after {
        let name = series.split('{').next().unwrap_or(series);
        if !name.starts_with("belfry_") {
            continue;
        }
        if !name.ends_with("_total") {
            c.after.insert(series.clone(), v);
            continue;
        }
        let d = (v - before.get(series).copied().unwrap_or(0.0))
            .max(0.0)
            .round() as u64;
        match name {
            "belfry_datagrams_received_total" => c.datagrams_received += d,
            "belfry_frames_received_total" => c.frames_received += d,
            "belfry_estimates_total" => c.estimates += d,
            "belfry_ws_dropped_total" => c.ws_dropped += d,
            "belfry_store_dropped_total" | "belfry_store_rows_dropped_total" => {
                c.store_dropped += d;
            }
            "belfry_store_rows_written_total" if series.contains("table=\"positions\"") => {
                c.store_rows_written += d;
            }
            "belfry_datagrams_dropped_total" if d > 0 => {
                *c.datagrams_dropped.entry(reason_label(series)).or_default() += d;
            }
            "belfry_frames_dropped_total" if d > 0 => {
                *c.frames_dropped.entry(reason_label(series)).or_default() += d;
            }
            _ if d > 0 => {
                c.other.insert(series.clone(), d);
            }
            _ => {}
        }
    }
    c
}

/// USER_HZ, the unit of `/proc/*/stat` times: 100 on every Linux architecture we run on.
const CLOCK_TICKS_PER_S: f64 = 100.0;

/// User + system CPU time of a process, seconds.
fn proc_cpu_s(pid: &str) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (field 2) may contain spaces; fields after it are plain.
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = f.get(11)?.parse().ok()?;
    let stime: f64 = f.get(12)?.parse().ok()?;
    Some((utime + stime) / CLOCK_TICKS_PER_S)
}

/// A `/proc/PID/status` field in kB, as MB.
fn proc_status_mb(pid: u32, field: &str) -> Option<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with(field))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

// ---------------------------------------------------------------------------------------------
// The run

fn validate(args: &LoadgenArgs) -> anyhow::Result<()> {
    ensure!(
        (1..=1_000_000).contains(&args.tags),
        "--tags must be 1 to 1,000,000"
    );
    // Epochs 1/R apart must not fall into one epoch window (0.05 s in the written file).
    ensure!(
        args.rate_hz.is_finite() && args.rate_hz > 0.0 && args.rate_hz <= 15.0,
        "--rate-hz must be in (0, 15]"
    );
    ensure!(
        (3..=belfry_core::tracker::MAX_EPOCH_RANGES).contains(&args.anchors),
        "--anchors must be 3 to {}",
        belfry_core::tracker::MAX_EPOCH_RANGES
    );
    ensure!(
        args.size_m.is_finite() && args.size_m >= 1.0 && args.size_m <= 1_000.0,
        "--size-m must be 1 to 1000"
    );
    ensure!(
        args.duration.is_finite() && args.duration > 0.0 && args.duration <= MAX_DURATION_S,
        "--duration must be in (0, {MAX_DURATION_S}] seconds"
    );
    ensure!(
        (1..=64).contains(&args.gateways),
        "--gateways must be 1 to 64"
    );
    ensure!(args.subscribers <= 100, "--subscribers must be at most 100");
    // The token goes into an HTTP header line and the facility file.
    ensure!(
        !args.token.is_empty() && args.token.chars().all(|c| c.is_ascii_graphic()),
        "--token must be printable ASCII without spaces"
    );
    ensure!(
        args.subscribers == 0 || args.http.is_some(),
        "--subscribers needs --http"
    );
    ensure!(
        args.slice_ms.is_finite() && (0.1..=100.0).contains(&args.slice_ms),
        "--slice-ms must be 0.1 to 100"
    );
    ensure!(
        args.reorder_window_s.is_finite() && args.reorder_window_s >= 0.0,
        "--reorder-window-s must be zero or positive"
    );
    ensure!(
        args.settle_s.is_finite() && (0.0..=120.0).contains(&args.settle_s),
        "--settle-s must be 0 to 120"
    );
    Ok(())
}

/// Writes the facility file (if asked) and runs the load (if `--server` is given); prints the
/// report as JSON on standard output and a one-line summary on standard error.
///
/// # Errors
/// Invalid arguments, a facility file that cannot be written, sockets that cannot be bound,
/// or subscribers that cannot connect. A server that drops or stops answering is not an
/// error: the report says what was lost.
pub fn run(args: &LoadgenArgs) -> anyhow::Result<LoadReport> {
    validate(args)?;
    GatewayKey::from_hex(&args.key_hex).map_err(|e| anyhow::anyhow!("--key-hex: {e}"))?;
    let world = World::new(args)?;
    let gateways = gateway_ids(args)?;
    let mut report = LoadReport {
        facility_written: None,
        run: None,
    };
    if let Some(path) = &args.write_facility {
        write_facility(path, &world.facility_toml(args, &gateways))?;
        report.facility_written = Some(path.clone());
    }
    if let Some(server) = args.server {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .context("tokio runtime")?;
        let r = rt.block_on(drive(args, server, world, gateways))?;
        eprintln!(
            "loadgen: {} frames/s sent, {} estimates expected, server counted {}; \
             latency p50 {:.2} ms p99 {:.2} ms; loss_free={}",
            r.sender.frames_per_s.round(),
            r.expected_estimates,
            r.server.as_ref().map_or(0, |s| s.estimates),
            r.latency_ms.p50,
            r.latency_ms.p99,
            r.loss_free
        );
        report.run = Some(r);
    }
    let json = serde_json::to_string_pretty(&report).context("report")?;
    println!("{json}");
    Ok(report)
}

fn write_facility(path: &Path, text: &str) -> anyhow::Result<()> {
    // Validate with the server's own parser: the file is useless if `serve` refuses it.
    Facility::from_toml(text).context("the generated facility does not validate")?;
    std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))
}

async fn drive(
    args: &LoadgenArgs,
    server: SocketAddr,
    world: World,
    gateways: Vec<GatewayId>,
) -> anyhow::Result<RunReport> {
    let key = GatewayKey::from_hex(&args.key_hex).map_err(|e| anyhow::anyhow!("--key-hex: {e}"))?;
    let uplinks = gateways
        .into_iter()
        .map(|id| Uplink::new(id, key.clone(), server))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let before = match args.http {
        Some(h) => Some(
            scrape(h)
                .await
                .context("scraping /metrics before the run")?,
        ),
        None => None,
    };

    // Subscribers first, so that they see the first estimate.
    let shared = Arc::new(Shared::new(args.tags, args.rate_hz, args.reorder_window_s));
    let (stop_tx, stop_rx) = watch::channel(false);
    let mut subs = Vec::new();
    if let Some(http) = args.http {
        let (ready_tx, mut ready_rx) = tokio::sync::mpsc::channel(args.subscribers.max(1));
        for _ in 0..args.subscribers {
            subs.push(tokio::spawn(subscriber(
                http,
                args.token.clone(),
                Arc::clone(&shared),
                stop_rx.clone(),
                ready_tx.clone(),
            )));
        }
        drop(ready_tx);
        for _ in 0..args.subscribers {
            match ready_rx.recv().await {
                Some(Ok(())) => {}
                Some(Err(e)) => return Err(e.context("a WebSocket subscriber")),
                None => bail!("a WebSocket subscriber ended before connecting"),
            }
        }
        // The server subscribes a socket to the stream only after the upgrade; wait until its
        // gauge shows ours (bounded) so that no early estimate is missed.
        let deadline = Instant::now() + Duration::from_secs(3);
        while args.subscribers > 0 && Instant::now() < deadline {
            let m = scrape(http).await?;
            if m.get("belfry_ws_subscribers").copied().unwrap_or(0.0) >= args.subscribers as f64 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    let pid = args.server_pid.map(|p| p.to_string());
    let cpu_before = pid.as_deref().and_then(proc_cpu_s);
    let self_cpu_before = proc_cpu_s("self");
    let stop = Arc::new(AtomicBool::new(false));
    let sender = {
        let shared = Arc::clone(&shared);
        let stop = Arc::clone(&stop);
        let args = SenderArgs::from(args);
        std::thread::Builder::new()
            .name("loadgen-uplink".into())
            .spawn(move || send_load(&args, &world, &shared, uplinks, &stop))
            .context("spawn the uplink thread")?
    };
    let started = Instant::now();

    // Sample the server's memory while the uplink runs.
    let mut rss_max_mb: f64 = 0.0;
    while !sender.is_finished() {
        if let Some(p) = args.server_pid
            && let Some(mb) = proc_status_mb(p, "VmRSS:")
        {
            rss_max_mb = rss_max_mb.max(mb);
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let sent = match sender.join() {
        Ok(r) => r?,
        Err(_) => bail!("the uplink thread panicked"),
    };
    let load_wall_s = started.elapsed().as_secs_f64();
    let cpu_at_load_end = pid.as_deref().and_then(proc_cpu_s);
    let expected = sent.epochs;

    // Settle: wait (bounded) until the server has counted, stored and streamed everything.
    let settle_deadline = Instant::now() + Duration::from_secs_f64(args.settle_s);
    let mut last_change = Instant::now();
    let mut last_seen = (0.0, 0.0);
    if let (Some(http), Some(before)) = (args.http, &before) {
        while Instant::now() < settle_deadline {
            if let Some(p) = args.server_pid
                && let Some(mb) = proc_status_mb(p, "VmRSS:")
            {
                rss_max_mb = rss_max_mb.max(mb);
            }
            let m = scrape(http).await?;
            let delta =
                |k: &str| m.get(k).copied().unwrap_or(0.0) - before.get(k).copied().unwrap_or(0.0);
            let est = delta("belfry_estimates_total");
            let rows = delta("belfry_store_rows_written_total{table=\"positions\"}");
            if (est, rows) != last_seen {
                last_seen = (est, rows);
                last_change = Instant::now();
            }
            if est >= expected as f64 && rows >= est {
                // Give the WebSocket messages a moment to arrive after the count.
                tokio::time::sleep(Duration::from_millis(300)).await;
                break;
            }
            // Nothing moved for a while after the silence timer had its chance: done.
            if last_change.elapsed() > Duration::from_secs(3) {
                break;
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    } else {
        tokio::time::sleep(Duration::from_secs_f64(args.settle_s.min(2.0))).await;
    }
    let wall_s = started.elapsed().as_secs_f64();
    let cpu_after = pid.as_deref().and_then(proc_cpu_s);
    let self_cpu_after = proc_cpu_s("self");

    let _ = stop_tx.send(true);
    let mut subscribers = Vec::new();
    let mut latency = Histogram::new();
    let mut epoch_latency = Histogram::new();
    for h in subs {
        match h.await {
            Ok(r) => {
                latency.merge(&r.latency);
                epoch_latency.merge(&r.epoch_latency);
                subscribers.push(r.report);
            }
            Err(e) => subscribers.push(SubscriberReport {
                error: Some(format!("subscriber task failed: {e}")),
                ..SubscriberReport::default()
            }),
        }
    }
    let server = match (args.http, &before) {
        (Some(http), Some(before)) => Some(counter_deltas(before, &scrape(http).await?)),
        _ => None,
    };
    let server_process = args.server_pid.map(|p| {
        let cpu_s = match (cpu_before, cpu_after) {
            (Some(a), Some(b)) => b - a,
            _ => 0.0,
        };
        let positions = server.as_ref().map_or(0, |s| s.estimates);
        let load_cpu_s = match (cpu_before, cpu_at_load_end) {
            (Some(a), Some(b)) => b - a,
            _ => 0.0,
        };
        ProcessReport {
            pid: p,
            cpu_s,
            cores: cpu_s / wall_s,
            load_cores: load_cpu_s / load_wall_s,
            cpu_ms_per_1000_positions: (positions > 0)
                .then(|| cpu_s * 1e3 / (positions as f64 / 1e3)),
            rss_max_mb,
            rss_hwm_mb: proc_status_mb(p, "VmHWM:").unwrap_or(0.0),
        }
    });
    let loadgen_cpu_s = match (self_cpu_before, self_cpu_after) {
        (Some(a), Some(b)) => Some(b - a),
        _ => None,
    };
    let problems = check(&sent, expected, &subscribers, server.as_ref());
    Ok(RunReport {
        load: LoadSpec {
            tags: args.tags,
            rate_hz: args.rate_hz,
            anchors: args.anchors,
            duration_s: args.duration,
            gateways: args.gateways,
            subscribers: args.subscribers,
            frames_per_s: args.tags as f64 * args.rate_hz * args.anchors as f64,
            positions_per_s: args.tags as f64 * args.rate_hz,
        },
        sender: sent,
        expected_estimates: expected,
        subscribers,
        latency_ms: latency.report(),
        epoch_latency_ms: epoch_latency.report(),
        server,
        server_process,
        loadgen_cpu_s,
        wall_s,
        loss_free: problems.is_empty(),
        problems,
    })
}

/// The checks of "without loss", from the server's own counters and the subscribers'.
fn check(
    sent: &SenderReport,
    expected: u64,
    subscribers: &[SubscriberReport],
    server: Option<&ServerCounters>,
) -> Vec<String> {
    let mut p = Vec::new();
    if sent.frames_abandoned > 0 {
        p.push(format!(
            "the uplink abandoned {} frames (in-flight window full)",
            sent.frames_abandoned
        ));
    }
    if sent.unacked_at_end > 0 {
        p.push(format!(
            "{} datagrams never acknowledged",
            sent.unacked_at_end
        ));
    }
    match server {
        None => p.push("no --http: the server's counters were not checked".into()),
        Some(s) => {
            if s.frames_received != sent.frames_sent {
                p.push(format!(
                    "server received {} frames of {} sent",
                    s.frames_received, sent.frames_sent
                ));
            }
            for (reason, n) in &s.frames_dropped {
                p.push(format!("server dropped {n} frames: {reason}"));
            }
            for (reason, n) in &s.datagrams_dropped {
                if reason != "duplicate" {
                    p.push(format!("server dropped {n} datagrams: {reason}"));
                }
            }
            if s.estimates != expected {
                p.push(format!(
                    "server counted {} estimates, {expected} epochs sent",
                    s.estimates
                ));
            }
            if s.store_rows_written != s.estimates {
                p.push(format!(
                    "server stored {} rows of {} estimates",
                    s.store_rows_written, s.estimates
                ));
            }
            if s.store_dropped > 0 {
                p.push(format!("server's store dropped {}", s.store_dropped));
            }
            if s.ws_dropped > 0 {
                p.push(format!(
                    "server dropped {} WebSocket messages",
                    s.ws_dropped
                ));
            }
        }
    }
    for (i, r) in subscribers.iter().enumerate() {
        if r.estimates != expected {
            p.push(format!(
                "subscriber {i} received {} estimates of {expected}",
                r.estimates
            ));
        }
        if let Some(e) = &r.error {
            p.push(format!("subscriber {i}: {e}"));
        }
    }
    p
}

/// The arguments the uplink thread needs, owned (the thread outlives the borrow of `args`).
#[derive(Debug, Clone)]
struct SenderArgs {
    tags: usize,
    rate_hz: f64,
    anchors: usize,
    duration: f64,
    slice_ms: f64,
    resend_ms: u64,
}

impl From<&LoadgenArgs> for SenderArgs {
    fn from(a: &LoadgenArgs) -> Self {
        Self {
            tags: a.tags,
            rate_hz: a.rate_hz,
            anchors: a.anchors,
            duration: a.duration,
            slice_ms: a.slice_ms,
            resend_ms: a.resend_ms,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser, Debug)]
    struct Cli {
        #[command(flatten)]
        args: LoadgenArgs,
    }

    fn args(extra: &[&str]) -> LoadgenArgs {
        let mut argv = vec!["loadgen"];
        argv.extend_from_slice(extra);
        Cli::parse_from(argv).args
    }

    #[test]
    fn the_written_facility_validates_and_matches_the_ranges() {
        let a = args(&["--anchors", "5", "--tags", "3", "--gateways", "2"]);
        let world = World::new(&a).unwrap();
        let ids = gateway_ids(&a).unwrap();
        let f = Facility::from_toml(&world.facility_toml(&a, &ids)).unwrap();
        assert_eq!(f.anchors.len(), 5);
        assert_eq!(f.gateways.len(), 2);
        assert_eq!(f.gateways[1].id.as_str(), "G1-2");
        assert_eq!(f.tracking.reorder_window_s, 0.0);
        assert_eq!(
            f.auth.unwrap().read_tokens,
            vec!["belfry-loadgen".to_owned()]
        );
        for (cfg, (id, p)) in f.anchors.iter().zip(&world.anchors) {
            assert_eq!(&cfg.id, id);
            assert_eq!(cfg.position, *p);
        }
        // Tags stay inside the square and move at walking pace.
        for i in 0..3 {
            let d0 = world.distance_m(i, 0.0, 0);
            let d1 = world.distance_m(i, 0.1, 0);
            assert!(d0 > 2.0 && d0 < 30.0 * 2f64.sqrt() + 1.0, "{d0}");
            assert!((d1 - d0).abs() <= TAG_SPEED_MPS * 0.1 + 1e-9);
        }
    }

    #[test]
    fn epochs_never_straddle_two_datagrams() {
        let a = args(&["--tags", "10"]);
        let world = World::new(&a).unwrap();
        let key = GatewayKey::from_hex(DEFAULT_KEY_HEX).unwrap();
        let server: SocketAddr = "127.0.0.1:9".parse().unwrap();
        let mut u = Uplink::new(GatewayId::new("G1").unwrap(), key, server).unwrap();
        for k in 0..40u64 {
            let frames: Vec<Frame> = (0..4)
                .map(|j| Frame {
                    t: 1.0 + k as f64,
                    tag: world.tags[0].clone(),
                    gateway: None,
                    body: Body::Range {
                        anchor: world.anchors[j].0.clone(),
                        distance_m: 1.0,
                    },
                })
                .collect();
            let mut b = DatagramBuilder::new(GatewayId::new("G1").unwrap(), 1);
            let empty = b.encoded_len();
            b.try_push(&frames[0]).unwrap();
            assert_eq!(b.encoded_len() - empty, range_frame_len(&frames[0]));
            u.push_epoch(&frames, 0, k).unwrap();
        }
        u.flush();
        assert!(u.queue.len() >= 3);
        for q in &u.queue {
            assert_eq!(q.builder.len(), 4 * q.epochs.len(), "whole epochs only");
        }
    }

    #[test]
    fn schedule_times_map_back_to_their_epochs() {
        let s = Shared::new(5_000, 10.0, 0.0);
        assert_eq!(s.closing_offset, 1);
        for (i, k) in [(0usize, 0u64), (4_999, 0), (1_234, 77), (17, 20_000_000)] {
            let t = s.t0_unix + s.epoch_offset_s(i, k);
            assert_eq!(s.epoch_of(i, t), Some(k), "tag {i} epoch {k}");
            s.record(i, k, 123_456);
            assert_eq!(s.sent_us(i, k), Some(123_456));
            assert_eq!(
                s.sent_us(i, k + RING as u64),
                None,
                "another epoch, same slot"
            );
        }
        assert_eq!(s.epoch_of(3, s.t0_unix + 0.05), None, "between two epochs");
        let tag = format!("T{:05}", 42);
        assert_eq!(s.tag_index(tag.as_bytes()), Some(42));
        assert_eq!(s.tag_index(b"T5000"), None);
        assert_eq!(s.tag_index(b"T99999"), None);
        assert_eq!(s.tag_index(b"X00001"), None);
        // A 0.2 s reorder window at 10 Hz: epoch k is closed by epoch k + 3.
        assert_eq!(Shared::new(1, 10.0, 0.2).closing_offset, 3);
        assert_eq!(Shared::new(1, 10.0, 0.15).closing_offset, 3);
    }

    #[test]
    fn estimates_are_read_without_a_json_parser() {
        let msg =
            br#"{"tag":"T00042","t":1700000000.125,"x":1.0,"y":2.0,"z":1.0,"cov":[1,0,0,1,0,1]}"#;
        let (tag, t) = tag_and_t(msg).unwrap();
        assert_eq!(tag, b"T00042");
        assert_eq!(t, 1_700_000_000.125);
        assert_eq!(tag_and_t(b"{\"tag\":\"T1\"}"), None);
        assert_eq!(tag_and_t(b"garbage"), None);
        assert_eq!(lagged(br#"{"type":"lagged","dropped":17}"#), Some(17));
        assert_eq!(lagged(br#"{"type":"lagged","dropped": 5 }"#), Some(5));
        assert_eq!(lagged(msg), None);
    }

    #[test]
    fn websocket_headers_of_every_length_form() {
        assert_eq!(ws_header(&[0x81]).unwrap(), None);
        assert_eq!(ws_header(&[0x81, 5]).unwrap(), Some((2, 5, true, 1)));
        assert_eq!(ws_header(&[0x01, 126, 0x01]).unwrap(), None);
        assert_eq!(
            ws_header(&[0x01, 126, 0x01, 0x00]).unwrap(),
            Some((4, 256, false, 1))
        );
        let mut long = vec![0x82, 127];
        long.extend_from_slice(&70_000u64.to_be_bytes());
        assert_eq!(ws_header(&long).unwrap(), Some((10, 70_000, true, 2)));
        assert!(ws_header(&[0x81, 0x85]).is_err(), "a masked server frame");
        let mut huge = vec![0x82, 127];
        huge.extend_from_slice(&u64::MAX.to_be_bytes());
        assert!(ws_header(&huge).is_err());
        let pong = ws_client_frame(0xA, b"hi");
        assert_eq!(pong[..2], [0x8A, 0x82]);
        assert_eq!(pong[6] ^ pong[2], b'h');
        assert_eq!(pong[7] ^ pong[3], b'i');
    }

    #[test]
    fn histogram_quantiles_are_bucket_upper_edges() {
        let mut h = Histogram::new();
        for us in 1..=1_000 {
            h.add(us);
        }
        let r = h.report();
        assert_eq!(r.count, 1_000);
        // 500 µs lies in [500, 510): the upper edge is reported.
        assert_eq!(r.p50, 0.51);
        assert_eq!(r.p90, 0.91);
        assert_eq!(r.max, 1.0);
        let mut g = Histogram::new();
        g.add(25_500);
        g.add(2_000_000);
        h.merge(&g);
        assert_eq!(h.quantile_ms(1.0), 2_000.0);
        assert_eq!(Histogram::upper_us(Histogram::bucket(25_500)), 26_000);
        assert_eq!(Histogram::bucket(u64::MAX), HIST_BUCKETS - 1);
        assert_eq!(h.report().share_over_10ms, 2.0 / 1_002.0);
    }

    #[test]
    fn metrics_text_and_counter_deltas() {
        let before = parse_metrics(
            "# TYPE belfry_frames_received_total counter\nbelfry_frames_received_total 10\n",
        );
        let after = parse_metrics(
            "belfry_frames_received_total 110\n\
             belfry_frames_dropped_total{reason=\"late\"} 3\n\
             belfry_datagrams_dropped_total{reason=\"duplicate\"} 2\n\
             belfry_store_rows_written_total{table=\"positions\"} 25\n\
             belfry_store_rows_written_total{table=\"frames\"} 99\n\
             belfry_estimates_total 25\n\
             belfry_store_batch_rows{quantile=\"0.5\"} 12.5\n",
        );
        let c = counter_deltas(&before, &after);
        assert_eq!(c.frames_received, 100);
        assert_eq!(c.frames_dropped.get("late"), Some(&3));
        assert_eq!(c.datagrams_dropped.get("duplicate"), Some(&2));
        assert_eq!(c.store_rows_written, 25);
        assert_eq!(c.estimates, 25);
        assert_eq!(
            c.after.get("belfry_store_batch_rows{quantile=\"0.5\"}"),
            Some(&12.5)
        );
        assert_eq!(
            dechunk(b"5\r\nhello\r\n1;x=y\r\n!\r\n0\r\n\r\n").unwrap(),
            b"hello!"
        );
        assert!(dechunk(b"9\r\nhello\r\n").is_err());
    }

    #[test]
    fn arguments_are_bounded() {
        assert!(validate(&args(&["--duration", "601"])).is_err());
        assert!(validate(&args(&["--anchors", "2"])).is_err());
        assert!(validate(&args(&["--rate-hz", "0"])).is_err());
        assert!(
            validate(&args(&["--subscribers", "2"])).is_err(),
            "needs --http"
        );
        assert!(validate(&args(&[])).is_ok());
    }

    /// The whole tool against a real server in this process: every epoch is acknowledged,
    /// counted, and streamed to every subscriber. (The store's row count is not asserted:
    /// the metrics recorder is process-wide and other tests may write rows meanwhile.)
    #[test]
    fn a_short_run_against_a_real_server_loses_nothing() {
        let dir = std::env::temp_dir().join(format!(
            "belfry-loadgen-test-{}-{}",
            std::process::id(),
            SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos())
        ));
        std::fs::create_dir_all(&dir).unwrap();
        let db = dir.join("t.db").display().to_string();
        let facility_args = args(&["--db", &db]);
        let world = World::new(&facility_args).unwrap();
        let ids = gateway_ids(&facility_args).unwrap();
        let facility = Facility::from_toml(&world.facility_toml(&facility_args, &ids)).unwrap();

        let (addr_tx, addr_rx) = std::sync::mpsc::channel();
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let server = std::thread::spawn(move || {
            let rt = tokio::runtime::Runtime::new().unwrap();
            rt.block_on(async move {
                let opts = crate::app::ServeOptions {
                    workers: 2,
                    ..Default::default()
                };
                let app = crate::app::App::build(facility, opts).await.unwrap();
                addr_tx
                    .send((app.http_addr().unwrap(), app.udp_addr().unwrap()))
                    .unwrap();
                app.run_until_stopped(async {
                    let _ = stop_rx.await;
                })
                .await
                .unwrap();
            });
        });
        let (http, udp) = addr_rx.recv_timeout(Duration::from_secs(20)).unwrap();
        let (http, udp) = (http.to_string(), udp.to_string());
        let a = args(&[
            "--server",
            &udp,
            "--http",
            &http,
            "--tags",
            "20",
            "--rate-hz",
            "10",
            "--duration",
            "1",
            "--subscribers",
            "2",
            "--settle-s",
            "10",
        ]);
        let report = run(&a).unwrap();
        let _ = stop_tx.send(());
        server.join().unwrap();
        let _ = std::fs::remove_dir_all(&dir);

        let r = report.run.unwrap();
        assert_eq!(
            r.sender.epochs,
            20 * 10 + 1,
            "1 s at 10 Hz, both ends included"
        );
        assert_eq!(r.sender.frames_sent, r.sender.epochs * 4);
        assert_eq!(r.sender.datagrams_acked, r.sender.datagrams_sent);
        assert_eq!(r.sender.unacked_at_end, 0);
        let s = r.server.unwrap();
        assert_eq!(s.frames_received, r.sender.frames_sent);
        assert!(s.frames_dropped.is_empty(), "{:?}", s.frames_dropped);
        assert_eq!(s.estimates, r.expected_estimates);
        for sub in &r.subscribers {
            assert_eq!(sub.estimates, r.expected_estimates, "{sub:?}");
            assert_eq!(sub.unmatched, 0);
            // Each tag's last epoch is closed by the server's silence timer.
            assert_eq!(sub.closed_by_timer, 20);
        }
        assert_eq!(r.latency_ms.count, 2 * (r.expected_estimates - 20));
        assert!(
            r.epoch_latency_ms.p50 >= 90.0,
            "the next epoch is 100 ms later"
        );
    }
}
