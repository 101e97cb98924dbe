//! The extended Kalman filter of one tag: models, CSS scale correction, ETOA, gating and the
//! LOS/NLOS hypotheses.
//!
//! This module owns the arithmetic of one epoch (spec §4 and §5, `spec/nlos-tracking.md`):
//! prediction with odometry input (and the odometry-driven model with its heading-offset
//! state), the ETOA window test and replacement, CSS scale correction, the optional
//! chi-square gate, the measurement update, and ([`hypotheses`]) the joint LOS/NLOS
//! hypotheses that keep NLOS ranges as biased measurements. It knows nothing about frames, ids or time ordering; the
//! [`tracker`](crate::tracker) feeds it one epoch at a time.
//!
//! The state dimension is a const generic (`Ekf<2>`, `Ekf<3>` for the position model,
//! `Ekf<4>`, `Ekf<6>` for constant velocity, `Ekf<3>`, `Ekf<4>` for the odometry-driven model
//! in 2-D and 3-D, the [`Shape`] telling the two `Ekf<3>` apart) so every matrix is a stack-allocated nalgebra
//! static matrix and an epoch allocates nothing.
//!
//! **Update.** With a diagonal measurement covariance Q the batch update
//! `K = P H^T (H P H^T + Q)^-1` equals a sequence of scalar updates, provided each scalar
//! innovation is taken against the linearisation at the *prediction*:
//! `e_k = y_k - h_k(x_pred) - H_k (x - x_pred)`. That is what [`Ekf::epoch`] does (one
//! [`Ekf::update_scalar`] per range): it is the spec's batch EKF to rounding, needs no matrix
//! inverse, and each scalar step uses the Joseph form `P = (I - K H) P (I - K H)^T + K r K^T`,
//! then re-symmetrises, so P stays symmetric positive definite.

use nalgebra::{SMatrix, SVector};

use belfry_proto::api::Fate;

use crate::Vector3;
use crate::config::{EtoaWindow, NlosMethod, OdometryConfig, TrackingConfig};

pub mod hypotheses;

pub use hypotheses::MAX_HYPOTHESIS_LINKS;

/// Filter settings that apply to every epoch of a tag (from `[tracking]`).
#[derive(Debug, Clone, PartialEq)]
pub struct FilterParams {
    /// Process noise intensity q (position model: m^2/s; constant velocity: m^2/s^3).
    pub process_noise: f64,
    /// NLOS handling.
    pub nlos: NlosMethod,
    /// ETOA window factor k.
    pub window_factor: f64,
    /// Where the ETOA window is centred.
    pub etoa_window: EtoaWindow,
    /// Standard deviations of the predicted range added to the predicted window's half-width.
    pub window_sigmas: f64,
    /// Fastest plausible tag speed without odometry, m/s.
    pub max_speed_mps: f64,
    /// Fixed noise margin of the ETOA window, metres; `None`: `3 sigma` of the anchor.
    pub noise_margin_m: Option<f64>,
    /// Variance multiplier for replaced ranges.
    pub replaced_variance_factor: f64,
    /// Chi-square gate threshold (1 dof), if the gate is on.
    pub gate_threshold: Option<f64>,
    /// Time constant of the CSS scale factor's smoothing, s (0: per epoch, as published).
    pub scale_smoothing_s: f64,
    /// The odometry-driven model's noises.
    pub odometry: OdometryConfig,
    /// Most links enumerated jointly by the hypotheses method.
    pub max_hypothesis_links: usize,
    /// The hypotheses method's outlier threshold (normalised innovation squared).
    pub outlier_threshold: f64,
    /// Measurement updates per epoch of the hypotheses method.
    pub iterations: usize,
}

impl Default for FilterParams {
    fn default() -> Self {
        Self::from_config(&TrackingConfig::default())
    }
}

