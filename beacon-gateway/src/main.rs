//! `belfry-gateway`: reads frames from beacon hardware (or a file, or a simulated facility)
//! and streams them to `belfryd` over authenticated UDP.
//!
//! Exit codes: 0 done (for `replay` and `simulate`: everything sent was acknowledged and
//! nothing refused), 1 error (bad settings, unreadable input), 2 usage (clap), 3
//! `replay`/`simulate` ended with frames still unacknowledged after the drain timeout, 4
//! `replay`/`simulate` delivered everything but the server refused frames (its acks report
//! how many: a time more than 60 s ahead of its clock, an hour behind, a bad frame).

use std::io::Write;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, bail};
use belfry_core::sim::{SimOptions, Simulator};
use belfry_gateway::config::GatewayFile;
use belfry_gateway::parse::{JsonLines, LineParser};
#[cfg(feature = "serial")]
use belfry_gateway::source::serial;
use belfry_gateway::source::{self, replay, simulate};
use belfry_gateway::spool::{self, Spool, SpoolConfig};
use belfry_gateway::stats::Stats;
use belfry_gateway::status;
use belfry_gateway::uplink::{self, UplinkConfig, UplinkOutcome, UplinkSettings};
use belfry_proto::GatewayId;
use belfry_proto::codec::GatewayKey;
use clap::{Parser, Subcommand};
use tokio_util::sync::CancellationToken;

/// Belfry beacon gateway.
#[derive(Parser, Debug)]
#[command(name = "belfry-gateway", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Read frames (one JSON object per line) from a serial port.
    #[cfg(feature = "serial")]
    Serial {
        /// Serial device (a stable /dev/serial/by-id/... path survives re-plugging).
        #[arg(long, value_name = "PATH")]
        port: Option<PathBuf>,
        /// Baud rate.
        #[arg(long, value_name = "N")]
        baud: Option<u32>,
        /// Line format of the hardware.
        #[arg(long, value_enum, default_value_t = LineFormat::Json)]
        format: LineFormat,
        #[command(flatten)]
        common: Common,
    },
    /// Receive frames (lines of JSON per datagram) on a UDP socket.
    Udp {
        /// Listen address, e.g. 0.0.0.0:7800.
        #[arg(long, value_name = "ADDR")]
        listen: Option<String>,
        /// Accept datagrams only from these sender IPs (repeat or comma-separate; default:
        /// any). The hardware's lines carry no authentication.
        #[arg(long, value_name = "IP", value_delimiter = ',')]
        allow_from: Vec<std::net::IpAddr>,
        /// Line format of the hardware.
        #[arg(long, value_enum, default_value_t = LineFormat::Json)]
        format: LineFormat,
        #[command(flatten)]
        common: Common,
    },
    /// Stream a recorded JSONL file into a live server; exits when all is acknowledged.
    Replay {
        /// The recording.
        #[arg(long, value_name = "FRAMES.jsonl")]
        input: PathBuf,
        /// Time scale of the spacing between frames (2: twice as fast).
        #[arg(long, default_value_t = 1.0, conflicts_with = "fast")]
        speed: f64,
        /// As fast as the uplink allows.
        #[arg(long)]
        fast: bool,
        /// Keep the recorded times instead of shifting the first frame to now.
        #[arg(long, conflicts_with = "end_now")]
        keep_time: bool,
        /// Shift the times so that the last frame is now (for --fast or --speed above 1:
        /// the server accepts frames up to an hour old but only 60 s ahead).
        #[arg(long)]
        end_now: bool,
        #[command(flatten)]
        common: Common,
    },
    /// Simulate a facility from a scenario file: to a server, or to files.
    Simulate {
        /// Scenario: a facility file with a [simulation] table.
        #[arg(long, value_name = "FILE")]
        scenario: PathBuf,
        /// Write frames here (JSONL) instead of sending them; needs --truth.
        #[arg(
            long,
            value_name = "FRAMES.jsonl",
            requires = "truth",
            conflicts_with = "server"
        )]
        out: Option<PathBuf>,
        /// Write the ground truth here (CSV t,x,y,z,tag); with --server, as it is sent.
        #[arg(long, value_name = "TRUTH.csv")]
        truth: Option<PathBuf>,
        /// Simulated seconds per second when sending (ignored with --out).
        #[arg(long, default_value_t = 1.0, conflicts_with = "fast")]
        speed: f64,
        /// Send as fast as the uplink allows (the load generator).
        #[arg(long)]
        fast: bool,
        /// Seed instead of the scenario's simulation.seed.
        #[arg(long)]
        seed: Option<u64>,
        /// Simulated seconds instead of the scenario's duration ("inf": until stopped).
        #[arg(long, value_name = "S")]
        duration: Option<f64>,
        /// Keep the scenario's start time (when sending). Otherwise real time starts now, and
        /// faster than real time (--speed, --fast) with a finite duration ends now.
        #[arg(long)]
        keep_time: bool,
        #[command(flatten)]
        common: Common,
    },
}

