//! The `[tracking]` table: the filter's models, the NLOS methods and their settings, the
//! per-tag profiles laid over it, and their validation (`tracking.*` keys; a profile's keys
//! are named `tracking.profiles[i].*`).

use belfry_proto::api::{Anchor, Ranging};
use serde::{Deserialize, Serialize};

use super::{
    ConfigError, invalid, non_negative, positive, scale_corrected_by_default,
    validate_floorplan_bounds,
};
use crate::{Dims, Vector3, ranging};

/// Motion model of the tracking filter.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Model {
    /// Random walk plus odometry input.
    #[default]
    Position,
    /// Constant velocity (velocity in the state), for tags without odometry.
    ConstantVelocity,
    /// Odometry-driven (robots): the odometry displacement moves the position, rotated by
    /// the odometry frame's heading offset, which is a state (gyro bias integrates into it);
    /// see `[tracking.odometry]`.
    Odometry,
}

/// How a tracker obtains its first state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Init {
    /// Start at `initial_position` with `initial_variance`; the first epoch updates it directly.
    #[default]
    Fixed,
    /// Start from the first epoch a snapshot solver can solve.
    Snapshot,
}

/// NLOS handling method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NlosMethod {
    /// Take every range as it comes.
    None,
    /// Window test (see [`EtoaWindow`]); replace outliers by the estimated range.
    #[default]
    Etoa,
    /// NLOS as a positive excess: per epoch the joint LOS/NLOS hypotheses over its links,
    /// with a Markov prior per link, NLOS ranges entered as `y - mu_e` with variance
    /// `sigma^2 + sigma_e^2`, collapsed by moment matching (`spec/nlos-tracking.md` §2-3).
    Hypotheses,
}

/// Where the ETOA acceptance window is centred (`tracking.nlos.etoa_window`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EtoaWindow {
    /// Belfry's form: centred on the range predicted from the prior state, `h_j(x-)`, with
    /// half-width `window_factor * V * dt + window_sigmas * sqrt(H_j P- H_j^T)` plus the noise
    /// margin; a replaced range does not update the filter (it carries no information), and a
    /// blocked anchor is re-admitted as soon as its raw range fits the prediction again.
    #[default]
    Predicted,
    /// The published form (spec §5): centred on the last *used* range, half-width
    /// `window_factor * V * T`; a replaced range enters the filter with
    /// `replaced_variance_factor` times the variance. Reproduces the published figures, and
    /// its lock-out after a long block.
    Published,
}