impl FilterParams {
    /// The parameters of a `[tracking]` table.
    #[must_use]
    pub fn from_config(t: &TrackingConfig) -> Self {
        Self {
            process_noise: t.process_noise,
            nlos: t.nlos.method,
            window_factor: t.nlos.window_factor,
            etoa_window: t.nlos.etoa_window,
            window_sigmas: t.nlos.window_sigmas,
            max_speed_mps: t.nlos.max_speed_mps,
            noise_margin_m: t.nlos.noise_margin_m,
            replaced_variance_factor: t.nlos.replaced_variance_factor,
            gate_threshold: t.gate.enabled.then_some(t.gate.threshold),
            scale_smoothing_s: t.scale_smoothing_s,
            odometry: t.odometry.clone(),
            max_hypothesis_links: t.nlos.max_hypothesis_links,
            outlier_threshold: t.nlos.outlier_threshold,
            iterations: t.nlos.iterations,
        }
    }
}

/// One range of an epoch, as the filter needs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpochRange {
    /// The anchor's position, metres.
    pub anchor: Vector3<f64>,
    /// The measured range, metres (after ranging, before any correction).
    pub range_m: f64,
    /// Its variance, m^2.
    pub variance_m2: f64,
    /// Whether CSS scale correction applies to it.
    pub scale_corrected: bool,
    /// The range last *used* for this anchor and its time (`(range_m, t)`), for ETOA.
    pub previous: Option<(f64, f64)>,
    /// The NLOS excess of this link when NLOS: mean and variance (m, m^2), for the
    /// hypotheses method.
    pub excess: (f64, f64),
    /// The prior probability that this link is NLOS this epoch, for the hypotheses method.
    pub prior_nlos: f64,
}

/// The outcome for one range: its fate and the value that entered the filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeOutcome {
    /// What happened to it.
    pub fate: Fate,
    /// The range that entered the filter (after scale correction or replacement), metres;
    /// for a gated range, the corrected measured value that was refused.
    pub used_m: f64,
    /// The innovation `y - h(x_pred)` it produced (0 for a replaced range), metres.
    pub innovation_m: f64,
    /// The variance it entered with, m^2 (infinite for a range replaced under the predicted
    /// ETOA window: it did not enter the update at all).
    pub variance_m2: f64,
    /// Its normalised innovation squared `e^2 / (H P H^T + r)` against the prediction (for
    /// the hypotheses method, under the label that fits it better).
    pub nis: f64,
    /// The hypotheses method's posterior probability that the link was NLOS this epoch.
    pub nlos_probability: Option<f64>,
}

impl Default for RangeOutcome {
    fn default() -> Self {
        Self {
            fate: Fate::Used,
            used_m: 0.0,
            innovation_m: 0.0,
            variance_m2: 0.0,
            nis: 0.0,
            nlos_probability: None,
        }
    }
}

/// One epoch's inputs apart from the ranges.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpochInput {
    /// The epoch's time, seconds.
    pub t: f64,
    /// Time since the previous epoch, seconds; `None`: no prediction (the first epoch of a
    /// fixed-init filter updates the initial state directly).
    pub dt_s: Option<f64>,
    /// The tag's odometry displacement since the previous epoch, metres; `None` when it
    /// reported no odometry over the interval.
    pub odometry_m: Option<Vector3<f64>>,
    /// The tag's speed from odometry over the interval, if known, m/s (ETOA's V).
    pub odometry_speed_mps: Option<f64>,
    /// The CSS scale factor applied at the previous epoch (for smoothing).
    pub scale_prior: Option<f64>,
}

/// The summary of one epoch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpochSummary {
    /// The CSS scale factor applied, if scale correction ran.
    pub scale_factor: Option<f64>,
    /// Number of measured ranges used.
    pub used: usize,
    /// Number of ranges replaced (ETOA).
    pub replaced: usize,
    /// Number of ranges refused by the gate.
    pub gated: usize,
}

/// What the state components after the position are.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Shape {
    /// Position only (`N = d`).
    Position,
    /// Position and velocity (`N = 2 d`).
    Velocity,
    /// Position and the odometry frame's heading offset alpha (`N = d + 1`).
    Odometry,
}

