//! NLOS as a positive excess: the joint LOS/NLOS hypotheses of one epoch
//! (`spec/nlos-tracking.md` §2-3).
//!
//! Each link `j` of the epoch is LOS (`b_j = 0`: `y_j = h_j(x) + v_j`) or NLOS (`b_j = 1`:
//! `y_j = h_j(x) + e_j + v_j`, the excess `e_j` entered by its mean `mu_j` and variance
//! `sigma_ej^2`). For every label vector `b` of the enumerated links the update from the
//! prediction gives `(x_b, P_b)` and the weight `w_b ~ N(y - b mu; h, H P H^T + R_b)
//! prod_j pi_j^b_j (1 - pi_j)^(1 - b_j)`; the hypotheses collapse by moment matching and
//! `gamma_j = sum_b w_b b_j` is the link's posterior NLOS probability.
//!
//! **Cost.** With the measurement noise diagonal, the update of a hypothesis is a sequence of
//! scalar updates, and so is its likelihood (the prediction-error decomposition: the product
//! of the scalar innovations' densities). Hypotheses that share their first `k` labels share
//! the first `k` updates, so the enumeration is a depth-first walk of the binary tree:
//! `2^(m+1) - 2` scalar updates for `m` links instead of `m 2^m`, and the leaves are folded
//! into the moment-matched sums as they are reached (nothing is stored per hypothesis).
//! Links beyond `max_hypothesis_links` are not enumerated: each gets its own posterior at
//! the prediction (one EM step) and enters every hypothesis as `y - gamma mu` with variance
//! `sigma^2 + gamma sigma_e^2 + gamma (1 - gamma) mu^2` (the moments of the two-label
//! mixture). **Outliers.** A range whose normalised innovation exceeds
//! `outlier_threshold` under both labels (a wild ultrasonic echo, a range to the wrong tag)
//! is refused, unless that would refuse most of an over-determined epoch: then the
//! prediction is the suspect, and re-acquisition the cure.

use nalgebra::{SMatrix, SVector};

use belfry_proto::api::Fate;

use super::{Ekf, EpochRange, EpochSummary, FilterParams, RangeOutcome};
use crate::tracker::MAX_EPOCH_RANGES;

/// Most links a profile may enumerate jointly (`2^8 = 256` hypotheses).
pub const MAX_HYPOTHESIS_LINKS: usize = 8;

/// The density of a scalar innovation `e` with variance `s`, as `-2 ln` (without `ln 2 pi`).
fn neg2_log_density(e: f64, s: f64) -> f64 {
    e * e / s + s.ln()
}

/// Posterior NLOS probability of one link alone at the prediction: innovation `e`, its
/// LOS variance `s`, excess mean `mu` and variance `var_e`, prior `pi`.
#[must_use]
pub fn single_link_posterior(e: f64, s: f64, mu: f64, var_e: f64, pi: f64) -> f64 {
    let l_los = -0.5 * neg2_log_density(e, s) + (1.0 - pi).ln();
    let l_nlos = -0.5 * neg2_log_density(e - mu, s + var_e) + pi.ln();
    // gamma = 1 / (1 + exp(l_los - l_nlos)), overflow-safe.
    let d = l_los - l_nlos;
    if d > 0.0 {
        let z = (-d).exp();
        z / (1.0 + z)
    } else {
        1.0 / (1.0 + d.exp())
    }
}

/// One link of the epoch as the enumeration needs it.
#[derive(Debug, Clone, Copy, Default)]
struct Link {
    /// Index into the epoch's ranges.
    index: usize,
    /// Jacobian row at the linearisation point.
    h: [f64; 8],
    /// Innovation against the linearisation at the prediction: `y - h(x_lin) - H (x- - x_lin)`.
    e0: f64,
    /// Measurement variance (LOS).
    r: f64,
    /// Excess mean and variance.
    mu: f64,
    var_e: f64,
    /// Prior NLOS probability.
    pi: f64,
}

