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

use std::cmp::{Ordering, Reverse};
use std::collections::{BinaryHeap, HashMap, VecDeque};
use std::f64::consts::PI;

use belfry_proto::frame::{MAX_DISTANCE_M, MAX_DURATION_S, MAX_SPEED_MPS};
use belfry_proto::time::is_valid_t;
use belfry_proto::{AnchorId, Body, Frame, GatewayId, Odometry, TagId};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::HasPosition;
use crate::Vector3;
use crate::config::{Facility, Ranging};
use crate::ranging::{
    DEFAULT_ULTRASONIC_FREQUENCY_HZ, SPEED_OF_LIGHT_MPS, speed_of_sound_mps, twr_timings,
};

/// Default simulation start: 2026-01-01T00:00:00Z, Unix seconds.
pub const DEFAULT_START_T: f64 = 1_767_225_600.0;
/// Default spacing of the frames of one epoch, seconds.
pub const DEFAULT_ANCHOR_STAGGER_S: f64 = 0.001;
/// Default length of a [`Simulator::next_batch`] time slice, seconds.
pub const DEFAULT_BATCH_S: f64 = 0.1;
/// Highest ranging or odometry rate accepted, Hz.
pub const MAX_RATE_HZ: f64 = 1_000.0;

// ---------------------------------------------------------------------------------------------
// The scenario: `[simulation]`

/// The `[simulation]` table of a facility file: the tags, their motion and the measurement
/// physics. Anchors come from the facility's `[[anchors]]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimulationSpec {
    /// Seed of every random stream (overridable on the command line).
    pub seed: u64,
    /// Time of the simulation's start, Unix seconds.
    pub start_t: f64,
    /// Length of the simulation, seconds (epochs and odometry before `start_t + duration_s`).
    pub duration_s: f64,
    /// Air temperature, degrees Celsius: sets the true speed of sound.
    pub temperature_c: f64,
    /// Whether `toa` frames carry `temp_c` (otherwise the tracker falls back to the anchor's
    /// configured temperature, which may be wrong: a systematic scale error).
    pub report_temperature: bool,
    /// Frame form of CSS and UWB measurements.
    pub rf_frames: RfFrames,
    /// Time between the frames of one epoch, seconds.
    pub anchor_stagger_s: f64,
    /// Range beyond which no anchor gives a frame, metres (none: unlimited).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_range_m: Option<f64>,
    /// Gateway id written into every frame (none: frames carry no gateway).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gateway: Option<GatewayId>,
    /// Two-way ranging timing model, for `rf_frames = "twr"`.
    pub twr: TwrSpec,
    /// Range noise per technology.
    pub noise: NoiseSpec,
    /// The simulated tags.
    pub tags: Vec<TagSpec>,
    /// Boxes that make a link NLOS.
    pub obstacles: Vec<ObstacleSpec>,
    /// Timed NLOS windows.
    pub nlos: Vec<NlosWindowSpec>,
    /// Per-anchor overrides.
    pub anchors: Vec<AnchorSimSpec>,
}

impl Default for SimulationSpec {
    fn default() -> Self {
        Self {
            seed: 0,
            start_t: DEFAULT_START_T,
            duration_s: 60.0,
            temperature_c: crate::ranging::DEFAULT_TEMPERATURE_C,
            report_temperature: true,
            rf_frames: RfFrames::Twr,
            anchor_stagger_s: DEFAULT_ANCHOR_STAGGER_S,
            max_range_m: None,
            gateway: None,
            twr: TwrSpec::default(),
            noise: NoiseSpec::default(),
            tags: Vec::new(),
            obstacles: Vec::new(),
            nlos: Vec::new(),
            anchors: Vec::new(),
        }
    }
}

/// Frame form of RF (CSS, UWB) measurements.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RfFrames {
    /// `twr` frames: SDS-TWR timings, as raw ranging hardware reports them.
    #[default]
    Twr,
    /// `range` frames: a distance computed by the hardware.
    Range,
}

/// `[simulation.twr]`: how the timings of a two-way ranging exchange are drawn.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TwrSpec {
    /// Shortest reply delay of a node, seconds.
    pub reply_min_s: f64,
    /// Longest reply delay of a node, seconds (each delay uniform in `[min, max]`).
    pub reply_max_s: f64,
    /// Each node's clock rate error is drawn once, uniform in `±clock_drift_ppm` parts per
    /// million (crystals are a few ppm off).
    pub clock_drift_ppm: f64,
}

impl Default for TwrSpec {
    fn default() -> Self {
        Self {
            reply_min_s: 100e-6,
            reply_max_s: 300e-6,
            clock_drift_ppm: 5.0,
        }
    }
}

/// `[simulation.noise]`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NoiseSpec {
    /// Ultrasonic TOA.
    pub ultrasonic: UltrasonicNoise,
    /// CSS two-way ranging.
    pub css: CssNoise,
    /// UWB two-way ranging.
    pub uwb: UwbNoise,
}

impl NoiseSpec {
    /// No noise and no bias at all: ranges equal the true path length.
    #[must_use]
    pub fn noiseless() -> Self {
        Self {
            ultrasonic: UltrasonicNoise {
                threshold_wavelengths: 0.0,
                sigma_m: 0.0,
            },
            css: CssNoise {
                bias: 0.0,
                bias_spread: 0.0,
                variance_m2: 0.0,
            },
            uwb: UwbNoise {
                bias: 0.0,
                bias_spread: 0.0,
                variance_m2: 0.0,
            },
        }
    }
}

/// `[simulation.noise.ultrasonic]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UltrasonicNoise {
    /// Threshold detection is late by a uniform `[0, threshold_wavelengths * lambda)`, lambda
    /// the carrier wavelength at the simulation's temperature and the anchor's frequency.
    pub threshold_wavelengths: f64,
    /// Standard deviation of extra Gaussian noise, metres.
    pub sigma_m: f64,
}

impl Default for UltrasonicNoise {
    fn default() -> Self {
        Self {
            threshold_wavelengths: 1.0,
            sigma_m: 0.0,
        }
    }
}

/// `[simulation.noise.css]`: measured = true * (1 + bias) + N(0, variance).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CssNoise {
    /// Proportional bias (0.18 = +18 %, the published example).
    pub bias: f64,
    /// Each anchor's bias is `bias` plus a uniform offset in `±bias_spread`, drawn once (the
    /// environment around each anchor differs).
    pub bias_spread: f64,
    /// Variance of the Gaussian noise, m^2.
    pub variance_m2: f64,
}

impl Default for CssNoise {
    fn default() -> Self {
        Self {
            bias: 0.18,
            bias_spread: 0.0,
            variance_m2: 0.85,
        }
    }
}

/// `[simulation.noise.uwb]`: measured = true * (1 + bias) + N(0, variance).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UwbNoise {
    /// Proportional bias.
    pub bias: f64,
    /// Per-anchor uniform bias offset, `±bias_spread`.
    pub bias_spread: f64,
    /// Variance of the Gaussian noise, m^2 (0.01: sigma 10 cm).
    pub variance_m2: f64,
}

impl Default for UwbNoise {
    fn default() -> Self {
        Self {
            bias: 0.0,
            bias_spread: 0.0,
            variance_m2: 0.01,
        }
    }
}

/// `[[simulation.tags]]`: one simulated tag.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TagSpec {
    /// The tag's id, as its frames name it.
    pub id: TagId,
    /// Ranging epochs per second.
    pub rate_hz: f64,
    /// Height of the tag for 2-coordinate waypoints, metres (default
    /// `tracking.tag_height_m`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub height_m: Option<f64>,
    /// Speed along the path, m/s (needed by every path but `stationary`).
    #[serde(default)]
    pub speed_mps: f64,
    /// Time of the first epoch after the start, seconds, in `[0, 1 / rate_hz)`; default
    /// derived from the id, which spreads the epochs of many tags evenly.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub phase_s: Option<f64>,
    /// How the tag moves.
    pub path: PathSpec,
    /// The tag's own odometry.
    #[serde(default)]
    pub odometry: OdometrySpec,
    /// Technologies the tag ranges with (empty: every anchor).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub ranging: Vec<Ranging>,
}

/// How a tag moves. Points are `[x, y]` (at the tag's height) or `[x, y, z]`, metres.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum PathSpec {
    /// Stands still.
    Stationary {
        /// Where.
        position: Vec<f64>,
    },
    /// Goes round a closed polygon of waypoints (last back to first), again and again.
    Loop {
        /// The corners, at least two.
        waypoints: Vec<Vec<f64>>,
        /// Distance along the loop at the start, metres (spreads tags on one loop).
        #[serde(default)]
        start_m: f64,
    },
    /// Goes back and forth between two points, pausing at each end.
    Line {
        /// One end.
        from: Vec<f64>,
        /// The other end.
        to: Vec<f64>,
        /// Pause at each end, seconds.
        #[serde(default)]
        pause_s: f64,
        /// Distance from `from` at the start, metres (along the way out and back).
        #[serde(default)]
        start_m: f64,
    },
    /// Walks from one uniformly drawn point of the rectangle to the next (a random-waypoint
    /// walk), pausing a uniform `[0, pause_max_s]` at each.
    RandomWalk {
        /// Lower corner `[x, y]`.
        min: [f64; 2],
        /// Upper corner `[x, y]`.
        max: [f64; 2],
        /// Starting point (default: drawn within the rectangle).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        start: Option<[f64; 2]>,
        /// Longest pause at a waypoint, seconds.
        #[serde(default)]
        pause_max_s: f64,
    },
}

/// The odometry a tag reports. Odometry is planar (wheels and a gyro): it reports x and y.
/// The heading error grows as `heading_bias_rad_per_s * t` from the tag's first epoch, the
/// reported distance is scaled by `1 + scale_error`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "form", rename_all = "snake_case", deny_unknown_fields)]
pub enum OdometrySpec {
    /// No odometry frames.
    #[default]
    None,
    /// `dx_m`/`dy_m` since the previous odom frame (wheel encoders).
    Displacement {
        /// Odom frames per second.
        rate_hz: f64,
        /// Relative distance error (0.01: 1 % long).
        #[serde(default)]
        scale_error: f64,
        /// Heading drift, rad/s.
        #[serde(default)]
        heading_bias_rad_per_s: f64,
        /// Standard deviation of each displacement component per frame, metres.
        #[serde(default)]
        noise_m: f64,
    },
    /// `speed_mps`/`heading_rad`: the mean velocity over the time since the previous odom
    /// frame (speedometer and gyro), so that `speed * dt` along the heading is the chord
    /// travelled.
    Velocity {
        /// Odom frames per second.
        rate_hz: f64,
        /// Relative speed error.
        #[serde(default)]
        scale_error: f64,
        /// Heading drift, rad/s.
        #[serde(default)]
        heading_bias_rad_per_s: f64,
        /// Standard deviation of the speed per frame, m/s.
        #[serde(default)]
        speed_noise_mps: f64,
        /// Standard deviation of the heading per frame, radians.
        #[serde(default)]
        heading_noise_rad: f64,
    },
}