/// An extended Kalman filter over `N` state components: the tag's `d` position coordinates,
/// followed by its velocity (constant-velocity model, `N = 2d`) or by the odometry's heading
/// offset (odometry-driven model, `N = d + 1`).
///
/// Serialisable, so that a tracker's state survives a server restart (the checkpoint).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Ekf<const N: usize> {
    /// State estimate.
    pub x: SVector<f64, N>,
    /// State covariance.
    pub p: SMatrix<f64, N, N>,
    /// Number of position coordinates (2 or 3).
    d: usize,
    /// The tag's height when `d == 2`, metres.
    tag_height_m: f64,
    /// The state layout.
    shape: Shape,
}

impl<const N: usize> Ekf<N> {
    /// A filter at `position` with covariance `variance * I` (velocity zero, same variance).
    ///
    /// # Panics
    /// If `N` is not `d` or `2 d` with `d` 2 or 3 (a programming error, not input).
    #[must_use]
    pub fn new(d: usize, tag_height_m: f64, position: Vector3<f64>, variance: f64) -> Self {
        assert!(
            (d == 2 || d == 3) && (N == d || N == 2 * d),
            "state size {N} does not fit {d} position coordinates"
        );
        let mut x = SVector::<f64, N>::zeros();
        for i in 0..d {
            x[i] = position[i];
        }
        Self {
            x,
            p: SMatrix::<f64, N, N>::identity() * variance,
            d,
            tag_height_m,
            shape: if N == d {
                Shape::Position
            } else {
                Shape::Velocity
            },
        }
    }

    /// An odometry-driven filter at `position` (covariance `variance * I`) with heading
    /// offset 0 and variance `heading_variance_rad2`.
    ///
    /// # Panics
    /// If `N` is not `d + 1` with `d` 2 or 3 (a programming error, not input).
    #[must_use]
    pub fn odometry(
        d: usize,
        tag_height_m: f64,
        position: Vector3<f64>,
        variance: f64,
        heading_variance_rad2: f64,
    ) -> Self {
        assert!(
            (d == 2 || d == 3) && N == d + 1,
            "state size {N} does not fit {d} position coordinates and a heading offset"
        );
        let mut x = SVector::<f64, N>::zeros();
        let mut p = SMatrix::<f64, N, N>::zeros();
        for i in 0..d {
            x[i] = position[i];
            p[(i, i)] = variance;
        }
        p[(d, d)] = heading_variance_rad2;
        Self {
            x,
            p,
            d,
            tag_height_m,
            shape: Shape::Odometry,
        }
    }

    /// The state layout.
    #[must_use]
    pub fn shape(&self) -> Shape {
        self.shape
    }

    /// Whether the state carries velocity.
    #[must_use]
    pub fn has_velocity(&self) -> bool {
        self.shape == Shape::Velocity
    }

    /// The odometry frame's estimated heading offset and its variance (rad, rad^2), for the
    /// odometry-driven model.
    #[must_use]
    pub fn heading_offset(&self) -> Option<(f64, f64)> {
        (self.shape == Shape::Odometry).then(|| (self.x[self.d], self.p[(self.d, self.d)]))
    }

    /// Number of position coordinates.
    #[must_use]
    pub fn position_dims(&self) -> usize {
        self.d
    }

    /// The tag's position (z = tag height in 2-D).
    #[must_use]
    pub fn position(&self) -> Vector3<f64> {
        position_of::<N>(&self.x, self.d, self.tag_height_m)
    }

    /// The tag's velocity, for the constant-velocity model.
    #[must_use]
    pub fn velocity(&self) -> Option<Vector3<f64>> {
        self.has_velocity().then(|| {
            let mut v = Vector3::zeros();
            for i in 0..self.d {
                v[i] = self.x[self.d + i];
            }
            v
        })
    }

    /// The position block of the covariance as a 3x3 matrix (zero z row and column in 2-D).
    #[must_use]
    pub fn position_covariance(&self) -> SMatrix<f64, 3, 3> {
        let mut c = SMatrix::<f64, 3, 3>::zeros();
        for i in 0..self.d {
            for j in 0..self.d {
                c[(i, j)] = self.p[(i, j)];
            }
        }
        c
    }