/// The moment-matched sums over the leaves, with log-sum-exp scaling.
struct Collapse<const N: usize> {
    /// The largest `ln w` so far; the sums are scaled by `exp(-max)`.
    max: f64,
    w: f64,
    /// `sum w (x_b - x-)`.
    dx: SVector<f64, N>,
    /// `sum w (P_b + (x_b - x-)(x_b - x-)^T)`.
    second: SMatrix<f64, N, N>,
    /// `sum w b_j` per enumerated link.
    gamma: [f64; MAX_HYPOTHESIS_LINKS],
}

/// What a path from the root of the label tree has accumulated.
#[derive(Debug, Clone, Copy)]
struct Path {
    /// `-1/2 sum e^2 / s` over the updates so far.
    quad: f64,
    /// The product of their innovation variances `s`.
    prod_s: f64,
    /// The product of the labels' prior probabilities.
    prior: f64,
    /// The NLOS labels so far (bit per depth).
    labels: u32,
}

impl<const N: usize> Collapse<N> {
    fn new() -> Self {
        Self {
            max: f64::NEG_INFINITY,
            w: 0.0,
            dx: SVector::zeros(),
            second: SMatrix::zeros(),
            gamma: [0.0; MAX_HYPOTHESIS_LINKS],
        }
    }

    /// Folds in a leaf of weight `exp(quad) * factor` (`quad` the exponent of its Gaussian
    /// density, `factor` its prior over the square root of its innovation variances'
    /// product): the scaling follows the largest `quad`, so only one `exp` per leaf is
    /// needed and nothing overflows.
    fn add(
        &mut self,
        quad: f64,
        factor: f64,
        dx: &SVector<f64, N>,
        p: &SMatrix<f64, N, N>,
        labels: u32,
    ) {
        if !(quad.is_finite() && factor.is_finite() && factor > 0.0) {
            return;
        }
        if quad > self.max {
            let scale = (self.max - quad).exp();
            self.w *= scale;
            self.dx *= scale;
            self.second *= scale;
            for g in &mut self.gamma {
                *g *= scale;
            }
            self.max = quad;
        }
        let w = (quad - self.max).exp() * factor;
        self.w += w;
        self.dx += dx * w;
        self.second += (p + dx * dx.transpose()) * w;
        let mut bits = labels;
        while bits != 0 {
            let j = bits.trailing_zeros() as usize;
            self.gamma[j] += w;
            bits &= bits - 1;
        }
    }
}

impl<const N: usize> Ekf<N> {
    fn row(h: &[f64; 8]) -> SVector<f64, N> {
        SVector::<f64, N>::from_fn(|i, _| h[i])
    }