/// `[[simulation.obstacles]]`: an axis-aligned box; a link through its interior is NLOS.
/// Exactly one of `excess_m` and `drop = true`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObstacleSpec {
    /// Lower corner, metres.
    pub min: [f64; 3],
    /// Upper corner, metres.
    pub max: [f64; 3],
    /// Extra range `[lo, hi]` (uniform per frame), metres: a reflected path.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub excess_m: Option<[f64; 2]>,
    /// No echo: the frame is lost.
    #[serde(default)]
    pub drop: bool,
}

/// `[[simulation.nlos]]`: a time window in which one anchor's links (to one tag, or all) are
/// NLOS. Exactly one of `excess_m` and `drop = true`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NlosWindowSpec {
    /// The anchor.
    pub anchor: AnchorId,
    /// The tag (none: every tag).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tag: Option<TagId>,
    /// Start of the window, seconds after the start.
    pub from_s: f64,
    /// End of the window (exclusive), seconds after the start.
    pub to_s: f64,
    /// Extra range `[lo, hi]`, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub excess_m: Option<[f64; 2]>,
    /// No echo.
    #[serde(default)]
    pub drop: bool,
}

/// `[[simulation.anchors]]`: simulation settings of one facility anchor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AnchorSimSpec {
    /// The anchor (one of `[[anchors]]`).
    pub id: AnchorId,
    /// This anchor's maximum range, metres (overrides `simulation.max_range_m`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_range_m: Option<f64>,
    /// This anchor's proportional bias (RF anchors; overrides the technology's bias and
    /// spread).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bias: Option<f64>,
}

// ---------------------------------------------------------------------------------------------
// Errors and validation

/// Why a scenario cannot be simulated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    /// The facility file has no `[simulation]` table.
    #[error("the facility file has no [simulation] table")]
    NoSimulation,
    /// A key has an invalid value.
    #[error("`{key}`: {reason}")]
    Invalid {
        /// The key, e.g. `simulation.tags[1].path`.
        key: String,
        /// Why it is refused.
        reason: String,
    },
}

fn invalid(key: impl Into<String>, reason: impl Into<String>) -> SimError {
    SimError::Invalid {
        key: key.into(),
        reason: reason.into(),
    }
}

fn check(ok: bool, key: impl FnOnce() -> String, reason: &str) -> Result<(), SimError> {
    if ok {
        Ok(())
    } else {
        Err(invalid(key(), reason))
    }
}

fn finite(key: &str, v: f64) -> Result<(), SimError> {
    check(v.is_finite(), || key.to_owned(), "must be a finite number")
}

fn non_negative(key: &str, v: f64) -> Result<(), SimError> {
    check(
        v.is_finite() && v >= 0.0,
        || key.to_owned(),
        "must be zero or positive",
    )
}

fn positive(key: &str, v: f64) -> Result<(), SimError> {
    check(
        v.is_finite() && v > 0.0,
        || key.to_owned(),
        "must be a positive number",
    )
}

fn rate(key: &str, v: f64) -> Result<(), SimError> {
    check(
        v.is_finite() && v > 0.0 && v <= MAX_RATE_HZ,
        || key.to_owned(),
        "must be a rate in (0, 1000] Hz",
    )
}

fn bias(key: &str, v: f64) -> Result<(), SimError> {
    check(
        v.is_finite() && v > -1.0,
        || key.to_owned(),
        "must be a finite number above -1",
    )
}

fn point(key: &str, p: &[f64]) -> Result<(), SimError> {
    check(
        (p.len() == 2 || p.len() == 3) && p.iter().all(|v| v.is_finite()),
        || key.to_owned(),
        "must be 2 or 3 finite coordinates [x, y(, z)] in metres",
    )
}

fn effect(key: &str, excess_m: Option<[f64; 2]>, drop: bool) -> Result<Effect, SimError> {
    match (excess_m, drop) {
        (Some([lo, hi]), false) => {
            check(
                lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo <= hi,
                || format!("{key}.excess_m"),
                "must be [lo, hi] with 0 <= lo <= hi metres",
            )?;
            Ok(Effect::Excess { lo_m: lo, hi_m: hi })
        }
        (None, true) => Ok(Effect::Drop),
        (Some(_), true) => Err(invalid(
            format!("{key}.drop"),
            "give either excess_m or drop = true, not both",
        )),
        (None, false) => Err(invalid(key, "needs excess_m = [lo, hi] or drop = true")),
    }
}

impl SimulationSpec {
    /// Checks every value against itself and the facility (anchor and tag ids, the epoch
    /// window).
    ///
    /// # Errors
    /// [`SimError::Invalid`] naming the first bad key, e.g. `simulation.tags[1].path`.
    pub fn validate(&self, facility: &Facility) -> Result<(), SimError> {
        let s = "simulation";
        check(
            is_valid_t(self.start_t),
            || format!("{s}.start_t"),
            "must be a Unix time in seconds",
        )?;
        let d = self.duration_s;
        check(
            d == f64::INFINITY || (d > 0.0 && is_valid_t(self.start_t + d)),
            || format!("{s}.duration_s"),
            "must be a positive number of seconds (inf: endless)",
        )?;
        check(
            (-60.0..=90.0).contains(&self.temperature_c),
            || format!("{s}.temperature_c"),
            "must be within -60..90",
        )?;
        non_negative(&format!("{s}.anchor_stagger_s"), self.anchor_stagger_s)?;
        if let Some(r) = self.max_range_m {
            positive(&format!("{s}.max_range_m"), r)?;
        }
        let t = &self.twr;
        positive(&format!("{s}.twr.reply_min_s"), t.reply_min_s)?;
        check(
            t.reply_max_s.is_finite() && t.reply_min_s <= t.reply_max_s && t.reply_max_s <= 0.1,
            || format!("{s}.twr.reply_max_s"),
            "must be within [reply_min_s, 0.1] seconds",
        )?;
        check(
            (0.0..=1000.0).contains(&t.clock_drift_ppm),
            || format!("{s}.twr.clock_drift_ppm"),
            "must be within 0..1000 ppm",
        )?;
        let n = &self.noise;
        non_negative(
            &format!("{s}.noise.ultrasonic.threshold_wavelengths"),
            n.ultrasonic.threshold_wavelengths,
        )?;
        non_negative(
            &format!("{s}.noise.ultrasonic.sigma_m"),
            n.ultrasonic.sigma_m,
        )?;
        for (tech, b, spread, var) in [
            ("css", n.css.bias, n.css.bias_spread, n.css.variance_m2),
            ("uwb", n.uwb.bias, n.uwb.bias_spread, n.uwb.variance_m2),
        ] {
            bias(&format!("{s}.noise.{tech}.bias"), b)?;
            non_negative(&format!("{s}.noise.{tech}.bias_spread"), spread)?;
            bias(&format!("{s}.noise.{tech}.bias_spread"), b - spread)?;
            non_negative(&format!("{s}.noise.{tech}.variance_m2"), var)?;
        }
        if self.tags.is_empty() {
            return Err(invalid(
                format!("{s}.tags"),
                "a simulation needs at least one tag",
            ));
        }
        if facility.anchors.is_empty() {
            return Err(invalid("anchors", "a simulation needs at least one anchor"));
        }
        let mut tag_ids = HashMap::new();
        for (i, tag) in self.tags.iter().enumerate() {
            let k = format!("{s}.tags[{i}]");
            if tag_ids.insert(tag.id.as_str(), i).is_some() {
                return Err(invalid(
                    format!("{k}.id"),
                    format!("duplicate tag id {:?}", tag.id.as_str()),
                ));
            }
            validate_tag(tag, &k, self, facility)?;
        }
        for (i, o) in self.obstacles.iter().enumerate() {
            let k = format!("{s}.obstacles[{i}]");
            check(
                o.min.iter().chain(&o.max).all(|v| v.is_finite()),
                || format!("{k}.min"),
                "min and max must be finite [x, y, z] in metres",
            )?;
            check(
                o.min.iter().zip(&o.max).all(|(lo, hi)| lo < hi),
                || format!("{k}.max"),
                "must exceed min on every axis",
            )?;
            effect(&k, o.excess_m, o.drop)?;
        }
        for (i, w) in self.nlos.iter().enumerate() {
            let k = format!("{s}.nlos[{i}]");
            check(
                facility.anchor(w.anchor.as_str()).is_some(),
                || format!("{k}.anchor"),
                "names no anchor of [[anchors]]",
            )?;
            if let Some(tag) = &w.tag {
                check(
                    tag_ids.contains_key(tag.as_str()),
                    || format!("{k}.tag"),
                    "names no tag of [[simulation.tags]]",
                )?;
            }
            non_negative(&format!("{k}.from_s"), w.from_s)?;
            check(
                w.to_s > w.from_s,
                || format!("{k}.to_s"),
                "must be after from_s",
            )?;
            effect(&k, w.excess_m, w.drop)?;
        }
        let mut seen = HashMap::new();
        for (i, a) in self.anchors.iter().enumerate() {
            let k = format!("{s}.anchors[{i}]");
            check(
                facility.anchor(a.id.as_str()).is_some(),
                || format!("{k}.id"),
                "names no anchor of [[anchors]]",
            )?;
            check(
                seen.insert(a.id.as_str(), i).is_none(),
                || format!("{k}.id"),
                "anchor listed twice",
            )?;
            if let Some(r) = a.max_range_m {
                positive(&format!("{k}.max_range_m"), r)?;
            }
            if let Some(b) = a.bias {
                bias(&format!("{k}.bias"), b)?;
            }
        }
        Ok(())
    }
}

