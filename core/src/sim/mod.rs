//! Seeded facility simulator with ground truth.
//!
//! This module owns the `[simulation]` table of a facility file ([`SimulationSpec`]) and the
//! [`Simulator`] that turns it into the frames real hardware would send, together with the
//! true position of every tag at every ranging epoch ([`TruthSample`]). One TOML file is
//! therefore both the facility the tracker runs on and the scenario that feeds it.
//!
//! What is modelled, and why:
//! - **Motion**: waypoint loops, back-and-forth lines with pauses, random walks (random
//!   waypoints within a rectangle) and stationary tags, at a constant speed.
//! - **Ranging**: per tag, one epoch every `1 / rate_hz` seconds gives one frame per anchor,
//!   the frames `anchor_stagger_s` apart (hardware ranges anchors one after another; the
//!   tracker groups them back into an epoch with `tracking.epoch_window_s`). All ranges of an
//!   epoch are measured at the tag's position at the epoch's time, the time of its truth
//!   sample: an epoch is the instant the tracker assumes it is.
//! - **Noise** per technology (`positioning.md` section 1): ultrasonic threshold detection is
//!   late by up to one wavelength (uniform in `[0, lambda)`) plus optional Gaussian noise; CSS
//!   ranges carry a proportional bias (+18 %) plus Gaussian noise (0.85 m^2); UWB Gaussian
//!   noise. RF frames are either SDS-TWR timings (random reply delays, per-node clock drift)
//!   or plain `range` frames.
//! - **NLOS**: axis-aligned boxes that block any anchor-tag segment through their interior,
//!   and timed windows per anchor (and tag); either adds a uniform excess range (a reflected
//!   path) or drops the frame (no echo). Anchors can have a maximum range.
//! - **Link truth**: [`Simulator::link_truth`] tells, for any anchor-tag link at an epoch,
//!   whether it is LOS, NLOS (with the mean and variance of the excess) or lost, from the
//!   same list of effects the frames are drawn from; the accuracy tools use it for bounds.
//! - **Odometry**: the true motion since the previous odom frame, distorted by a scale error,
//!   an accumulating heading bias and per-frame noise, in displacement or velocity form.
//!
//! The simulator is a stream: [`Simulator::next_event`] (also its [`Iterator`]) yields events
//! in time order across all tags (a k-way merge over the tags' next event times), and
//! [`Simulator::next_batch`] / [`Simulator::fill_until`] group them into time slices for a
//! real-time sender or a load generator. Apart from the frames themselves nothing is allocated
//! per event. The core is sans-IO: no files, no clock; the binaries write the output.
//!
//! Determinism: the same facility and seed give the same events, bit for bit. Every random
//! stream is derived from the seed and the *id* of the tag or anchor it belongs to (not its
//! index), and a tag's default epoch phase from its id, so adding, removing or reordering a
//! tag leaves every other tag's output unchanged.
//!
//! The module is a folder of one concept per file:
//! - `spec`: the `[simulation]` table's types and defaults;
//! - `validate`: their validation against the facility, and [`SimError`];
//! - [`Scenario`] (`scenario`): a facility file and its `[simulation]` table, parsed from one
//!   text, so that the facility's own parsing (`config`) does not depend on the simulator;
//! - `motion`: the tags' true paths and the geometry they need;
//! - `streams`: the seeded random streams;
//! - `world`: anchors, obstacles, physics and the per-tag state;
//! - this file: the [`Simulator`] stream (the k-way merge over the tags) and [`run_all`].

mod motion;
mod scenario;
mod spec;
mod streams;
mod validate;
mod world;

use std::cmp::{Ordering, Reverse};
use std::collections::{BinaryHeap, HashMap};

use belfry_proto::{Frame, TagId};
use rand::Rng;

pub use motion::segment_crosses_box;
pub use scenario::Scenario;
pub use spec::{
    AnchorSimSpec, CssNoise, DEFAULT_ANCHOR_STAGGER_S, DEFAULT_START_T, NlosWindowSpec, NoiseSpec,
    ObstacleSpec, OdometrySpec, PathSpec, RfFrames, SimulationSpec, TagSpec, TwrSpec,
    UltrasonicNoise, UwbNoise,
};
use streams::{Purpose, stream};
pub use validate::{MAX_RATE_HZ, SimError};
use validate::{effect, invalid};
pub use world::{LinkTruth, TruthSample};
use world::{Next, Obstacle, SimAnchor, TagState, Window, World, tag_state};

use crate::HasPosition;
use crate::Vector3;
use crate::ranging::{DEFAULT_ULTRASONIC_FREQUENCY_HZ, speed_of_sound_mps};
use belfry_proto::api::Ranging;