    /// The hypotheses update of one epoch, after prediction and scale correction (the filter
    /// is at the prediction `x_pred`); fills `out` and `summary`.
    pub(super) fn update_hypotheses(
        &mut self,
        params: &FilterParams,
        x_pred: &SVector<f64, N>,
        ranges: &[EpochRange],
        scale_factor: Option<f64>,
        out: &mut [RangeOutcome],
        summary: &mut EpochSummary,
    ) {
        let p_pred = self.p;
        // The tracker never passes more (`MAX_EPOCH_RANGES`); a direct caller's extra ranges
        // are left out rather than overflowing the fixed buffers.
        let ranges = &ranges[..ranges.len().min(MAX_EPOCH_RANGES)];
        let n = ranges.len();
        // The corrected ranges, and the first screening at the prediction.
        let mut ys = [0.0; MAX_EPOCH_RANGES];
        let mut outlier = [false; MAX_EPOCH_RANGES];
        let mut candidates = 0;
        for (i, r) in ranges.iter().enumerate() {
            let mut y = r.range_m;
            if r.scale_corrected
                && let Some(s) = scale_factor
            {
                y *= s;
            }
            ys[i] = y;
            let (h_pred, hrow) = self.range_and_jacobian(x_pred, &r.anchor);
            let e = y - h_pred;
            let s = hrow.dot(&(p_pred * hrow)) + r.variance_m2;
            let (mu, var_e) = r.excess;
            let z_los = e * e / s;
            let z_nlos = (e - mu).powi(2) / (s + var_e);
            // Beyond the excess interval's far side the NLOS label explains no more than
            // the LOS one: both must fail for an outlier.
            outlier[i] = z_los.min(z_nlos) > params.outlier_threshold;
            candidates += usize::from(outlier[i]);
            out[i] = RangeOutcome {
                fate: Fate::Used,
                used_m: y,
                innovation_m: e,
                variance_m2: r.variance_m2,
                // Under the label that explains it better: what the tracker's consistency
                // watch averages.
                nis: z_los.min(z_nlos),
                nlos_probability: Some(r.prior_nlos),
            };
        }
        let outvoted = n > self.d + 1 && candidates * 2 > n;
        if outvoted {
            outlier = [false; MAX_EPOCH_RANGES];
        }

        let mut x_lin = *x_pred;
        for _ in 0..params.iterations.max(1) {
            // The links, linearised at x_lin.
            let mut links = [Link::default(); MAX_EPOCH_RANGES];
            let mut count = 0;
            for (i, r) in ranges.iter().enumerate() {
                if outlier[i] {
                    continue;
                }
                let (h_lin, hrow) = self.range_and_jacobian(&x_lin, &r.anchor);
                let mut h = [0.0; 8];
                for (k, v) in hrow.iter().enumerate() {
                    h[k] = *v;
                }
                let pi = r.prior_nlos.clamp(1e-6, 1.0 - 1e-6);
                links[count] = Link {
                    index: i,
                    h,
                    e0: ys[i] - h_lin - hrow.dot(&(x_pred - x_lin)),
                    r: r.variance_m2,
                    mu: r.excess.0,
                    var_e: r.excess.1,
                    pi,
                };
                count += 1;
            }
            let (x_new, p_new) = self.collapse_links(params, x_pred, &p_pred, &links[..count], out);
            x_lin = x_new;
            self.x = x_new;
            self.p = p_new;
        }
        for (i, o) in out[..n].iter_mut().enumerate() {
            if outlier[i] {
                o.fate = Fate::Gated;
                o.nlos_probability = None;
                summary.gated += 1;
            } else {
                summary.used += 1;
            }
        }
    }

    /// Enumerates (or, beyond the limit, EM-weights) the links' labels from the prediction
    /// and returns the collapsed `(x, P)`; writes each link's `gamma` into `out`.
    fn collapse_links(
        &self,
        params: &FilterParams,
        x_pred: &SVector<f64, N>,
        p_pred: &SMatrix<f64, N, N>,
        links: &[Link],
        out: &mut [RangeOutcome],
    ) -> (SVector<f64, N>, SMatrix<f64, N, N>) {
        let limit = params.max_hypothesis_links.clamp(1, MAX_HYPOTHESIS_LINKS);
        // Which links to enumerate: all if they fit, else the most ambiguous (single-link
        // posterior nearest 1/2); the others get their single-link posterior (one EM step).
        let mut enumerated = [0usize; MAX_HYPOTHESIS_LINKS];
        let mut m = 0;
        let mut root_x = *x_pred;
        let mut root_p = *p_pred;
        if links.len() > limit {
            // (ambiguity |g - 1/2|, g, link)
            let mut order = [(0.0, 0.0, 0usize); MAX_EPOCH_RANGES];
            for (k, l) in links.iter().enumerate() {
                let hrow = Self::row(&l.h);
                let s = hrow.dot(&(p_pred * hrow)) + l.r;
                let g = single_link_posterior(l.e0, s, l.mu, l.var_e, l.pi);
                order[k] = ((g - 0.5).abs(), g, k);
            }
            let order = &mut order[..links.len()];
            order.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
            for &(_, g, k) in &order[limit..] {
                let l = &links[k];
                let hrow = Self::row(&l.h);
                let e = l.e0 - g * l.mu - hrow.dot(&(root_x - x_pred));
                let r = l.r + g * l.var_e + g * (1.0 - g) * l.mu * l.mu;
                scalar_update(&mut root_x, &mut root_p, &hrow, e, r);
                out[l.index].nlos_probability = Some(g);
            }
            for &(_, _, k) in &order[..limit] {
                enumerated[m] = k;
                m += 1;
            }
        } else {
            for (k, slot) in enumerated.iter_mut().enumerate().take(links.len()) {
                *slot = k;
            }
            m = links.len();
        }
        if m == 0 {
            return (root_x, root_p);
        }
        let mut acc = Collapse::<N>::new();
        let root = Path {
            quad: 0.0,
            prod_s: 1.0,
            prior: 1.0,
            labels: 0,
        };
        walk(
            links,
            &enumerated[..m],
            0,
            x_pred,
            root_x,
            root_p,
            root,
            &mut acc,
        );
        if !(acc.w > 0.0 && acc.w.is_finite()) {
            return (root_x, root_p);
        }
        let mean_dx = acc.dx / acc.w;
        let mut p = acc.second / acc.w - mean_dx * mean_dx.transpose();
        p = (p + p.transpose()) * 0.5;
        for (j, &k) in enumerated[..m].iter().enumerate() {
            out[links[k].index].nlos_probability = Some((acc.gamma[j] / acc.w).clamp(0.0, 1.0));
        }
        (x_pred + mean_dx, p)
    }
}

