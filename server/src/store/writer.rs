//! The writer task: batches of estimates and frames from a bounded queue, one transaction
//! each, retried with backoff (by default until it succeeds), drained on shutdown. It also
//! assembles checkpoints from their parts and commits each with the positions before it.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use belfry_core::tracker::TrackerSetSnapshot;
use belfry_core::zones::EngineState;
use belfry_proto::Frame;
use belfry_proto::api::{Estimate, Event};
use serde::Serialize;
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;

use super::{Checkpoint, Store};
use crate::journal::JournalState;
use crate::metrics::{
    CHECKPOINTS_TOTAL, STORE_BATCH_ROWS, STORE_BATCH_SECONDS, STORE_ERRORS_TOTAL,
    STORE_ROWS_DROPPED_TOTAL, STORE_ROWS_WRITTEN_TOTAL, TABLE,
};

/// What the pipeline hands to the writer.
///
/// An estimate travels as an `Arc` because the same estimate also goes to the latest-position
/// view and the WebSocket broadcast: one allocation shared by all three instead of a clone of
/// its ranges per consumer. A frame is owned (ingest decodes it fresh).
#[derive(Debug, Clone)]
pub enum WriteItem {
    /// A position estimate, for `positions` (and `tags`).
    Position(Arc<Estimate>),
    /// A raw frame, for `frames` (only with `store_frames = true`).
    Frame(Frame),
    /// An event of a zone engine, for `events`.
    Event(Arc<Event>),
    /// A part of a checkpoint: committed once all parts of its number have arrived, in the
    /// transaction that also holds (or follows) every item queued before them.
    Checkpoint(CheckpointPart),
}

/// One part of a checkpoint. Ingest sends its part when it takes the checkpoint; each
/// pipeline worker sends its own when the checkpoint's barrier reaches it in its queue, after
/// the estimates of every frame before the barrier.
#[derive(Debug, Clone)]
pub enum CheckpointPart {
    /// Ingest's state at the barrier.
    Ingest {
        /// The checkpoint's number.
        number: u64,
        /// Journal records below this seq were routed before the barrier.
        journal_seq: u64,
        /// When it was taken, Unix seconds.
        t: f64,
        /// The receive windows, JSON.
        state: String,
    },
    /// One worker's trackers at the barrier.
    Trackers {
        /// The checkpoint's number.
        number: u64,
        /// The worker.
        shard: usize,
        /// Its trackers' state: serialised by the writer, off the worker (a worker that
        /// wrote a few MB of JSON held back every estimate queued behind the barrier).
        state: Box<TrackerSetSnapshot>,
        /// Its zone engine's state (visits), serialised with the trackers'.
        zones: Box<EngineState>,
    },
}

/// What the writer needs to commit checkpoints: how many parts make one, and the journal it
/// must not get ahead of.
#[derive(Debug, Clone)]
pub struct CheckpointLink {
    /// Pipeline workers (each sends one part).
    pub workers: usize,
    /// The journal's durable bound: a checkpoint is committed only once every record it
    /// covers is on disk, so it never refers to records a crash could still lose.
    pub durable: watch::Receiver<u64>,
    /// Told the bound of the committed checkpoint, so it can delete covered segments.
    pub journal: Arc<JournalState>,
}

/// The writer task's settings.
#[derive(Debug, Clone)]
pub struct WriterConfig {
    /// Most items per transaction.
    pub max_batch: usize,
    /// Longest an item waits for its batch to fill.
    pub max_delay: Duration,
    /// Attempts per batch (first try included) before it is dropped and counted. The server
    /// uses `u32::MAX`: what it acknowledged is never given up, the queue backs up instead.
    pub max_attempts: u32,
    /// Wait after the first failed attempt; doubled after each further one.
    pub retry_backoff: Duration,
    /// Longest wait between attempts.
    pub max_backoff: Duration,
    /// Checkpoints: `None` ignores checkpoint parts (tools and tests without a journal).
    pub checkpoints: Option<CheckpointLink>,
}

