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
    /// How obstacle excesses are drawn (a field fixed by geometry, a log-normal tail) and
    /// how detection fails with attenuation; the defaults are the plain model (a uniform
    /// draw per epoch, no loss).
    pub excess: ExcessSpec,
    /// Standard deviation of the length of each anchor's survey error, metres: the
    /// simulator places an anchor at its configured position plus an isotropic Gaussian
    /// offset of this RMS length (drawn once from the seed), while the tracker only knows
    /// the configured position. 0: anchors are where the file says.
    pub anchor_survey_error_m: f64,
    /// Anchors that go silent for a time window.
    pub outages: Vec<OutageSpec>,
    /// Random outages: each anchor goes silent on average this often per hour of uptime
    /// (0: none).
    pub outage_rate_per_h: f64,
    /// Length of a random outage, uniform in `[lo, hi]` seconds.
    pub outage_duration_s: [f64; 2],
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
            excess: ExcessSpec::default(),
            anchor_survey_error_m: 0.0,
            outages: Vec::new(),
            outage_rate_per_h: 0.0,
            outage_duration_s: DEFAULT_OUTAGE_DURATION_S,
        }
    }
}

/// Default length of a random anchor outage, `[lo, hi]` seconds.
pub const DEFAULT_OUTAGE_DURATION_S: [f64; 2] = [60.0, 300.0];
/// Default excess range of a `kind = "soft"` obstacle, metres.
pub const DEFAULT_SOFT_EXCESS_M: [f64; 2] = [0.05, 0.5];

/// `[simulation.excess]`: the distribution of the excess an obstacle adds, and the loss of
/// detection with attenuation.
///
/// The excess of a hard obstacle has the marginal distribution "uniform on `excess_m` with
/// probability `1 - tail_share`, else `tail_from_m` plus a log-normal of median
/// `tail_median_m` and shape `tail_sigma`"; soft obstacles have no tail. With `field = true`
/// a link's excess is that distribution's quantile at `Phi(g(x, y))`, `g` a smooth Gaussian
/// random field over the floor per anchor and obstacle, so it is fixed by where the tag
/// stands; otherwise it is drawn afresh every epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExcessSpec {
    /// Obstacle excesses from a random field fixed by geometry (a still tag keeps its bias)
    /// instead of a draw per epoch.
    pub field: bool,
    /// Correlation length of the field, metres: the correlation of `g` at distance `r` is
    /// `exp(-r^2 / (2 correlation_m^2))` (0.61 at `r = correlation_m`).
    pub correlation_m: f64,
    /// Number of random cosines summed into each field (more: closer to Gaussian).
    pub field_terms: usize,
    /// Share of a hard obstacle's excess in the log-normal tail (0: no tail).
    pub tail_share: f64,
    /// Where the tail starts, metres: every tail excess exceeds it.
    pub tail_from_m: f64,
    /// Median of the tail's excess beyond `tail_from_m`, metres.
    pub tail_median_m: f64,
    /// Shape of the tail: standard deviation of the log of the excess beyond `tail_from_m`.
    pub tail_sigma: f64,
    /// Detection loss per metre of excess: a range carrying an excess `e` is lost with
    /// probability `1 - exp(-loss_per_m * e)` (a longer reflected path is weaker), on top of
    /// the obstacles' and the body's own `loss`.
    pub loss_per_m: f64,
}

impl Default for ExcessSpec {
    fn default() -> Self {
        Self {
            field: false,
            correlation_m: 1.5,
            field_terms: 24,
            tail_share: 0.0,
            tail_from_m: 3.0,
            tail_median_m: 1.0,
            tail_sigma: 0.7,
            loss_per_m: 0.0,
        }
    }
}

/// `[[simulation.outages]]`: a window in which an anchor sends nothing at all.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutageSpec {
    /// The anchor.
    pub anchor: AnchorId,
    /// Start of the outage, seconds after the start.
    pub from_s: f64,
    /// End of the outage (exclusive), seconds after the start.
    pub to_s: f64,
}