fn validate_tag(
    tag: &TagSpec,
    k: &str,
    spec: &SimulationSpec,
    facility: &Facility,
) -> Result<(), SimError> {
    rate(&format!("{k}.rate_hz"), tag.rate_hz)?;
    if let Some(h) = tag.height_m {
        finite(&format!("{k}.height_m"), h)?;
    }
    check(
        tag.speed_mps.is_finite() && (0.0..=MAX_SPEED_MPS).contains(&tag.speed_mps),
        || format!("{k}.speed_mps"),
        "must be within 0..100 m/s",
    )?;
    if let Some(p) = tag.phase_s {
        check(
            p.is_finite() && p >= 0.0 && p * tag.rate_hz < 1.0,
            || format!("{k}.phase_s"),
            "must be within [0, 1 / rate_hz)",
        )?;
    }
    let moving = !matches!(tag.path, PathSpec::Stationary { .. });
    check(
        !moving || tag.speed_mps > 0.0,
        || format!("{k}.speed_mps"),
        "a moving path needs speed_mps > 0 (use kind = \"stationary\" for a still tag)",
    )?;
    let p = format!("{k}.path");
    match &tag.path {
        PathSpec::Stationary { position } => point(&format!("{p}.position"), position)?,
        PathSpec::Loop { waypoints, start_m } => {
            check(
                waypoints.len() >= 2,
                || format!("{p}.waypoints"),
                "a loop needs at least 2 waypoints",
            )?;
            for (j, w) in waypoints.iter().enumerate() {
                point(&format!("{p}.waypoints[{j}]"), w)?;
            }
            finite(&format!("{p}.start_m"), *start_m)?;
            let z = tag.height_m.unwrap_or(facility.tracking.tag_height_m);
            let pts: Vec<_> = waypoints.iter().map(|w| to_point(w, z)).collect();
            check(
                Polyline::new(pts, true).length_m > 0.0,
                || format!("{p}.waypoints"),
                "the loop has zero length",
            )?;
        }
        PathSpec::Line {
            from,
            to,
            pause_s,
            start_m,
        } => {
            point(&format!("{p}.from"), from)?;
            point(&format!("{p}.to"), to)?;
            non_negative(&format!("{p}.pause_s"), *pause_s)?;
            finite(&format!("{p}.start_m"), *start_m)?;
        }
        PathSpec::RandomWalk {
            min,
            max,
            start,
            pause_max_s,
        } => {
            check(
                min.iter().chain(max).all(|v| v.is_finite()) && min[0] < max[0] && min[1] < max[1],
                || format!("{p}.max"),
                "min and max must be finite [x, y] with max above min on both axes",
            )?;
            if let Some(st) = start {
                check(
                    (min[0]..=max[0]).contains(&st[0]) && (min[1]..=max[1]).contains(&st[1]),
                    || format!("{p}.start"),
                    "must lie within [min, max]",
                )?;
            }
            non_negative(&format!("{p}.pause_max_s"), *pause_max_s)?;
        }
    }
    let o = format!("{k}.odometry");
    match &tag.odometry {
        OdometrySpec::None => {}
        OdometrySpec::Displacement {
            rate_hz,
            scale_error,
            heading_bias_rad_per_s,
            noise_m,
        } => {
            rate(&format!("{o}.rate_hz"), *rate_hz)?;
            bias(&format!("{o}.scale_error"), *scale_error)?;
            finite(
                &format!("{o}.heading_bias_rad_per_s"),
                *heading_bias_rad_per_s,
            )?;
            non_negative(&format!("{o}.noise_m"), *noise_m)?;
        }
        OdometrySpec::Velocity {
            rate_hz,
            scale_error,
            heading_bias_rad_per_s,
            speed_noise_mps,
            heading_noise_rad,
        } => {
            rate(&format!("{o}.rate_hz"), *rate_hz)?;
            bias(&format!("{o}.scale_error"), *scale_error)?;
            finite(
                &format!("{o}.heading_bias_rad_per_s"),
                *heading_bias_rad_per_s,
            )?;
            non_negative(&format!("{o}.speed_noise_mps"), *speed_noise_mps)?;
            non_negative(&format!("{o}.heading_noise_rad"), *heading_noise_rad)?;
        }
    }
    // The frames of one epoch must fall into one tracker epoch and before the next epoch.
    let slots = ranged_anchors(tag, facility).count();
    let span_s = slots.saturating_sub(1) as f64 * spec.anchor_stagger_s;
    check(
        span_s < facility.tracking.epoch_window_s || slots <= 1,
        || "simulation.anchor_stagger_s".to_owned(),
        "the frames of one epoch span tracking.epoch_window_s or more",
    )?;
    check(
        span_s * tag.rate_hz < 1.0,
        || format!("{k}.rate_hz"),
        "the frames of one epoch span the epoch period (lower rate_hz or anchor_stagger_s)",
    )?;
    Ok(())
}

/// The facility anchors (indices) a tag ranges with.
fn ranged_anchors<'a>(
    tag: &'a TagSpec,
    facility: &'a Facility,
) -> impl Iterator<Item = usize> + 'a {
    facility
        .anchors
        .iter()
        .enumerate()
        .filter(|(_, a)| tag.ranging.is_empty() || tag.ranging.contains(&a.ranging))
        .map(|(i, _)| i)
}

fn to_point(p: &[f64], z: f64) -> Vector3<f64> {
    Vector3::new(
        p.first().copied().unwrap_or(0.0),
        p.get(1).copied().unwrap_or(0.0),
        p.get(2).copied().unwrap_or(z),
    )
}

// ---------------------------------------------------------------------------------------------
// Geometry

/// Whether the segment from `a` to `b` passes through the interior of the axis-aligned box
/// `[min, max]`.
///
/// A segment that only touches the box (grazes a face, an edge or a corner, runs along a
/// face, or ends on its surface) does not count: a ray along a shelf's face is not blocked by
/// it. A segment that ends inside the box does.
#[must_use]
pub fn segment_crosses_box(a: [f64; 3], b: [f64; 3], min: [f64; 3], max: [f64; 3]) -> bool {
    // Slab method on the open box: the parameter interval (t_in, t_out) of the segment
    // a + t (b - a), t in [0, 1], inside every open slab min < x < max must be non-empty.
    let mut t_in = 0.0_f64;
    let mut t_out = 1.0_f64;
    for axis in 0..3 {
        let d = b[axis] - a[axis];
        if d == 0.0 {
            if !(min[axis] < a[axis] && a[axis] < max[axis]) {
                return false;
            }
            continue;
        }
        let t1 = (min[axis] - a[axis]) / d;
        let t2 = (max[axis] - a[axis]) / d;
        t_in = t_in.max(t1.min(t2));
        t_out = t_out.min(t1.max(t2));
        if t_in >= t_out {
            return false;
        }
    }
    t_in < t_out
}

/// Wraps an angle into `[-pi, pi]`.
fn wrap_rad(a: f64) -> f64 {
    a - 2.0 * PI * (a / (2.0 * PI)).round()
}

/// A polyline with its cumulative lengths, walked at constant speed.
#[derive(Debug, Clone)]
struct Polyline {
    points: Vec<Vector3<f64>>,
    /// `cum_m[i]`: distance from the first point to point `i`; one more entry than segments.
    cum_m: Vec<f64>,
    length_m: f64,
}

impl Polyline {
    fn new(mut points: Vec<Vector3<f64>>, closed: bool) -> Self {
        if closed && let Some(&first) = points.first() {
            points.push(first);
        }
        let mut cum_m = Vec::with_capacity(points.len());
        let mut total = 0.0;
        cum_m.push(0.0);
        for w in points.windows(2) {
            total += (w[1] - w[0]).norm();
            cum_m.push(total);
        }
        Self {
            points,
            cum_m,
            length_m: total,
        }
    }

    /// The point at distance `s_m` along the polyline, clamped to its ends.
    fn at(&self, s_m: f64) -> Vector3<f64> {
        let last = self.points.len() - 1;
        if s_m <= 0.0 || last == 0 {
            return self.points[0];
        }
        if s_m >= self.length_m {
            return self.points[last];
        }
        // First point strictly beyond s: the segment ends there.
        let end = self.cum_m.partition_point(|&c| c <= s_m).clamp(1, last);
        let (s0, s1) = (self.cum_m[end - 1], self.cum_m[end]);
        let f = if s1 > s0 { (s_m - s0) / (s1 - s0) } else { 0.0 };
        self.points[end - 1] + (self.points[end] - self.points[end - 1]) * f
    }
}

/// A tag's true motion: position as a function of time since the start, queried at
/// non-decreasing times (the random walk draws its legs as time goes on).
#[derive(Debug)]
enum Motion {
    Still(Vector3<f64>),
    Loop {
        line: Polyline,
        speed_mps: f64,
        start_m: f64,
    },
    Shuttle {
        line: Polyline,
        speed_mps: f64,
        pause_s: f64,
        /// Time offset into the out-and-back cycle at the start.
        start_s: f64,
    },
    Walk(Box<Walk>),
}

#[derive(Debug)]
struct Walk {
    rng: ChaCha8Rng,
    min: [f64; 2],
    max: [f64; 2],
    z: f64,
    speed_mps: f64,
    pause_max_s: f64,
    from: Vector3<f64>,
    to: Vector3<f64>,
    depart_s: f64,
    arrive_s: f64,
    leave_s: f64,
}

impl Walk {
    fn draw(&mut self) -> Vector3<f64> {
        let x = self.min[0] + (self.max[0] - self.min[0]) * self.rng.random::<f64>();
        let y = self.min[1] + (self.max[1] - self.min[1]) * self.rng.random::<f64>();
        Vector3::new(x, y, self.z)
    }

    fn next_leg(&mut self) {
        self.from = self.to;
        self.to = self.draw();
        self.depart_s = self.leave_s;
        self.arrive_s = self.depart_s + (self.to - self.from).norm() / self.speed_mps;
        self.leave_s = self.arrive_s + self.pause_max_s * self.rng.random::<f64>();
    }

    fn at(&mut self, t_s: f64) -> Vector3<f64> {
        // Each leg is at least as long as a draw's distance; a leg of zero length and zero
        // pause (probability zero) still advances by drawing the next one.
        let mut guard = 0;
        while t_s >= self.leave_s && guard < 1_000_000 {
            self.next_leg();
            guard += 1;
        }
        if t_s >= self.arrive_s {
            return self.to;
        }
        let f = ((t_s - self.depart_s) / (self.arrive_s - self.depart_s)).clamp(0.0, 1.0);
        self.from + (self.to - self.from) * f
    }
}

