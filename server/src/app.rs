//! `belfryd serve`: building the server from a facility and running it until shutdown.
//!
//! [`App::build`] binds both sockets, opens (and migrates) the database and starts nothing
//! yet, so a caller (a test) can bind `127.0.0.1:0` and read the ports back;
//! [`App::run_until_stopped`] starts every task under one `CancellationToken` and one
//! `TaskTracker` and, when the shutdown future resolves, stops ingest, lets the pipeline
//! flush its open epochs, lets the store writer write everything queued, closes the
//! WebSockets, and returns.
//!
//! **Start after a crash (or any stop).** Before ingest reads a datagram, the run restores the
//! last stored checkpoint (tracker states, receive windows) and re-processes the frame
//! journal's records after it (`ingest::recover`), so positions lost with the crash are
//! derived again, exactly as the first time, and replays of old datagrams are refused.

use std::collections::HashMap;
use std::future::Future;
use std::net::SocketAddr;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use anyhow::Context;
use belfry_core::config::Facility;
use belfry_core::tracker::Layout;
use belfry_proto::time::now_unix_s;
use metrics_exporter_prometheus::{PrometheusBuilder, PrometheusHandle};
use tokio::net::{TcpListener, UdpSocket};
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;

use crate::floorplan::Floorplan;
use crate::http::{self, ApiContext};
use crate::ingest::{self, Durable, Ingest, IngestOptions};
use crate::journal::{self, Journal, JournalOptions, JournalState};
use crate::pipeline::{Pipeline, PipelineOptions};
use crate::store::{self, CheckpointLink, Store, WriterConfig};

/// Settings of one server run beyond the facility file.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Pipeline workers (default: the number of cores).
    pub workers: usize,
    /// Store queue capacity, in estimates.
    pub store_queue: usize,
    /// Largest store batch.
    pub store_batch: usize,
    /// Longest a row waits before its batch is written.
    pub store_delay: Duration,
    /// Ingest time checks.
    pub ingest: IngestOptions,
    /// Wall time after which a silent tag's open epoch is closed.
    pub silence_timeout: Duration,
    /// Messages a WebSocket may fall behind.
    pub stream_capacity: usize,
    /// How long shutdown may take before it gives up waiting.
    pub shutdown_grace: Duration,
}

impl Default for ServeOptions {
    fn default() -> Self {
        Self {
            workers: std::thread::available_parallelism().map_or(2, std::num::NonZero::get),
            store_queue: 200_000,
            // Measured: with thousands of tags each commit rewrites about one page per tag,
            // so large transactions are what sustains 50k rows/s (see store.rs).
            store_batch: 50_000,
            store_delay: Duration::from_secs(1),
            ingest: IngestOptions::default(),
            silence_timeout: Duration::from_millis(500),
            stream_capacity: 16_384,
            shutdown_grace: Duration::from_secs(10),
        }
    }
}

/// The process-wide Prometheus recorder (a process has one global recorder).
pub fn metrics_handle() -> PrometheusHandle {
    static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();
    HANDLE
        .get_or_init(|| {
            let recorder = PrometheusBuilder::new().build_recorder();
            let handle = recorder.handle();
            // Fails only if another recorder is installed already; then ours stays empty.
            if metrics::set_global_recorder(recorder).is_ok() {
                crate::metrics::describe();
            }
            handle
        })
        .clone()
}

/// A built, not yet running server.
#[derive(Debug)]
pub struct App {
    facility: Facility,
    opts: ServeOptions,
    http: TcpListener,
    udp: UdpSocket,
    store: Store,
    floorplan: Option<Arc<Floorplan>>,
    /// HTTPS (`server.tls_cert`, `tls_key`), loaded before anything is bound.
    tls: Option<http::serve::Tls>,
    /// What the last run left, read before the listening line: a database that cannot be
    /// read (locked past the busy timeout) fails the start, not a server already listening.
    checkpoint: Option<store::Checkpoint>,
    /// `[mqtt]`, its client options built (and its CA file read) before the listening line.
    mqtt: Option<(belfry_core::config::MqttConfig, rumqttc::MqttOptions)>,
    /// `[[webhooks]]`, their URLs parsed and their cursors created before the listening
    /// line (so that a new webhook gets every event from the first one the server stores).
    webhooks: crate::webhooks::Webhooks,
}