    /// Resets the position (and zeroes velocity) with covariance `variance * I`; an
    /// odometry-driven filter keeps its heading offset and its variance.
    pub fn reset(&mut self, position: Vector3<f64>, variance: f64) {
        if let Some((alpha, var)) = self.heading_offset() {
            *self = Self::odometry(self.d, self.tag_height_m, position, variance, var);
            self.x[self.d] = alpha;
        } else {
            *self = Self::new(self.d, self.tag_height_m, position, variance);
        }
    }

    /// Reflects the x-y position across the line through `centre` with unit normal `normal`
    /// (the mirror image of an estimate across a row of anchors), the x-y velocity with it,
    /// and the covariance by the same map (`P = T P T^T`), so the filter's confidence moves to
    /// the mirror side unchanged. Not for the odometry-driven model, whose heading offset ties
    /// the position to the odometry's frame: returns `false` there, and for a degenerate
    /// normal, and changes nothing.
    pub fn reflect_xy(&mut self, centre: [f64; 2], normal: [f64; 2]) -> bool {
        let [nx, ny] = normal;
        let len = nx.hypot(ny);
        if self.shape == Shape::Odometry || !len.is_finite() || len <= 1e-12 {
            return false;
        }
        let (nx, ny) = (nx / len, ny / len);
        // T = I - 2 n n^T on each x-y pair (position, then velocity).
        let mut t = SMatrix::<f64, N, N>::identity();
        let pairs: &[usize] = if self.has_velocity() {
            &[0, self.d]
        } else {
            &[0]
        };
        for &k in pairs {
            t[(k, k)] = 1.0 - 2.0 * nx * nx;
            t[(k, k + 1)] = -2.0 * nx * ny;
            t[(k + 1, k)] = -2.0 * nx * ny;
            t[(k + 1, k + 1)] = 1.0 - 2.0 * ny * ny;
        }
        let off = (self.x[0] - centre[0]) * nx + (self.x[1] - centre[1]) * ny;
        let mut x = t * self.x;
        // The position reflects about the line, not the origin: x' = x - 2 ((x - c) . n) n.
        x[0] = self.x[0] - 2.0 * off * nx;
        x[1] = self.x[1] - 2.0 * off * ny;
        self.x = x;
        self.p = t * self.p * t.transpose();
        true
    }

    /// Adds `variance_m2` to the variance of each x-y position coordinate: less confidence
    /// after a jump the measurements did not make (a reflection, a re-acquisition).
    pub fn inflate_xy(&mut self, variance_m2: f64) {
        if variance_m2.is_finite() && variance_m2 > 0.0 {
            self.p[(0, 0)] += variance_m2;
            self.p[(1, 1)] += variance_m2;
        }
    }

    /// Keeps the position on the floor `b` (x and y): a coordinate outside is moved to the
    /// edge and its variance grows by the square of the move, so the covariance still covers
    /// where the unclamped estimate thought the tag was. Returns whether it moved.
    pub fn clamp_to(&mut self, b: &belfry_proto::Bounds) -> bool {
        let mut moved = false;
        for (i, (lo, hi)) in [(b.xmin, b.xmax), (b.ymin, b.ymax)].into_iter().enumerate() {
            let v = self.x[i];
            let c = v.clamp(lo, hi);
            if c != v && c.is_finite() {
                self.x[i] = c;
                self.p[(i, i)] += (v - c).powi(2);
                moved = true;
            }
        }
        moved
    }

    /// Prediction of the odometry-driven model over `dt_s` with the odometry displacement
    /// `odometry_m` in the odometry's frame (`spec/nlos-tracking.md` §1):
    /// `p += R(-alpha) u` (z unrotated), `F = I` plus the column `d(R(-alpha) u)/d alpha`,
    /// `P = F P F^T + Q` with `(a + b |u|)^2 + q dt` per position axis and
    /// `q_alpha dt` for alpha. Without odometry the tag may have moved at up to
    /// `unreported_speed_mps`: `(speed dt)^2` per axis.
    pub fn predict_odometry(
        &mut self,
        dt_s: f64,
        odometry_m: Option<&Vector3<f64>>,
        q: f64,
        noise: &OdometryConfig,
    ) {
        let d = self.d;
        let dt = dt_s.max(0.0);
        let q_pos = match odometry_m {
            Some(u) => {
                let alpha = self.x[d];
                let (s, c) = alpha.sin_cos();
                let mut f = SMatrix::<f64, N, N>::identity();
                self.x[0] += c * u.x + s * u.y;
                self.x[1] += -s * u.x + c * u.y;
                f[(0, d)] = -s * u.x + c * u.y;
                f[(1, d)] = -c * u.x - s * u.y;
                if d == 3 {
                    self.x[2] += u.z;
                }
                self.p = f * self.p * f.transpose();
                (noise.noise_m + noise.noise_fraction * u.norm()).powi(2) + q * dt
            }
            None => (noise.unreported_speed_mps * dt).powi(2) + q * dt,
        };
        for i in 0..d {
            self.p[(i, i)] += q_pos;
        }
        self.p[(d, d)] += noise.heading_noise_rad2_per_s * dt;
    }