/// Hardware line formats: one `LineParser` each (`belfry_gateway::parse`). Vendor formats
/// are added here and in that module; everything downstream is the same.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
enum LineFormat {
    /// The JSON form of frames, one object per line (docs/protocol.md).
    Json,
}

impl LineFormat {
    fn parser(self) -> Box<dyn LineParser> {
        match self {
            LineFormat::Json => Box::new(JsonLines),
        }
    }
}

/// Options every command takes (all but `--config` can also come from that file).
#[derive(clap::Args, Debug, Default)]
struct Common {
    /// Settings file (TOML; the keys of these flags, flags win).
    #[arg(long, value_name = "FILE", env = "BELFRY_GATEWAY_CONFIG")]
    config: Option<PathBuf>,
    /// The server's UDP ingest, HOST:PORT.
    #[arg(long, value_name = "HOST:PORT", env = "BELFRY_GATEWAY_SERVER")]
    server: Option<String>,
    /// This gateway's id (the server's [[gateways]] id).
    #[arg(long, value_name = "ID", env = "BELFRY_GATEWAY_ID")]
    gateway_id: Option<String>,
    /// The gateway's HMAC key, hex (prefer the settings file or the environment: a flag is
    /// visible in the process list).
    #[arg(
        long,
        value_name = "HEX",
        env = "BELFRY_GATEWAY_KEY_HEX",
        hide_env_values = true
    )]
    key_hex: Option<String>,
    /// Longest a frame waits for its datagram to fill, milliseconds (default 10).
    #[arg(long, value_name = "MS")]
    max_delay_ms: Option<f64>,
    /// Bound of the resend buffer, MiB (default 32); beyond it the oldest frames are dropped.
    #[arg(long, value_name = "MIB")]
    buffer_mb: Option<f64>,
    /// Serve GET /status (JSON counters) here, e.g. 127.0.0.1:7710.
    #[arg(long, value_name = "ADDR")]
    status_listen: Option<String>,
    /// Log a status line every S seconds (default 10; 0: off).
    #[arg(long, value_name = "S")]
    status_interval_s: Option<f64>,
    /// Spool directory: frames the server has not acknowledged are kept here, on disk, and
    /// sent first after a restart. Default for `serial` and `udp`:
    /// $STATE_DIRECTORY/spool-ID (systemd's StateDirectory=), else
    /// $XDG_STATE_HOME/belfry-gateway/spool-ID, else ~/.local/state/belfry-gateway/spool-ID.
    /// `replay` and `simulate` spool only when this is given.
    #[arg(long, value_name = "DIR")]
    spool: Option<PathBuf>,
    /// No spool: unacknowledged frames are kept in memory only (lost if the gateway dies).
    #[arg(long, conflicts_with = "spool")]
    no_spool: bool,
    /// Bound of the spool, MiB (default 1024); when full, the oldest frames are dropped.
    #[arg(long, value_name = "MIB")]
    spool_max_mib: Option<f64>,
    /// Group-commit interval of the spool, milliseconds (default 10).
    #[arg(long, value_name = "MS")]
    spool_commit_ms: Option<f64>,
    /// How long `replay` and `simulate` keep resending at the end before giving up, seconds.
    #[arg(long, value_name = "S", default_value_t = 60.0)]
    drain_timeout_s: f64,
    /// Log as JSON lines.
    #[arg(long)]
    log_json: bool,
}

