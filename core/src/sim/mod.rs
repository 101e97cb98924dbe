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
//! - **A harder world**, every part opt-in (a scenario that asks for none of it gives the
//!   frames it always gave): obstacle excess fixed by geometry (a smooth random field per
//!   anchor and obstacle, `simulation.excess.field`) with a log-normal tail; soft obstacles
//!   that delay the direct path by 0.05-0.5 m; detection that fails per obstacle and with
//!   the excess; the wearer's body shadowing the anchors behind them; anchors placed with a
//!   survey error the tracker does not know; anchor outages; dwells on paths (`excess`).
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
//! - `excess`: excess distributions (uniform, log-normal tail), their moments, and the
//!   random field that fixes an excess by geometry;
//! - `world`: anchors, obstacles, physics and the per-tag state;
//! - this file: the [`Simulator`] stream (the k-way merge over the tags) and [`run_all`].

mod excess;
mod motion;
mod scenario;
mod spec;
mod streams;
mod validate;
mod world;

use std::cmp::{Ordering, Reverse};
use std::collections::{BinaryHeap, HashMap};
use std::sync::Mutex;

use belfry_proto::{Frame, TagId};
use rand::Rng;

pub use crate::geometry::sight::segment_crosses_box;
pub use scenario::Scenario;
pub use spec::{
    AnchorSimSpec, BodyShadowingSpec, CssNoise, DEFAULT_ANCHOR_STAGGER_S,
    DEFAULT_OUTAGE_DURATION_S, DEFAULT_SOFT_EXCESS_M, DEFAULT_START_T, ExcessSpec, NlosWindowSpec,
    NoiseSpec, ObstacleKind, ObstacleSpec, OdometrySpec, OutageSpec, PathSpec, RfFrames,
    SimulationSpec, StopSpec, TagSpec, TwrSpec, UltrasonicNoise, UwbNoise,
};
use streams::{Purpose, normal, stream};
pub use validate::{MAX_OUTAGE_HORIZON_S, MAX_RATE_HZ, SimError};
use validate::{effect, invalid};
pub use world::{LinkTruth, TruthSample};
use world::{Next, Obstacle, SimAnchor, TagState, Window, World, body, tag_state};