/// `[tracking.nlos]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NlosConfig {
    /// Detection method.
    pub method: NlosMethod,
    /// Fastest a tag can move, m/s: sets the ETOA window when there is no odometry speed.
    pub max_speed_mps: f64,
    /// The factor `k` of the ETOA window (4 in the published method).
    pub window_factor: f64,
    /// Extra half-width of the window for range noise, metres; default
    /// `3 * sqrt(range variance)` of the anchor (a window that shrinks to zero for a tag at
    /// rest would reject every noisy range).
    pub noise_margin_m: Option<f64>,
    /// With `etoa_window = "published"`: a replaced range enters the filter with its variance
    /// multiplied by this (it carries no new information about the position; it only keeps
    /// the geometry). Unused with `"predicted"`, where a replaced range is not entered.
    pub replaced_variance_factor: f64,
    /// A tag whose ranges have all been rejected or replaced for this long is degraded, s.
    pub degraded_after_s: f64,
    /// Where the ETOA window is centred: `"predicted"` (default) or `"published"`.
    pub etoa_window: EtoaWindow,
    /// With `etoa_window = "predicted"`: the window widens by this many standard deviations
    /// of the predicted range, `sqrt(H_j P- H_j^T)`, so an uncertain prediction (after a long
    /// block) accepts ranges it could not have predicted well.
    pub window_sigmas: f64,
    /// With `method = "hypotheses"`: the excess interval `[lo, hi]` of an NLOS range per
    /// technology, metres (mean `(lo + hi) / 2`, variance `(hi - lo)^2 / 12`).
    pub excess_m: ExcessConfig,
    /// With `method = "hypotheses"`: probability that an NLOS link stays NLOS from one epoch
    /// to the next (`p_NN`).
    pub p_stay_nlos: f64,
    /// With `method = "hypotheses"`: probability that a LOS link turns NLOS from one epoch to
    /// the next (`p_LN`).
    pub p_become_nlos: f64,
    /// With `method = "hypotheses"`: a link unseen for this long restarts from the chain's
    /// stationary prior, s.
    pub relax_after_s: f64,
    /// With `method = "hypotheses"`: the most links whose labels are enumerated jointly
    /// (`2^n` hypotheses); the other links of a larger epoch get a per-link (EM) weight.
    pub max_hypothesis_links: usize,
    /// With `method = "hypotheses"`: a range whose normalised innovation squared exceeds this
    /// under both labels is refused as an outlier (unless most ranges would be).
    pub outlier_threshold: f64,
    /// With `method = "hypotheses"`: measurement updates per epoch (1: linearised at the
    /// prediction; more: iterated, re-linearised at the collapsed estimate).
    pub iterations: usize,
    /// With `method = "hypotheses"`: when the ranges' normalised innovation squared (under
    /// their better label), averaged over `reacquire_after_s`, exceeds this, the track is
    /// re-acquired from a robust multi-start fix of the epoch's ranges.
    pub reacquire_nis: f64,
    /// With `method = "hypotheses"`: the averaging time of the consistency watch, s.
    pub reacquire_after_s: f64,
    /// With `method = "hypotheses"`: the mirror watch (on by default): where the LOS anchors
    /// stand in one row, a track whose mirror image across the row explains the epoch's
    /// ranges clearly better is moved there.
    pub mirror_watch: bool,
    /// With `method = "hypotheses"` and `[[obstacles]]` declared: the prior NLOS probability
    /// of a link whose line of sight from the estimate to the anchor crosses an obstacle
    /// (blended with the link's own chain by the share of the estimate's uncertainty for
    /// which it crosses).
    pub map_nlos_probability: f64,
}

/// `[tracking.nlos.excess_m]`: the NLOS excess interval per technology, metres.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExcessConfig {
    /// Ultrasonic time of arrival.
    pub ultrasonic: [f64; 2],
    /// IEEE 802.15.4a CSS two-way ranging.
    pub css: [f64; 2],
    /// UWB two-way ranging.
    pub uwb: [f64; 2],
}

impl Default for ExcessConfig {
    fn default() -> Self {
        Self {
            ultrasonic: [0.05, 1.0],
            css: [0.3, 2.0],
            uwb: [0.3, 2.0],
        }
    }
}

impl ExcessConfig {
    /// The interval of one technology.
    #[must_use]
    pub fn of(&self, r: Ranging) -> [f64; 2] {
        match r {
            Ranging::Ultrasonic => self.ultrasonic,
            Ranging::Css => self.css,
            Ranging::Uwb => self.uwb,
        }
    }
}

impl Default for NlosConfig {
    fn default() -> Self {
        Self {
            method: NlosMethod::Etoa,
            max_speed_mps: 0.5,
            window_factor: 4.0,
            noise_margin_m: None,
            replaced_variance_factor: 4.0,
            degraded_after_s: 2.0,
            etoa_window: EtoaWindow::Predicted,
            window_sigmas: 3.0,
            excess_m: ExcessConfig::default(),
            p_stay_nlos: 0.97,
            p_become_nlos: 0.03,
            relax_after_s: 5.0,
            max_hypothesis_links: 6,
            outlier_threshold: 100.0,
            iterations: 1,
            reacquire_nis: 6.0,
            reacquire_after_s: 2.0,
            mirror_watch: true,
            map_nlos_probability: 0.9,
        }
    }
}

/// `[tracking.gate]`: optional chi-square innovation gate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GateConfig {
    /// Whether the gate is on.
    pub enabled: bool,
    /// Threshold on the normalised innovation squared of one range (chi-square, 1 dof);
    /// 9.0 is a 3-sigma gate (0.27 % false rejections for Gaussian noise).
    pub threshold: f64,
}