/// Default length of a [`Simulator::next_batch`] time slice, seconds.
pub const DEFAULT_BATCH_S: f64 = 0.1;

/// One output of the simulator.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// A frame, as hardware would send it.
    Frame(Frame),
    /// The truth of a ranging epoch; it precedes the epoch's frames.
    Truth(TruthSample),
}

impl Event {
    /// The event's time, Unix seconds.
    #[must_use]
    pub fn t(&self) -> f64 {
        match self {
            Event::Frame(f) => f.t,
            Event::Truth(s) => s.t,
        }
    }
}

/// The events of one time slice, each list in time order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Batch {
    /// Frames with `t` before `until_t`, in time order.
    pub frames: Vec<Frame>,
    /// Truth samples with `t` before `until_t`, in time order.
    pub truth: Vec<TruthSample>,
    /// End (exclusive) of the slice, Unix seconds: a real-time sender may send the batch at
    /// this time.
    pub until_t: f64,
}

impl Batch {
    /// Empties the lists, keeping their capacity.
    pub fn clear(&mut self) {
        self.frames.clear();
        self.truth.clear();
    }
}

/// Overrides of the scenario for one run.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SimOptions {
    /// Seed instead of `simulation.seed`.
    pub seed: Option<u64>,
    /// Duration instead of `simulation.duration_s` (`f64::INFINITY`: endless).
    pub duration_s: Option<f64>,
    /// Start time instead of `simulation.start_t` (a real-time sender starts now).
    pub start_t: Option<f64>,
}

/// Heap entry: a tag's next event time (seconds since the start); ties go to the lower tag
/// index, so the merge is deterministic.
#[derive(Debug, Clone, Copy)]
struct Key {
    t_s: f64,
    tag: usize,
}

impl PartialEq for Key {
    fn eq(&self, other: &Self) -> bool {
        self.cmp(other) == Ordering::Equal
    }
}
impl Eq for Key {}
impl PartialOrd for Key {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Key {
    fn cmp(&self, other: &Self) -> Ordering {
        self.t_s
            .total_cmp(&other.t_s)
            .then(self.tag.cmp(&other.tag))
    }
}

/// A running simulation: yields frames and truth in time order.
///
/// # Examples
/// ```
/// use belfry_core::sim::{Event, Scenario, Simulator};
///
/// let scenario = Scenario::from_toml(r#"
/// [[anchors]]
/// id = "A1"
/// position = [0.0, 0.0, 3.0]
/// ranging = "uwb"
///
/// [simulation]
/// duration_s = 1.0
///
/// [[simulation.tags]]
/// id = "T1"
/// rate_hz = 10.0
/// path = { kind = "stationary", position = [1.0, 2.0] }
/// "#).unwrap();
/// let mut sim = Simulator::new(&scenario, Some(7)).unwrap();
/// let frames = sim.by_ref().filter(|e| matches!(e, Event::Frame(_))).count();
/// assert_eq!(frames, 10);
/// ```
#[derive(Debug)]
pub struct Simulator {
    world: World,
    tags: Vec<TagState>,
    heap: BinaryHeap<Reverse<Key>>,
    seed: u64,
    batch_s: f64,
    /// Start of the next [`Simulator::next_batch`] slice, seconds since the start.
    cursor_s: f64,
}

impl Simulator {
    /// A simulator for the scenario's `[simulation]`, with `seed` instead of
    /// `simulation.seed` when given.
    ///
    /// # Errors
    /// [`SimError::NoSimulation`] without a `[simulation]` table, [`SimError::Invalid`]
    /// naming the key of a bad value.
    pub fn new(scenario: &Scenario, seed: Option<u64>) -> Result<Self, SimError> {
        Self::with_options(
            scenario,
            &SimOptions {
                seed,
                ..SimOptions::default()
            },
        )
    }