/// Human-body shadowing of a worn tag: the wearer's body blocks the anchors behind them.
/// Written `body_shadowing = true` (these defaults) or as a table of the numbers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BodyShadowingSpec {
    /// Excess of a shadowed link, uniform per epoch in `[lo, hi]` metres.
    pub excess_m: [f64; 2],
    /// Probability that a shadowed link's frame is lost.
    pub loss: f64,
    /// Half-angle of the shadowed sector, degrees: an anchor is behind the wearer when the
    /// horizontal direction to it is within this angle of the direction opposite to the
    /// walking direction (90: the whole half-plane behind).
    pub half_angle_deg: f64,
}

impl Default for BodyShadowingSpec {
    fn default() -> Self {
        Self {
            excess_m: [0.1, 0.8],
            loss: 0.2,
            half_angle_deg: 60.0,
        }
    }
}

/// `body_shadowing = true | false | { ... }`: a bool or the table, with the table's own
/// errors (an unknown key is named) rather than serde's untagged "did not match".
mod body_shadowing_serde {
    use serde::de::{self, MapAccess, Visitor};
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    use super::BodyShadowingSpec;

    pub(super) fn deserialize<'de, D: Deserializer<'de>>(
        d: D,
    ) -> Result<Option<BodyShadowingSpec>, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Option<BodyShadowingSpec>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("true, false or a table { excess_m, loss, half_angle_deg }")
            }
            fn visit_bool<E: de::Error>(self, v: bool) -> Result<Self::Value, E> {
                Ok(v.then(BodyShadowingSpec::default))
            }
            fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<Self::Value, A::Error> {
                BodyShadowingSpec::deserialize(de::value::MapAccessDeserializer::new(map)).map(Some)
            }
        }
        d.deserialize_any(V)
    }

    pub(super) fn serialize<S: Serializer>(
        v: &Option<BodyShadowingSpec>,
        s: S,
    ) -> Result<S::Ok, S::Error> {
        match v {
            Some(b) => b.serialize(s),
            None => s.serialize_bool(false),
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
    /// The tag is worn by a person whose body shadows the anchors behind them (none: no
    /// shadowing).
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        with = "body_shadowing_serde"
    )]
    pub body_shadowing: Option<BodyShadowingSpec>,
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
        /// Dwell at each waypoint on every pass, seconds, one per waypoint (empty: no
        /// stops; the tag keeps facing the way it came while it dwells).
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        dwell_s: Vec<f64>,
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
        /// Stops on the way out (from `from` to `to`), e.g. at a rack (empty: none).
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        stops: Vec<StopSpec>,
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

/// A stop on a `line` path's way out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StopSpec {
    /// Where, metres from `from` along the line.
    pub at_m: f64,
    /// How long, seconds.
    pub dwell_s: f64,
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
/// Exactly one of `excess_m` and `drop = true` (a `soft` obstacle may leave out both: its
/// excess defaults to 0.05-0.5 m).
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
    /// What the obstacle is made of.
    #[serde(default)]
    pub kind: ObstacleKind,
    /// Probability that a link through it loses its frame (attenuation), on top of the
    /// excess-driven loss of `simulation.excess.loss_per_m`.
    #[serde(default)]
    pub loss: f64,
}

/// What an obstacle is made of.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ObstacleKind {
    /// A rack, a wall: the range follows a reflected path (`excess_m`, with the log-normal
    /// tail of `simulation.excess`).
    #[default]
    Hard,
    /// A thin obstacle (a partition, a stack of boxes): the direct path goes through,
    /// slightly delayed (default 0.05-0.5 m, never in the tail).
    Soft,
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
    /// This anchor's survey error, `[dx, dy, dz]` metres: the true position is the
    /// configured one plus this (overrides the drawn `simulation.anchor_survey_error_m`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub survey_error_m: Option<[f64; 3]>,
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