impl Default for GateConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            threshold: 9.0,
        }
    }
}

/// `[tracking.odometry]`: the noise of the odometry-driven model (`model = "odometry"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OdometryConfig {
    /// Fixed part `a` of the per-step displacement error, metres: the position variance grows
    /// by `(a + b |u|)^2` per axis and step, `u` the step's odometry displacement.
    pub noise_m: f64,
    /// Proportional part `b` of the per-step displacement error (share of the step length).
    pub noise_fraction: f64,
    /// Random-walk intensity of the heading offset, rad^2/s (gyro bias drift).
    pub heading_noise_rad2_per_s: f64,
    /// Initial variance of the heading offset, rad^2.
    pub initial_heading_variance_rad2: f64,
    /// Without odometry over an interval the tag may have moved at up to this speed, m/s:
    /// the position variance grows by `(speed dt)^2` per axis.
    pub unreported_speed_mps: f64,
}

impl Default for OdometryConfig {
    fn default() -> Self {
        Self {
            noise_m: 0.003,
            noise_fraction: 0.02,
            heading_noise_rad2_per_s: 1e-6,
            initial_heading_variance_rad2: 0.09,
            unreported_speed_mps: 2.0,
        }
    }
}

/// `[tracking.body_shadowing]`: the wearer's body delays the ranges of the anchors behind the
/// walking direction (a tag worn on the chest): those ranges enter less the mean of this
/// excess and with its variance added, whatever their LOS/NLOS label.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BodyShadowingConfig {
    /// The body's excess `[lo, hi]`, metres (uniform).
    pub excess_m: [f64; 2],
    /// An anchor within this angle of straight behind the walking direction is shadowed,
    /// degrees.
    pub half_angle_deg: f64,
    /// The walking direction is taken from the estimated velocity when the tag moves at least
    /// this fast (and kept while it stands), m/s.
    pub min_speed_mps: f64,
}

impl Default for BodyShadowingConfig {
    fn default() -> Self {
        Self {
            excess_m: [0.1, 0.8],
            half_angle_deg: 60.0,
            min_speed_mps: 0.3,
        }
    }
}

/// `[[tracking.profiles]]`: settings for the tags it matches, laid over `[tracking]`.
///
/// A tag takes the first profile one of whose `match` glob patterns matches its id (or, once
/// the tag registry gives the tag a kind, whose `kinds` names it); a tag no profile matches takes
/// `[tracking]` itself. Every other key of a profile is a `[tracking]` key (nested tables such
/// as `nlos` merge key by key) and is validated as such.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProfileConfig {
    /// The profile's name (in logs and the accuracy table).
    pub name: String,
    /// Glob patterns (`*`, `?`, `[...]`) on the tag id.
    #[serde(rename = "match", default)]
    pub tags: Vec<String>,
    /// Tag kinds (from the tag registry) this profile applies to.
    #[serde(default)]
    pub kinds: Vec<String>,
    /// The `[tracking]` keys this profile sets.
    #[serde(flatten)]
    pub settings: toml::Table,
}