impl App {
    /// Binds the sockets and opens the database.
    ///
    /// A relative `[floorplan] image` is read relative to the working directory (`belfryd
    /// serve` makes it relative to the facility file first).
    ///
    /// # Errors
    /// An address that cannot be bound or parsed, a database that cannot be opened, or a
    /// configured floor plan that cannot be read or is not an accepted image.
    pub async fn build(mut facility: Facility, opts: ServeOptions) -> anyhow::Result<Self> {
        let http_addr: SocketAddr = facility.server.http_listen.parse().with_context(|| {
            format!(
                "server.http_listen: {:?} is not an address",
                facility.server.http_listen
            )
        })?;
        let udp_addr: SocketAddr = facility.server.udp_listen.parse().with_context(|| {
            format!(
                "server.udp_listen: {:?} is not an address",
                facility.server.udp_listen
            )
        })?;
        // A certificate that does not load fails the start before a port is bound.
        let tls = match (&facility.server.tls_cert, &facility.server.tls_key) {
            (Some(c), Some(k)) => Some(http::serve::tls_acceptor(c, k)?),
            _ => None,
        };
        let http = TcpListener::bind(http_addr)
            .await
            .with_context(|| format!("cannot listen on {http_addr} (server.http_listen)"))?;
        let udp = ingest::bind(udp_addr)
            .with_context(|| format!("cannot bind {udp_addr} (server.udp_listen)"))?;
        // Checked before the database is touched: a wrong path fails the start, naming it.
        let floorplan = match &facility.floorplan {
            Some(cfg) => Some(Arc::new(
                Floorplan::load(cfg, std::path::Path::new(""), now_unix_s())
                    .context("floorplan.image")?,
            )),
            None => None,
        };
        let store = Store::open(std::path::Path::new(&facility.storage.path)).await?;
        // The database wins after the first start, so anchors changed through the API survive
        // a restart; the first start seeds it from the facility file.
        if !store.seed_anchors(&facility.anchors, now_unix_s()).await? {
            let stored = store.load_anchors().await?;
            tracing::info!(
                anchors = stored.len(),
                "anchors loaded from the database (the API's changes win over the file)"
            );
            facility.anchors = stored;
            facility
                .validate()
                .context("anchors stored in the database")?;
        }
        // Zones as the anchors: the file seeds the first start, the database wins after it.
        if !store.seed_zones(&facility.zones, now_unix_s()).await? {
            facility.zones = store.load_zones().await?;
            belfry_core::config::validate_zones(&facility.zones)
                .context("zones stored in the database")?;
        }
        if facility.auth.is_none() && !http.local_addr()?.ip().is_loopback() {
            tracing::warn!("no [auth] table: the API is open to anyone who can reach it");
        }
        let checkpoint = store
            .load_checkpoint()
            .await
            .context("tracker checkpoint")?;
        let mqtt = match &facility.mqtt {
            Some(m) => Some((m.clone(), crate::mqtt::options(m, site(&facility))?)),
            None => None,
        };
        let webhooks = crate::webhooks::Webhooks::prepare(&facility.webhooks, &store).await?;
        Ok(Self {
            facility,
            opts,
            http,
            udp,
            store,
            floorplan,
            tls,
            checkpoint,
            mqtt,
            webhooks,
        })
    }

    /// Replaces the configured floor plan (what `[floorplan]` would give) with one the caller
    /// already holds: `belfryd demo` serves the warehouse plan embedded in the binary. An
    /// upload through the API still wins over it.
    pub fn set_configured_floorplan(&mut self, floorplan: Floorplan) {
        self.floorplan = Some(Arc::new(floorplan));
    }

    /// The bound HTTP address.
    ///
    /// # Errors
    /// The socket has no local address.
    pub fn http_addr(&self) -> std::io::Result<SocketAddr> {
        self.http.local_addr()
    }

    /// The bound UDP address.
    ///
    /// # Errors
    /// The socket has no local address.
    pub fn udp_addr(&self) -> std::io::Result<SocketAddr> {
        self.udp.local_addr()
    }