/// One scalar update of `(x, p)` with row `h`, innovation `e`, variance `r`; returns the
/// innovation variance `s` (non-positive or NaN: no update was made).
fn scalar_update<const N: usize>(
    x: &mut SVector<f64, N>,
    p: &mut SMatrix<f64, N, N>,
    h: &SVector<f64, N>,
    e: f64,
    r: f64,
) -> f64 {
    let ph = *p * h;
    let s = h.dot(&ph) + r;
    if !(s.is_finite() && s > 0.0) {
        return s;
    }
    let k = ph / s;
    *x += k * e;
    // P - K S K^T = P - (P h)(P h)^T / s: the optimal-gain form, symmetric by construction.
    *p -= ph * ph.transpose() / s;
    s
}

/// Depth-first over the labels of `enumerated[depth..]` from the state `(x, p)` reached along
/// `path`; folds every leaf into `acc`.
#[allow(clippy::too_many_arguments)]
fn walk<const N: usize>(
    links: &[Link],
    enumerated: &[usize],
    depth: usize,
    x_pred: &SVector<f64, N>,
    x: SVector<f64, N>,
    p: SMatrix<f64, N, N>,
    path: Path,
    acc: &mut Collapse<N>,
) {
    if depth == enumerated.len() {
        acc.add(
            path.quad,
            path.prior / path.prod_s.sqrt(),
            &(x - x_pred),
            &p,
            path.labels,
        );
        return;
    }
    let l = &links[enumerated[depth]];
    let h = SVector::<f64, N>::from_fn(|i, _| l.h[i]);
    let e_lin = l.e0 - h.dot(&(x - x_pred));
    for nlos in [false, true] {
        let (e, r, prior) = if nlos {
            (e_lin - l.mu, l.r + l.var_e, l.pi)
        } else {
            (e_lin, l.r, 1.0 - l.pi)
        };
        let mut xb = x;
        let mut pb = p;
        let s = scalar_update(&mut xb, &mut pb, &h, e, r);
        if !(s.is_finite() && s > 0.0) {
            continue;
        }
        let next = Path {
            quad: path.quad - 0.5 * e * e / s,
            prod_s: path.prod_s * s,
            prior: path.prior * prior,
            labels: if nlos {
                path.labels | (1 << depth)
            } else {
                path.labels
            },
        };
        walk(links, enumerated, depth + 1, x_pred, xb, pb, next, acc);
    }
}
