//! The tracking pipeline: N worker tasks, each owning the trackers of its tags.
//!
//! Frames are routed by a hash of the tag id, so all frames of one tag go to one worker and
//! stay in order, and no lock is taken on the hot path: a worker owns its
//! [`TrackerSet`] outright. Each estimate is published three ways: into the worker's shard of
//! the latest-position view (read by REST), serialised once into shared bytes for every
//! WebSocket subscriber, and queued for the store writer. A slow subscriber cannot stall a
//! worker (the broadcast drops its oldest messages). A slow disk can, on purpose: nothing
//! derived from acknowledged frames is dropped, so a full store queue makes the worker wait,
//! its full queue makes ingest wait, and ingest waiting means no acks, so the gateways keep
//! the data (backpressure instead of loss).
//!
//! **Checkpoints.** Ingest puts a [`Work::Barrier`] into every worker's queue when it takes a
//! checkpoint; a worker that reaches it sends a copy of the state of its trackers (after the
//! estimates of every frame before the barrier) to the store writer, which serialises it and
//! commits the checkpoint once all parts are in. [`Pipeline::start`] restores such a state: each worker takes the tags
//! that hash to it.
//!
//! A tag's open epoch is closed by its window in frame time, and also when the tag has sent
//! nothing for `silence_timeout` of wall time, so the last epoch of a tag that falls silent is
//! still processed. Both rules apply to the stream the same way `belfryd replay` applies the
//! first, so replaying a recording reproduces the served positions.

use std::collections::HashMap;
use std::hash::BuildHasher;
use std::sync::{Arc, RwLock};
use std::time::{Duration, Instant};

use belfry_core::tracker::{Layout, TrackerSet, TrackerSetSnapshot};
use belfry_core::zones::{EngineOptions, EngineState, ZoneEngine};
use belfry_proto::api::{Estimate, Event, EventKind, Zone};
use belfry_proto::time::now_unix_s;
use belfry_proto::{Frame, TagId};
use bytes::Bytes;
use tokio::sync::{broadcast, mpsc, watch};
use tokio_util::sync::CancellationToken;

use crate::metrics::{
    EPOCHS_TOTAL, ESTIMATES_DIVERGED_TOTAL, ESTIMATES_TOTAL, EVENTS_TOTAL, FRAMES_DROPPED_TOTAL,
    FRAMES_TRACKED_TOTAL, RANGES_GATED_TOTAL, RANGES_REPLACED_TOTAL, REACQUISITIONS_TOTAL, REASON,
};
use crate::store::{CheckpointPart, WriteItem};

/// What a worker's queue carries.
#[derive(Debug)]
pub enum Work {
    /// Frames of the worker's tags, in arrival order.
    Frames(Vec<Frame>),
    /// Checkpoint `number`: send the trackers' state to the store writer.
    Barrier(u64),
    /// The frame journal's records after the last checkpoint were all routed before this:
    /// the zone engine's clock-driven `lost` may start (see [`Pipeline::recovered`]).
    Recovered,
}

/// The kinds of the registry's entries that have one.
#[must_use]
pub fn kinds_of(entries: &[belfry_proto::api::RegistryEntry]) -> TagKinds {
    entries
        .iter()
        .filter_map(|e| Some((e.id.clone(), e.kind.clone()?)))
        .collect()
}

/// One estimate, serialised once, for every WebSocket subscriber.
#[derive(Debug)]
pub struct StreamItem {
    /// The tag, for subscribers' filters.
    pub tag: TagId,
    /// The estimate's JSON text.
    pub json: Bytes,
}

/// One event, serialised once as the stream's message (`{"type":"event", ...}`), for
/// WebSocket subscribers and the MQTT publisher.
#[derive(Debug)]
pub struct EventItem {
    /// The event.
    pub event: Event,
    /// `{"type":"event", ...the event's fields}`.
    pub json: Bytes,
}

