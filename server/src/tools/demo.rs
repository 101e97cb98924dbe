//! `belfryd demo`: the whole system in one command, for a newcomer on a fresh clone.
//!
//! Owns nothing of its own: it starts the real server ([`crate::app::App`], a SQLite file in
//! the working directory) and, in the same process, a real simulated gateway
//! (`belfry_gateway`'s simulated source and uplink) streaming the warehouse scenario (56 tags)
//! in real time, endlessly, over authenticated UDP on loopback: the frames take exactly the
//! path a hardware gateway's take (codec, MAC, acks, ingest), not a shortcut into the
//! pipeline. The gateway key and the API tokens are random for each run, so a demo left
//! running on a shared machine is not an open door. It prints
//! `dashboard: http://ADDR/?token=TOKEN` (a read token: the page only reads) and the admin
//! token on a line of its own, and runs until Ctrl-C (or SIGTERM).

use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use belfry_core::config::{AuthConfig, GatewayConfig};
use belfry_core::sim::{Scenario, SimOptions, Simulator};
use belfry_gateway::source::simulate::{self, Pace};
use belfry_gateway::stats::Stats;
use belfry_gateway::uplink::{self, UplinkConfig, UplinkSettings};
use belfry_proto::codec::GatewayKey;
use tokio_util::sync::CancellationToken;

/// The scenario the demo runs, embedded so the binary needs no file.
pub const WAREHOUSE: &str = include_str!("../../../scenarios/warehouse.toml");
/// Its floor plan (the `[floorplan]` of the scenario), embedded too.
pub const WAREHOUSE_FLOORPLAN: &[u8] = include_bytes!("../../../scenarios/warehouse-floorplan.svg");

/// Arguments of `belfryd demo`.
#[derive(clap::Args, Debug)]
pub struct DemoArgs {
    /// HTTP listen address (the dashboard and the API).
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:8080")]
    pub listen: String,
    /// SQLite file (created in the working directory by default).
    #[arg(long, value_name = "PATH", default_value = "belfry-demo.db")]
    pub db: PathBuf,
    /// Another scenario instead of the embedded warehouse.
    #[arg(long, value_name = "FILE")]
    pub scenario: Option<PathBuf>,
    /// Simulated seconds per second.
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Stop after this many seconds (default: run until Ctrl-C).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Hours of positions and frames to keep (`storage.retention_days`): a demo left running
    /// for days should not fill the disk. 0 keeps everything.
    #[arg(long, value_name = "H", default_value_t = DEFAULT_RETENTION_HOURS)]
    pub retention_hours: f64,
}

/// The history `belfryd demo` keeps unless told otherwise, hours.
pub const DEFAULT_RETENTION_HOURS: f64 = 1.0;

fn random_hex(bytes: usize) -> anyhow::Result<String> {
    let mut buf = vec![0_u8; bytes];
    getrandom::fill(&mut buf).map_err(|e| anyhow::anyhow!("no randomness: {e}"))?;
    Ok(buf.iter().map(|b| format!("{b:02x}")).collect())
}

/// The scenario the demo runs, its facility the one the demo serves: with this run's listen
/// address, database, fresh gateway key and fresh tokens.
///
/// # Errors
/// The scenario is invalid, or no randomness is available.
pub fn demo_facility(
    scenario_text: &str,
    args: &DemoArgs,
) -> anyhow::Result<(Scenario, AuthConfig)> {
    let mut scenario = Scenario::from_toml(scenario_text).context("invalid demo scenario")?;
    let facility = &mut scenario.facility;
    facility.server.http_listen = args.listen.clone();
    // Loopback and an ephemeral port: only the in-process gateway sends here.
    facility.server.udp_listen = "127.0.0.1:0".into();
    facility.storage.path = args.db.display().to_string();
    anyhow::ensure!(
        args.retention_hours.is_finite() && args.retention_hours >= 0.0,
        "--retention-hours must be a non-negative number (0 keeps everything)"
    );
    facility.storage.retention_days =
        (args.retention_hours > 0.0).then_some(args.retention_hours / 24.0);
    let gateway = scenario
        .simulation
        .as_ref()
        .and_then(|s| s.gateway.clone())
        .or_else(|| facility.gateways.first().map(|g| g.id.clone()))
        .map_or_else(|| "demo".parse(), Ok)
        .context("the demo gateway id")?;
    facility.gateways = vec![GatewayConfig {
        id: gateway,
        key_hex: random_hex(32)?,
    }];
    let auth = AuthConfig {
        read_tokens: vec![format!("read-{}", random_hex(12)?)],
        admin_tokens: vec![format!("admin-{}", random_hex(12)?)],
    };
    facility.auth = Some(auth.clone());
    scenario.validate().context("demo settings")?;
    Ok((scenario, auth))
}