/// `[tracking]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackingConfig {
    /// Motion model.
    pub model: Model,
    /// 2: x,y at `tag_height_m`; 3: x,y,z.
    pub dims: u8,
    /// Tag height for `dims = 2`, metres.
    pub tag_height_m: f64,
    /// Process noise q: S = q * dt * I, m^2/s (for the constant-velocity model, the velocity
    /// random-walk intensity, m^2/s^3).
    pub process_noise: f64,
    /// Default range variance (the diagonal of Q), m^2.
    pub range_variance: f64,
    /// Starting position for `init = "fixed"`, metres (2 or 3 coordinates).
    pub initial_position: Vec<f64>,
    /// P0 = initial_variance * I, m^2.
    pub initial_variance: f64,
    /// How the first state is obtained.
    pub init: Init,
    /// CSS scale correction for CSS anchors.
    pub scale_correction: bool,
    /// Time constant over which the CSS scale factor is averaged, s; 0: a new factor every
    /// epoch (the published method).
    pub scale_smoothing_s: f64,
    /// Ranges of one tag within this many seconds form one epoch.
    pub epoch_window_s: f64,
    /// Frames may arrive out of order by up to this many seconds; older ones are dropped.
    pub reorder_window_s: f64,
    /// Without any accepted range for this long the tag is reported lost, s.
    pub lost_after_s: f64,
    /// NLOS handling.
    pub nlos: NlosConfig,
    /// Innovation gate.
    pub gate: GateConfig,
    /// The odometry-driven model's noises.
    pub odometry: OdometryConfig,
    /// The standard deviation of a slowly varying bias of every range that the filter cannot
    /// average away (anchor survey error, thin-obstacle delay), metres; 0: none. The reported
    /// covariance then never falls below what such biases leave of the epoch's geometry,
    /// `(sum_j H_j^T H_j / range_bias_m^2)^-1`, added to the filter's own.
    pub range_bias_m: f64,
    /// Body shadowing of a worn tag (constant-velocity model: the walking direction is its
    /// velocity's); off when absent.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub body_shadowing: Option<BodyShadowingConfig>,
    /// The floor `[min_x, min_y, max_x, max_y]`, metres: estimates are kept on it and robust
    /// (re-)acquisition searches it; default `floorplan.bounds_m`, if any.
    pub bounds_m: Option<[f64; 4]>,
    /// Per-tag profiles laid over these settings.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub profiles: Vec<ProfileConfig>,
}

impl Default for TrackingConfig {
    fn default() -> Self {
        Self {
            model: Model::Position,
            dims: 2,
            tag_height_m: 0.0,
            process_noise: 0.01,
            range_variance: 0.8547,
            initial_position: vec![0.0, 0.0],
            initial_variance: 1.0,
            init: Init::Fixed,
            scale_correction: true,
            scale_smoothing_s: 0.0,
            epoch_window_s: 0.05,
            reorder_window_s: 0.2,
            lost_after_s: 10.0,
            nlos: NlosConfig::default(),
            gate: GateConfig::default(),
            odometry: OdometryConfig::default(),
            range_bias_m: 0.0,
            body_shadowing: None,
            bounds_m: None,
            profiles: Vec::new(),
        }
    }
}

impl TrackingConfig {
    /// The estimated dimensions.
    #[must_use]
    pub fn dims(&self) -> Dims {
        if self.dims == 3 {
            Dims::Three
        } else {
            Dims::Two {
                tag_height_m: self.tag_height_m,
            }
        }
    }

    /// The range variance anchor `a`'s measurements enter the filter with, m^2: its own
    /// `range_variance`, else `tracking.range_variance`.
    #[must_use]
    pub fn range_variance_m2(&self, a: &Anchor) -> f64 {
        a.range_variance.unwrap_or(self.range_variance)
    }

    /// The worst-case range error of anchor `a` for the geometry bound, metres: its own
    /// `range_error_m`, else one ultrasonic wavelength for an ultrasonic anchor (at its
    /// temperature and carrier frequency) and `3 * sqrt(range variance)` for the others.
    #[must_use]
    pub fn range_error_m(&self, a: &Anchor) -> f64 {
        if let Some(e) = a.range_error_m {
            return e;
        }
        match a.ranging {
            Ranging::Ultrasonic => ranging::ultrasonic_wavelength_m(
                ranging::anchor_temperature_c(a),
                a.frequency_hz
                    .unwrap_or(ranging::DEFAULT_ULTRASONIC_FREQUENCY_HZ),
            ),
            Ranging::Css | Ranging::Uwb => 3.0 * self.range_variance_m2(a).sqrt(),
        }
    }