impl EventItem {
    /// The event and its stream message; `None` if it does not serialise (never for an
    /// event the engine made). Webhooks build their bodies with it from the stored events,
    /// so that a POST carries the very bytes a WebSocket subscriber got.
    #[must_use]
    pub fn new(event: Event) -> Option<Self> {
        let mut v = serde_json::to_value(&event).ok()?;
        let obj = v.as_object_mut()?;
        // `type` beside the fields (serde_json sorts the keys: it lands where `t` sorts).
        let mut out = serde_json::Map::with_capacity(obj.len() + 1);
        out.insert("type".into(), "event".into());
        out.append(obj);
        let json = serde_json::to_vec(&out).ok()?;
        Some(Self {
            event,
            json: Bytes::from(json),
        })
    }

    /// The event's kind.
    #[must_use]
    pub fn kind(&self) -> EventKind {
        self.event.kind
    }
}

/// The latest estimate of each tag, sharded by worker: each shard is written by its worker
/// only and read by HTTP handlers.
#[derive(Debug)]
pub struct LatestView {
    shards: Vec<RwLock<HashMap<TagId, Arc<Estimate>>>>,
    hasher: std::hash::RandomState,
}

impl LatestView {
    fn new(n: usize) -> Self {
        Self {
            shards: (0..n).map(|_| RwLock::new(HashMap::new())).collect(),
            hasher: std::hash::RandomState::new(),
        }
    }

    /// The worker (and shard) of a tag.
    pub fn shard_of(&self, tag: &str) -> usize {
        // The modulo of a 64-bit hash by a small count: truncation is the point.
        #[allow(clippy::cast_possible_truncation)]
        let i = (self.hasher.hash_one(tag) % self.shards.len() as u64) as usize;
        i
    }

    /// The latest estimate of `tag`.
    pub fn get(&self, tag: &str) -> Option<Arc<Estimate>> {
        let shard = self.shards[self.shard_of(tag)].read().ok()?;
        shard.get(tag).cloned()
    }

    /// Every tag's latest estimate, sorted by tag.
    pub fn all(&self) -> Vec<Arc<Estimate>> {
        let mut out: Vec<Arc<Estimate>> = self
            .shards
            .iter()
            .filter_map(|s| {
                s.read()
                    .ok()
                    .map(|m| m.values().cloned().collect::<Vec<_>>())
            })
            .flatten()
            .collect();
        out.sort_by(|a, b| a.tag.cmp(&b.tag));
        out
    }

    fn put(&self, shard: usize, est: Arc<Estimate>) {
        if let Ok(mut m) = self.shards[shard].write() {
            m.insert(est.tag.clone(), est);
        }
    }
}

/// Handles to a running pipeline.
#[derive(Debug, Clone)]
pub struct Pipeline {
    /// One sender per worker.
    senders: Vec<mpsc::Sender<Work>>,
    /// The latest estimates.
    pub latest: Arc<LatestView>,
    /// Estimates for WebSocket subscribers.
    pub stream: broadcast::Sender<Arc<StreamItem>>,
    /// The layout every worker follows; sending a new one applies it to running trackers.
    pub layout: watch::Sender<Arc<Layout>>,
    /// Events (zone enters and exits, lost and found tags) for subscribers.
    pub events: broadcast::Sender<Arc<EventItem>>,
    /// The zones every worker's zone engine uses; sending new ones applies them.
    pub zones: watch::Sender<Arc<Vec<Zone>>>,
    /// The tags' registry kinds (which a profile's `kinds` names); sending new ones
    /// re-matches the running trackers' profiles ([`Pipeline::publish_kinds`]).
    pub kinds: watch::Sender<Arc<TagKinds>>,
}

/// Every tag's registry kind (tags without an entry or without a kind are not in it).
pub type TagKinds = HashMap<TagId, String>;

/// Pipeline settings.
#[derive(Debug, Clone)]
pub struct PipelineOptions {
    /// Number of workers.
    pub workers: usize,
    /// Frames (in batches) queued per worker.
    pub queue_batches: usize,
    /// A tag silent this long (wall time) has its pending epoch closed.
    pub silence_timeout: Duration,
    /// Messages a WebSocket subscriber may fall behind before it loses the oldest.
    pub stream_capacity: usize,
    /// The zone engines' settings.
    pub zone_options: EngineOptions,
    /// The zones at start.
    pub zones: Vec<Zone>,
    /// The tags' registry kinds at start (before the checkpoint's trackers are restored, so
    /// they come back under the profile their kind selects).
    pub kinds: TagKinds,
}