impl Default for WriterConfig {
    /// 50,000 items or 1 s per batch. With thousands of tags every commit rewrites about one
    /// B-tree page per tag, so throughput scales with rows per commit (measured on 2 cores,
    /// 5,000 tags interleaved, database growing to 1 M rows: ~25,000 rows/s with 5,000-row
    /// batches, ~50,000 with 20,000, ~90,000 with 50,000; that was the layout before
    /// migration 0004, which the compact one writes 2.6x as fast at 1 s batches:
    /// `docs/performance.md`). Attempts without end, 0.1, 0.2, .. up to 5 s apart: the rows
    /// are derived from acknowledged frames, so giving them up would break the promise of
    /// the ack; a disk that does not come back backs the queue up into ingest, which stops
    /// acknowledging, and `/healthz` says why.
    fn default() -> Self {
        Self {
            max_batch: 50_000,
            max_delay: Duration::from_secs(1),
            max_attempts: u32::MAX,
            retry_backoff: Duration::from_millis(100),
            max_backoff: Duration::from_secs(5),
            checkpoints: None,
        }
    }
}

/// What the writer did, returned when it stops.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct WriterStats {
    /// Transactions committed.
    pub batches: u64,
    /// Position rows written.
    pub positions: u64,
    /// Frame rows written.
    pub frames: u64,
    /// Write attempts that failed (each retried or, the last one, dropped).
    pub failed_attempts: u64,
    /// Rows dropped after the last attempt failed.
    pub dropped_rows: u64,
}

/// Spawns the writer task with [`WriterConfig::default`]'s retry policy. See
/// [`spawn_writer_with`].
#[must_use]
pub fn spawn_writer(
    store: Store,
    rx: mpsc::Receiver<WriteItem>,
    cancel: CancellationToken,
    max_batch: usize,
    max_delay: Duration,
) -> tokio::task::JoinHandle<WriterStats> {
    spawn_writer_with(
        store,
        rx,
        cancel,
        WriterConfig {
            max_batch,
            max_delay,
            ..WriterConfig::default()
        },
    )
}

/// Spawns the writer task: it collects items from `rx` until `max_batch` items or
/// `max_delay` after the first, writes them in one transaction and reports into
/// [`Store::health`] and metrics (`belfry_store_rows_written_total{table}`,
/// `belfry_store_batch_rows`, `belfry_store_batch_seconds`, `belfry_store_errors_total`,
/// `belfry_store_rows_dropped_total`, `belfry_store_healthy`).
///
/// It returns its stats when `cancel` fires, after closing `rx` (later `try_send`s fail and
/// are the sender's drops) and writing everything that was queued, or when every sender is
/// gone. While shutting down, once a batch has been given up the rest get one attempt each,
/// so a dead disk cannot hold shutdown for the whole retry schedule of every batch.
#[must_use]
pub fn spawn_writer_with(
    store: Store,
    rx: mpsc::Receiver<WriteItem>,
    cancel: CancellationToken,
    config: WriterConfig,
) -> tokio::task::JoinHandle<WriterStats> {
    tokio::spawn(Writer::new(store, config).run(rx, cancel))
}

/// The writer task's state.
struct Writer {
    store: Store,
    config: WriterConfig,
    stats: WriterStats,
    /// Items of the batch being collected.
    items: Vec<WriteItem>,
    /// Shutting down: the channel is closed and what is left in it is being written.
    draining: bool,
    /// Shutting down and a batch was already given up: no more retries.
    fail_fast: bool,
    /// Checkpoints being assembled, by number: ingest's part and the workers' parts so far.
    assembling: BTreeMap<u64, Assembly>,
    /// A complete checkpoint, its trackers not serialised yet.
    complete: Option<(u64, Assembly)>,
    /// A complete checkpoint waiting for the next commit.
    ready: Option<Checkpoint>,
}

#[derive(Debug, Default)]
struct Assembly {
    ingest: Option<(u64, f64, String)>,
    trackers: BTreeMap<usize, (Box<TrackerSetSnapshot>, Box<EngineState>)>,
}

