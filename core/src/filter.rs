//! The extended Kalman filter of one tag: models, CSS scale correction, ETOA and gating.
//!
//! This module owns the arithmetic of one epoch (spec §4 and §5): prediction with odometry
//! input, the ETOA window test and replacement, CSS scale correction, the optional chi-square
//! gate and the measurement update. It knows nothing about frames, ids or time ordering; the
//! [`tracker`](crate::tracker) feeds it one epoch at a time.
//!
//! The state dimension is a const generic (`Ekf<2>`, `Ekf<3>` for the position model,
//! `Ekf<4>`, `Ekf<6>` for constant velocity) so every matrix is a stack-allocated nalgebra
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
use crate::config::{EtoaWindow, NlosMethod, TrackingConfig};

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
    /// Its normalised innovation squared `e^2 / (H P H^T + r)` against the prediction.
    pub nis: f64,
}

impl Default for RangeOutcome {
    fn default() -> Self {
        Self {
            fate: Fate::Used,
            used_m: 0.0,
            innovation_m: 0.0,
            variance_m2: 0.0,
            nis: 0.0,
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

/// An extended Kalman filter over `N` state components: the tag's `d` position coordinates,
/// followed (constant-velocity model, `N = 2d`) by its velocity.
#[derive(Debug, Clone, PartialEq)]
pub struct Ekf<const N: usize> {
    /// State estimate.
    pub x: SVector<f64, N>,
    /// State covariance.
    pub p: SMatrix<f64, N, N>,
    /// Number of position coordinates (2 or 3).
    d: usize,
    /// The tag's height when `d == 2`, metres.
    tag_height_m: f64,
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
        }
    }

    /// Whether the state carries velocity.
    #[must_use]
    pub fn has_velocity(&self) -> bool {
        N == 2 * self.d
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

    /// Resets the position (and zeroes velocity) with covariance `variance * I`.
    pub fn reset(&mut self, position: Vector3<f64>, variance: f64) {
        *self = Self::new(self.d, self.tag_height_m, position, variance);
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
            self.predict(dt, input.odometry_m.as_ref(), params.process_noise);
        }
        let x_pred = self.x;
        let p_pred = self.p;
        let pos_pred = self.position();

        // CSS scale correction: rescale the corrected ranges to the length the prediction
        // expects, y' = (|h(x_pred)| / |y|) y, over those ranges only.
        let mut scale_factor = None;
        let (mut ny2, mut nh2, mut count) = (0.0, 0.0, 0);
        for r in ranges.iter().filter(|r| r.scale_corrected) {
            ny2 += r.range_m * r.range_m;
            let h = (pos_pred - r.anchor).norm();
            nh2 += h * h;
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
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use nalgebra::{DMatrix, DVector};

    fn params() -> FilterParams {
        FilterParams {
            process_noise: 0.01,
            nlos: NlosMethod::None,
            window_factor: 4.0,
            etoa_window: EtoaWindow::Published,
            window_sigmas: 3.0,
            max_speed_mps: 0.5,
            noise_margin_m: None,
            replaced_variance_factor: 4.0,
            gate_threshold: None,
            scale_smoothing_s: 0.0,
        }
    }

    fn square() -> [Vector3<f64>; 4] {
        [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(9.0, 0.0, 0.0),
            Vector3::new(9.0, 9.0, 0.0),
            Vector3::new(0.0, 9.0, 0.0),
        ]
    }

    fn ranges_of(anchors: &[Vector3<f64>], ys: &[f64], var: f64, scale: bool) -> Vec<EpochRange> {
        anchors
            .iter()
            .zip(ys)
            .map(|(a, &y)| EpochRange {
                anchor: *a,
                range_m: y,
                variance_m2: var,
                scale_corrected: scale,
                previous: None,
            })
            .collect()
    }

    /// The spec's batch EKF update, written with dynamic matrices and an explicit inverse:
    /// an independent computation to compare the sequential Joseph updates against.
    fn batch_update(
        x: &[f64],
        p: &DMatrix<f64>,
        anchors: &[Vector3<f64>],
        y: &[f64],
        r: f64,
    ) -> (DVector<f64>, DMatrix<f64>) {
        let n = x.len();
        let m = anchors.len();
        let xv = DVector::from_column_slice(x);
        let mut h = DMatrix::zeros(m, n);
        let mut e = DVector::zeros(m);
        for (k, a) in anchors.iter().enumerate() {
            let pos = Vector3::new(x[0], x[1], if n == 3 { x[2] } else { 0.0 });
            let diff = pos - a;
            let d = diff.norm();
            for i in 0..n {
                h[(k, i)] = diff[i] / d;
            }
            e[k] = y[k] - d;
        }
        let q = DMatrix::identity(m, m) * r;
        let s = &h * p * h.transpose() + q;
        let k = p * h.transpose() * s.try_inverse().unwrap();
        let x_new = &xv + &k * e;
        let p_new = (DMatrix::identity(n, n) - &k * &h) * p;
        (x_new, p_new)
    }

    #[test]
    fn sequential_update_equals_the_batch_formula() {
        let anchors = square();
        let ys = [5.1, 6.3, 7.2, 5.9];
        let mut ekf = Ekf::<2>::new(2, 0.0, Vector3::new(4.0, 3.5, 0.0), 1.0);
        ekf.p[(0, 1)] = 0.3;
        ekf.p[(1, 0)] = 0.3;
        let p0 = DMatrix::from_fn(2, 2, |i, j| ekf.p[(i, j)]);
        let (xb, pb) = batch_update(&[4.0, 3.5], &p0, &anchors, &ys, 0.8547);
        let mut out = [RangeOutcome::default(); 4];
        let input = EpochInput {
            t: 0.0,
            dt_s: None,
            odometry_m: None,
            odometry_speed_mps: None,
            scale_prior: None,
        };
        ekf.epoch(
            &params(),
            &input,
            &ranges_of(&anchors, &ys, 0.8547, false),
            &mut out,
        );
        assert_relative_eq!(ekf.x[0], xb[0], epsilon = 1e-12);
        assert_relative_eq!(ekf.x[1], xb[1], epsilon = 1e-12);
        for i in 0..2 {
            for j in 0..2 {
                assert_relative_eq!(ekf.p[(i, j)], pb[(i, j)], epsilon = 1e-12);
            }
        }
    }

    #[test]
    fn prediction_by_hand() {
        let mut ekf = Ekf::<2>::new(2, 0.0, Vector3::new(1.0, 2.0, 0.0), 1.0);
        ekf.predict(0.5, Some(&Vector3::new(0.2, -0.1, 0.0)), 0.01);
        assert_relative_eq!(ekf.x[0], 1.2);
        assert_relative_eq!(ekf.x[1], 1.9);
        assert_relative_eq!(ekf.p[(0, 0)], 1.005);
        assert_relative_eq!(ekf.p[(0, 1)], 0.0);
        // Constant velocity, 1-D view of x: F = [[1, dt], [0, 1]], P0 = I, dt = 2, q = 0.5:
        // F P F^T = [[1 + 4, 2], [2, 1]]; Q = [[0.5*8/3, 0.5*4/2], [1, 0.5*2]].
        let mut cv = Ekf::<4>::new(2, 0.0, Vector3::new(0.0, 0.0, 0.0), 1.0);
        cv.x[2] = 0.3; // vx
        cv.predict(2.0, None, 0.5);
        assert_relative_eq!(cv.x[0], 0.6);
        assert_relative_eq!(cv.p[(0, 0)], 5.0 + 4.0 / 3.0);
        assert_relative_eq!(cv.p[(0, 2)], 2.0 + 1.0);
        assert_relative_eq!(cv.p[(2, 2)], 1.0 + 1.0);
        assert_relative_eq!(cv.p[(0, 1)], 0.0);
    }

    #[test]
    fn scale_correction_by_hand() {
        // Prediction at the centre of the 9 m square: every predicted range is
        // sqrt(2) * 4.5 = 6.3640 m. Measured ranges 18 % long: the factor must be 1/1.18 and
        // the corrected ranges equal the predicted ones, so the innovation vanishes.
        let anchors = square();
        let h = (2.0f64).sqrt() * 4.5;
        let ys = [h * 1.18; 4];
        let mut ekf = Ekf::<2>::new(2, 0.0, Vector3::new(4.5, 4.5, 0.0), 1.0);
        let mut out = [RangeOutcome::default(); 4];
        let input = EpochInput {
            t: 0.0,
            dt_s: None,
            odometry_m: None,
            odometry_speed_mps: None,
            scale_prior: None,
        };
        let s = ekf.epoch(
            &params(),
            &input,
            &ranges_of(&anchors, &ys, 0.85, true),
            &mut out,
        );
        assert_relative_eq!(s.scale_factor.unwrap(), 1.0 / 1.18, epsilon = 1e-12);
        for o in out {
            assert_relative_eq!(o.used_m, h, epsilon = 1e-12);
            assert_relative_eq!(o.innovation_m, 0.0, epsilon = 1e-12);
        }
        assert_relative_eq!(ekf.x[0], 4.5, epsilon = 1e-12);
        // Without the correction the same ranges pull the estimate nowhere (symmetry) but the
        // innovation is the full 18 %.
        let mut plain = Ekf::<2>::new(2, 0.0, Vector3::new(4.5, 4.5, 0.0), 1.0);
        plain.epoch(
            &params(),
            &input,
            &ranges_of(&anchors, &ys, 0.85, false),
            &mut out,
        );
        assert_relative_eq!(out[0].innovation_m, h * 0.18, epsilon = 1e-12);
    }

    #[test]
    fn smoothed_scale_factor_moves_by_dt_over_tau() {
        // Raw factor 1/1.18 (as in `scale_correction_by_hand`); prior 1.0, dt 0.5 s, tau 5 s:
        // applied = 1 + (0.5 / 5) (1/1.18 - 1) = 0.98474...
        let anchors = square();
        let h = (2.0f64).sqrt() * 4.5;
        let ys = [h * 1.18; 4];
        let mut p = params();
        p.scale_smoothing_s = 5.0;
        p.process_noise = 0.0;
        let mut ekf = Ekf::<2>::new(2, 0.0, Vector3::new(4.5, 4.5, 0.0), 1.0);
        let mut out = [RangeOutcome::default(); 4];
        let input = EpochInput {
            t: 0.0,
            dt_s: Some(0.5),
            odometry_m: None,
            odometry_speed_mps: None,
            scale_prior: Some(1.0),
        };
        let s = ekf.epoch(&p, &input, &ranges_of(&anchors, &ys, 0.85, true), &mut out);
        assert_relative_eq!(
            s.scale_factor.unwrap(),
            1.0 + 0.1 * (1.0 / 1.18 - 1.0),
            epsilon = 1e-12
        );
        assert_relative_eq!(
            out[0].used_m,
            h * 1.18 * s.scale_factor.unwrap(),
            epsilon = 1e-12
        );
    }

    #[test]
    fn etoa_window_by_hand() {
        // prev 2.5 m, dz 1.5 m -> horizontal 2.0 m; reach 0.4 m -> [1.6, 2.4] horizontally:
        // r_low = sqrt(1.6^2 + 1.5^2) = 2.19317, r_high = sqrt(2.4^2 + 1.5^2) = 2.83019.
        let (lo, hi) = etoa_window(2.5, 1.5, 0.4);
        assert_relative_eq!(lo, (1.6f64 * 1.6 + 2.25).sqrt(), epsilon = 1e-12);
        assert_relative_eq!(hi, (2.4f64 * 2.4 + 2.25).sqrt(), epsilon = 1e-12);
        // A reach beyond the horizontal distance clamps r_low at dz.
        assert_relative_eq!(etoa_window(2.5, 1.5, 3.0).0, 1.5, epsilon = 1e-12);
    }

    #[test]
    fn predicted_etoa_window_by_hand() {
        // Predicted range 5.0 m, reach 4 * 0.5 m/s * 0.1 s = 0.2 m, spread 3 * 0.1 m = 0.3 m:
        // [4.5, 5.5]; clamped at zero close to the anchor.
        let (lo, hi) = etoa_predicted_window(5.0, 0.2, 0.3);
        assert_relative_eq!(lo, 4.5, epsilon = 1e-12);
        assert_relative_eq!(hi, 5.5, epsilon = 1e-12);
        assert_relative_eq!(etoa_predicted_window(0.3, 0.2, 0.3).0, 0.0);
        // In an epoch: prediction at (3, 4) with P = 0.01 I, so sqrt(H P H^T) = 0.1 m for every
        // anchor; dt 0.1 s, V 0.5 m/s, k 4: reach 0.2 m; 3 sigma = 0.3 m; noise margin
        // 3 * 0.01 m. Half-width 0.53 m: an excess of 0.52 m is used, 0.54 m replaced.
        let anchors = square();
        let truth = Vector3::new(3.0, 4.0, 0.0);
        let mut p = params();
        p.nlos = NlosMethod::Etoa;
        p.etoa_window = EtoaWindow::Predicted;
        p.process_noise = 0.0;
        let input = EpochInput {
            t: 0.0,
            dt_s: Some(0.1),
            odometry_m: None,
            odometry_speed_mps: None,
            scale_prior: None,
        };
        for (excess, fate) in [
            (0.52, Fate::Used),
            (0.54, Fate::ReplacedNlos),
            (-0.52, Fate::Used),
            (-0.54, Fate::ReplacedNlos),
        ] {
            let mut ys: Vec<f64> = anchors.iter().map(|a| (truth - a).norm()).collect();
            ys[1] += excess;
            let mut ranges = ranges_of(&anchors, &ys, 0.0001, false);
            for r in &mut ranges {
                // Far in the past: the published window would accept anything.
                r.previous = Some((0.0, -100.0));
            }
            let mut ekf = Ekf::<2>::new(2, 0.0, truth, 0.01);
            let mut out = [RangeOutcome::default(); 4];
            ekf.epoch(&p, &input, &ranges, &mut out);
            assert_eq!(out[1].fate, fate, "excess {excess}");
        }
    }

    #[test]
    fn a_replaced_range_leaves_the_covariance_at_the_prediction() {
        // One range, replaced: with the predicted window P after the epoch equals the predicted
        // P (no update); with the published window the replaced range shrinks it.
        let anchor = [Vector3::new(0.0, 0.0, 0.0)];
        let truth = Vector3::new(3.0, 4.0, 0.0);
        let mut ranges = ranges_of(&anchor, &[5.0 + 1.5], 0.0001, false);
        ranges[0].previous = Some((5.0, -0.1));
        let input = EpochInput {
            t: 0.0,
            dt_s: Some(0.1),
            odometry_m: None,
            odometry_speed_mps: None,
            scale_prior: None,
        };
        let mut p = params();
        p.nlos = NlosMethod::Etoa;
        let mut predicted_p = Ekf::<2>::new(2, 0.0, truth, 0.01);
        predicted_p.predict(0.1, None, p.process_noise);
        let mut out = [RangeOutcome::default(); 1];

        p.etoa_window = EtoaWindow::Predicted;
        let mut ekf = Ekf::<2>::new(2, 0.0, truth, 0.01);
        let s = ekf.epoch(&p, &input, &ranges, &mut out);
        assert_eq!((s.used, s.replaced), (0, 1));
        assert_eq!(out[0].fate, Fate::ReplacedNlos);
        assert_relative_eq!(out[0].used_m, 5.0, epsilon = 1e-12);
        assert_eq!(ekf.p, predicted_p.p);
        assert_eq!(ekf.x, predicted_p.x);

        p.etoa_window = EtoaWindow::Published;
        let mut ekf = Ekf::<2>::new(2, 0.0, truth, 0.01);
        ekf.epoch(&p, &input, &ranges, &mut out);
        assert_eq!(out[0].fate, Fate::ReplacedNlos);
        assert!(ekf.p.trace() < predicted_p.p.trace() - 1e-3);
    }

    #[test]
    fn etoa_replaces_an_outlier_with_the_predicted_range() {
        let anchors = square();
        let truth = Vector3::new(3.0, 4.0, 0.0);
        let mut ys: Vec<f64> = anchors.iter().map(|a| (truth - a).norm()).collect();
        ys[1] += 1.2; // NLOS excess on anchor 1
        let mut ranges = ranges_of(&anchors, &ys, 0.0001, false);
        for (r, a) in ranges.iter_mut().zip(&anchors) {
            r.previous = Some(((truth - a).norm(), -0.1));
        }
        let mut p = params();
        p.nlos = NlosMethod::Etoa;
        let mut ekf = Ekf::<2>::new(2, 0.0, truth, 0.01);
        let mut out = [RangeOutcome::default(); 4];
        let input = EpochInput {
            t: 0.0,
            dt_s: Some(0.1),
            odometry_m: None,
            odometry_speed_mps: None,
            scale_prior: None,
        };
        let s = ekf.epoch(&p, &input, &ranges, &mut out);
        assert_eq!((s.used, s.replaced), (3, 1));
        assert_eq!(out[1].fate, Fate::ReplacedNlos);
        assert_relative_eq!(out[1].used_m, (truth - anchors[1]).norm(), epsilon = 1e-9);
        assert!((ekf.position() - truth).norm() < 1e-3);
        // The same epoch without ETOA is pulled off by the excess.
        let mut plain = Ekf::<2>::new(2, 0.0, truth, 0.01);
        plain.epoch(&params(), &input, &ranges, &mut out);
        assert!((plain.position() - truth).norm() > 0.05);
    }

    #[test]
    fn gate_refuses_a_wild_range() {
        let anchors = square();
        let truth = Vector3::new(3.0, 4.0, 0.0);
        let mut ys: Vec<f64> = anchors.iter().map(|a| (truth - a).norm()).collect();
        ys[2] += 5.0;
        let mut p = params();
        p.gate_threshold = Some(9.0);
        let mut ekf = Ekf::<2>::new(2, 0.0, truth, 0.01);
        let mut out = [RangeOutcome::default(); 4];
        let input = EpochInput {
            t: 0.0,
            dt_s: Some(0.1),
            odometry_m: None,
            odometry_speed_mps: None,
            scale_prior: None,
        };
        let s = ekf.epoch(&p, &input, &ranges_of(&anchors, &ys, 0.01, false), &mut out);
        assert_eq!(s.gated, 1);
        assert_eq!(out[2].fate, Fate::Gated);
        assert!((ekf.position() - truth).norm() < 1e-6);
    }

    #[test]
    fn gate_stands_aside_when_redundant_ranges_outvote_the_prediction() {
        // Six anchors, the prediction 2 m off the truth: most ranges disagree with it, so the
        // gate must not lock the filter out; the update pulls the estimate towards the truth.
        let anchors = [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(9.0, 0.0, 0.0),
            Vector3::new(9.0, 9.0, 0.0),
            Vector3::new(0.0, 9.0, 0.0),
            Vector3::new(4.5, 0.0, 0.0),
            Vector3::new(4.5, 9.0, 0.0),
        ];
        let truth = Vector3::new(3.0, 4.0, 0.0);
        let ys: Vec<f64> = anchors.iter().map(|a| (truth - a).norm()).collect();
        let mut p = params();
        p.gate_threshold = Some(9.0);
        let mut ekf = Ekf::<2>::new(2, 0.0, Vector3::new(5.0, 4.0, 0.0), 0.01);
        let mut out = [RangeOutcome::default(); 6];
        let input = EpochInput {
            t: 0.0,
            dt_s: None,
            odometry_m: None,
            odometry_speed_mps: None,
            scale_prior: None,
        };
        let s = ekf.epoch(&p, &input, &ranges_of(&anchors, &ys, 0.01, false), &mut out);
        assert!(out.iter().filter(|o| o.nis > 9.0).count() > 3);
        assert_eq!(s.gated, 0);
        assert!((ekf.position() - truth).norm() < 1.0);
        // Three anchors, two outliers: no redundancy, both are refused.
        let mut ys3: Vec<f64> = anchors[..3].iter().map(|a| (truth - a).norm()).collect();
        ys3[0] += 1.0;
        ys3[1] += 1.5;
        let mut ekf = Ekf::<2>::new(2, 0.0, truth, 0.01);
        let mut out = [RangeOutcome::default(); 3];
        let s = ekf.epoch(
            &p,
            &input,
            &ranges_of(&anchors[..3], &ys3, 0.01, false),
            &mut out,
        );
        assert_eq!(s.gated, 2);
        assert_eq!(out[2].fate, Fate::Used);
    }

    /// The filter against `core/tests/fixtures/ekf_steps.json`, written by an independent
    /// pure-Python implementation of the spec's batch EKF (see the script beside it).
    #[test]
    fn matches_the_independent_python_reference() {
        let fx: serde_json::Value =
            serde_json::from_str(include_str!("../tests/fixtures/ekf_steps.json")).unwrap();
        let num = |v: &serde_json::Value| v.as_f64().unwrap();
        let anchors: Vec<Vector3<f64>> = fx["anchors"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| Vector3::new(num(&a[0]), num(&a[1]), num(&a[2])))
            .collect();
        let mut p = params();
        p.process_noise = num(&fx["q"]);
        let r = num(&fx["r"]);
        let mut ekf = Ekf::<2>::new(
            2,
            0.0,
            Vector3::new(num(&fx["x0"][0]), num(&fx["x0"][1]), 0.0),
            1.0,
        );
        let mut out = [RangeOutcome::default(); 4];
        for step in fx["steps"].as_array().unwrap() {
            let ys: Vec<f64> = step["ranges"].as_array().unwrap().iter().map(num).collect();
            let input = EpochInput {
                t: 0.0,
                dt_s: step["dt"].as_f64(),
                odometry_m: Some(Vector3::new(
                    num(&step["odometry"][0]),
                    num(&step["odometry"][1]),
                    0.0,
                )),
                odometry_speed_mps: None,
                scale_prior: None,
            };
            let scale = step["scale"].as_bool().unwrap();
            ekf.epoch(&p, &input, &ranges_of(&anchors, &ys, r, scale), &mut out);
            for i in 0..2 {
                assert_relative_eq!(ekf.x[i], num(&step["x"][i]), epsilon = 1e-10);
                for j in 0..2 {
                    assert_relative_eq!(ekf.p[(i, j)], num(&step["p"][i][j]), epsilon = 1e-10);
                }
            }
        }
    }

    mod prop {
        use super::*;
        use proptest::prelude::*;

        proptest! {
            #[test]
            fn covariance_stays_symmetric_positive_definite(
                steps in proptest::collection::vec(
                    (0.0..2.0f64, -0.5..0.5f64, -0.5..0.5f64, proptest::collection::vec(-2.0..2.0f64, 4)),
                    1..40),
                var in 1e-6..2.0f64,
            ) {
                let anchors = square();
                let mut ekf = Ekf::<4>::new(2, 0.0, Vector3::new(4.0, 4.0, 0.0), 1.0);
                let mut out = [RangeOutcome::default(); 4];
                for (dt, dx, dy, noise) in steps {
                    let truth = ekf.position();
                    let ys: Vec<f64> = anchors.iter().zip(&noise).map(|(a, n)| ((truth - a).norm() + n).max(0.0)).collect();
                    let input = EpochInput { t: 0.0, dt_s: Some(dt), odometry_m: Some(Vector3::new(dx, dy, 0.0)), odometry_speed_mps: None, scale_prior: None };
                    ekf.epoch(&params(), &input, &ranges_of(&anchors, &ys, var, true), &mut out);
                    prop_assert!(ekf.x.iter().all(|v| v.is_finite()));
                    let asym = (ekf.p - ekf.p.transpose()).abs().max();
                    prop_assert!(asym < 1e-12);
                    let eig = ekf.p.symmetric_eigen().eigenvalues;
                    prop_assert!(eig.iter().all(|&l| l > 0.0), "eigenvalues {:?}", eig);
                }
            }
        }
    }
}