impl Pipeline {
    /// Starts the workers, their trackers restored from `restore` and their zone engines from
    /// `restore_zones` (a checkpoint's parts; each worker takes the tags that hash to it).
    pub fn start(
        layout: Arc<Layout>,
        opts: &PipelineOptions,
        store: mpsc::Sender<WriteItem>,
        restore: &[TrackerSetSnapshot],
        restore_zones: &[EngineState],
        cancel: CancellationToken,
        tasks: &tokio_util::task::TaskTracker,
    ) -> Self {
        let n = opts.workers.max(1);
        let latest = Arc::new(LatestView::new(n));
        let (stream, _) = broadcast::channel(opts.stream_capacity.max(1));
        let (layout_tx, layout_rx) = watch::channel(Arc::clone(&layout));
        let (events, _) = broadcast::channel(opts.stream_capacity.max(1));
        let (zones_tx, zones_rx) = watch::channel(Arc::new(opts.zones.clone()));
        let kinds = Arc::new(opts.kinds.clone());
        let (kinds_tx, kinds_rx) = watch::channel(Arc::clone(&kinds));
        let mut senders = Vec::with_capacity(n);
        for shard in 0..n {
            let (tx, rx) = mpsc::channel(opts.queue_batches.max(1));
            senders.push(tx);
            let mut set = TrackerSet::new(Arc::clone(&layout));
            set.set_kinds(Arc::clone(&kinds));
            for part in restore {
                match set.restore(part.clone(), |tag| latest.shard_of(tag.as_str()) == shard) {
                    Ok(_) => {}
                    Err(e) => tracing::error!(error = %e, shard,
                        "checkpoint part not restored: these tags start afresh"),
                }
            }
            let mut visits = EngineState::default();
            for part in restore_zones {
                visits.tags.extend(
                    part.tags
                        .iter()
                        .filter(|(tag, _)| latest.shard_of(tag.as_str()) == shard)
                        .map(|(tag, state)| (tag.clone(), state.clone())),
                );
            }
            let clock = MeasurementClock::starting_at(
                visits
                    .tags
                    .values()
                    .map(belfry_core::zones::TagState::last_seen_t)
                    .max_by(f64::total_cmp),
            );
            // A zone removed since the checkpoint ends its visits here (emitted at start).
            let mut fired = Vec::new();
            let engine =
                ZoneEngine::restore(opts.zones.clone(), opts.zone_options, visits, &mut fired);
            let worker = Worker {
                shard,
                rx,
                set,
                layout: layout_rx.clone(),
                latest: Arc::clone(&latest),
                stream: stream.clone(),
                store: store.clone(),
                silence_timeout: opts.silence_timeout,
                engine,
                zones: zones_rx.clone(),
                kinds: kinds_rx.clone(),
                events: events.clone(),
                fired,
                live: false,
                clock,
            };
            tasks.spawn(worker.run(cancel.clone()));
        }
        Self {
            senders,
            latest,
            stream,
            layout: layout_tx,
            events,
            zones: zones_tx,
            kinds: kinds_tx,
        }
    }

    /// Sends the registry's kinds to every worker: the trackers of tags whose kind changed
    /// re-match their profile.
    pub fn publish_kinds(&self, entries: &[belfry_proto::api::RegistryEntry]) {
        let _ = self.kinds.send(Arc::new(kinds_of(entries)));
    }

    /// Routes frames to their workers, waiting while a worker's queue is full (that wait is
    /// the backpressure ingest passes on by not acknowledging). Returns whether it waited.
    pub async fn route(&self, frames: Vec<Frame>) -> bool {
        let n = self.senders.len();
        if n == 1 {
            return self.send(0, Work::Frames(frames)).await;
        }
        let mut per: Vec<Vec<Frame>> = (0..n).map(|_| Vec::new()).collect();
        for f in frames {
            per[self.latest.shard_of(f.tag.as_str())].push(f);
        }
        let mut waited = false;
        for (i, batch) in per.into_iter().enumerate() {
            if !batch.is_empty() {
                waited |= self.send(i, Work::Frames(batch)).await;
            }
        }
        waited
    }