    /// Whether CSS scale correction applies to anchor `a`'s ranges: its own
    /// `scale_correction`, else `tracking.scale_correction` for the technologies it applies
    /// to by default.
    #[must_use]
    pub fn scale_corrected(&self, a: &Anchor) -> bool {
        a.scale_correction
            .unwrap_or(self.scale_correction && scale_corrected_by_default(a.ranging))
    }

    /// The settings of profile `i` (`profiles[i]` laid over these settings, without the
    /// profiles themselves).
    ///
    /// # Errors
    /// A profile key that is not a `[tracking]` key or has the wrong type, named
    /// `tracking.profiles[i]...`.
    pub fn profile(&self, i: usize) -> Result<TrackingConfig, ConfigError> {
        let key = format!("tracking.profiles[{i}]");
        let Some(p) = self.profiles.get(i) else {
            return Err(invalid(key, "no such profile"));
        };
        if p.settings.contains_key("profiles") {
            return Err(invalid(format!("{key}.profiles"), "profiles do not nest"));
        }
        let mut base = self.clone();
        base.profiles.clear();
        let Ok(toml::Value::Table(mut table)) = toml::Value::try_from(&base) else {
            return Err(invalid(key, "cannot restate [tracking] as a table"));
        };
        merge_table(&mut table, &p.settings);
        toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| invalid(key, e.message().to_owned()))
    }

    /// The initial position as a 3-vector (z = `tag_height_m` when 2-D or not given).
    #[must_use]
    pub fn initial_position(&self) -> Vector3<f64> {
        let p = &self.initial_position;
        Vector3::new(
            p.first().copied().unwrap_or(0.0),
            p.get(1).copied().unwrap_or(0.0),
            if self.dims == 3 {
                p.get(2).copied().unwrap_or(self.tag_height_m)
            } else {
                self.tag_height_m
            },
        )
    }
}

