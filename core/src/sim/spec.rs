//! The `[simulation]` table of a scenario file, as parsed: the tags, their paths and odometry,
//! the NLOS obstacles and windows, per-anchor settings and the measurement physics. The types
//! say what each key means and its default; [`super::validate`] checks the values.

use belfry_proto::{AnchorId, GatewayId, TagId};
use serde::{Deserialize, Serialize};

use belfry_proto::api::Ranging;

use crate::config::Facility;

/// Default simulation start: 2026-01-01T00:00:00Z, Unix seconds.
pub const DEFAULT_START_T: f64 = 1_767_225_600.0;
/// Default spacing of the frames of one epoch, seconds.
pub const DEFAULT_ANCHOR_STAGGER_S: f64 = 0.001;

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

/// The facility anchors (indices) a tag ranges with.
pub(super) fn ranged_anchors<'a>(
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