    /// Puts checkpoint `number`'s barrier into every worker's queue, behind everything routed
    /// so far.
    pub async fn barrier(&self, number: u64) {
        for i in 0..self.senders.len() {
            self.send(i, Work::Barrier(number)).await;
        }
    }

    /// Tells every worker that the journal's re-processed frames are all in its queue before
    /// this; until then a worker's zone engine decides `lost` from the estimates only, not
    /// from the clock, which is far ahead of those old frames (a tick in the middle of them
    /// would call their tags lost at other instants than the first run did). Call once,
    /// after `ingest::recover` (or at once when there was nothing to recover).
    pub async fn recovered(&self) {
        for i in 0..self.senders.len() {
            self.send(i, Work::Recovered).await;
        }
    }

    /// The number of workers (each sends one checkpoint part).
    #[must_use]
    pub fn workers(&self) -> usize {
        self.senders.len()
    }

    async fn send(&self, i: usize, work: Work) -> bool {
        match self.senders[i].try_send(work) {
            Ok(()) => false,
            Err(mpsc::error::TrySendError::Full(work)) => {
                // A worker gone (shutdown) cannot take it; nothing else to do with it then.
                let _ = self.senders[i].send(work).await;
                true
            }
            Err(mpsc::error::TrySendError::Closed(_)) => false,
        }
    }

    /// Frames queued (in batches) across workers.
    pub fn queue_depth(&self) -> usize {
        self.senders
            .iter()
            .map(|s| s.max_capacity() - s.capacity())
            .sum()
    }
}

struct Worker {
    shard: usize,
    rx: mpsc::Receiver<Work>,
    /// The trackers of this worker's tags (restored from a checkpoint, or empty).
    set: TrackerSet,
    layout: watch::Receiver<Arc<Layout>>,
    latest: Arc<LatestView>,
    stream: broadcast::Sender<Arc<StreamItem>>,
    store: mpsc::Sender<WriteItem>,
    silence_timeout: Duration,
    /// Zone enters and exits, lost and found, of this worker's tags.
    engine: ZoneEngine,
    zones: watch::Receiver<Arc<Vec<Zone>>>,
    kinds: watch::Receiver<Arc<TagKinds>>,
    events: broadcast::Sender<Arc<EventItem>>,
    /// The engine's output, reused.
    fired: Vec<Event>,
    /// Past the journal's re-processed frames ([`Work::Recovered`]): the clock may decide
    /// `lost`.
    live: bool,
    /// The time `lost` is decided against.
    clock: MeasurementClock,
}

/// The zone engine's "now" for `lost`: the newest estimate's time (never ahead of the wall
/// clock) plus the wall time since it came. Not the wall clock itself: frames that arrive late
/// but without a gap in their own times (a gateway's spool drained after an outage, a replay
/// that keeps its timing from the past, the journal after a restart) are no silence, and a
/// `lost` decided by the wall clock between two of their bursts would be stamped after the
/// `found` the next burst brings. A real silence still comes: with no new estimate the clock
/// runs on with the wall time.
#[derive(Debug, Clone, Copy, Default)]
struct MeasurementClock {
    /// The newest estimate's time (capped at the wall clock) and when it came.
    newest: Option<(f64, Instant)>,
}

impl MeasurementClock {
    /// A clock at `t` (the restored engine's newest sighting) from now on.
    fn starting_at(t: Option<f64>) -> Self {
        Self {
            newest: t.map(|t| (t.min(now_unix_s()), Instant::now())),
        }
    }

    /// Takes estimates' times.
    fn advance(&mut self, newest_t: f64) {
        let t = newest_t.min(now_unix_s());
        if self.newest.is_none_or(|(c, _)| t > c) {
            self.newest = Some((t, Instant::now()));
        }
    }

    /// Now on this clock; `None` before any estimate.
    fn now(&self) -> Option<f64> {
        self.newest
            .map(|(t, at)| (t + at.elapsed().as_secs_f64()).min(now_unix_s()))
    }
}