/// Runs the demo until Ctrl-C (or `--duration`).
///
/// # Errors
/// The scenario is invalid, an address cannot be bound, or the database cannot be opened.
pub fn run(args: &DemoArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.speed.is_finite() && args.speed > 0.0,
        "--speed must be a positive number"
    );
    let text = match &args.scenario {
        Some(p) => {
            std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?
        }
        None => WAREHOUSE.to_string(),
    };
    let (mut scenario, auth) = demo_facility(&text, args)?;
    // The embedded scenario's floor plan is embedded too; another scenario's is read from
    // beside that file, as `belfryd serve` does.
    let floorplan = match (&args.scenario, scenario.facility.floorplan.take()) {
        (None, Some(cfg)) => Some(
            crate::floorplan::Floorplan::check(
                bytes::Bytes::from_static(WAREHOUSE_FLOORPLAN),
                Some("image/svg+xml"),
                cfg.bounds_m,
                belfry_proto::time::now_unix_s(),
            )
            .context("the embedded floor plan")?,
        ),
        (Some(path), Some(cfg)) => {
            let base = path.parent().unwrap_or(std::path::Path::new(""));
            Some(
                crate::floorplan::Floorplan::load(&cfg, base, belfry_proto::time::now_unix_s())
                    .context("floorplan.image")?,
            )
        }
        (_, None) => None,
    };
    let rt = tokio::runtime::Runtime::new().context("tokio runtime")?;
    rt.block_on(async move {
        let gateway = scenario.facility.gateways[0].clone();
        let sim = Simulator::with_options(
            &scenario,
            &SimOptions {
                seed: None,
                duration_s: Some(args.duration.map_or(f64::INFINITY, |d| d * args.speed)),
                start_t: Some(belfry_proto::time::now_unix_s()),
            },
        )
        .context("invalid demo scenario")?;
        let tags = sim.tag_ids().count();
        let mut app =
            crate::app::App::build(scenario.facility, crate::app::ServeOptions::default())
                .await
                .with_context(|| {
                    format!(
                        "cannot start the demo server (is {} in use? try --listen 127.0.0.1:0)",
                        args.listen
                    )
                })?;
        if let Some(fp) = floorplan {
            app.set_configured_floorplan(fp);
        }
        let (http, udp) = (app.http_addr()?, app.udp_addr()?);
        let stop = CancellationToken::new();
        let server_stop = stop.clone();
        let server = tokio::spawn(app.run_until_stopped(async move {
            server_stop.cancelled().await;
        }));

        let stats = Arc::new(Stats::default());
        let (tx, rx) = tokio::sync::mpsc::channel(16_384);
        let uplink_stop = CancellationToken::new();
        let up = tokio::spawn(uplink::run(
            UplinkSettings {
                server: udp,
                gateway: gateway.id.clone(),
                key: GatewayKey::from_hex(&gateway.key_hex)?,
                config: UplinkConfig::default(),
                drain_timeout: Duration::from_secs(2),
            },
            rx,
            stats.clone(),
            uplink_stop.clone(),
        ));
        let sim_stop = CancellationToken::new();
        let source = tokio::spawn(simulate::stream(
            sim,
            Pace::Speed(args.speed),
            stats.clone(),
            tx,
            None,
            sim_stop.clone(),
        ));

        let read = &auth.read_tokens[0];
        let admin = &auth.admin_tokens[0];
        // Before the banner: a signal from then on is a graceful stop.
        let shutdown = crate::app::shutdown_signal();
        tracing::info!(%http, %udp, tags, db = %args.db.display(), "demo running");
        // One write, and a closed stdout (`belfryd demo | head -2`) is no reason to stop
        // serving.
        let banner = format!(
            "Belfry demo: {tags} simulated tags in a warehouse, stored in {}\n\
             dashboard: http://{http}/?token={read}\n\
             api: http://{http}/api/v1/tags  (Authorization: Bearer {read})\n\
             admin token (anchor, floor plan and tag registry changes; keep it out of URLs): {admin}\n\
             Ctrl-C to stop.\n",
            args.db.display()
        );
        let mut out = std::io::stdout().lock();
        if let Err(e) = out.write_all(banner.as_bytes()).and_then(|()| out.flush()) {
            tracing::warn!(error = %e, "cannot write the banner to stdout");
        }
        drop(out);

        let duration = args.duration.map(Duration::from_secs_f64);
        tokio::select! {
            () = shutdown => {}
            () = async {
                match duration {
                    Some(d) => tokio::time::sleep(d).await,
                    None => std::future::pending().await,
                }
            } => {}
        }
        tracing::info!("demo stopping");
        // Source first, then let the uplink deliver what it holds, then the server.
        sim_stop.cancel();
        let _ = source.await;
        let outcome = up.await.context("uplink task")??;
        stop.cancel();
        server.await.context("server task")??;
        tracing::info!(
            sent = outcome.counters.frames_sent,
            acked = outcome.counters.frames_acked,
            "demo stopped"
        );
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args() -> DemoArgs {
        DemoArgs {
            listen: "127.0.0.1:0".into(),
            db: "x.db".into(),
            scenario: None,
            speed: 1.0,
            duration: None,
            retention_hours: DEFAULT_RETENTION_HOURS,
        }
    }

    #[test]
    fn each_run_gets_its_own_key_and_tokens() {
        let (sa, auth_a) = demo_facility(WAREHOUSE, &args()).unwrap();
        let (sb, auth_b) = demo_facility(WAREHOUSE, &args()).unwrap();
        let (a, b) = (&sa.facility, &sb.facility);
        assert_ne!(a.gateways[0].key_hex, b.gateways[0].key_hex);
        assert_ne!(auth_a, auth_b);
        // The repository's demo key is not used: it is public.
        let shipped = belfry_core::config::Facility::from_toml(WAREHOUSE).unwrap();
        assert_ne!(a.gateways[0].key_hex, shipped.gateways[0].key_hex);
        assert_eq!(a.gateways[0].key_hex.len(), 64);
        assert!(a.server.udp_listen.starts_with("127.0.0.1:"));
        assert_eq!(a.storage.path, "x.db");
        // One hour of history by default (1/24 day), none kept forever unless asked.
        assert_eq!(a.storage.retention_days, Some(1.0 / 24.0));
        let keep_all = DemoArgs {
            retention_hours: 0.0,
            ..args()
        };
        let (all, _) = demo_facility(WAREHOUSE, &keep_all).unwrap();
        assert_eq!(all.facility.storage.retention_days, None);
        let bad = DemoArgs {
            retention_hours: -1.0,
            ..args()
        };
        assert!(demo_facility(WAREHOUSE, &bad).is_err());
        // The warehouse promise of the issue: at least 50 tags.
        assert!(sa.simulation.as_ref().unwrap().tags.len() >= 50);
        // The embedded floor plan is a valid SVG for the scenario's hall.
        let cfg = a.floorplan.clone().unwrap();
        let fp = crate::floorplan::Floorplan::check(
            bytes::Bytes::from_static(WAREHOUSE_FLOORPLAN),
            Some("image/svg+xml"),
            cfg.bounds_m,
            0.0,
        )
        .unwrap();
        assert_eq!(fp.bounds_m, [0.0, 0.0, 40.0, 25.0]);
    }
}