impl Motion {
    fn new(tag: &TagSpec, z: f64, rng: ChaCha8Rng) -> Self {
        let v = tag.speed_mps;
        match &tag.path {
            PathSpec::Stationary { position } => Motion::Still(to_point(position, z)),
            PathSpec::Loop { waypoints, start_m } => Motion::Loop {
                line: Polyline::new(waypoints.iter().map(|w| to_point(w, z)).collect(), true),
                speed_mps: v,
                start_m: *start_m,
            },
            PathSpec::Line {
                from,
                to,
                pause_s,
                start_m,
            } => {
                let line = Polyline::new(vec![to_point(from, z), to_point(to, z)], false);
                if line.length_m == 0.0 {
                    return Motion::Still(line.points[0]);
                }
                Motion::Shuttle {
                    start_s: start_m / v,
                    line,
                    speed_mps: v,
                    pause_s: *pause_s,
                }
            }
            PathSpec::RandomWalk {
                min,
                max,
                start,
                pause_max_s,
            } => {
                let mut walk = Walk {
                    rng,
                    min: *min,
                    max: *max,
                    z,
                    speed_mps: v,
                    pause_max_s: *pause_max_s,
                    from: Vector3::zeros(),
                    to: Vector3::zeros(),
                    depart_s: 0.0,
                    arrive_s: 0.0,
                    leave_s: 0.0,
                };
                let first = match start {
                    Some(p) => Vector3::new(p[0], p[1], z),
                    None => walk.draw(),
                };
                walk.to = first;
                walk.next_leg();
                Motion::Walk(Box::new(walk))
            }
        }
    }