impl Worker {
    #[tracing::instrument(name = "pipeline_worker", skip_all, fields(shard = self.shard))]
    async fn run(mut self, cancel: CancellationToken) {
        let mut out: Vec<Estimate> = Vec::with_capacity(64);
        // Restored tags are not in here until their next frame: an open epoch restored from a
        // checkpoint waits for the rest of its frames (the gateways resend them) instead of
        // being closed by a silence that was only the restart.
        let mut last_arrival: HashMap<TagId, Instant> = HashMap::new();
        let mut tick =
            tokio::time::interval(self.silence_timeout.max(Duration::from_millis(10)) / 2);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        // Restored counters were exported by the previous run.
        let mut stats_seen = self.set.stats();
        self.emit().await;
        loop {
            tokio::select! {
                work = self.rx.recv() => {
                    let Some(work) = work else { break };
                    self.take(work, &mut last_arrival, &mut out).await;
                }
                _ = tick.tick() => {
                    let now = Instant::now();
                    let timeout = self.silence_timeout;
                    let set = &mut self.set;
                    last_arrival.retain(|tag, t| {
                        if now.duration_since(*t) >= timeout {
                            set.flush_tag(tag.as_str(), &mut out);
                            false
                        } else {
                            true
                        }
                    });
                    self.publish(&mut out).await;
                    if self.live && let Some(now_t) = self.clock.now() {
                        self.engine.tick(now_t, &mut self.fired);
                    }
                    self.emit().await;
                    export_stats(&self.set, &mut stats_seen);
                }
                changed = self.zones.changed() => {
                    if changed.is_err() { break; }
                    let zones = Vec::clone(&self.zones.borrow_and_update());
                    self.engine.set_zones(zones, now_unix_s(), &mut self.fired);
                    self.emit().await;
                }
                changed = self.kinds.changed() => {
                    if changed.is_err() { break; }
                    let kinds = Arc::clone(&self.kinds.borrow_and_update());
                    self.set.set_kinds(kinds);
                }
                changed = self.layout.changed() => {
                    if changed.is_err() { break; }
                    let layout = Arc::clone(&self.layout.borrow_and_update());
                    self.set.set_layout(layout);
                }
                () = cancel.cancelled() => break,
            }
        }
        // Shutdown: take what is still queued (a final checkpoint's barrier among it, taken
        // before the flush below, so a restart continues the open epochs instead of starting
        // after them), close every open epoch, publish and store it.
        while let Ok(work) = self.rx.try_recv() {
            self.take(work, &mut last_arrival, &mut out).await;
        }
        self.set.flush(&mut out);
        self.publish(&mut out).await;
        export_stats(&self.set, &mut stats_seen);
    }

    async fn take(
        &mut self,
        work: Work,
        last_arrival: &mut HashMap<TagId, Instant>,
        out: &mut Vec<Estimate>,
    ) {
        match work {
            Work::Frames(batch) => {
                let now = Instant::now();
                for f in batch {
                    match last_arrival.get_mut(f.tag.as_str()) {
                        Some(t) => *t = now,
                        None => {
                            last_arrival.insert(f.tag.clone(), now);
                        }
                    }
                    self.set.push(f, out);
                }
                self.publish(out).await;
            }
            Work::Recovered => self.live = true,
            Work::Barrier(number) => {
                // A copy only: the writer serialises it (off this worker's queue).
                let part = CheckpointPart::Trackers {
                    number,
                    shard: self.shard,
                    state: Box::new(self.set.snapshot()),
                    zones: Box::new(self.engine.state()),
                };
                let _ = self.store.send(WriteItem::Checkpoint(part)).await;
            }
        }
    }