/// The resolved settings of a run.
struct Resolved {
    file: GatewayFile,
    uplink: UplinkSettings,
    status_listen: Option<String>,
    status_interval: Option<Duration>,
    /// The spool and its commit interval; `None`: memory only.
    spool: Option<(SpoolConfig, Duration)>,
}

/// Whether a subcommand spools unless told otherwise: the hardware sources do (their frames
/// exist nowhere else); `replay` and `simulate` do not (the recording or the scenario is the
/// durable copy, and a spool left behind by a test run would be sent by the next one).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SpoolDefault {
    On,
    Off,
}

/// The default spool directory of gateway `id`: systemd's `$STATE_DIRECTORY` (set by
/// `StateDirectory=`), else the XDG state directory.
fn default_spool_dir(id: &GatewayId) -> Option<PathBuf> {
    let non_empty = |v: std::ffi::OsString| (!v.is_empty()).then_some(v);
    let base = std::env::var_os("STATE_DIRECTORY")
        .and_then(non_empty)
        .and_then(|v| {
            // systemd lists several directories with ':' when the unit names several.
            v.to_str()
                .and_then(|s| s.split(':').next())
                .map(PathBuf::from)
        })
        .or_else(|| {
            std::env::var_os("XDG_STATE_HOME")
                .and_then(non_empty)
                .map(|p| PathBuf::from(p).join("belfry-gateway"))
        })
        .or_else(|| {
            std::env::var_os("HOME")
                .and_then(non_empty)
                .map(|h| PathBuf::from(h).join(".local/state/belfry-gateway"))
        })?;
    Some(base.join(format!("spool-{id}")))
}

fn resolve_spool(
    common: &Common,
    file: &GatewayFile,
    gateway: &GatewayId,
    default: SpoolDefault,
) -> anyhow::Result<Option<(SpoolConfig, Duration)>> {
    let f = file.spool.clone().unwrap_or_default();
    if common.no_spool {
        return Ok(None);
    }
    let dir = match (default, &common.spool) {
        (_, Some(dir)) => dir.clone(),
        (SpoolDefault::Off, None) => return Ok(None),
        (SpoolDefault::On, None) if f.enabled == Some(false) => return Ok(None),
        (SpoolDefault::On, None) => match f.path.clone().or_else(|| default_spool_dir(gateway)) {
            Some(d) => d,
            None => bail!(
                "no spool directory: give --spool DIR (or [spool] path), or --no-spool                  (neither STATE_DIRECTORY, XDG_STATE_HOME nor HOME is set)"
            ),
        },
    };
    let max_mib = positive(
        "spool_max_mib",
        common
            .spool_max_mib
            .or(f.max_mib)
            .unwrap_or((spool::DEFAULT_MAX_BYTES >> 20) as f64),
    )?;
    let commit_ms = common.spool_commit_ms.or(f.commit_ms).map_or(
        Ok(spool::DEFAULT_COMMIT_INTERVAL),
        |ms| {
            if ms.is_finite() && ms >= 0.0 {
                Ok(Duration::from_secs_f64(ms / 1000.0))
            } else {
                Err(anyhow::anyhow!(
                    "spool_commit_ms must be a non-negative number, is {ms}"
                ))
            }
        },
    )?;
    let max_bytes = (max_mib * 1024.0 * 1024.0) as u64;
    Ok(Some((SpoolConfig::new(dir, max_bytes), commit_ms)))
}

