//! `belfryd`: the Belfry server binary and its offline tools.

use std::io::Write;

use anyhow::Context;
use belfry_server::tools;
use clap::{Parser, Subcommand};

/// Belfry indoor localization server.
#[derive(Parser, Debug)]
#[command(name = "belfryd", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run the server: UDP ingest, tracking, SQLite store, REST and WebSocket API.
    Serve(ServeArgs),
    /// Solve single epochs of ranges (stdin: one JSON object per line, anchor id -> metres).
    Solve(tools::solve::SolveArgs),
    /// Geometry quality of an anchor layout: at one point (--at, --json) or as a floor grid.
    Plan(tools::plan::PlanArgs),
    /// Run recorded frames through the tracker; estimates to stdout, accuracy to stderr.
    Replay(tools::replay::ReplayArgs),
    /// Simulate a scenario: frames (JSONL) and ground truth (CSV).
    Simulate(tools::simulate::SimulateArgs),
    /// Accuracy of every method on simulated scenarios against ground truth (Markdown table).
    Accuracy(tools::accuracy::AccuracyArgs),
    /// The whole system at once: the server and a simulated 56-tag warehouse gateway.
    Demo(tools::demo::DemoArgs),
}

/// `belfryd serve` arguments. Each overrides the facility file; each can also come from the
/// environment (`BELFRY_...`): flags win over the environment, which wins over the file.
#[derive(clap::Args, Debug)]
struct ServeArgs {
    /// Facility file.
    #[arg(long, env = "BELFRY_CONFIG")]
    config: std::path::PathBuf,
    /// HTTP listen address (server.http_listen).
    #[arg(long, env = "BELFRY_HTTP_LISTEN")]
    http_listen: Option<String>,
    /// UDP ingest listen address (server.udp_listen).
    #[arg(long, env = "BELFRY_UDP_LISTEN")]
    udp_listen: Option<String>,
    /// SQLite file (storage.path).
    #[arg(long, env = "BELFRY_DB")]
    db: Option<String>,
    /// Pipeline workers (default: the number of cores).
    #[arg(long, env = "BELFRY_WORKERS")]
    workers: Option<usize>,
    /// Estimates a WebSocket subscriber may fall behind before it loses the oldest.
    #[arg(long, env = "BELFRY_STREAM_CAPACITY")]
    stream_capacity: Option<usize>,
    /// Log as JSON lines.
    #[arg(long, env = "BELFRY_LOG_JSON")]
    log_json: bool,
}

fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let mut facility = tools::load_facility(&args.config)?;
    // The floor plan's path is written relative to the facility file, like an include.
    let base = args.config.parent().unwrap_or(std::path::Path::new(""));
    if let Some(fp) = &mut facility.floorplan {
        fp.image = base.join(&fp.image).to_string_lossy().into_owned();
    }
    // So are the TLS certificate and key, and the MQTT broker's CA.
    let mqtt_ca = facility.mqtt.as_mut().and_then(|m| m.ca_cert.as_mut());
    for p in [
        facility.server.tls_cert.as_mut(),
        facility.server.tls_key.as_mut(),
        mqtt_ca,
    ]
    .into_iter()
    .flatten()
    {
        *p = base.join(&*p).to_string_lossy().into_owned();
    }
    if let Some(v) = args.http_listen {
        facility.server.http_listen = v;
    }
    if let Some(v) = args.udp_listen {
        facility.server.udp_listen = v;
    }
    if let Some(v) = args.db {
        facility.storage.path = v;
    }
    facility
        .validate()
        .context("settings after flags and environment")?;
    let mut opts = belfry_server::app::ServeOptions::default();
    if let Some(w) = args.workers {
        anyhow::ensure!(w >= 1, "--workers must be at least 1");
        opts.workers = w;
    }
    if let Some(c) = args.stream_capacity {
        anyhow::ensure!(c >= 1, "--stream-capacity must be at least 1");
        opts.stream_capacity = c;
    }
    let rt = tokio::runtime::Runtime::new().context("tokio runtime")?;
    rt.block_on(async move {
        let app = belfry_server::app::App::build(facility, opts).await?;
        let (http, udp) = (app.http_addr()?, app.udp_addr()?);
        // Before the listening line: a SIGTERM from then on is a graceful stop.
        let shutdown = belfry_server::app::shutdown_signal();
        tracing::info!(%http, %udp, "belfryd listening");
        // A machine-readable line for scripts and tests that bind port 0.
        let mut out = std::io::stdout().lock();
        writeln!(out, "listening: http={http} udp={udp}")?;
        out.flush()?;
        drop(out);
        app.run_until_stopped(shutdown).await
    })
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let filter = tracing_subscriber::EnvFilter::try_from_env("BELFRY_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        // Colours only for a person at a terminal: a log file, journald or a pipe gets plain
        // text (no ESC bytes to grep around).
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()));
    if matches!(&cli.command, Command::Serve(a) if a.log_json) {
        builder.json().init();
    } else {
        builder.init();
    }
    match cli.command {
        Command::Serve(args) => serve(args),
        Command::Solve(args) => {
            let stdin = std::io::stdin().lock();
            let stdout = std::io::stdout().lock();
            tools::solve::run(&args, stdin, stdout)
        }
        Command::Plan(args) => tools::plan::run(&args, std::io::stdout().lock()),
        Command::Replay(args) => {
            tools::replay::run(&args, std::io::stdout().lock(), std::io::stderr().lock())?;
            std::io::stderr().flush().context("stderr")?;
            Ok(())
        }
        Command::Simulate(args) => tools::simulate::run(&args),
        Command::Accuracy(args) => tools::accuracy::run(&args, std::io::stdout().lock()),
        Command::Demo(args) => tools::demo::run(&args),
    }
}