    /// A simulator with overrides of the seed, duration and start time.
    ///
    /// # Errors
    /// As [`Simulator::new`]; an override is checked like the key it replaces.
    pub fn with_options(scenario: &Scenario, options: &SimOptions) -> Result<Self, SimError> {
        let facility = &scenario.facility;
        let mut spec = scenario.simulation.clone().ok_or(SimError::NoSimulation)?;
        if let Some(seed) = options.seed {
            spec.seed = seed;
        }
        if let Some(d) = options.duration_s {
            spec.duration_s = d;
        }
        if let Some(t) = options.start_t {
            spec.start_t = t;
        }
        spec.validate(facility)?;
        let seed = spec.seed;
        let c = speed_of_sound_mps(spec.temperature_c);
        let overrides: HashMap<&str, &AnchorSimSpec> =
            spec.anchors.iter().map(|a| (a.id.as_str(), a)).collect();
        let anchors = facility
            .anchors
            .iter()
            .map(|a| {
                let id = a.id.as_str();
                let over = overrides.get(id);
                let mut rng = stream(seed, "anchor", id, Purpose::Clock);
                let drift = spec.twr.clock_drift_ppm * 1e-6 * (2.0 * rng.random::<f64>() - 1.0);
                let (b, spread) = match a.ranging {
                    Ranging::Css => (spec.noise.css.bias, spec.noise.css.bias_spread),
                    Ranging::Uwb => (spec.noise.uwb.bias, spec.noise.uwb.bias_spread),
                    Ranging::Ultrasonic => (0.0, 0.0),
                };
                let offset = spread * (2.0 * rng.random::<f64>() - 1.0);
                SimAnchor {
                    id: a.id.clone(),
                    position: a.position(),
                    ranging: a.ranging,
                    wavelength_m: c / a.frequency_hz.unwrap_or(DEFAULT_ULTRASONIC_FREQUENCY_HZ),
                    bias: over.and_then(|o| o.bias).unwrap_or(b + offset),
                    drift,
                    max_range_m: over
                        .and_then(|o| o.max_range_m)
                        .or(spec.max_range_m)
                        .unwrap_or(f64::INFINITY),
                }
            })
            .collect();
        let anchor_index = |id: &str| {
            facility
                .anchors
                .iter()
                .position(|a| a.id.as_str() == id)
                .unwrap_or(0)
        };
        let tag_index = |id: &str| {
            spec.tags
                .iter()
                .position(|t| t.id.as_str() == id)
                .unwrap_or(0)
        };
        let mut windows = Vec::with_capacity(spec.nlos.len());
        for (i, w) in spec.nlos.iter().enumerate() {
            windows.push(Window {
                anchor: anchor_index(w.anchor.as_str()),
                tag: w.tag.as_ref().map(|t| tag_index(t.as_str())),
                from_s: w.from_s,
                to_s: w.to_s,
                effect: effect(&format!("simulation.nlos[{i}]"), w.excess_m, w.drop)?,
            });
        }
        let mut obstacles = Vec::with_capacity(spec.obstacles.len());
        for (i, o) in spec.obstacles.iter().enumerate() {
            obstacles.push(Obstacle {
                min: o.min,
                max: o.max,
                effect: effect(&format!("simulation.obstacles[{i}]"), o.excess_m, o.drop)?,
            });
        }
        let tags: Vec<TagState> = spec
            .tags
            .iter()
            .map(|t| tag_state(t, seed, facility, spec.twr.clock_drift_ppm))
            .collect();
        let world = World {
            start_t: spec.start_t,
            duration_s: spec.duration_s,
            stagger_s: spec.anchor_stagger_s,
            gateway: spec.gateway.clone(),
            anchors,
            obstacles,
            windows,
            speed_of_sound_mps: c,
            temp_c: spec.report_temperature.then_some(spec.temperature_c),
            rf_frames: spec.rf_frames,
            twr: spec.twr.clone(),
            noise: spec.noise.clone(),
        };
        let mut heap = BinaryHeap::with_capacity(tags.len());
        for (i, tag) in tags.iter().enumerate() {
            if let Some((t_s, _)) = tag.next(world.duration_s) {
                heap.push(Reverse(Key { t_s, tag: i }));
            }
        }
        Ok(Self {
            world,
            tags,
            heap,
            seed,
            batch_s: DEFAULT_BATCH_S,
            cursor_s: 0.0,
        })
    }

    /// The seed in use.
    #[must_use]
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Start of the simulation, Unix seconds.
    #[must_use]
    pub fn start_t(&self) -> f64 {
        self.world.start_t
    }

    /// End of the simulation, Unix seconds: no epoch or odom frame at or after it (the last
    /// epoch's staggered frames may follow it by a few milliseconds).
    #[must_use]
    pub fn end_t(&self) -> f64 {
        self.world.start_t + self.world.duration_s
    }

    /// The simulated tags' ids, in scenario order.
    pub fn tag_ids(&self) -> impl Iterator<Item = &TagId> {
        self.tags.iter().map(|t| &t.id)
    }