    /// Prediction over `dt_s` with the tag's odometry displacement `odometry_m` (if it reported
    /// any) and process noise `q`: position model `x += dx`, `P += q dt I`; constant velocity
    /// without odometry `x = F x`, `P = F P F^T + Q` with the white-acceleration `Q`
    /// (`q dt^3/3`, `q dt^2/2`, `q dt`). A constant-velocity tag that does report odometry is
    /// moved by its odometry instead of its velocity (integrating both would count the motion
    /// twice), its velocity set to `dx / dt`, and its position variance grown by `q dt`.
    pub fn predict(&mut self, dt_s: f64, odometry_m: Option<&Vector3<f64>>, q: f64) {
        let d = self.d;
        let dt = dt_s.max(0.0);
        if let Some(dx) = odometry_m {
            for i in 0..d {
                self.x[i] += dx[i];
            }
        }
        match (self.has_velocity(), odometry_m) {
            (true, None) => {
                let mut f = SMatrix::<f64, N, N>::identity();
                for i in 0..d {
                    f[(i, d + i)] = dt;
                    self.x[i] += dt * self.x[d + i];
                }
                self.p = f * self.p * f.transpose();
                let (q11, q12, q22) = (q * dt.powi(3) / 3.0, q * dt * dt / 2.0, q * dt);
                for i in 0..d {
                    self.p[(i, i)] += q11;
                    self.p[(i, d + i)] += q12;
                    self.p[(d + i, i)] += q12;
                    self.p[(d + i, d + i)] += q22;
                }
            }
            (true, Some(dx)) => {
                for i in 0..d {
                    if dt > 0.0 {
                        self.x[d + i] = dx[i] / dt;
                    }
                    self.p[(i, i)] += q * dt;
                    self.p[(d + i, d + i)] += q * dt;
                }
            }
            (false, _) => {
                for i in 0..d {
                    self.p[(i, i)] += q * dt;
                }
            }
        }
    }

    /// The predicted range to `anchor` from state `x` and its Jacobian row (`H^T`).
    #[must_use]
    pub fn range_and_jacobian(
        &self,
        x: &SVector<f64, N>,
        anchor: &Vector3<f64>,
    ) -> (f64, SVector<f64, N>) {
        let diff = position_of::<N>(x, self.d, self.tag_height_m) - anchor;
        let r = diff.norm();
        let mut h = SVector::<f64, N>::zeros();
        if r > 1e-9 {
            for i in 0..self.d {
                h[i] = diff[i] / r;
            }
        }
        (r, h)
    }

    /// One scalar Joseph-form update with Jacobian row `h`, innovation `e` and variance `r`.
    pub fn update_scalar(&mut self, h: &SVector<f64, N>, e: f64, r: f64) {
        let ph = self.p * h;
        let s = h.dot(&ph) + r;
        if !(s.is_finite() && s > 0.0) {
            return;
        }
        let k = ph / s;
        self.x += k * e;
        let ikh = SMatrix::<f64, N, N>::identity() - k * h.transpose();
        self.p = ikh * self.p * ikh.transpose() + k * k.transpose() * r;
        self.p = (self.p + self.p.transpose()) * 0.5;
    }