/// Lays `over` onto `base`, merging nested tables key by key.
fn merge_table(base: &mut toml::Table, over: &toml::Table) {
    for (k, v) in over {
        match (base.get_mut(k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge_table(b, o),
            _ => {
                base.insert(k.clone(), v.clone());
            }
        }
    }
}

/// Checks the values of a `[tracking]` table (or a profile laid over it) named `key`.
pub(super) fn validate_tracking(t: &TrackingConfig, key: &str) -> Result<(), ConfigError> {
    if t.dims != 2 && t.dims != 3 {
        return Err(invalid(
            format!("{key}.dims"),
            format!("must be 2 or 3, is {}", t.dims),
        ));
    }
    if !t.tag_height_m.is_finite() {
        return Err(invalid(
            format!("{key}.tag_height_m"),
            "must be a finite number",
        ));
    }
    non_negative(&format!("{key}.process_noise"), t.process_noise)?;
    positive(&format!("{key}.range_variance"), t.range_variance)?;
    positive(&format!("{key}.initial_variance"), t.initial_variance)?;
    let n = usize::from(t.dims);
    // Two coordinates are enough in 3-D too: z then defaults to `tag_height_m`.
    if !(2..=3).contains(&t.initial_position.len()) {
        return Err(invalid(
            format!("{key}.initial_position"),
            format!(
                "needs 2 or {n} coordinates, has {}",
                t.initial_position.len()
            ),
        ));
    }
    if t.initial_position.iter().any(|v| !v.is_finite()) {
        return Err(invalid(
            format!("{key}.initial_position"),
            "must be finite numbers",
        ));
    }
    non_negative(&format!("{key}.epoch_window_s"), t.epoch_window_s)?;
    non_negative(&format!("{key}.scale_smoothing_s"), t.scale_smoothing_s)?;
    non_negative(&format!("{key}.reorder_window_s"), t.reorder_window_s)?;
    positive(&format!("{key}.lost_after_s"), t.lost_after_s)?;
    non_negative(&format!("{key}.nlos.max_speed_mps"), t.nlos.max_speed_mps)?;
    positive(&format!("{key}.nlos.window_factor"), t.nlos.window_factor)?;
    if let Some(m) = t.nlos.noise_margin_m {
        non_negative(&format!("{key}.nlos.noise_margin_m"), m)?;
    }
    if !(t.nlos.replaced_variance_factor.is_finite() && t.nlos.replaced_variance_factor >= 1.0) {
        return Err(invalid(
            format!("{key}.nlos.replaced_variance_factor"),
            "must be at least 1",
        ));
    }
    positive(
        &format!("{key}.nlos.degraded_after_s"),
        t.nlos.degraded_after_s,
    )?;
    non_negative(&format!("{key}.nlos.window_sigmas"), t.nlos.window_sigmas)?;
    positive(&format!("{key}.gate.threshold"), t.gate.threshold)?;
    let e = &t.nlos.excess_m;
    for (name, [lo, hi]) in [("ultrasonic", e.ultrasonic), ("css", e.css), ("uwb", e.uwb)] {
        if !(lo.is_finite() && hi.is_finite() && lo >= 0.0 && hi > lo) {
            return Err(invalid(
                format!("{key}.nlos.excess_m.{name}"),
                "must be [lo, hi] with 0 <= lo < hi",
            ));
        }
    }
    for (name, v) in [
        ("p_stay_nlos", t.nlos.p_stay_nlos),
        ("p_become_nlos", t.nlos.p_become_nlos),
        ("map_nlos_probability", t.nlos.map_nlos_probability),
    ] {
        if !(v > 0.0 && v < 1.0) {
            return Err(invalid(
                format!("{key}.nlos.{name}"),
                "must be a probability strictly between 0 and 1",
            ));
        }
    }
    positive(&format!("{key}.nlos.relax_after_s"), t.nlos.relax_after_s)?;
    positive(
        &format!("{key}.nlos.outlier_threshold"),
        t.nlos.outlier_threshold,
    )?;
    if !(1..=crate::filter::MAX_HYPOTHESIS_LINKS).contains(&t.nlos.max_hypothesis_links) {
        return Err(invalid(
            format!("{key}.nlos.max_hypothesis_links"),
            format!("must be 1 to {}", crate::filter::MAX_HYPOTHESIS_LINKS),
        ));
    }
    positive(&format!("{key}.nlos.reacquire_nis"), t.nlos.reacquire_nis)?;
    positive(
        &format!("{key}.nlos.reacquire_after_s"),
        t.nlos.reacquire_after_s,
    )?;
    non_negative(&format!("{key}.range_bias_m"), t.range_bias_m)?;
    if let Some(b) = &t.body_shadowing {
        let [lo, hi] = b.excess_m;
        if !(lo.is_finite() && hi.is_finite() && lo >= 0.0 && hi > lo) {
            return Err(invalid(
                format!("{key}.body_shadowing.excess_m"),
                "must be [lo, hi] with 0 <= lo < hi",
            ));
        }
        if !(b.half_angle_deg > 0.0 && b.half_angle_deg <= 180.0) {
            return Err(invalid(
                format!("{key}.body_shadowing.half_angle_deg"),
                "must be more than 0 and at most 180",
            ));
        }
        non_negative(
            &format!("{key}.body_shadowing.min_speed_mps"),
            b.min_speed_mps,
        )?;
    }
    if let Some(b) = t.bounds_m {
        validate_floorplan_bounds(&format!("{key}.bounds_m"), b)?;
    }
    if !(1..=5).contains(&t.nlos.iterations) {
        return Err(invalid(format!("{key}.nlos.iterations"), "must be 1 to 5"));
    }
    let o = &t.odometry;
    non_negative(&format!("{key}.odometry.noise_m"), o.noise_m)?;
    non_negative(&format!("{key}.odometry.noise_fraction"), o.noise_fraction)?;
    non_negative(
        &format!("{key}.odometry.heading_noise_rad2_per_s"),
        o.heading_noise_rad2_per_s,
    )?;
    positive(
        &format!("{key}.odometry.initial_heading_variance_rad2"),
        o.initial_heading_variance_rad2,
    )?;
    non_negative(
        &format!("{key}.odometry.unreported_speed_mps"),
        o.unreported_speed_mps,
    )?;
    Ok(())
}