use crate::HasPosition;
use crate::Vector3;
use crate::ranging::{DEFAULT_ULTRASONIC_FREQUENCY_HZ, speed_of_sound_mps};
use belfry_proto::api::Ranging;
use excess::{ExcessDist, Field, Tail};
use motion::Motion;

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
    /// Per tag, a replay of its motion for [`Simulator::link_truth`] (body-shadowed tags
    /// only: their shadow depends on the walking direction), with the time it was last
    /// queried at; a query before that time restarts the replay.
    oracle: Mutex<Vec<Option<(f64, Motion)>>>,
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
        let anchors: Vec<SimAnchor> = facility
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
                // The survey error: the true position is off the configured one. Its own
                // stream, and no draw at all without it, so the clock stream is unchanged.
                let survey = match over.and_then(|o| o.survey_error_m) {
                    Some(e) => Vector3::from(e),
                    None if spec.anchor_survey_error_m > 0.0 => {
                        let mut rng = stream(seed, "anchor", id, Purpose::Survey);
                        // Isotropic: each axis sigma / sqrt(3), so the RMS length is sigma.
                        let s = spec.anchor_survey_error_m / 3f64.sqrt();
                        Vector3::new(normal(&mut rng), normal(&mut rng), normal(&mut rng)) * s
                    }
                    None => Vector3::zeros(),
                };
                SimAnchor {
                    id: a.id.clone(),
                    position: a.position() + survey,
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
        let ex = &spec.excess;
        let tail = (ex.tail_share > 0.0).then_some(Tail {
            share: ex.tail_share,
            from_m: ex.tail_from_m,
            median_m: ex.tail_median_m,
            sigma: ex.tail_sigma,
        });
        let mut obstacles = Vec::with_capacity(spec.obstacles.len());
        for (i, o) in spec.obstacles.iter().enumerate() {
            let soft = o.kind == ObstacleKind::Soft;
            let excess_m = o
                .excess_m
                .or((soft && !o.drop).then_some(DEFAULT_SOFT_EXCESS_M));
            let excess = match effect(&format!("simulation.obstacles[{i}]"), excess_m, o.drop)? {
                validate::Effect::Drop => None,
                validate::Effect::Excess { lo_m, hi_m } => Some(ExcessDist {
                    lo_m,
                    hi_m,
                    // A thin obstacle delays the direct path; only reflections have tails.
                    tail: if soft { None } else { tail },
                }),
            };
            obstacles.push(Obstacle {
                min: o.min,
                max: o.max,
                excess,
                loss: o.loss,
            });
        }
        let fields = if ex.field {
            let mut fields = Vec::with_capacity(obstacles.len() * anchors.len());
            for i in 0..obstacles.len() {
                for a in &anchors {
                    // Keyed by the anchor's id and the obstacle's index: one field per
                    // anchor and obstacle, independent of each other.
                    let key = format!("{}/{i}", a.id.as_str());
                    let mut rng = stream(seed, "field", &key, Purpose::Field);
                    fields.push(Field::new(ex.correlation_m, ex.field_terms, &mut rng));
                }
            }
            fields
        } else {
            Vec::new()
        };
        let outages = outages(&spec, facility, &anchors, seed);
        let tags: Vec<TagState> = spec
            .tags
            .iter()
            .map(|t| tag_state(t, seed, facility, spec.twr.clock_drift_ppm))
            .collect();
        let bodies = spec.tags.iter().map(|t| body(t, seed)).collect();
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
            fields,
            bodies,
            outages,
            loss_per_m: ex.loss_per_m,
            moments: Mutex::new(HashMap::new()),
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
            oracle: Mutex::new(Vec::new()),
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
    /// For a body-shadowed tag it replays the tag's motion to find its walking direction;
    /// that is cheapest when each tag is asked about in time order.
    ///
    /// What it cannot tell: whether a frame survived detection (obstacle and body `loss`,
    /// `simulation.excess.loss_per_m`) is a draw; an NLOS answer is the truth of the range
    /// if one arrives.
    #[must_use]
    pub fn link_truth(
        &self,
        anchor: usize,
        tag: usize,
        t: f64,
        position: [f64; 3],
    ) -> Option<LinkTruth> {
        let state = self.tags.get(tag)?;
        let t_s = t - self.world.start_t;
        let heading = match (&self.world.bodies[tag], &state.motion_template) {
            (Some(_), Some(template)) => self.oracle_heading(tag, template, t_s),
            _ => None,
        };
        self.world
            .link_truth(anchor, tag, t_s, Vector3::from(position), heading)
    }

    /// The walking direction of tag `tag` at `t_s`, from a replay of its motion.
    fn oracle_heading(&self, tag: usize, template: &Motion, t_s: f64) -> Option<f64> {
        let mut oracle = self
            .oracle
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if oracle.len() < self.tags.len() {
            oracle.resize_with(self.tags.len(), || None);
        }
        let slot = &mut oracle[tag];
        // The random walk only draws forwards: an earlier time needs a fresh replay.
        if slot.as_ref().is_none_or(|(last_s, _)| *last_s > t_s) {
            *slot = Some((t_s, template.clone()));
        }
        let (last_s, motion) = slot.as_mut()?;
        *last_s = t_s;
        motion.at(t_s);
        motion.heading(t_s)
    }

    /// The true position of anchor `anchor` (index into the facility's anchors): the
    /// configured one plus its survey error. `None` for an index out of range.
    #[must_use]
    pub fn true_anchor_position(&self, anchor: usize) -> Option<[f64; 3]> {
        self.world.anchors.get(anchor).map(|a| a.position.into())
    }

    /// The outage windows of anchor `anchor`, Unix seconds `[from, to)`, in time order
    /// (the listed ones and the random ones, merged).
    pub fn outages(&self, anchor: usize) -> impl Iterator<Item = (f64, f64)> + '_ {
        let start = self.world.start_t;
        self.world
            .outages
            .get(anchor)
            .into_iter()
            .flatten()
            .map(move |&(a, b)| (start + a, start + b))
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

/// The outage windows of every anchor (indices of the facility's), seconds since the start,
/// sorted and merged: the listed ones and, with `outage_rate_per_h`, random ones (gaps of
/// uptime exponential with that rate, lengths uniform in `outage_duration_s`, drawn from the
/// anchor's own stream up to the end of the simulation, at most [`MAX_OUTAGE_HORIZON_S`]).
fn outages(
    spec: &SimulationSpec,
    facility: &crate::config::Facility,
    anchors: &[SimAnchor],
    seed: u64,
) -> Vec<Vec<(f64, f64)>> {
    let mut out: Vec<Vec<(f64, f64)>> = vec![Vec::new(); anchors.len()];
    for o in &spec.outages {
        if let Some(i) = facility
            .anchors
            .iter()
            .position(|a| a.id.as_str() == o.anchor.as_str())
        {
            out[i].push((o.from_s, o.to_s));
        }
    }
    if spec.outage_rate_per_h > 0.0 {
        let rate_per_s = spec.outage_rate_per_h / 3600.0;
        let horizon_s = spec.duration_s.min(MAX_OUTAGE_HORIZON_S);
        let [lo, hi] = spec.outage_duration_s;
        for (a, list) in anchors.iter().zip(&mut out) {
            let mut rng = stream(seed, "anchor", a.id.as_str(), Purpose::Outage);
            let mut t_s = 0.0;
            loop {
                t_s += -(1.0 - rng.random::<f64>()).ln() / rate_per_s;
                if t_s >= horizon_s {
                    break;
                }
                let d_s = lo + (hi - lo) * rng.random::<f64>();
                list.push((t_s, t_s + d_s));
                t_s += d_s;
            }
        }
    }
    for list in &mut out {
        list.sort_by(|x, y| x.0.total_cmp(&y.0));
        let mut merged: Vec<(f64, f64)> = Vec::with_capacity(list.len());
        for &(a, b) in list.iter() {
            match merged.last_mut() {
                Some(last) if a <= last.1 => last.1 = last.1.max(b),
                _ => merged.push((a, b)),
            }
        }
        *list = merged;
    }
    out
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