    async fn publish(&mut self, out: &mut Vec<Estimate>) {
        if out.is_empty() {
            return;
        }
        metrics::counter!(ESTIMATES_TOTAL).increment(out.len() as u64);
        if let Some(t) = out.iter().map(|e| e.t).max_by(f64::total_cmp) {
            self.clock.advance(t);
        }
        for est in out.drain(..) {
            let est = Arc::new(est);
            self.engine.observe_estimate(&est, &mut self.fired);
            if self.stream.receiver_count() > 0 {
                match serde_json::to_vec(&*est) {
                    Ok(json) => {
                        let _ = self.stream.send(Arc::new(StreamItem {
                            tag: est.tag.clone(),
                            json: Bytes::from(json),
                        }));
                    }
                    Err(e) => tracing::error!(error = %e, "estimate did not serialise"),
                }
            }
            self.latest.put(self.shard, Arc::clone(&est));
            // Waits while the store is behind: see the module docs. An error means the writer
            // is gone (shutdown after its grace), when there is nothing left to do.
            let _ = self.store.send(WriteItem::Position(est)).await;
        }
        self.emit().await;
    }

    /// Sends the engine's events to subscribers and the store (after the positions they
    /// were derived from: the same batch or an earlier one).
    async fn emit(&mut self) {
        if self.fired.is_empty() {
            return;
        }
        metrics::counter!(EVENTS_TOTAL).increment(self.fired.len() as u64);
        for ev in self.fired.drain(..) {
            if self.events.receiver_count() > 0
                && let Some(item) = EventItem::new(ev.clone())
            {
                let _ = self.events.send(Arc::new(item));
            }
            let _ = self.store.send(WriteItem::Event(Arc::new(ev))).await;
        }
    }
}

/// Adds what the trackers counted since the last call to the metrics.
fn export_stats(set: &TrackerSet, seen: &mut belfry_core::tracker::TrackerStats) {
    let now = set.stats();
    let d = |a: u64, b: u64| a.saturating_sub(b);
    metrics::counter!(FRAMES_TRACKED_TOTAL).increment(d(now.frames, seen.frames));
    metrics::counter!(FRAMES_DROPPED_TOTAL, REASON => "late").increment(d(now.late, seen.late));
    metrics::counter!(FRAMES_DROPPED_TOTAL, REASON => "unknown_anchor")
        .increment(d(now.unknown_anchor, seen.unknown_anchor));
    metrics::counter!(FRAMES_DROPPED_TOTAL, REASON => "bad_range")
        .increment(d(now.bad_range, seen.bad_range));
    metrics::counter!(EPOCHS_TOTAL).increment(d(now.epochs, seen.epochs));
    metrics::counter!(RANGES_REPLACED_TOTAL).increment(d(now.replaced, seen.replaced));
    metrics::counter!(RANGES_GATED_TOTAL).increment(d(now.gated, seen.gated));
    metrics::counter!(REACQUISITIONS_TOTAL).increment(d(now.reacquired, seen.reacquired));
    metrics::counter!(ESTIMATES_DIVERGED_TOTAL).increment(d(now.diverged, seen.diverged));
    *seen = now;
}

#[cfg(test)]
mod clock_tests {
    use super::*;

    /// The clock runs from the newest estimate's time, not from the wall clock: an hour-old
    /// estimate puts it an hour back (so old frames arriving now are no silence), an older
    /// one does not move it back, a future one is capped at the wall clock, and it runs on
    /// with the wall time.
    #[test]
    fn the_clock_follows_the_estimates_and_runs_on_with_the_wall_time() {
        assert_eq!(MeasurementClock::default().now(), None);
        let wall = now_unix_s();
        let mut c = MeasurementClock::starting_at(Some(wall - 3_600.0));
        let now = c.now().unwrap();
        assert!((now - (wall - 3_600.0)).abs() < 1.0, "{now} against {wall}");
        c.advance(wall - 7_200.0);
        assert!(
            (c.now().unwrap() - (wall - 3_600.0)).abs() < 1.0,
            "not moved back"
        );
        c.advance(wall - 1_800.0);
        assert!((c.now().unwrap() - (wall - 1_800.0)).abs() < 1.0);
        std::thread::sleep(Duration::from_millis(200));
        let ran = c.now().unwrap() - (wall - 1_800.0);
        assert!((0.2..1.0).contains(&ran), "ran {ran} s in 0.2 s");
        c.advance(wall + 600.0);
        assert!(c.now().unwrap() <= now_unix_s(), "capped at the wall clock");
    }
}