    fn at(&mut self, t_s: f64) -> Vector3<f64> {
        match self {
            Motion::Still(p) => *p,
            Motion::Loop {
                line,
                speed_mps,
                start_m,
            } => line.at((*start_m + *speed_mps * t_s).rem_euclid(line.length_m)),
            Motion::Shuttle {
                line,
                speed_mps,
                pause_s,
                start_s,
            } => {
                let travel_s = line.length_m / *speed_mps;
                let cycle_s = 2.0 * (travel_s + *pause_s);
                let u = (*start_s + t_s).rem_euclid(cycle_s);
                let s_m = if u < travel_s {
                    *speed_mps * u
                } else if u < travel_s + *pause_s {
                    line.length_m
                } else if u < 2.0 * travel_s + *pause_s {
                    line.length_m - *speed_mps * (u - travel_s - *pause_s)
                } else {
                    0.0
                };
                line.at(s_m)
            }
            Motion::Walk(w) => w.at(t_s),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Random streams

/// FNV-1a over the parts: a stable hash (std's hasher may change between releases, and the
/// streams must not).
fn fnv1a(parts: &[&[u8]]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for part in parts {
        for &b in *part {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
        // Separator, so that ("ab", "c") and ("a", "bc") differ.
        h ^= 0xff;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// What a random stream is for; each purpose of each tag or anchor has its own stream, so
/// that, e.g., turning the odometry noise up does not change the ranging noise.
#[derive(Clone, Copy)]
enum Purpose {
    Motion = 0,
    Ranging = 1,
    Odometry = 2,
    Clock = 3,
}

/// ChaCha8 keyed by the seed, on a stream chosen by the owner's kind, id and purpose.
fn stream(seed: u64, kind: &str, id: &str, purpose: Purpose) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(fnv1a(&[kind.as_bytes(), id.as_bytes(), &[purpose as u8]]));
    rng
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    rng.sample::<f64, _>(StandardNormal)
}

// ---------------------------------------------------------------------------------------------
// The simulator

/// The true position of a tag at one of its ranging epochs.
#[derive(Debug, Clone, PartialEq)]
pub struct TruthSample {
    /// The tag.
    pub tag: TagId,
    /// The epoch's time, Unix seconds (the `t` of the epoch's first frame).
    pub t: f64,
    /// True position in the facility frame, metres.
    pub position: [f64; 3],
}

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

#[derive(Debug, Clone, Copy)]
enum Effect {
    Excess { lo_m: f64, hi_m: f64 },
    Drop,
}

#[derive(Debug)]
struct Obstacle {
    min: [f64; 3],
    max: [f64; 3],
    effect: Effect,
}

#[derive(Debug)]
struct Window {
    anchor: usize,
    tag: Option<usize>,
    from_s: f64,
    to_s: f64,
    effect: Effect,
}

#[derive(Debug)]
struct SimAnchor {
    id: AnchorId,
    position: Vector3<f64>,
    ranging: Ranging,
    /// Ultrasonic carrier wavelength in the simulated air, metres.
    wavelength_m: f64,
    /// Proportional bias of RF ranges.
    bias: f64,
    /// Clock rate error (node A of TWR).
    drift: f64,
    max_range_m: f64,
}

/// Everything shared by the tags: anchors, obstacles, physics.
#[derive(Debug)]
struct World {
    start_t: f64,
    duration_s: f64,
    stagger_s: f64,
    gateway: Option<GatewayId>,
    anchors: Vec<SimAnchor>,
    obstacles: Vec<Obstacle>,
    windows: Vec<Window>,
    speed_of_sound_mps: f64,
    temp_c: Option<f64>,
    rf_frames: RfFrames,
    twr: TwrSpec,
    noise: NoiseSpec,
}

#[derive(Debug, Clone, Copy)]
enum OdomForm {
    Displacement {
        noise_m: f64,
    },
    Velocity {
        speed_noise_mps: f64,
        heading_noise_rad: f64,
    },
}

#[derive(Debug)]
struct OdomState {
    form: OdomForm,
    rate_hz: f64,
    scale: f64,
    heading_bias_rad_per_s: f64,
    rng: ChaCha8Rng,
    /// Index of the next odom frame (1-based: frame j at `phase + j / rate`).
    next_j: u64,
    prev_s: f64,
    prev_pos: Vector3<f64>,
    /// Last heading of real motion (a stopped robot keeps its heading).
    heading_rad: f64,
}

#[derive(Debug)]
struct TagState {
    id: TagId,
    rate_hz: f64,
    phase_s: f64,
    next_k: u64,
    motion: Motion,
    rng: ChaCha8Rng,
    clock_drift: f64,
    /// Anchors (indices into `World::anchors`) this tag ranges with, in stagger order.
    slots: Vec<usize>,
    /// Frames of the current epoch not yet emitted, with their time since the start.
    pending: VecDeque<(f64, Frame)>,
    odom: Option<OdomState>,
}

#[derive(Debug, Clone, Copy)]
enum Next {
    Odom,
    Pending,
    Epoch,
}

impl TagState {
    fn epoch_s(&self) -> f64 {
        // Multiply rather than accumulate, so long runs do not drift.
        self.phase_s + self.next_k as f64 / self.rate_hz
    }

    /// The tag's next event and its time since the start. On equal times odometry comes
    /// first (it applies to the epoch at that time), then the frames of the current epoch.
    fn next(&self, duration_s: f64) -> Option<(f64, Next)> {
        let mut best: Option<(f64, Next)> = None;
        if let Some(o) = &self.odom {
            let t = self.phase_s + o.next_j as f64 / o.rate_hz;
            if t < duration_s {
                best = Some((t, Next::Odom));
            }
        }
        if let Some(&(t, _)) = self.pending.front()
            && best.is_none_or(|(b, _)| t < b)
        {
            best = Some((t, Next::Pending));
        }
        let t = self.epoch_s();
        if t < duration_s && best.is_none_or(|(b, _)| t < b) {
            best = Some((t, Next::Epoch));
        }
        best
    }

    fn epoch(&mut self, world: &World, tag_index: usize, t_s: f64) -> TruthSample {
        self.next_k += 1;
        let p = self.motion.at(t_s);
        for (slot, &ai) in self.slots.iter().enumerate() {
            let a = &world.anchors[ai];
            let d_m = (a.position - p).norm();
            if d_m > a.max_range_m {
                continue;
            }
            let Some(excess_m) = world.nlos(ai, tag_index, t_s, a, &p, &mut self.rng) else {
                continue;
            };
            let Some(body) = world.measure(a, d_m + excess_m, self.clock_drift, &mut self.rng)
            else {
                continue;
            };
            let frame_s = t_s + slot as f64 * world.stagger_s;
            self.pending.push_back((
                frame_s,
                Frame {
                    t: world.start_t + frame_s,
                    tag: self.id.clone(),
                    gateway: world.gateway.clone(),
                    body,
                },
            ));
        }
        TruthSample {
            tag: self.id.clone(),
            t: world.start_t + t_s,
            position: p.into(),
        }
    }

    fn odometry(&mut self, world: &World) -> Option<Frame> {
        let o = self.odom.as_mut()?;
        let t_s = self.phase_s + o.next_j as f64 / o.rate_hz;
        o.next_j += 1;
        let p = self.motion.at(t_s);
        let d = p - o.prev_pos;
        let dt_s = t_s - o.prev_s;
        o.prev_pos = p;
        o.prev_s = t_s;
        // The odometry's frame is rotated by the accumulated heading error.
        let (sin, cos) = (o.heading_bias_rad_per_s * (t_s - self.phase_s)).sin_cos();
        let mx = o.scale * (cos * d.x - sin * d.y);
        let my = o.scale * (sin * d.x + cos * d.y);
        let odom = match o.form {
            OdomForm::Displacement { noise_m } => Odometry::Displacement {
                dx_m: mx + noise_m * normal(&mut o.rng),
                dy_m: my + noise_m * normal(&mut o.rng),
                dz_m: None,
            },
            OdomForm::Velocity {
                speed_noise_mps,
                heading_noise_rad,
            } => {
                let dist_m = mx.hypot(my);
                if dist_m > 1e-12 {
                    o.heading_rad = my.atan2(mx);
                }
                let speed_mps = if dt_s > 0.0 { dist_m / dt_s } else { 0.0 };
                Odometry::Velocity {
                    speed_mps: speed_mps + speed_noise_mps * normal(&mut o.rng),
                    heading_rad: wrap_rad(o.heading_rad + heading_noise_rad * normal(&mut o.rng)),
                }
            }
        };
        Some(Frame {
            t: world.start_t + t_s,
            tag: self.id.clone(),
            gateway: world.gateway.clone(),
            body: Body::Odom(odom),
        })
    }
}

impl World {
    /// The extra path length of the link between anchor `ai` and the tag at `p`, or `None`
    /// when the frame is lost. A drop wins over any excess; of several excesses the largest
    /// counts (one reflected path is measured, the longest-delayed detection dominates).
    fn nlos(
        &self,
        ai: usize,
        tag_index: usize,
        t_s: f64,
        a: &SimAnchor,
        p: &Vector3<f64>,
        rng: &mut ChaCha8Rng,
    ) -> Option<f64> {
        let mut excess_m = 0.0_f64;
        let mut apply = |e: Effect, rng: &mut ChaCha8Rng| match e {
            Effect::Drop => false,
            Effect::Excess { lo_m, hi_m } => {
                excess_m = excess_m.max(lo_m + (hi_m - lo_m) * rng.random::<f64>());
                true
            }
        };
        for w in &self.windows {
            if w.anchor == ai
                && w.tag.is_none_or(|t| t == tag_index)
                && (w.from_s..w.to_s).contains(&t_s)
                && !apply(w.effect, rng)
            {
                return None;
            }
        }
        let (a3, p3): ([f64; 3], [f64; 3]) = (a.position.into(), (*p).into());
        for o in &self.obstacles {
            if segment_crosses_box(a3, p3, o.min, o.max) && !apply(o.effect, rng) {
                return None;
            }
        }
        Some(excess_m)
    }

    /// The frame body for a path of length `path_m` to anchor `a`, with the technology's
    /// noise; `None` when the value would not be a valid frame.
    fn measure(
        &self,
        a: &SimAnchor,
        path_m: f64,
        tag_drift: f64,
        rng: &mut ChaCha8Rng,
    ) -> Option<Body> {
        // Draw the same number of variates whatever the settings, so that one setting does
        // not shift the random sequence of the others.
        let u: f64 = rng.random();
        let z = normal(rng);
        match a.ranging {
            Ranging::Ultrasonic => {
                let n = &self.noise.ultrasonic;
                let range_m =
                    (path_m + n.threshold_wavelengths * a.wavelength_m * u + n.sigma_m * z)
                        .max(0.0);
                let tof_s = range_m / self.speed_of_sound_mps;
                (tof_s <= MAX_DURATION_S).then(|| Body::Toa {
                    anchor: a.id.clone(),
                    tof_s,
                    temp_c: self.temp_c,
                })
            }
            Ranging::Css | Ranging::Uwb => {
                let var = match a.ranging {
                    Ranging::Css => self.noise.css.variance_m2,
                    _ => self.noise.uwb.variance_m2,
                };
                let range_m = (path_m * (1.0 + a.bias) + var.sqrt() * z).max(0.0);
                let reply_a_s = self.reply_s(rng);
                let reply_b_s = self.reply_s(rng);
                if range_m > MAX_DISTANCE_M {
                    return None;
                }
                Some(match self.rf_frames {
                    RfFrames::Range => Body::Range {
                        anchor: a.id.clone(),
                        distance_m: range_m,
                    },
                    RfFrames::Twr => {
                        let [round_a_s, reply_a_s, round_b_s, reply_b_s] = twr_timings(
                            range_m / SPEED_OF_LIGHT_MPS,
                            reply_a_s,
                            reply_b_s,
                            a.drift,
                            tag_drift,
                        );
                        Body::Twr {
                            anchor: a.id.clone(),
                            round_a_s,
                            reply_a_s,
                            round_b_s,
                            reply_b_s,
                        }
                    }
                })
            }
        }
    }

    fn reply_s(&self, rng: &mut ChaCha8Rng) -> f64 {
        self.twr.reply_min_s + (self.twr.reply_max_s - self.twr.reply_min_s) * rng.random::<f64>()
    }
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
/// use belfry_core::config::Facility;
/// use belfry_core::sim::{Event, Simulator};
///
/// let facility = Facility::from_toml(r#"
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
/// let mut sim = Simulator::new(&facility, Some(7)).unwrap();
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
    /// A simulator for the facility's `[simulation]`, with `seed` instead of
    /// `simulation.seed` when given.
    ///
    /// # Errors
    /// [`SimError::NoSimulation`] without a `[simulation]` table, [`SimError::Invalid`]
    /// naming the key of a bad value.
    pub fn new(facility: &Facility, seed: Option<u64>) -> Result<Self, SimError> {
        Self::with_options(
            facility,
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
    pub fn with_options(facility: &Facility, options: &SimOptions) -> Result<Self, SimError> {
        let mut spec = facility.simulation.clone().ok_or(SimError::NoSimulation)?;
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

fn tag_state(t: &TagSpec, seed: u64, facility: &Facility, drift_ppm: f64) -> TagState {
    let id = t.id.as_str();
    let z = t.height_m.unwrap_or(facility.tracking.tag_height_m);
    let mut motion = Motion::new(t, z, stream(seed, "tag", id, Purpose::Motion));
    // Default phase from the id (not the seed): spreads many tags' epochs evenly over the
    // period and keeps the time grid when only the seed changes.
    let phase_s = t.phase_s.unwrap_or_else(|| {
        (fnv1a(&[b"phase", id.as_bytes()]) >> 11) as f64 / (1u64 << 53) as f64 / t.rate_hz
    });
    let mut clock = stream(seed, "tag", id, Purpose::Clock);
    let clock_drift = drift_ppm * 1e-6 * (2.0 * clock.random::<f64>() - 1.0);
    let odom = match t.odometry {
        OdometrySpec::None => None,
        OdometrySpec::Displacement {
            rate_hz,
            scale_error,
            heading_bias_rad_per_s,
            noise_m,
        } => Some((
            OdomForm::Displacement { noise_m },
            rate_hz,
            scale_error,
            heading_bias_rad_per_s,
        )),
        OdometrySpec::Velocity {
            rate_hz,
            scale_error,
            heading_bias_rad_per_s,
            speed_noise_mps,
            heading_noise_rad,
        } => Some((
            OdomForm::Velocity {
                speed_noise_mps,
                heading_noise_rad,
            },
            rate_hz,
            scale_error,
            heading_bias_rad_per_s,
        )),
    }
    .map(
        |(form, rate_hz, scale_error, heading_bias_rad_per_s)| OdomState {
            form,
            rate_hz,
            scale: 1.0 + scale_error,
            heading_bias_rad_per_s,
            rng: stream(seed, "tag", id, Purpose::Odometry),
            next_j: 1,
            prev_s: phase_s,
            // The odometry counts from the tag's first epoch; the motion is queried there first.
            prev_pos: motion.at(phase_s),
            heading_rad: 0.0,
        },
    );
    TagState {
        id: t.id.clone(),
        rate_hz: t.rate_hz,
        phase_s,
        next_k: 0,
        motion,
        rng: stream(seed, "tag", id, Purpose::Ranging),
        clock_drift,
        slots: ranged_anchors(t, facility).collect(),
        pending: VecDeque::with_capacity(facility.anchors.len()),
        odom,
    }
}

/// Runs the whole scenario: every frame and every truth sample, each in time order.
///
/// # Errors
/// As [`Simulator::new`]; an endless scenario (`duration_s = inf`) is refused.
pub fn run_all(
    facility: &Facility,
    seed: Option<u64>,
) -> Result<(Vec<Frame>, Vec<TruthSample>), SimError> {
    let sim = Simulator::new(facility, seed)?;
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
mod tests {
    use super::*;
    use crate::ranging::range_m;

    fn facility(text: &str) -> Facility {
        Facility::from_toml(text).unwrap_or_else(|e| panic!("{e}\n{text}"))
    }

    fn run(f: &Facility, seed: Option<u64>) -> (Vec<Frame>, Vec<TruthSample>) {
        run_all(f, seed).unwrap()
    }

    fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
    }

    /// Pairs every ranging frame with the truth of its epoch (the latest truth sample of its
    /// tag before it) and its measured and true range.
    fn ranges(f: &Facility, seed: Option<u64>) -> Vec<(Frame, TruthSample, f64, f64)> {
        let mut last: HashMap<TagId, TruthSample> = HashMap::new();
        let mut out = Vec::new();
        for e in Simulator::new(f, seed).unwrap() {
            match e {
                Event::Truth(s) => {
                    last.insert(s.tag.clone(), s);
                }
                Event::Frame(fr) => {
                    let Some(id) = fr.anchor() else { continue };
                    let a = f.anchor(id.as_str()).unwrap();
                    let truth = last[&fr.tag].clone();
                    let measured = range_m(&fr.body, a).unwrap();
                    let true_m = dist(a.position, truth.position);
                    out.push((fr, truth, measured, true_m));
                }
            }
        }
        out
    }

    const MIXED: &str = r#"
[[anchors]]
id = "U1"
position = [0.0, 0.0, 3.0]
ranging = "ultrasonic"

[[anchors]]
id = "C1"
position = [8.0, 0.0, 3.0]
ranging = "css"

[[anchors]]
id = "W1"
position = [8.0, 6.0, 3.0]
ranging = "uwb"

[[anchors]]
id = "C2"
position = [0.0, 6.0, 2.5]
ranging = "css"
twr_formula = "symmetric"

[tracking]
tag_height_m = 1.0

[simulation]
seed = 42
duration_s = 20.0
temperature_c = 27.0

[[simulation.tags]]
id = "L1"
rate_hz = 5.0
speed_mps = 0.7
odometry = { form = "displacement", rate_hz = 10.0, scale_error = 0.02, heading_bias_rad_per_s = 0.001, noise_m = 0.003 }
[simulation.tags.path]
kind = "loop"
waypoints = [[1.0, 1.0], [7.0, 1.0, 1.5], [7.0, 5.0], [1.0, 5.0, 0.5]]

[[simulation.tags]]
id = "S1"
rate_hz = 4.0
speed_mps = 1.0
odometry = { form = "velocity", rate_hz = 8.0, speed_noise_mps = 0.01, heading_noise_rad = 0.02 }
path = { kind = "line", from = [1.0, 3.0], to = [7.0, 3.0], pause_s = 2.0, start_m = 1.0 }

[[simulation.tags]]
id = "P1"
rate_hz = 2.0
speed_mps = 1.2
path = { kind = "random_walk", min = [0.5, 0.5], max = [7.5, 5.5], pause_max_s = 3.0 }

[[simulation.tags]]
id = "X1"
rate_hz = 3.0
height_m = 0.2
path = { kind = "stationary", position = [4.0, 2.0] }
"#;

    fn noiseless(text: &str) -> Facility {
        let mut f = facility(text);
        let sim = f.simulation.as_mut().unwrap();
        sim.noise = NoiseSpec::noiseless();
        sim.twr.clock_drift_ppm = 0.0;
        f
    }

    #[test]
    fn same_seed_same_bytes_other_seed_other_noise() {
        let f = facility(MIXED);
        let text = |(frames, truth): (Vec<Frame>, Vec<TruthSample>)| {
            let mut s = String::new();
            for fr in frames {
                s.push_str(&fr.to_json());
                s.push('\n');
            }
            for t in truth {
                s.push_str(&format!("{:?}\n", t));
            }
            s
        };
        let a = text(run(&f, None));
        assert_eq!(a, text(run(&f, None)));
        assert_eq!(a, text(run(&f, Some(42))), "the file's seed is 42");
        assert_ne!(a, text(run(&f, Some(43))));
        assert!(a.len() > 10_000);
    }

    #[test]
    fn adding_a_tag_leaves_the_others_unchanged() {
        let f = facility(MIXED);
        let mut g = f.clone();
        let sim = g.simulation.as_mut().unwrap();
        let mut extra = sim.tags[2].clone();
        extra.id = TagId::new("NEW").unwrap();
        sim.tags.insert(0, extra);
        let of = |frames: Vec<Frame>, tag: &str| -> Vec<Frame> {
            frames
                .into_iter()
                .filter(|fr| fr.tag.as_str() == tag)
                .collect()
        };
        let (a, _) = run(&f, None);
        let (b, _) = run(&g, None);
        for tag in ["L1", "S1", "P1", "X1"] {
            let (x, y) = (of(a.clone(), tag), of(b.clone(), tag));
            assert!(!x.is_empty());
            assert_eq!(x, y, "{tag}");
        }
        assert!(!of(b, "NEW").is_empty());
    }

    #[test]
    fn noiseless_ranges_are_the_true_distances() {
        for form in [RfFrames::Twr, RfFrames::Range] {
            let mut f = noiseless(MIXED);
            f.simulation.as_mut().unwrap().rf_frames = form;
            let all = ranges(&f, None);
            assert!(all.len() > 500, "{}", all.len());
            let mut kinds = HashMap::new();
            for (fr, _, measured, true_m) in &all {
                *kinds.entry(fr.type_name()).or_insert(0) += 1;
                assert!(
                    ((measured - true_m) / true_m).abs() < 1e-9,
                    "{form:?} {}: {measured} vs {true_m}",
                    fr.to_json()
                );
                if let Body::Toa { temp_c, .. } = fr.body {
                    assert_eq!(temp_c, Some(27.0));
                }
            }
            let rf = if form == RfFrames::Twr {
                "twr"
            } else {
                "range"
            };
            assert!(kinds["toa"] > 100 && kinds[rf] > 300, "{kinds:?}");
            assert_eq!(kinds.len(), 2, "{kinds:?}");
        }
    }

    #[test]
    fn ultrasonic_error_is_within_one_wavelength_mean_half() {
        let f = facility(
            r#"
[[anchors]]
id = "U1"
position = [1.0, 2.0, 2.5]
ranging = "ultrasonic"
frequency_hz = 40000.0
[simulation]
duration_s = 40.0
temperature_c = 10.0
[[simulation.tags]]
id = "M1"
rate_hz = 100.0
path = { kind = "stationary", position = [2.0, 0.5, 0.2] }
"#,
        );
        // lambda = (331.5 + 0.607 * 10) / 40 kHz = 337.57 / 40000 = 8.43925 mm.
        let lambda = 337.57 / 40_000.0;
        let errors: Vec<f64> = ranges(&f, None).iter().map(|r| r.2 - r.3).collect();
        assert_eq!(errors.len(), 4000);
        let (lo, hi) = errors
            .iter()
            .fold((f64::MAX, f64::MIN), |(l, h), &e| (l.min(e), h.max(e)));
        assert!(
            lo >= -1e-12 && hi < lambda + 1e-12,
            "[{lo}, {hi}] vs lambda {lambda}"
        );
        // The draws fill the interval.
        assert!(lo < 0.01 * lambda && hi > 0.99 * lambda, "[{lo}, {hi}]");
        // Mean of U[0, lambda): lambda/2, standard error lambda / sqrt(12 * 4000) = 0.0046 lambda.
        let mean = errors.iter().sum::<f64>() / errors.len() as f64;
        assert!(
            (mean - lambda / 2.0).abs() < 0.02 * lambda,
            "mean {mean}, lambda {lambda}"
        );
    }

    #[test]
    fn css_ranges_carry_the_proportional_bias_and_variance() {
        let f = facility(
            r#"
[[anchors]]
id = "A1"
position = [0.0, 0.0, 0.0]
ranging = "css"
[[anchors]]
id = "A2"
position = [9.0, 0.0, 0.0]
ranging = "css"
[[anchors]]
id = "A3"
position = [9.0, 9.0, 0.0]
ranging = "css"
[[anchors]]
id = "A4"
position = [0.0, 9.0, 0.0]
ranging = "css"
[simulation]
duration_s = 20.0
[[simulation.tags]]
id = "R1"
rate_hz = 100.0
path = { kind = "stationary", position = [3.0, 2.0] }
"#,
        );
        let all = ranges(&f, Some(5));
        assert_eq!(all.len(), 8000);
        let (sum_r, sum_d) = all.iter().fold((0.0, 0.0), |(r, d), x| (r + x.2, d + x.3));
        // Standard error of the ratio: 0.92 m / (sqrt(8000) * 7.2 m mean distance) = 0.0014.
        let bias = sum_r / sum_d - 1.0;
        assert!((bias - 0.18).abs() < 0.008, "bias {bias}");
        // Residual variance around 1.18 d: standard error 0.85 * sqrt(2 / 8000) = 0.013.
        let var = all.iter().map(|x| (x.2 - 1.18 * x.3).powi(2)).sum::<f64>() / all.len() as f64;
        assert!((var - 0.85).abs() < 0.06, "variance {var}");
    }

    #[test]
    fn box_intersection_by_hand() {
        let (min, max) = ([1.0, 1.0, 0.0], [2.0, 2.0, 1.0]);
        let cases = [
            // Straight through the middle, and diagonally through.
            ([0.0, 1.5, 0.5], [3.0, 1.5, 0.5], true),
            ([0.0, 0.0, 0.5], [3.0, 3.0, 0.5], true),
            // From the ceiling straight down through the top.
            ([1.5, 1.5, 3.0], [1.5, 1.5, 0.2], true),
            // Ends inside; starts inside.
            ([0.0, 1.5, 0.5], [1.5, 1.5, 0.5], true),
            ([1.5, 1.5, 0.5], [5.0, 9.0, 3.0], true),
            // Beside, above, short of it.
            ([0.0, 2.5, 0.5], [3.0, 2.5, 0.5], false),
            ([0.0, 1.5, 1.5], [3.0, 1.5, 1.5], false),
            ([0.0, 1.5, 0.5], [0.9, 1.5, 0.5], false),
            // Touching: along the face y = 2, through the corner (1, 1) only, ending on the
            // face x = 1, grazing the top edge (x = 2, z = 1) from a ceiling anchor.
            ([0.0, 2.0, 0.5], [3.0, 2.0, 0.5], false),
            ([0.0, 2.0, 0.5], [2.0, 0.0, 0.5], false),
            ([0.0, 1.5, 0.5], [1.0, 1.5, 0.5], false),
            ([0.0, 1.5, 3.0], [3.0, 1.5, 0.0], false),
            // Slightly lower than the grazing line: through the top edge region.
            ([0.0, 1.5, 2.9], [3.0, 1.5, 0.0], true),
        ];
        for (a, b, expected) in cases {
            assert_eq!(
                segment_crosses_box(a, b, min, max),
                expected,
                "{a:?} -> {b:?}"
            );
            assert_eq!(
                segment_crosses_box(b, a, min, max),
                expected,
                "{b:?} -> {a:?}"
            );
        }
    }

    const TWO_ANCHORS: &str = r#"
[[anchors]]
id = "A"
position = [0.0, 0.0, 2.0]
ranging = "uwb"
[[anchors]]
id = "B"
position = [10.0, 0.0, 2.0]
ranging = "uwb"
[tracking]
tag_height_m = 1.0
[simulation]
duration_s = 30.0
rf_frames = "range"
[[simulation.tags]]
id = "T1"
rate_hz = 10.0
phase_s = 0.0
path = { kind = "stationary", position = [5.0, 0.0] }
[[simulation.tags]]
id = "T2"
rate_hz = 10.0
phase_s = 0.05
path = { kind = "stationary", position = [5.0, 0.5] }
"#;

    #[test]
    fn obstacles_make_crossing_links_nlos() {
        let base = format!(
            "{TWO_ANCHORS}\n[[simulation.obstacles]]\nmin = [2.0, -1.0, 0.0]\nmax = [3.0, 0.2, 3.0]\n"
        );
        // T1's link to A (y = 0) crosses the box; T2's (y from 0 to 0.5, through y <= 0.2
        // only for x < 2) passes beside it: at x = 2 the link is at y = 0.2 exactly, so it
        // touches the box's edge, for x in (2, 3] it is above y = 0.2.
        let f = noiseless(&format!("{base}excess_m = [0.5, 1.0]\n"));
        let all = ranges(&f, None);
        let mut n = HashMap::new();
        for (fr, _, measured, true_m) in &all {
            let key = (
                fr.tag.as_str().to_owned(),
                fr.anchor().unwrap().as_str().to_owned(),
            );
            *n.entry(key.clone()).or_insert(0) += 1;
            let e = measured - true_m;
            if key == ("T1".into(), "A".into()) {
                assert!((0.5..=1.0).contains(&e), "{e}");
            } else {
                assert!(e.abs() < 1e-9, "{key:?} {e}");
            }
        }
        assert_eq!(n.len(), 4);
        assert!(n.values().all(|&c| c == 300), "{n:?}");
        let f = noiseless(&format!("{base}drop = true\n"));
        let all = ranges(&f, None);
        assert!(
            all.iter()
                .all(|(fr, ..)| !(fr.tag.as_str() == "T1" && fr.anchor().unwrap().as_str() == "A"))
        );
        assert_eq!(all.len(), 900);
    }

    #[test]
    fn timed_windows_apply_only_within_their_time() {
        let f = noiseless(&format!(
            "{TWO_ANCHORS}
[[simulation.nlos]]
anchor = \"A\"
tag = \"T1\"
from_s = 10.0
to_s = 20.0
drop = true
[[simulation.nlos]]
anchor = \"B\"
from_s = 5.0
to_s = 7.0
excess_m = [1.0, 2.0]
"
        ));
        let start = f.simulation.as_ref().unwrap().start_t;
        let all = ranges(&f, None);
        let mut a_t1 = 0;
        for (fr, truth, measured, true_m) in &all {
            let rel = truth.t - start;
            let e = measured - true_m;
            match (fr.tag.as_str(), fr.anchor().unwrap().as_str()) {
                ("T1", "A") => {
                    assert!(!(10.0..20.0).contains(&rel), "{rel}");
                    a_t1 += 1;
                }
                (_, "B") if (5.0..7.0).contains(&rel) => assert!((1.0..=2.0).contains(&e), "{e}"),
                _ => assert!(e.abs() < 1e-9, "{} at {rel}: {e}", fr.to_json()),
            }
        }
        // Epochs at k / 10 s: those in [10, 20) are k = 100..=199 (k / 10 computed exactly
        // enough for these boundaries: 100 / 10 = 10 and 200 / 10 = 20 are exact).
        assert_eq!(a_t1, 300 - 100);
        // T2 keeps all of A; B keeps all frames of both tags.
        assert_eq!(all.len(), 1200 - 100);
    }

    #[test]
    fn max_range_removes_far_anchors() {
        let mut f = noiseless(TWO_ANCHORS);
        let sim = f.simulation.as_mut().unwrap();
        sim.tags[0].path = PathSpec::Stationary {
            position: vec![1.0, 0.0],
        };
        sim.max_range_m = Some(8.0);
        // T1 at 1.41 m from A and 9.06 m from B; T2 at 5.15 m from both.
        let all = ranges(&f, None);
        assert!(all.iter().all(|(_, _, _, d)| *d <= 8.0));
        assert_eq!(all.len(), 900);
        // A per-anchor override wins.
        f.simulation.as_mut().unwrap().anchors.push(AnchorSimSpec {
            id: AnchorId::new("A").unwrap(),
            max_range_m: Some(2.0),
            bias: None,
        });
        // T1 keeps A (1.41 m), T2 keeps only B.
        assert_eq!(ranges(&f, None).len(), 600);
    }

    fn one_tag(path: &str, odometry: &str, extra: &str) -> Facility {
        noiseless(&format!(
            r#"
[[anchors]]
id = "A"
position = [0.0, 0.0, 3.0]
ranging = "uwb"
[simulation]
duration_s = 8.0
[[simulation.tags]]
id = "R1"
rate_hz = 2.0
phase_s = 0.0
speed_mps = 0.5
path = {path}
odometry = {odometry}
{extra}
"#
        ))
    }

    fn odometry(f: &Facility) -> (Vec<(f64, Odometry)>, Vec<TruthSample>) {
        let (frames, truth) = run(f, None);
        let start = f.simulation.as_ref().unwrap().start_t;
        let odo = frames
            .into_iter()
            .filter_map(|fr| match fr.body {
                Body::Odom(o) => Some((fr.t - start, o)),
                _ => None,
            })
            .collect();
        (odo, truth)
    }

    const LINE: &str = r#"{ kind = "line", from = [1.0, 1.0], to = [5.0, 4.0] }"#;
    const SQUARE: &str =
        r#"{ kind = "loop", waypoints = [[1.0, 1.0], [3.0, 1.0], [3.0, 2.5], [1.0, 2.5]] }"#;

    #[test]
    fn displacement_odometry_without_drift_integrates_to_the_true_motion() {
        let f = one_tag(LINE, r#"{ form = "displacement", rate_hz = 10.0 }"#, "");
        let (odo, _) = odometry(&f);
        // Frames at j / 10 s for j = 1..=79 (8.0 is the end); the line (length 5 m, direction
        // (0.8, 0.6)) takes 10 s one way, so the tag is still on its way out at 7.9 s.
        assert_eq!(odo.len(), 79);
        let (sx, sy) = odo.iter().fold((0.0, 0.0), |(x, y), (_, o)| match o {
            Odometry::Displacement {
                dx_m,
                dy_m,
                dz_m: None,
            } => (x + dx_m, y + dy_m),
            other => panic!("{other:?}"),
        });
        assert!(
            (sx - 0.5 * 7.9 * 0.8).abs() < 1e-9 && (sy - 0.5 * 7.9 * 0.6).abs() < 1e-9,
            "{sx} {sy}"
        );

        // Round the corners of a loop: at every epoch, the odometry so far equals the truth's
        // displacement since the first epoch.
        let f = one_tag(SQUARE, r#"{ form = "displacement", rate_hz = 10.0 }"#, "");
        let (odo, truth) = odometry(&f);
        let start = f.simulation.as_ref().unwrap().start_t;
        let p0 = truth[0].position;
        for s in &truth {
            let (sx, sy) = odo.iter().filter(|(t, _)| *t <= s.t - start + 1e-6).fold(
                (0.0, 0.0),
                |(x, y), (_, o)| match o {
                    Odometry::Displacement { dx_m, dy_m, .. } => (x + dx_m, y + dy_m),
                    Odometry::Velocity { .. } => unreachable!(),
                },
            );
            assert!((p0[0] + sx - s.position[0]).abs() < 1e-9, "{s:?}");
            assert!((p0[1] + sy - s.position[1]).abs() < 1e-9, "{s:?}");
        }
        assert_eq!(truth.len(), 16);
    }

    #[test]
    fn velocity_odometry_speed_times_dt_is_the_motion() {
        let f = one_tag(LINE, r#"{ form = "velocity", rate_hz = 10.0 }"#, "");
        let (odo, _) = odometry(&f);
        assert_eq!(odo.len(), 79);
        for (_, o) in &odo {
            let Odometry::Velocity {
                speed_mps,
                heading_rad,
            } = *o
            else {
                panic!("{o:?}")
            };
            assert!((speed_mps - 0.5).abs() < 1e-9, "{speed_mps}");
            assert!(
                (heading_rad - 0.6_f64.atan2(0.8)).abs() < 1e-9,
                "{heading_rad}"
            );
        }
        let f = one_tag(SQUARE, r#"{ form = "velocity", rate_hz = 10.0 }"#, "");
        let (odo, truth) = odometry(&f);
        let (mut x, mut y, mut prev) = (truth[0].position[0], truth[0].position[1], 0.0);
        let start = f.simulation.as_ref().unwrap().start_t;
        let mut k = 1;
        for (t, o) in &odo {
            let Odometry::Velocity {
                speed_mps,
                heading_rad,
            } = *o
            else {
                panic!("{o:?}")
            };
            let dt = t - prev;
            prev = *t;
            x += speed_mps * dt * heading_rad.cos();
            y += speed_mps * dt * heading_rad.sin();
            if k < truth.len() && (truth[k].t - start - t).abs() < 1e-6 {
                assert!(
                    (x - truth[k].position[0]).abs() < 1e-9,
                    "{t}: {x} vs {:?}",
                    truth[k]
                );
                assert!(
                    (y - truth[k].position[1]).abs() < 1e-9,
                    "{t}: {y} vs {:?}",
                    truth[k]
                );
                k += 1;
            }
        }
        assert_eq!(k, truth.len());
    }

    #[test]
    fn odometry_drift_scales_and_turns() {
        let f = one_tag(
            LINE,
            r#"{ form = "displacement", rate_hz = 10.0, scale_error = 0.1 }"#,
            "",
        );
        let (odo, _) = odometry(&f);
        let sx: f64 = odo
            .iter()
            .map(|(_, o)| {
                if let Odometry::Displacement { dx_m, .. } = o {
                    *dx_m
                } else {
                    0.0
                }
            })
            .sum();
        assert!((sx - 1.1 * 0.5 * 7.9 * 0.8).abs() < 1e-9, "{sx}");
        let f = one_tag(
            r#"{ kind = "line", from = [0.0, 0.0], to = [9.0, 0.0] }"#,
            r#"{ form = "velocity", rate_hz = 10.0, heading_bias_rad_per_s = 0.01 }"#,
            "",
        );
        for (t, o) in odometry(&f).0 {
            let Odometry::Velocity { heading_rad, .. } = o else {
                panic!()
            };
            assert!((heading_rad - 0.01 * t).abs() < 1e-9, "{t}: {heading_rad}");
        }
    }

    #[test]
    fn stream_is_time_ordered_and_epochs_are_counted() {
        let f = facility(MIXED);
        let (frames, truth) = run(&f, None);
        assert!(frames.windows(2).all(|w| w[0].t <= w[1].t));
        assert!(truth.windows(2).all(|w| w[0].t <= w[1].t));
        for fr in &frames {
            // Every frame is valid input; values come back to within an ulp (serde_json's
            // default float parser is not exactly round-trip).
            let back = Frame::from_json(&fr.to_json()).unwrap_or_else(|e| panic!("{e}"));
            let (a, b): (serde_json::Value, serde_json::Value) = (
                serde_json::from_str(&fr.to_json()).unwrap(),
                serde_json::from_str(&back.to_json()).unwrap(),
            );
            for (key, va) in a.as_object().unwrap() {
                let vb = &b[key];
                match (va.as_f64(), vb.as_f64()) {
                    (Some(x), Some(y)) => assert!((x - y).abs() <= 4.0 * f64::EPSILON * x.abs()),
                    _ => assert_eq!(va, vb),
                }
            }
        }
        let sim = f.simulation.as_ref().unwrap();
        for tag in &sim.tags {
            let n = truth.iter().filter(|s| s.tag == tag.id).count();
            // 20 s at rate_hz, one more or less depending on the phase.
            let expected = sim.duration_s * tag.rate_hz;
            assert!((n as f64 - expected).abs() <= 1.0, "{}: {n}", tag.id);
            let ranging = frames
                .iter()
                .filter(|fr| fr.tag == tag.id && fr.anchor().is_some())
                .count();
            assert_eq!(ranging, 4 * n, "{}: one frame per anchor and epoch", tag.id);
        }
        // The frames of one epoch are 1 ms apart, within the epoch window.
        let l1: Vec<_> = frames
            .iter()
            .filter(|fr| fr.tag.as_str() == "L1" && fr.anchor().is_some())
            .collect();
        for chunk in l1.chunks(4) {
            assert!((chunk[3].t - chunk[0].t - 0.003).abs() < 1e-6);
        }
    }

    #[test]
    fn batches_cover_the_same_stream() {
        let f = facility(MIXED);
        let (frames, truth) = run(&f, None);
        let mut sim = Simulator::new(&f, None).unwrap();
        sim.set_batch_s(0.25);
        let (mut bf, mut bt) = (Vec::new(), Vec::new());
        let mut n = 0;
        while let Some(b) = sim.next_batch() {
            n += 1;
            assert!(b.frames.iter().all(|fr| fr.t < b.until_t));
            assert!(
                b.truth
                    .iter()
                    .all(|s| s.t < b.until_t && s.t >= b.until_t - 0.25 - 1e-6)
            );
            bf.extend(b.frames);
            bt.extend(b.truth);
        }
        assert!((80..=81).contains(&n), "{n}");
        assert_eq!(bf, frames);
        assert_eq!(bt, truth);
        assert!(sim.next_batch().is_none());
    }

    #[test]
    fn validation_names_the_key() {
        let cases: &[(&str, &str, &str)] = &[
            (
                "speed_mps = 0.7",
                "speed_mps = 0.0",
                "simulation.tags[0].speed_mps",
            ),
            (
                "rate_hz = 4.0",
                "rate_hz = 0.0",
                "simulation.tags[1].rate_hz",
            ),
            (
                "waypoints = [[1.0, 1.0], [7.0, 1.0, 1.5], [7.0, 5.0], [1.0, 5.0, 0.5]]",
                "waypoints = [[1.0, 1.0]]",
                "simulation.tags[0].path.waypoints",
            ),
            (
                "[7.0, 5.0]",
                "[7.0]",
                "simulation.tags[0].path.waypoints[2]",
            ),
            (
                "max = [7.5, 5.5]",
                "max = [0.5, 5.5]",
                "simulation.tags[2].path.max",
            ),
            ("id = \"S1\"", "id = \"L1\"", "simulation.tags[1].id"),
            (
                "duration_s = 20.0",
                "duration_s = -1.0",
                "simulation.duration_s",
            ),
            (
                "noise_m = 0.003",
                "noise_m = -0.003",
                "simulation.tags[0].odometry.noise_m",
            ),
        ];
        for (from, to, key) in cases {
            assert!(MIXED.contains(from), "{from}");
            // Loading the facility file validates its [simulation] table too.
            match Facility::from_toml(&MIXED.replacen(from, to, 1)) {
                Err(crate::config::ConfigError::Invalid { key: k, .. }) => {
                    assert_eq!(&k, key, "{to}");
                }
                other => panic!("{to}: {other:?}"),
            }
        }
        let appended: &[(&str, &str)] = &[
            (
                "[[simulation.nlos]]\nanchor = \"Q\"\nfrom_s = 1.0\nto_s = 2.0\ndrop = true",
                "simulation.nlos[0].anchor",
            ),
            (
                "[[simulation.nlos]]\nanchor = \"U1\"\nfrom_s = 3.0\nto_s = 2.0\ndrop = true",
                "simulation.nlos[0].to_s",
            ),
            (
                "[[simulation.nlos]]\nanchor = \"U1\"\ntag = \"ZZ\"\nfrom_s = 1.0\nto_s = 2.0\ndrop = true",
                "simulation.nlos[0].tag",
            ),
            (
                "[[simulation.obstacles]]\nmin = [0, 0, 0]\nmax = [1, 0, 1]\ndrop = true",
                "simulation.obstacles[0].max",
            ),
            (
                "[[simulation.obstacles]]\nmin = [0, 0, 0]\nmax = [1, 1, 1]",
                "simulation.obstacles[0]",
            ),
            (
                "[[simulation.obstacles]]\nmin = [0, 0, 0]\nmax = [1, 1, 1]\ndrop = true\nexcess_m = [0.1, 0.2]",
                "simulation.obstacles[0].drop",
            ),
            (
                "[[simulation.obstacles]]\nmin = [0, 0, 0]\nmax = [1, 1, 1]\nexcess_m = [0.3, 0.2]",
                "simulation.obstacles[0].excess_m",
            ),
            (
                "[[simulation.anchors]]\nid = \"Q\"\nmax_range_m = 3.0",
                "simulation.anchors[0].id",
            ),
            (
                "[simulation.noise.css]\nbias = -1.5",
                "simulation.noise.css.bias",
            ),
            (
                "[simulation.twr]\nreply_max_s = 1e-6",
                "simulation.twr.reply_max_s",
            ),
        ];
        for (text, key) in appended {
            match Facility::from_toml(&format!("{MIXED}\n{text}\n")) {
                Err(crate::config::ConfigError::Invalid { key: k, .. }) => {
                    assert_eq!(&k, key, "{text}");
                }
                other => panic!("{text}: {other:?}"),
            }
        }
        // Stagger beyond the epoch window.
        let text = MIXED.replacen("temperature_c = 27.0", "anchor_stagger_s = 0.02", 1);
        assert!(matches!(
            Facility::from_toml(&text),
            Err(crate::config::ConfigError::Invalid { key, .. }) if key == "simulation.anchor_stagger_s"
        ));
        // Unknown keys are parse errors that name the key, also inside paths and odometry.
        for (from, to, word) in [
            ("pause_s = 2.0", "pause = 2.0", "pause"),
            ("speed_noise_mps", "speed_noise", "speed_noise"),
            (
                "temperature_c = 27.0",
                "temprature_c = 27.0",
                "temprature_c",
            ),
            ("kind = \"loop\"", "kind = \"circle\"", "circle"),
        ] {
            let e = Facility::from_toml(&MIXED.replacen(from, to, 1)).unwrap_err();
            assert!(e.to_string().contains(word), "{word}: {e}");
        }
        assert_eq!(
            Simulator::new(&Facility::default(), None).unwrap_err(),
            SimError::NoSimulation
        );
    }

    /// Statistics of a shipped scenario's first `duration_s` seconds.
    struct Stats {
        tags: usize,
        epochs: usize,
        ranging: usize,
        odom: usize,
        /// Per epoch: how many of its ranges are more than `nlos_m` long.
        nlos_per_epoch: Vec<usize>,
        /// Per epoch: how many ranges it has.
        ranges_per_epoch: Vec<usize>,
        /// Sum of measured and of true ranges per technology.
        sums: HashMap<Ranging, (f64, f64, usize)>,
    }

    fn scenario(text: &str, duration_s: f64, nlos_m: f64) -> (Facility, Stats) {
        let f = facility(text);
        let options = SimOptions {
            duration_s: Some(duration_s),
            ..SimOptions::default()
        };
        let sim = Simulator::with_options(&f, &options).unwrap();
        let tags = sim.tag_ids().count();
        let mut st = Stats {
            tags,
            epochs: 0,
            ranging: 0,
            odom: 0,
            nlos_per_epoch: Vec::new(),
            ranges_per_epoch: Vec::new(),
            sums: HashMap::new(),
        };
        let mut last: HashMap<TagId, (TruthSample, usize)> = HashMap::new();
        let mut prev_t = 0.0;
        for e in sim {
            assert!(e.t() >= prev_t);
            prev_t = e.t();
            match e {
                Event::Truth(s) => {
                    st.epochs += 1;
                    st.nlos_per_epoch.push(0);
                    st.ranges_per_epoch.push(0);
                    last.insert(s.tag.clone(), (s, st.epochs - 1));
                }
                Event::Frame(fr) => {
                    Frame::from_json(&fr.to_json()).unwrap();
                    let Some(id) = fr.anchor() else {
                        st.odom += 1;
                        continue;
                    };
                    st.ranging += 1;
                    let a = f.anchor(id.as_str()).unwrap();
                    let (truth, epoch) = &last[&fr.tag];
                    let measured = range_m(&fr.body, a).unwrap();
                    let true_m = dist(a.position, truth.position);
                    st.ranges_per_epoch[*epoch] += 1;
                    if a.ranging != Ranging::Css && measured - true_m > nlos_m {
                        st.nlos_per_epoch[*epoch] += 1;
                    }
                    let e = st.sums.entry(a.ranging).or_insert((0.0, 0.0, 0));
                    *e = (e.0 + measured, e.1 + true_m, e.2 + 1);
                }
            }
        }
        (f, st)
    }

    fn share(st: &Stats, pred: impl Fn(usize) -> bool) -> f64 {
        st.nlos_per_epoch.iter().filter(|&&n| pred(n)).count() as f64 / st.epochs as f64
    }

    #[test]
    fn shipped_scenarios_have_what_they_promise() {
        let (f, st) = scenario(
            include_str!("../../scenarios/ceiling-room.toml"),
            120.0,
            0.1,
        );
        assert_eq!(f.tracking.dims, 3);
        assert!(
            f.anchors
                .iter()
                .all(|a| a.position[2] == 3.0 && a.ranging == Ranging::Ultrasonic)
        );
        assert_eq!((st.tags, st.epochs, st.ranging), (1, 1200, 4800));
        assert_eq!(share(&st, |n| n > 0), 0.0);

        let (f, st) = scenario(include_str!("../../scenarios/css-floor.toml"), 300.0, 1.0);
        assert_eq!((f.tracking.dims, f.tracking.tag_height_m), (2, 0.0));
        assert!(
            f.anchors
                .iter()
                .all(|a| a.position[2] == 0.0 && a.ranging == Ranging::Css)
        );
        assert_eq!((st.epochs, st.ranging, st.odom), (600, 2400, 2999));
        let (m, t, _) = st.sums[&Ranging::Css];
        assert!((m / t - 1.18).abs() < 0.02, "CSS ratio {}", m / t);

        let (f, st) = scenario(
            include_str!("../../scenarios/ultrasonic-room.toml"),
            120.0,
            0.2,
        );
        assert_eq!(f.anchors.len(), 3);
        assert_eq!((st.epochs, st.ranging, st.odom), (600, 1800, 1199));
        let (one, two, three) = (
            share(&st, |n| n >= 1),
            share(&st, |n| n == 2),
            share(&st, |n| n == 3),
        );
        println!("ultrasonic room: NLOS >= 1: {one:.2}, 2: {two:.2}, 3: {three:.2}");
        assert!(one > 0.6 && (0.1..0.3).contains(&two) && three == 0.0);

        let (f, st) = scenario(include_str!("../../scenarios/warehouse.toml"), 20.0, 0.4);
        assert!(st.tags >= 50 && f.anchors.len() >= 12);
        let per_epoch = st.ranging as f64 / st.epochs as f64;
        let nlos = st.nlos_per_epoch.iter().sum::<usize>() as f64 / st.sums[&Ranging::Uwb].2 as f64;
        println!(
            "warehouse: {} epochs, {per_epoch:.2} anchors per epoch, UWB NLOS share {nlos:.2}",
            st.epochs
        );
        assert!((4.0..=8.0).contains(&per_epoch), "{per_epoch}");
        let few = st.ranges_per_epoch.iter().filter(|&&n| n < 4).count() as f64 / st.epochs as f64;
        let many = st.ranges_per_epoch.iter().max().copied().unwrap_or(0);
        println!("warehouse: {few:.3} of epochs with fewer than 4 ranges, at most {many}");
        assert!(few < 0.05 && many <= 8, "{few} {many}");
        assert!((0.1..0.4).contains(&nlos), "{nlos}");
        assert!(!f.gateways.is_empty());
    }
}