fn positive(name: &str, v: f64) -> anyhow::Result<f64> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        bail!("{name} must be a positive number, is {v}")
    }
}

fn load_file(common: &Common) -> anyhow::Result<GatewayFile> {
    match &common.config {
        Some(p) => Ok(GatewayFile::load(p)?),
        None => Ok(GatewayFile::default()),
    }
}

async fn resolve(common: &Common, spool: SpoolDefault) -> anyhow::Result<Resolved> {
    let file = load_file(common)?;
    let server = common
        .server
        .clone()
        .or_else(|| file.server.clone())
        .context("no server: give --server HOST:PORT (or `server` in the settings file)")?;
    let server: SocketAddr = tokio::net::lookup_host(&server)
        .await
        .with_context(|| format!("cannot resolve the server address {server:?}"))?
        .next()
        .with_context(|| format!("the server address {server:?} resolves to nothing"))?;
    let gateway = common
        .gateway_id
        .clone()
        .or_else(|| file.gateway_id.clone())
        .context("no gateway id: give --gateway-id ID (or `gateway_id`)")?;
    let gateway: GatewayId = gateway
        .parse()
        .with_context(|| format!("invalid gateway id {gateway:?}"))?;
    let key_hex = common
        .key_hex
        .clone()
        .or_else(|| file.key_hex.clone())
        .context("no key: give --key-hex HEX (or `key_hex`, or BELFRY_GATEWAY_KEY_HEX)")?;
    let key = GatewayKey::from_hex(key_hex.trim()).context("invalid --key-hex")?;
    let mut config = UplinkConfig::default();
    if let Some(ms) = common.max_delay_ms.or(file.max_delay_ms) {
        if !(ms.is_finite() && ms >= 0.0) {
            bail!("max_delay_ms must be a non-negative number, is {ms}");
        }
        config.max_delay = Duration::from_secs_f64(ms / 1000.0);
    }
    if let Some(mb) = common.buffer_mb.or(file.buffer_mb) {
        let mb = positive("buffer_mb", mb)?;
        config.buffer_bytes = (mb * 1024.0 * 1024.0) as usize;
    }
    let interval = common
        .status_interval_s
        .or(file.status_interval_s)
        .unwrap_or(10.0);
    if !(interval.is_finite() && interval >= 0.0) {
        bail!("status_interval_s must be a non-negative number, is {interval}");
    }
    let spool = resolve_spool(common, &file, &gateway, spool)?;
    Ok(Resolved {
        spool,
        status_listen: common
            .status_listen
            .clone()
            .or_else(|| file.status_listen.clone()),
        status_interval: (interval > 0.0).then(|| Duration::from_secs_f64(interval)),
        uplink: UplinkSettings {
            server,
            gateway,
            key,
            config,
            drain_timeout: Duration::from_secs_f64(positive(
                "--drain-timeout-s",
                common.drain_timeout_s,
            )?),
        },
        file,
    })
}

