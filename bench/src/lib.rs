//! belfry-loadgen: a load generator that drives a running `belfryd serve` the way a fleet of
//! gateways and dashboards would, and reports what the server sustained.
//!
//! This crate owns the whole benchmark client side, outside the production binary: the
//! synthetic facility and the facility file that matches it (`world`,
//! `--write-facility`), the paced sending thread (`sender`) that drives the
//! gateways' own sans-IO uplink (`belfry-uplink`: real authenticated datagrams over UDP,
//! `MAX_IN_FLIGHT`, acks, resends with Karn's rule), the WebSocket subscribers
//! (`subscriber`, `tokio-tungstenite`), the latency histograms
//! (`hdrhistogram`), a scrape of the server's `/metrics` before and after
//! (`metrics`, `reqwest`), and optionally the server process's CPU time and
//! resident memory from `/proc`. It never touches the server's internals: every figure is
//! what a client can observe, and "without loss" is judged from the server's own counters.
//! `scripts/bench-server.sh` runs it; `docs/performance.md` reads its JSON report.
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

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, ensure};
use belfry_core::config::Facility;
use belfry_proto::codec::GatewayKey;

use crate::report::LoadReport;
use crate::world::{World, gateway_ids};

mod drive;
mod latency;
mod metrics;
mod procfs;
pub mod report;
mod schedule;
mod sender;
mod subscriber;
mod world;

#[cfg(test)]
mod tests;

/// The design document's example key: fine for a loopback benchmark, never for a deployment.
pub(crate) const DEFAULT_KEY_HEX: &str =
    "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff";
/// Longest a run may be: the benchmark must stop by itself.
const MAX_DURATION_S: f64 = 600.0;
/// Network timeouts of the HTTP and WebSocket clients.
pub(crate) const IO_TIMEOUT: Duration = Duration::from_secs(5);

/// Arguments of `belfry-loadgen` (the flags of the former `belfryd loadgen`, unchanged).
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
    /// Zones in the written facility: a grid of about this many equal rectangles over the
    /// square (a square number gives exactly that many), so tags circling in it cross their
    /// edges and the zone engines have work (`scripts/bench-server.sh` `ZONES=`).
    #[arg(long, default_value_t = 0)]
    pub zones: usize,
    /// The subscribers also ask for every event (`?events=all`) and time them as estimates
    /// (an event carries its estimate's `t`).
    #[arg(long)]
    pub events: bool,
    /// The written facility's `tracking.nlos.method` (`etoa`, `none` or `hypotheses`).
    #[arg(long, default_value = "etoa", value_parser = ["etoa", "none", "hypotheses"])]
    pub nlos_method: String,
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
    /// Overload: this many more tags (after the --tags ones, at the same rate) during the
    /// first --burst-s seconds; `--burst-tags N --tags N` doubles the load for that time.
    #[arg(long, default_value_t = 0)]
    pub burst_tags: usize,
    /// Seconds the --burst-tags send from the start of the run.
    #[arg(long, default_value_t = 0.0)]
    pub burst_s: f64,
    /// Longest the uplink keeps sending and resending after the last epoch, seconds (default:
    /// 5 plus --burst-s): a backlog the server backpressured drains meanwhile; what is left
    /// then counts as abandoned.
    #[arg(long)]
    pub drain_s: Option<f64>,
    /// The written facility also stores every raw frame (`storage.store_frames`), so that a
    /// run can be checked frame by frame against the database.
    #[arg(long)]
    pub store_frames: bool,
}

impl LoadgenArgs {
    /// Every tag of the run: the steady ones and the burst's.
    #[must_use]
    pub fn all_tags(&self) -> usize {
        self.tags + self.burst_tags
    }
}

/// Checks the bounds of every argument.
///
/// # Errors
/// The first argument out of bounds, by its flag.
pub fn validate(args: &LoadgenArgs) -> anyhow::Result<()> {
    ensure!(
        (1..=1_000_000).contains(&args.tags),
        "--tags must be 1 to 1,000,000"
    );
    ensure!(
        args.drain_s
            .is_none_or(|d| d.is_finite() && (0.0..=600.0).contains(&d)),
        "--drain-s must be 0 to 600"
    );
    ensure!(
        args.burst_tags <= 1_000_000,
        "--burst-tags must be at most 1,000,000"
    );
    ensure!(
        args.burst_s.is_finite()
            && args.burst_s >= 0.0
            && args.burst_s <= args.duration
            && (args.burst_s > 0.0) == (args.burst_tags > 0),
        "--burst-s must be in (0, --duration] with --burst-tags, and 0 without"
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
    ensure!(args.zones <= 10_000, "--zones must be at most 10000");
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
        write_facility(path, &world.facility_toml(args, &gateways)?)?;
        report.facility_written = Some(path.clone());
    }
    if let Some(server) = args.server {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .context("tokio runtime")?;
        let r = rt.block_on(drive::drive(args, server, world, gateways))?;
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