    /// Runs one epoch: prediction, CSS scale correction, ETOA, gate and update.
    ///
    /// `out` receives one outcome per range (it must be at least as long as `ranges`).
    pub fn epoch(
        &mut self,
        params: &FilterParams,
        input: &EpochInput,
        ranges: &[EpochRange],
        out: &mut [RangeOutcome],
    ) -> EpochSummary {
        if let Some(dt) = input.dt_s {
            if self.shape == Shape::Odometry {
                self.predict_odometry(
                    dt,
                    input.odometry_m.as_ref(),
                    params.process_noise,
                    &params.odometry,
                );
            } else {
                self.predict(dt, input.odometry_m.as_ref(), params.process_noise);
            }
        }
        let x_pred = self.x;
        let p_pred = self.p;
        let pos_pred = self.position();

        // CSS scale correction: rescale the corrected ranges to the length the prediction
        // expects, y' = (|h(x_pred)| / |y|) y, over those ranges only.
        let mut scale_factor = None;
        let (mut ny2, mut nh2, mut count) = (0.0, 0.0, 0);
        let hypotheses = params.nlos == NlosMethod::Hypotheses;
        for r in ranges.iter().filter(|r| r.scale_corrected) {
            // With the hypotheses method a link believed NLOS counts for its LOS probability
            // only: its excess is no scale error.
            let w = if hypotheses { 1.0 - r.prior_nlos } else { 1.0 };
            ny2 += w * r.range_m * r.range_m;
            let h = (pos_pred - r.anchor).norm();
            nh2 += w * h * h;
            count += 1;
        }
        if count >= 2 && ny2 > 0.0 {
            let raw = (nh2 / ny2).sqrt();
            // Belfry's refinement: the per-epoch factor of the published method forces |y'| to
            // the predicted length and so discards the length information of every epoch. A
            // proportional bias changes slowly, so with `scale_smoothing_s` the factor is
            // averaged over that time constant instead, and each epoch's ranges keep their
            // own length.
            let applied = match (input.scale_prior, input.dt_s) {
                (Some(prior), Some(dt)) if params.scale_smoothing_s > 0.0 => {
                    prior + (dt / params.scale_smoothing_s).min(1.0) * (raw - prior)
                }
                _ => raw,
            };
            scale_factor = Some(applied);
        }

        let mut summary = EpochSummary {
            scale_factor,
            used: 0,
            replaced: 0,
            gated: 0,
        };
        if hypotheses {
            self.update_hypotheses(params, &x_pred, ranges, scale_factor, out, &mut summary);
            return summary;
        }
        // Pass 1: correct, test the ETOA window, and compute each range's normalised
        // innovation squared against the prediction.
        let mut gate_candidates = 0;
        let mut measured = 0;
        for (i, r) in ranges.iter().enumerate() {
            let (h_pred, hrow) = self.range_and_jacobian(&x_pred, &r.anchor);
            let mut y = r.range_m;
            if r.scale_corrected
                && let Some(s) = scale_factor
            {
                y *= s;
            }
            let mut variance = r.variance_m2;
            let mut fate = Fate::Used;
            if params.nlos == NlosMethod::Etoa
                && let Some((prev_m, prev_t)) = r.previous
            {
                let speed = input.odometry_speed_mps.unwrap_or(params.max_speed_mps);
                let margin = params
                    .noise_margin_m
                    .unwrap_or_else(|| 3.0 * r.variance_m2.sqrt());
                let (lo, hi) = match params.etoa_window {
                    EtoaWindow::Published => {
                        let dz = r.anchor.z - pos_pred.z;
                        let reach = params.window_factor * speed * (input.t - prev_t).max(0.0);
                        etoa_window(prev_m, dz, reach)
                    }
                    EtoaWindow::Predicted => {
                        // Belfry's form: the tag can have moved `k V dt` since the prediction's
                        // epoch, and the prediction itself is uncertain by sqrt(H P- H^T).
                        let reach = params.window_factor * speed * input.dt_s.unwrap_or(0.0);
                        let sigma_pred = hrow.dot(&(p_pred * hrow)).max(0.0).sqrt();
                        etoa_predicted_window(h_pred, reach, params.window_sigmas * sigma_pred)
                    }
                };
                if y < lo - margin || y > hi + margin {
                    // ETOA: the range to the dead-reckoned position (the prediction, which
                    // already includes the odometry).
                    y = h_pred;
                    variance = match params.etoa_window {
                        EtoaWindow::Published => variance * params.replaced_variance_factor,
                        // The prediction restated is no measurement: infinite variance, i.e.
                        // no update, so it cannot shrink P.
                        EtoaWindow::Predicted => f64::INFINITY,
                    };
                    fate = Fate::ReplacedNlos;
                }
            }
            let e_pred = y - h_pred;
            let nis = if variance.is_finite() {
                e_pred * e_pred / (hrow.dot(&(p_pred * hrow)) + variance)
            } else {
                0.0
            };
            if fate == Fate::Used {
                measured += 1;
                if params.gate_threshold.is_some_and(|g| nis > g) {
                    gate_candidates += 1;
                }
            }
            out[i] = RangeOutcome {
                fate,
                used_m: y,
                innovation_m: e_pred,
                variance_m2: variance,
                nis,
                nlos_probability: None,
            };
        }
        // Pass 2: when the ranges over-determine the position (more than d + 1 of them) and
        // most of them disagree with the prediction, the prediction is the likely culprit (a
        // tag that moved faster than the model allows): refusing them would lock the filter
        // out of the very ranges that could pull it back, so the gate stands aside. With no
        // such redundancy (three beacons in 2-D, two of them blocked) the ranges cannot
        // outvote the prediction and the gate refuses every outlier.
        let outvoted = measured > self.d + 1 && gate_candidates * 2 > measured;
        if let Some(threshold) = params.gate_threshold
            && !outvoted
        {
            for o in out[..ranges.len()].iter_mut() {
                if o.fate == Fate::Used && o.nis > threshold {
                    o.fate = Fate::Gated;
                }
            }
        }
        // Pass 3: sequential scalar updates, linearised at the prediction:
        // e = y - h(x_pred) - H (x - x_pred).
        for (r, o) in ranges.iter().zip(out.iter()) {
            match o.fate {
                Fate::Used => summary.used += 1,
                Fate::ReplacedNlos => summary.replaced += 1,
                Fate::Gated => {
                    summary.gated += 1;
                    continue;
                }
            }
            if !o.variance_m2.is_finite() {
                // A replaced range under the predicted window: no information, no update.
                continue;
            }
            let (_, hrow) = self.range_and_jacobian(&x_pred, &r.anchor);
            let e = o.innovation_m - hrow.dot(&(self.x - x_pred));
            self.update_scalar(&hrow, e, o.variance_m2);
        }
        summary
    }
}