/// Starts the uplink and the status tasks; returns the frame sender and the uplink handle.
async fn start(
    r: &Resolved,
    stats: &Arc<Stats>,
    hard: &CancellationToken,
) -> anyhow::Result<(
    tokio::sync::mpsc::Sender<belfry_proto::Frame>,
    tokio::task::JoinHandle<std::io::Result<UplinkOutcome>>,
)> {
    // The spool first: a spool in use by another process fails the start before anything
    // listens, and the status endpoint shows what was recovered from the first request on.
    let spool = match &r.spool {
        Some((config, commit_interval)) => {
            let config = config.clone();
            let dir = config.dir.clone();
            // Opening reads the newest segment and may cut a torn tail: blocking I/O.
            let spool = tokio::task::spawn_blocking(move || Spool::open(config))
                .await
                .context("spool open task")?
                .with_context(|| format!("cannot open the spool {}", dir.display()))?;
            stats.set_spool(spool.counters());
            Some((spool, *commit_interval))
        }
        None => None,
    };
    if let Some(addr) = &r.status_listen {
        let listener = tokio::net::TcpListener::bind(addr)
            .await
            .with_context(|| format!("cannot listen on {addr} for the status endpoint"))?;
        let local = listener.local_addr()?;
        tracing::info!(%local, "status endpoint: GET /status");
        // A machine-readable line for scripts and tests that bind port 0.
        let mut out = std::io::stdout().lock();
        writeln!(out, "status: http://{local}/status")?;
        out.flush()?;
        tokio::spawn(status::serve(listener, stats.clone(), hard.clone()));
    }
    if let Some(period) = r.status_interval {
        tokio::spawn(status::log_every(period, stats.clone(), hard.clone()));
    }
    let (tx, rx) = tokio::sync::mpsc::channel(16_384);
    let up = match spool {
        Some((spool, commit_interval)) => tokio::spawn(uplink::run_spooled(
            r.uplink.clone(),
            spool,
            commit_interval,
            rx,
            stats.clone(),
            hard.clone(),
        )),
        None => tokio::spawn(uplink::run(
            r.uplink.clone(),
            rx,
            stats.clone(),
            hard.clone(),
        )),
    };
    Ok((tx, up))
}

/// First Ctrl-C or SIGTERM: stop the source, let the uplink drain what it holds (up to the
/// drain timeout). Second: stop the uplink too.
async fn shutdown_signal(source: CancellationToken, uplink: CancellationToken) {
    let Ok(mut term) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
    else {
        return;
    };
    for (i, token) in [source, uplink].into_iter().enumerate() {
        tokio::select! {
            r = tokio::signal::ctrl_c() => if r.is_err() { return },
            _ = term.recv() => {},
        }
        if i == 0 {
            tracing::info!("stopping: draining the uplink (signal again to quit now)");
        } else {
            tracing::info!("stopping now");
        }
        token.cancel();
    }
}

/// What a run promises about its end, for [`finish`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Ending {
    /// A hardware source (`serial`, `udp`) that runs until stopped: refused frames are
    /// warned about and counted, the exit code is about the drain only.
    Service,
    /// `replay`: success means every frame of the recording was delivered *and* taken.
    Replay,
    /// `simulate`: the same.
    Simulate,
}

/// Exit code of a `replay` or `simulate` whose frames were all acknowledged but some refused.
const EXIT_REFUSED: u8 = 4;

/// The message of a finite run whose frames the server refused, naming the count, the cause
/// and what to do about it.
fn refused_message(ending: Ending, counters: &uplink::UplinkCounters) -> String {
    use belfry_proto::codec::RefusalReason;
    let advice = match (ending, counters.refused_reason) {
        (Ending::Replay, Some(RefusalReason::TimeFuture)) => {
            "; use --end-now or pace the replay (--speed), so that no frame is ahead of the \
             server's clock"
        }
        (Ending::Replay, Some(RefusalReason::TimePast)) => {
            "; the server takes frames up to an hour old: replay without --keep-time, or at \
             most the last hour of a longer recording"
        }
        (Ending::Simulate, Some(RefusalReason::TimeFuture)) => {
            "; faster than real time, give a finite --duration (the run then ends now) and no \
             --keep-time"
        }
        (Ending::Simulate, Some(RefusalReason::TimePast)) => {
            "; with --keep-time the scenario must start within the server's last hour"
        }
        (_, Some(RefusalReason::TimeFuture | RefusalReason::TimePast)) => {
            "; check that this host's clock and the server's are synchronised"
        }
        _ => "",
    };
    format!(
        "{} of {} frames refused by the server: {}{advice}",
        counters.frames_refused,
        counters.frames_acked,
        uplink::refusal_cause(counters.refused_reason),
    )
}