    /// Runs until `shutdown` resolves, then stops gracefully.
    ///
    /// # Errors
    /// The HTTP server fails.
    pub async fn run_until_stopped(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> anyhow::Result<()> {
        let Self {
            facility,
            opts,
            http,
            udp,
            store,
            floorplan,
            tls,
            checkpoint,
            mqtt,
            webhooks,
        } = self;
        let metrics = metrics_handle();
        let cancel = CancellationToken::new();
        // Ingest and HTTP stop first; the pipeline and the writer drain after them.
        let drain = CancellationToken::new();
        let tasks = TaskTracker::new();
        let writer_tasks = TaskTracker::new();

        let (store_tx, store_rx) = tokio::sync::mpsc::channel(opts.store_queue.max(1));
        let health = store.health();
        let workers = opts.workers.max(1);

        // What the last run left: its checkpoint (read in `build`) and the journal after it.
        let (journal, report) = Journal::open(
            JournalOptions::new(facility.storage.journal_dir()),
            checkpoint.as_ref().map_or(1, |c| c.journal_seq),
        )
        .context("frame journal")?;
        let from = checkpoint.as_ref().map_or(1, |c| c.journal_seq);
        let records = journal.records_from(from).context("frame journal")?;
        tracing::info!(
            dir = %journal.dir().display(),
            segments = report.segments,
            torn_bytes = report.torn_bytes,
            corrupt_segments = report.corrupt_segments,
            checkpoint = checkpoint.as_ref().map(|c| c.number),
            replay = records.len(),
            "frame journal opened"
        );
        let (durable_tx, durable_rx) = tokio::sync::watch::channel(journal.next_seq());
        let journal_state = Arc::new(JournalState::default());

        // The writer ends when the last worker (the last sender) is gone, after writing all
        // it was sent; its token is only the backstop should a worker hang.
        let writer_cancel = CancellationToken::new();
        let writer = store::spawn_writer_with(
            store.clone(),
            store_rx,
            writer_cancel.clone(),
            WriterConfig {
                max_batch: opts.store_batch,
                max_delay: opts.store_delay,
                checkpoints: Some(CheckpointLink {
                    workers,
                    durable: durable_rx,
                    journal: Arc::clone(&journal_state),
                }),
                ..WriterConfig::default()
            },
        );
        let raw_frames = facility.storage.store_frames.then(|| store_tx.clone());
        if let Some(days) = facility.storage.retention_days {
            tasks.spawn(retention(store.clone(), days, cancel.clone()));
        }
        tasks.spawn(watch_file(store.clone(), cancel.clone()));
        let restore: Vec<_> = checkpoint
            .as_ref()
            .map(|c| c.trackers.as_slice())
            .unwrap_or_default()
            .iter()
            .filter_map(|json| match serde_json::from_str(json) {
                Ok(s) => Some(s),
                Err(e) => {
                    tracing::error!(error = %e, "checkpoint trackers do not decode: those tags start afresh");
                    None
                }
            })
            .collect();
        let restore_zones: Vec<belfry_core::zones::EngineState> = checkpoint
            .as_ref()
            .map(|c| c.zones.as_slice())
            .unwrap_or_default()
            .iter()
            .flatten()
            .filter_map(|json| match serde_json::from_str(json) {
                Ok(s) => Some(s),
                Err(e) => {
                    tracing::error!(error = %e, "checkpoint zone visits do not decode: those tags' visits start afresh");
                    None
                }
            })
            .collect();
        let layout = Arc::new(Layout::new(&facility));
        // The registry's kinds select tracking profiles (`kinds = [...]`): known before the
        // checkpoint's trackers are restored.
        let kinds = match store.registry().await {
            Ok(entries) => crate::pipeline::kinds_of(&entries),
            Err(e) => {
                tracing::error!(error = %e, "tag registry not read: profiles by kind wait for its next change");
                HashMap::new()
            }
        };
        let pipeline = Pipeline::start(
            layout,
            &PipelineOptions {
                workers,
                queue_batches: 4_096,
                silence_timeout: opts.silence_timeout,
                stream_capacity: opts.stream_capacity,
                zone_options: belfry_core::zones::EngineOptions::for_tracking(&facility.tracking),
                zones: facility.zones.clone(),
                kinds,
            },
            store_tx.clone(),
            &restore,
            &restore_zones,
            drain.clone(),
            &writer_tasks,
        );
        let gateways = ingest::gateways(&facility.gateways)?;
        let counters: HashMap<_, _> = gateways
            .iter()
            .map(|(id, g)| (id.clone(), Arc::clone(&g.counters)))
            .collect();
        let mut ingest_state = Ingest::new(gateways, opts.ingest);
        if let Some(c) = &checkpoint
            && let Err(e) = ingest_state.restore_windows(&c.ingest)
        {
            tracing::error!(error = %e, "checkpoint windows do not decode: sessions start afresh");
        }
        if !records.is_empty() {
            let started = std::time::Instant::now();
            let n =
                ingest::recover(&mut ingest_state, records, &pipeline, raw_frames.as_ref()).await;
            tracing::info!(
                datagrams = n,
                seconds = started.elapsed().as_secs_f64(),
                "re-processed the journal after the last checkpoint"
            );
        }
        pipeline.recovered().await;
        let (journal_tx, journal_rx) = tokio::sync::mpsc::channel(8_192);
        let (acks_tx, acks_rx) = tokio::sync::mpsc::unbounded_channel();
        let next_seq = journal.next_seq();
        let committer = journal::committer(
            journal,
            journal_rx,
            acks_tx,
            durable_tx,
            Arc::clone(&journal_state),
        );
        tasks.spawn(ingest::run(
            udp,
            ingest_state,
            pipeline.clone(),
            Durable {
                journal: journal_tx,
                acks: acks_rx,
                next_seq,
                checkpoint_number: checkpoint.as_ref().map_or(0, |c| c.number),
                checkpoint_every: Duration::from_secs_f64(facility.storage.checkpoint_interval_s),
                store: store_tx.clone(),
                raw_frames,
            },
            cancel.clone(),
        ));

        tasks.spawn(crate::equipment::run(
            crate::equipment::Sources {
                gateways: Arc::new(counters.clone()),
                gateway_down_after_s: facility.server.gateway_down_after_s,
                latest: Arc::clone(&pipeline.latest),
                layout: pipeline.layout.subscribe(),
                anchor_down_after_s: facility.server.anchor_down_after_s,
                anchor_reach_m: facility.server.anchor_reach_m,
                events: pipeline.events.clone(),
            },
            store_tx.clone(),
            cancel.clone(),
        ));
        if let Some((config, options)) = mqtt {
            let sources = crate::mqtt::Sources {
                positions: pipeline.stream.subscribe(),
                events: Some(pipeline.events.subscribe()),
            };
            let site = site(&facility).to_owned();
            tasks.spawn(crate::mqtt::run(
                config,
                options,
                site,
                sources,
                cancel.clone(),
            ));
        }
        webhooks.spawn(&store, &pipeline.events, &tasks, &cancel);
        let ctx_store = store.clone();
        let server_config = facility.server.clone();
        let ctx = ApiContext {
            pipeline,
            store,
            store_health: health,
            auth: facility.auth.clone().map(Arc::new),
            facility: Arc::new(tokio::sync::Mutex::new(facility)),
            metrics,
            gateways: Arc::new(counters),
            cancel: cancel.clone(),
            configured_floorplan: floorplan,
            journal: journal_state,
            store_queue: store_tx,
            ws_policy: Arc::new(http::stream::WsPolicy::new(&server_config)),
            request_timeout: std::time::Duration::from_secs_f64(server_config.request_timeout_s),
        };
        let app = http::router(ctx);
        let stop = cancel.clone();
        tokio::spawn(async move {
            shutdown.await;
            stop.cancel();
        });
        let serve_cancel = cancel.clone();
        http::serve::serve(
            http,
            app,
            http::serve::ServeLimits {
                header_read_timeout: Duration::from_secs_f64(server_config.header_read_timeout_s),
                max_connections: server_config.max_http_connections,
                max_connections_per_client: server_config.max_http_connections_per_client,
                shutdown_grace: opts.shutdown_grace,
                tls,
            },
            serve_cancel,
        )
        .await
        .context("HTTP server")?;
        tasks.close();
        let grace = opts.shutdown_grace;
        if tokio::time::timeout(grace, tasks.wait()).await.is_err() {
            tracing::warn!("ingest did not stop in time");
        }
        // Now nothing new arrives: the workers flush, then the writer writes all it holds.
        drain.cancel();
        writer_tasks.close();
        if tokio::time::timeout(grace, writer_tasks.wait())
            .await
            .is_err()
        {
            tracing::warn!("pipeline did not drain in time");
            writer_cancel.cancel();
        }
        match tokio::time::timeout(grace, writer).await {
            Ok(Ok(stats)) => tracing::info!(?stats, "store writer finished"),
            Ok(Err(e)) => tracing::error!(error = %e, "store writer failed"),
            Err(_) => tracing::error!("store writer did not finish in time: rows may be lost"),
        }
        ctx_store.close().await;
        // The committer ends once ingest (its only sender) has; it has synced all it took.
        if committer.join().is_err() {
            tracing::error!("frame journal thread panicked");
        }
        Ok(())
    }
}

/// Checks once a second that the database file is still the one opened, so that a deleted
/// or replaced file turns `/healthz` to 503 at once, not at the next write.
async fn watch_file(store: Store, cancel: CancellationToken) {
    let mut tick = tokio::time::interval(Duration::from_secs(1));
    let health = store.health();
    let mut told = false;
    loop {
        tokio::select! {
            _ = tick.tick() => {
                if let Err(e) = store.check_file() {
                    health.record_failure(&e);
                    if !told {
                        tracing::error!(error = %e, "the database file is gone: nothing is written or acknowledged any more");
                        told = true;
                    }
                }
            }
            () = cancel.cancelled() => break,
        }
    }
}

/// Deletes positions and frames older than `days`, once a minute, in small batches so the
/// writer is never blocked for long.
async fn retention(store: Store, days: f64, cancel: CancellationToken) {
    let mut tick = tokio::time::interval(Duration::from_secs(60));
    loop {
        tokio::select! {
            _ = tick.tick() => {
                let cutoff = now_unix_s() - days * 86_400.0;
                match store.delete_older_than(cutoff, 1_000).await {
                    Ok(n) if n > 0 => tracing::info!(rows = n, "retention deleted old rows"),
                    Ok(_) => {}
                    Err(e) => tracing::error!(error = %e, "retention failed"),
                }
            }
            () = cancel.cancelled() => break,
        }
    }
}

/// Resolves at Ctrl-C or SIGTERM: the server's (and the demo's) signal to stop gracefully.
///
/// The handlers are installed when this is called, not when the future is first polled:
/// `belfryd serve` calls it before it prints its listening line, so a SIGTERM sent as soon as
/// the line is read (as the e2e tests do) stops the server gracefully instead of killing it
/// with the signal's default action.
///
/// # Panics
/// Outside a tokio runtime with its signal driver (what `tokio::signal::unix::signal`
/// needs).
pub fn shutdown_signal() -> impl Future<Output = ()> + Send + 'static {
    #[cfg(unix)]
    let (mut term, mut interrupt) = {
        use tokio::signal::unix::{SignalKind, signal};
        (
            signal(SignalKind::terminate()).ok(),
            signal(SignalKind::interrupt()).ok(),
        )
    };
    async move {
        #[cfg(unix)]
        {
            async fn recv(s: Option<&mut tokio::signal::unix::Signal>) {
                match s {
                    Some(s) => {
                        s.recv().await;
                    }
                    None => std::future::pending::<()>().await,
                }
            }
            tokio::select! {
                () = recv(term.as_mut()) => {},
                () = recv(interrupt.as_mut()) => {},
            }
        }
        #[cfg(not(unix))]
        {
            let _ = tokio::signal::ctrl_c().await;
        }
        tracing::info!("shutting down");
    }
}

/// The facility's site id (MQTT topics, client id).
fn site(facility: &Facility) -> &str {
    &facility.facility.site
}