/// The ETOA window `[r_low, r_high]` around the previously used range `prev_m` for a tag that
/// may have moved `reach_m` (= k V T) horizontally, with height difference `dz_m`.
#[must_use]
pub fn etoa_window(prev_m: f64, dz_m: f64, reach_m: f64) -> (f64, f64) {
    let horizontal = (prev_m * prev_m - dz_m * dz_m).max(0.0).sqrt();
    let lo = (horizontal - reach_m).max(0.0);
    let hi = horizontal + reach_m;
    (
        (lo * lo + dz_m * dz_m).sqrt(),
        (hi * hi + dz_m * dz_m).sqrt(),
    )
}

/// Belfry's ETOA window `[h - w, h + w]` (clamped at 0) around the range `predicted_m`
/// predicted from the prior state, with half-width `w = reach_m + spread_m`: `reach_m` the
/// published `k V dt`, `spread_m` a multiple of the predicted range's standard deviation.
#[must_use]
pub fn etoa_predicted_window(predicted_m: f64, reach_m: f64, spread_m: f64) -> (f64, f64) {
    let w = reach_m + spread_m;
    ((predicted_m - w).max(0.0), predicted_m + w)
}

fn position_of<const N: usize>(x: &SVector<f64, N>, d: usize, tag_height_m: f64) -> Vector3<f64> {
    if d == 2 {
        Vector3::new(x[0], x[1], tag_height_m)
    } else {
        Vector3::new(x[0], x[1], x[2])
    }
}

#[cfg(test)]
mod hypotheses_tests;
#[cfg(test)]
mod tests;