    /// The ground truth of the link between anchor `anchor` (index into the facility's
    /// anchors) and tag `tag` (index in [`Simulator::tag_ids`]) for a ranging epoch at `t`
    /// (Unix seconds) with the tag at `position`: LOS, NLOS with the mean and variance of
    /// the excess its range carries, or lost. `None` for an index out of range.
    ///
    /// A side channel for the accuracy tools: it reads the scenario only (it draws nothing),
    /// so asking it never changes the frames. The answer is exact for the epoch's truth
    /// sample (its `t` and `position`), the instant the simulator measures all of the epoch's
    /// ranges (up to the rounding of `t` minus the start time right at a window's edge).
    #[must_use]
    pub fn link_truth(
        &self,
        anchor: usize,
        tag: usize,
        t: f64,
        position: [f64; 3],
    ) -> Option<LinkTruth> {
        if tag >= self.tags.len() {
            return None;
        }
        self.world
            .link_truth(anchor, tag, t - self.world.start_t, Vector3::from(position))
    }

    /// Time of the next event, Unix seconds; `None` when the simulation is over.
    #[must_use]
    pub fn peek_t(&self) -> Option<f64> {
        self.heap
            .peek()
            .map(|Reverse(k)| self.world.start_t + k.t_s)
    }

    /// Whether every event has been yielded.
    #[must_use]
    pub fn is_finished(&self) -> bool {
        self.heap.is_empty()
    }

    /// The next event in time order across all tags; `None` at the end.
    pub fn next_event(&mut self) -> Option<Event> {
        loop {
            let Reverse(key) = self.heap.pop()?;
            let tag = &mut self.tags[key.tag];
            let event = match tag.next(self.world.duration_s) {
                Some((_, Next::Odom)) => tag.odometry(&self.world).map(Event::Frame),
                Some((_, Next::Pending)) => tag.pending.pop_front().map(|(_, f)| Event::Frame(f)),
                Some((t_s, Next::Epoch)) => {
                    Some(Event::Truth(tag.epoch(&self.world, key.tag, t_s)))
                }
                None => None,
            };
            if let Some((t_s, _)) = tag.next(self.world.duration_s) {
                self.heap.push(Reverse(Key { t_s, tag: key.tag }));
            }
            // Every heap entry stands for an event, so this always returns; the loop only
            // guards against a tag whose state and heap entry disagree.
            if event.is_some() {
                return event;
            }
        }
    }

    /// Appends every event before `until_t` (Unix seconds) to `out`, frames and truth each in
    /// time order, and sets `out.until_t`; returns the number of events appended.
    pub fn fill_until(&mut self, until_t: f64, out: &mut Batch) -> usize {
        let until_s = until_t - self.world.start_t;
        let mut n = 0;
        while self.heap.peek().is_some_and(|Reverse(k)| k.t_s < until_s) {
            match self.next_event() {
                Some(Event::Frame(f)) => out.frames.push(f),
                Some(Event::Truth(s)) => out.truth.push(s),
                None => break,
            }
            n += 1;
        }
        out.until_t = until_t;
        n
    }

    /// Sets the length of the slices [`Simulator::next_batch`] returns (default 0.1 s).
    pub fn set_batch_s(&mut self, batch_s: f64) {
        if batch_s.is_finite() && batch_s > 0.0 {
            self.batch_s = batch_s;
        }
    }

    /// The events of the next time slice `[start + n * batch_s, start + (n + 1) * batch_s)`;
    /// a slice may be empty. `None` once the simulation is over.
    pub fn next_batch(&mut self) -> Option<Batch> {
        if self.is_finished() {
            return None;
        }
        let mut batch = Batch::default();
        self.cursor_s += self.batch_s;
        self.fill_until(self.world.start_t + self.cursor_s, &mut batch);
        Some(batch)
    }
}

impl Iterator for Simulator {
    type Item = Event;

    fn next(&mut self) -> Option<Event> {
        self.next_event()
    }
}

/// Runs the whole scenario: every frame and every truth sample, each in time order.
///
/// # Errors
/// As [`Simulator::new`]; an endless scenario (`duration_s = inf`) is refused.
pub fn run_all(
    scenario: &Scenario,
    seed: Option<u64>,
) -> Result<(Vec<Frame>, Vec<TruthSample>), SimError> {
    let sim = Simulator::new(scenario, seed)?;
    if !sim.world.duration_s.is_finite() {
        return Err(invalid(
            "simulation.duration_s",
            "run_all needs a finite duration",
        ));
    }
    let mut frames = Vec::new();
    let mut truth = Vec::new();
    for event in sim {
        match event {
            Event::Frame(f) => frames.push(f),
            Event::Truth(s) => truth.push(s),
        }
    }
    Ok((frames, truth))
}

#[cfg(test)]
mod tests;