impl Writer {
    fn new(store: Store, mut config: WriterConfig) -> Self {
        // `recv_many` with a limit of 0 returns at once; a batch holds at least one item.
        config.max_batch = config.max_batch.max(1);
        config.max_attempts = config.max_attempts.max(1);
        Self {
            store,
            items: Vec::with_capacity(config.max_batch),
            config,
            stats: WriterStats::default(),
            draining: false,
            fail_fast: false,
            assembling: BTreeMap::new(),
            complete: None,
            ready: None,
        }
    }

    /// Files a checkpoint part; a checkpoint whose parts are all in becomes `complete` (and
    /// supersedes older ones, complete or not).
    fn assemble(&mut self, part: CheckpointPart) {
        let Some(link) = &self.config.checkpoints else {
            return;
        };
        let number = match part {
            CheckpointPart::Ingest {
                number,
                journal_seq,
                t,
                state,
            } => {
                self.assembling.entry(number).or_default().ingest = Some((journal_seq, t, state));
                number
            }
            CheckpointPart::Trackers {
                number,
                shard,
                state,
                zones,
            } => {
                self.assembling
                    .entry(number)
                    .or_default()
                    .trackers
                    .insert(shard, (state, zones));
                number
            }
        };
        let complete = self
            .assembling
            .get(&number)
            .is_some_and(|a| a.ingest.is_some() && a.trackers.len() >= link.workers);
        if !complete {
            return;
        }
        // Older checkpoints are superseded: this one covers more.
        let newer = self.assembling.split_off(&(number + 1));
        let mut done = std::mem::replace(&mut self.assembling, newer);
        if let Some(a) = done.remove(&number) {
            self.complete = Some((number, a));
        }
    }

    /// The complete checkpoint, serialised on the blocking pool (a few MB of JSON at
    /// thousands of tags: on a runtime thread it would stall the pipeline's tasks). It
    /// replaces a `ready` one not committed yet: it covers more.
    async fn serialise_complete(&mut self) {
        let Some((number, a)) = self.complete.take() else {
            return;
        };
        let Some((journal_seq, t, ingest)) = a.ingest else {
            return;
        };
        let parts: Vec<_> = a.trackers.into_values().collect();
        let json = tokio::task::spawn_blocking(move || {
            parts
                .iter()
                .map(|(trackers, zones)| {
                    Ok((
                        serde_json::to_string(trackers)?,
                        serde_json::to_string(zones)?,
                    ))
                })
                .collect::<Result<Vec<(String, String)>, serde_json::Error>>()
        })
        .await;
        match json {
            Ok(Ok(parts)) => {
                let (trackers, zones) = parts.into_iter().map(|(t, z)| (t, Some(z))).unzip();
                self.ready = Some(Checkpoint {
                    number,
                    journal_seq,
                    t,
                    ingest,
                    trackers,
                    zones,
                });
            }
            Ok(Err(e)) => tracing::error!(error = %e, number, "tracker state did not serialise"),
            Err(e) => tracing::error!(error = %e, number, "checkpoint serialisation failed"),
        }
    }

