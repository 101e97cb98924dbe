//! One load run: subscribers first, then the sending thread, then settling until the
//! server has counted, stored and streamed everything (bounded), then the report and the
//! checks of "without loss".

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use belfry_proto::GatewayId;
use belfry_proto::codec::GatewayKey;
use tokio::sync::watch;

use crate::LoadgenArgs;
use crate::latency::Latency;
use crate::metrics::{Scraper, counter_deltas};
use crate::procfs::{proc_cpu_s, proc_status_mb};
use crate::report::{
    LoadSpec, ProcessReport, RunReport, SenderReport, ServerCounters, SubscriberReport,
};
use crate::schedule::Shared;
use crate::sender::{Gateway, SenderArgs, send_load, uplink_config};
use crate::subscriber::subscriber;
use crate::world::World;

/// The server's gauges of the work it holds (set when `/metrics` is read).
const PIPELINE_QUEUE: &str = "belfry_pipeline_queue_batches";
const STORE_QUEUE: &str = "belfry_store_queue_items";

pub(crate) async fn drive(
    args: &LoadgenArgs,
    server: SocketAddr,
    world: World,
    gateways: Vec<GatewayId>,
) -> anyhow::Result<RunReport> {
    let key = GatewayKey::from_hex(&args.key_hex).map_err(|e| anyhow::anyhow!("--key-hex: {e}"))?;
    let sender_args = SenderArgs::from(args);
    let config = uplink_config(&sender_args, &world, gateways.len());
    let uplinks = gateways
        .into_iter()
        .map(|id| Gateway::new(id, key.clone(), server, config))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let scraper = args.http.map(Scraper::new).transpose()?;
    let before = match &scraper {
        Some(s) => Some(
            s.scrape()
                .await
                .context("scraping /metrics before the run")?,
        ),
        None => None,
    };

    // Subscribers first, so that they see the first estimate.
    let shared = Arc::new(Shared::new(
        args.all_tags(),
        args.rate_hz,
        args.reorder_window_s,
    ));
    let (stop_tx, stop_rx) = watch::channel(false);
    let mut subs = Vec::new();
    if let (Some(http), Some(scraper)) = (args.http, &scraper) {
        let (ready_tx, mut ready_rx) = tokio::sync::mpsc::channel(args.subscribers.max(1));
        for _ in 0..args.subscribers {
            subs.push(tokio::spawn(subscriber(
                http,
                args.token.clone(),
                args.events,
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
            let m = scraper.scrape().await?;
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
        std::thread::Builder::new()
            .name("loadgen-uplink".into())
            .spawn(move || send_load(&sender_args, &world, &shared, uplinks, &stop))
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
    let server_ack_latency_ms = match &scraper {
        Some(s) => Some(ack_quantiles_ms(&s.scrape().await?)),
        None => None,
    };
    let expected = sent.epochs;

    // Settle: wait (bounded) until the server has counted, stored and streamed everything.
    let settle_deadline = Instant::now() + Duration::from_secs_f64(args.settle_s);
    let mut last_change = Instant::now();
    let mut last_seen = (0.0, 0.0);
    if let (Some(scraper), Some(before)) = (&scraper, &before) {
        while Instant::now() < settle_deadline {
            if let Some(p) = args.server_pid
                && let Some(mb) = proc_status_mb(p, "VmRSS:")
            {
                rss_max_mb = rss_max_mb.max(mb);
            }
            let m = scraper.scrape().await?;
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
            // Nothing moved for a while after the silence timer had its chance: done. Not
            // while only the store is behind: a batch commit may take seconds, and the rows
            // follow until the settle deadline.
            // Nor while the server still holds work in its queues: a stalled store (a held
            // lock, a slow disk) stops the count too, and what is queued is not lost.
            let queued = m.get(PIPELINE_QUEUE).copied().unwrap_or(0.0)
                + m.get(STORE_QUEUE).copied().unwrap_or(0.0);
            if queued > 0.0 {
                last_change = Instant::now();
            }
            if last_change.elapsed() > Duration::from_secs(3) && est < expected as f64 {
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
    let mut latency = Latency::new();
    let mut epoch_latency = Latency::new();
    let mut event_latency = Latency::new();
    for h in subs {
        match h.await {
            Ok(r) => {
                latency.merge(&r.latency);
                epoch_latency.merge(&r.epoch_latency);
                event_latency.merge(&r.event_latency);
                subscribers.push(r.report);
            }
            Err(e) => subscribers.push(SubscriberReport {
                error: Some(format!("subscriber task failed: {e}")),
                ..SubscriberReport::default()
            }),
        }
    }
    let server = match (&scraper, &before) {
        (Some(scraper), Some(before)) => Some(counter_deltas(before, &scraper.scrape().await?)),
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
            burst_tags: args.burst_tags,
            burst_s: args.burst_s,
        },
        sender: sent,
        expected_estimates: expected,
        subscribers,
        latency_ms: latency.report(),
        epoch_latency_ms: epoch_latency.report(),
        event_latency_ms: args.events.then(|| event_latency.report()),
        server_ack_latency_ms,
        server,
        server_process,
        loadgen_cpu_s,
        wall_s,
        loss_free: problems.is_empty(),
        problems,
    })
}

/// `belfry_ack_latency_seconds{quantile="q"}` of a scrape as `{"p50": ms, ...}` (`q` 0.5 ->
/// `p50`, 0.999 -> `p99.9`, 1 -> `max`).
pub(crate) fn ack_quantiles_ms(
    m: &std::collections::BTreeMap<String, f64>,
) -> std::collections::BTreeMap<String, f64> {
    m.iter()
        .filter_map(|(series, v)| {
            let q = series
                .strip_prefix("belfry_ack_latency_seconds{quantile=\"")?
                .strip_suffix("\"}")?;
            let q: f64 = q.parse().ok()?;
            let name = if q >= 1.0 {
                "max".to_owned()
            } else {
                format!("p{}", (q * 1000.0).round() / 10.0)
            };
            Some((name, v * 1e3))
        })
        .collect()
}

/// The checks of "without loss", from the server's own counters and the subscribers'.
pub(crate) fn check(
    sent: &SenderReport,
    expected: u64,
    subscribers: &[SubscriberReport],
    server: Option<&ServerCounters>,
) -> Vec<String> {
    let mut p = Vec::new();
    if sent.frames_abandoned > 0 {
        p.push(format!(
            "the uplink abandoned {} frames (its buffer stayed full)",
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