/// Waits for the uplink, reports, and turns the outcome into an exit code.
async fn finish(
    up: tokio::task::JoinHandle<std::io::Result<UplinkOutcome>>,
    stats: &Stats,
    ending: Ending,
) -> anyhow::Result<ExitCode> {
    let outcome = up.await.context("uplink task")?.context("uplink")?;
    let snap = stats.snapshot();
    let spool = snap.spool.unwrap_or_default();
    tracing::info!(
        frames_read = snap.frames_read,
        malformed = snap.malformed,
        acked = outcome.counters.frames_acked,
        refused = outcome.counters.frames_refused,
        dropped = outcome.counters.frames_dropped,
        spooled = spool.frames_held,
        evicted = spool.frames_evicted,
        drained = outcome.drained,
        "gateway done"
    );
    let mut out = std::io::stdout().lock();
    writeln!(out, "summary: {}", serde_json::to_string(&snap)?)?;
    out.flush()?;
    drop(out);
    let refused = outcome.counters.frames_refused > 0 && ending != Ending::Service;
    if refused {
        eprintln!("error: {}", refused_message(ending, &outcome.counters));
    }
    Ok(if !outcome.drained {
        ExitCode::from(3)
    } else if refused {
        ExitCode::from(EXIT_REFUSED)
    } else {
        ExitCode::SUCCESS
    })
}

async fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    let stats = Arc::new(Stats::default());
    let cancel = CancellationToken::new();
    let hard = CancellationToken::new();
    tokio::spawn(shutdown_signal(cancel.clone(), hard.clone()));
    match cli.command {
        #[cfg(feature = "serial")]
        Command::Serial {
            port,
            baud,
            format,
            common,
        } => {
            let r = resolve(&common, SpoolDefault::On).await?;
            let file_serial = r.file.serial.clone().unwrap_or_default();
            let port = port
                .or(file_serial.port)
                .context("no port: give --port PATH (or [serial] port)")?;
            let baud = baud.or(file_serial.baud).unwrap_or(115_200);
            let (tx, up) = start(&r, &stats, &hard).await?;
            serial::run(
                serial::SerialSettings { port, baud },
                format.parser(),
                stats.clone(),
                tx,
                cancel.clone(),
            )
            .await;
            finish(up, &stats, Ending::Service).await
        }
        Command::Udp {
            listen,
            allow_from,
            format,
            common,
        } => {
            let r = resolve(&common, SpoolDefault::On).await?;
            let file_udp = r.file.udp.clone().unwrap_or_default();
            let listen = listen
                .or(file_udp.listen)
                .context("no listen address: give --listen ADDR (or [udp] listen)")?;
            let allow = if allow_from.is_empty() {
                file_udp.allow_from.unwrap_or_default()
            } else {
                allow_from
            };
            let socket = tokio::net::UdpSocket::bind(&listen)
                .await
                .with_context(|| format!("cannot listen on {listen}"))?;
            let mut out = std::io::stdout().lock();
            writeln!(out, "listening: udp={}", socket.local_addr()?)?;
            out.flush()?;
            drop(out);
            let (tx, up) = start(&r, &stats, &hard).await?;
            source::udp::run(
                socket,
                allow,
                move || format.parser(),
                stats.clone(),
                tx,
                cancel.clone(),
            )
            .await;
            finish(up, &stats, Ending::Service).await
        }
        Command::Replay {
            input,
            speed,
            fast,
            keep_time,
            end_now,
            common,
        } => {
            positive("--speed", speed)?;
            // Fail before connecting anything if the file is not there.
            std::fs::metadata(&input)
                .with_context(|| format!("cannot read {}", input.display()))?;
            let r = resolve(&common, SpoolDefault::Off).await?;
            let (tx, up) = start(&r, &stats, &hard).await?;
            replay::run(
                replay::ReplaySettings {
                    input: input.clone(),
                    speed,
                    fast,
                    keep_time,
                    end_now,
                },
                stats.clone(),
                tx,
                cancel.clone(),
            )
            .await
            .with_context(|| format!("cannot read {}", input.display()))?;
            finish(up, &stats, Ending::Replay).await
        }
        Command::Simulate {
            scenario,
            out,
            truth,
            speed,
            fast,
            seed,
            duration,
            keep_time,
            common,
        } => {
            positive("--speed", speed)?;
            if let Some(d) = duration
                && (d.is_nan() || d <= 0.0)
            {
                bail!("--duration must be a positive number of seconds (or inf), is {d}");
            }
            let text = std::fs::read_to_string(&scenario)
                .with_context(|| format!("cannot read {}", scenario.display()))?;
            let loaded = belfry_core::sim::Scenario::from_toml(&text)
                .with_context(|| format!("invalid scenario {}", scenario.display()))?;
            let sending = out.is_none();
            // Real time starts now. Faster than real time ends now (a backfill): the frames'
            // spacing is the simulated one, so started now they would run ahead of the clock,
            // and a server drops frames too far in its future. Endless and faster: starts now.
            let start_t = if !sending || keep_time {
                None
            } else {
                let span = duration
                    .or(loaded.simulation.as_ref().map(|s| s.duration_s))
                    .unwrap_or(f64::INFINITY);
                let real_time = !fast && (speed - 1.0).abs() < 1e-9;
                Some(if real_time || !span.is_finite() {
                    belfry_proto::time::now_unix_s()
                } else {
                    belfry_proto::time::now_unix_s() - span
                })
            };
            let options = SimOptions {
                seed,
                duration_s: duration,
                start_t,
            };
            let sim = Simulator::with_options(&loaded, &options)
                .with_context(|| format!("invalid scenario {}", scenario.display()))?;
            let truth_file = |p: &PathBuf| {
                std::fs::File::create(p).with_context(|| format!("cannot create {}", p.display()))
            };
            if let Some(out) = out {
                if !sim.end_t().is_finite() {
                    bail!("writing files needs a finite --duration");
                }
                let truth = truth.context("--out needs --truth")?;
                let mut frames_w = std::io::BufWriter::new(truth_file(&out)?);
                let mut truth_w = std::io::BufWriter::new(truth_file(&truth)?);
                let counts = simulate::write_files(sim, &mut frames_w, &mut truth_w)
                    .and_then(|c| {
                        frames_w.flush().map_err(|e| ("frames", e))?;
                        truth_w.flush().map_err(|e| ("truth", e))?;
                        Ok(c)
                    })
                    .map_err(|(which, e)| anyhow::anyhow!("cannot write the {which} file: {e}"))?;
                eprintln!(
                    "simulated: {} frames, {} truth samples",
                    counts.frames, counts.truth
                );
                return Ok(ExitCode::SUCCESS);
            }
            let truth_w: Option<Box<dyn Write + Send>> = match &truth {
                Some(p) => Some(Box::new(std::io::BufWriter::new(truth_file(p)?))),
                None => None,
            };
            let r = resolve(&common, SpoolDefault::Off).await?;
            let (tx, up) = start(&r, &stats, &hard).await?;
            let pace = if fast {
                simulate::Pace::Fast
            } else {
                simulate::Pace::Speed(speed)
            };
            let counts = simulate::stream(sim, pace, stats.clone(), tx, truth_w, cancel.clone())
                .await
                .context("cannot write the truth file")?;
            tracing::info!(
                frames = counts.frames,
                truth = counts.truth,
                "simulation ended"
            );
            finish(up, &stats, Ending::Simulate).await
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let json = match &cli.command {
        #[cfg(feature = "serial")]
        Command::Serial { common, .. } => common.log_json,
        Command::Udp { common, .. }
        | Command::Replay { common, .. }
        | Command::Simulate { common, .. } => common.log_json,
    };
    let filter = tracing_subscriber::EnvFilter::try_from_env("BELFRY_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        // Colours only for a person at a terminal: a log file, journald or a pipe gets plain
        // text (no ESC bytes to grep around).
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()));
    if json {
        builder.json().init();
    } else {
        builder.init();
    }
    let rt = match tokio::runtime::Runtime::new() {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("error: tokio runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    match rt.block_on(run(cli)) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