    async fn run(
        mut self,
        mut rx: mpsc::Receiver<WriteItem>,
        cancel: CancellationToken,
    ) -> WriterStats {
        let max = self.config.max_batch;
        'run: loop {
            // `recv_many` is cancel-safe: in a select that loses, it has taken nothing.
            let n = tokio::select! {
                biased;
                () = cancel.cancelled() => break 'run,
                n = rx.recv_many(&mut self.items, max) => n,
            };
            if n == 0 {
                break 'run; // every sender is gone and the channel is empty
            }
            let deadline = tokio::time::Instant::now() + self.config.max_delay;
            let mut stop = false;
            while self.items.len() < max {
                let room = max - self.items.len();
                tokio::select! {
                    biased;
                    () = cancel.cancelled() => { stop = true; break; }
                    () = tokio::time::sleep_until(deadline) => break,
                    n = rx.recv_many(&mut self.items, room) => if n == 0 { stop = true; break; },
                }
            }
            self.flush().await;
            if stop {
                break 'run;
            }
        }
        // Shutdown: no new items; write what is queued.
        rx.close();
        self.draining = true;
        while rx.recv_many(&mut self.items, max).await > 0 {
            if self.items.len() >= max || rx.is_empty() {
                self.flush().await;
            }
        }
        self.flush().await;
        if cancel.is_cancelled() {
            tracing::info!(stats = ?self.stats, "store writer drained and stopped");
        }
        self.stats
    }

    /// Writes the collected items in one transaction, retrying; on return they are gone
    /// (written or counted as dropped).
    async fn flush(&mut self) {
        if self.items.is_empty() {
            return;
        }
        let mut positions = Vec::new();
        let mut frames = Vec::new();
        let mut events = Vec::new();
        let mut parts = Vec::new();
        for item in self.items.drain(..) {
            match item {
                WriteItem::Position(e) => positions.push(e),
                WriteItem::Frame(f) => frames.push(f),
                WriteItem::Event(e) => events.push(e),
                WriteItem::Checkpoint(p) => parts.push(p),
            }
        }
        for p in parts {
            self.assemble(p);
        }
        self.serialise_complete().await;
        if positions.is_empty() && frames.is_empty() && events.is_empty() && self.ready.is_none() {
            return;
        }
        // A checkpoint may not refer to journal records a crash could still lose.
        if let (Some(c), Some(link)) = (&self.ready, &mut self.config.checkpoints) {
            let need = c.journal_seq;
            if link.durable.wait_for(|d| *d >= need).await.is_err() {
                // The journal is gone (shutdown): keep the rows, drop the checkpoint.
                self.ready = None;
            }
        }
        let rows = (positions.len() + frames.len() + events.len()) as u64;
        let health = &self.store.health;
        let attempts = if self.fail_fast {
            1
        } else {
            self.config.max_attempts
        };
        let mut backoff = self.config.retry_backoff;
        for attempt in 1..=attempts {
            let started = Instant::now();
            match self
                .store
                .write_batch(&positions, &frames, &events, self.ready.as_ref())
                .await
            {
                Ok(w) => {
                    if let Some(c) = self.ready.take() {
                        metrics::counter!(CHECKPOINTS_TOTAL).increment(1);
                        if let Some(link) = &self.config.checkpoints {
                            link.journal
                                .release_below
                                .store(c.journal_seq, Ordering::Release);
                        }
                    }
                    metrics::counter!(STORE_ROWS_WRITTEN_TOTAL, TABLE => "positions")
                        .increment(w.positions);
                    metrics::counter!(STORE_ROWS_WRITTEN_TOTAL, TABLE => "frames")
                        .increment(w.frames);
                    metrics::counter!(STORE_ROWS_WRITTEN_TOTAL, TABLE => "events")
                        .increment(w.events);
                    metrics::histogram!(STORE_BATCH_ROWS).record(rows as f64);
                    metrics::histogram!(STORE_BATCH_SECONDS)
                        .record(started.elapsed().as_secs_f64());
                    if !health.is_healthy() {
                        tracing::info!(rows, attempt, "store writes succeed again");
                    }
                    health.record_ok();
                    self.stats.batches += 1;
                    self.stats.positions += w.positions;
                    self.stats.frames += w.frames;
                    return;
                }
                Err(e) => {
                    metrics::counter!(STORE_ERRORS_TOTAL).increment(1);
                    self.stats.failed_attempts += 1;
                    let first = health.is_healthy();
                    health.record_failure(&e);
                    if attempt == attempts {
                        break;
                    }
                    if first {
                        tracing::error!(error = %e, rows, db = %self.store.path.display(),
                            "store write failed; retrying");
                    } else {
                        tracing::warn!(error = %e, rows, attempt, "store write failed again");
                    }
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(self.config.max_backoff);
                }
            }
        }
        // While draining for shutdown the disk has shown it is not coming back in time.
        self.fail_fast = self.draining;
        tracing::error!(rows, attempts, db = %self.store.path.display(),
            last_error = ?health.last_error(), "store write given up; rows dropped");
        metrics::counter!(STORE_ROWS_DROPPED_TOTAL).increment(rows);
        health.record_dropped(rows);
        self.stats.dropped_rows += rows;
    }
}
