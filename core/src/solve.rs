//! Snapshot solvers: one epoch of ranges to one position (`positioning.md` §2).
//!
//! This module owns the three methods of the spec and the logic that combines them into a
//! first fix:
//!
//! - [`direct_inverse`] (closed form, 3-D) and its two raw roots [`direct_inverse_candidates`];
//! - [`linear_2d`] and [`linear_3d`], linear least squares by differencing;
//! - [`nlls`], weighted Gauss-Newton with Levenberg-Marquardt damping;
//! - [`snapshot`], the best first fix: a closed-form or linear start refined by [`nlls`], used
//!   by the tracker for first fixes and re-acquisition.
//!
//! Every solver checks its input (lengths, counts, finiteness, signs) and the anchors' layout
//! (collinear, coplanar) first, and returns a [`SolveError`] for degenerate geometry instead
//! of a NaN. Nothing on these paths allocates: the normal equations are accumulated into 3x3
//! (or 2x2) static matrices, so a solve costs a few hundred nanoseconds.
//!
//! The layout is judged from the eigenvalues of the anchors' scatter matrix (their spread
//! along the principal axes). Two tolerances are used, both relative to the largest spread:
//! an *exact* one (1e-6 in length) below which a layout is collinear or coplanar for the
//! purpose of solvability, and a *thin* one (1 % in length) below which coplanar-looking
//! anchors (ceiling mounts at slightly different heights) are treated as one plane whose two
//! mirror-image solutions are told apart by [`Side`], because range residuals cannot tell
//! them apart reliably once the ranges are noisy *(choice)*.

use std::fmt;
use std::str::FromStr;

use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::Dims;

/// Which of two mirror-image solutions to take when the anchors are (nearly) coplanar.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    /// The solution with the smaller z: tags live below ceiling anchors (the default).
    #[default]
    Below,
    /// The solution with the larger z: tags live above floor anchors.
    Above,
}

impl fmt::Display for Side {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Side::Below => "below",
            Side::Above => "above",
        })
    }
}

/// A string that is neither `below` nor `above`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("side must be `below` or `above`, is {0:?}")]
pub struct ParseSideError(pub String);

impl FromStr for Side {
    type Err = ParseSideError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "below" => Ok(Side::Below),
            "above" => Ok(Side::Above),
            other => Err(ParseSideError(other.to_owned())),
        }
    }
}

/// Why a snapshot solve failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SolveError {
    /// Fewer anchors than the method needs.
    #[error("need at least {needed} anchors, got {got}")]
    TooFewAnchors {
        /// The method's minimum.
        needed: usize,
        /// How many were given.
        got: usize,
    },
    /// The anchors lie on one line (or coincide); for 2-D solvers, on one line in the x-y
    /// plane. The position is not determined.
    #[error("the anchors are collinear (or coincide): the position is not determined")]
    Collinear,
    /// A method that needs anchors spanning three dimensions got anchors in one plane.
    #[error(
        "the anchors are coplanar: a 3-D linear solve needs at least 4 anchors not in one plane"
    )]
    Coplanar,
    /// The anchors lie in a (nearly) vertical plane: the two mirror-image solutions differ
    /// horizontally, not in height, so `below`/`above` cannot choose between them.
    #[error(
        "the anchors lie in a vertical plane: the two mirror-image solutions cannot be told apart by side (below/above)"
    )]
    CoplanarNoSide,
    /// Anchors, ranges (and weights) differ in length.
    #[error("anchors, ranges and weights must have the same length")]
    LengthMismatch,
    /// An input is NaN or infinite, or the solution overflowed (absurdly large ranges).
    #[error("an anchor position, range, weight or start, or the solution, is not a finite number")]
    NotFinite,
    /// A range is negative.
    #[error("range {index} is negative ({range_m} m)")]
    NegativeRange {
        /// Position of the range in the input.
        index: usize,
        /// The offending value, metres.
        range_m: f64,
    },
    /// A weight is zero or negative.
    #[error("weight {index} must be positive, is {weight}")]
    InvalidWeight {
        /// Position of the weight in the input.
        index: usize,
        /// The offending value.
        weight: f64,
    },
    /// No start of [`snapshot`] led to a converged least-squares solution.
    #[error("the least-squares solve did not converge")]
    NoConvergence,
}

/// The result of [`nlls`] and [`snapshot`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NllsFit {
    /// The estimate, metres (for 2-D, z is the tag height).
    pub position: Vector3<f64>,
    /// Levenberg-Marquardt iterations taken (accepted and rejected steps).
    pub iterations: usize,
    /// Root mean square of the unweighted range residuals `rho_k - |a_k - X|`, metres.
    pub rms_residual_m: f64,
    /// Whether a stopping test (small step or small gradient) was met before the iteration
    /// limit.
    pub converged: bool,
}

/// Below this ratio of spreads (length, not variance) a layout is exactly degenerate.
const EXACT_SPREAD_RATIO: f64 = 1e-6;
/// Below this ratio of thickness to length anchors are one plane for side selection.
const THIN_SPREAD_RATIO: f64 = 0.01;
/// A plane whose unit normal has a smaller z component than this is vertical (about 5.7
/// degrees from vertical): the mirror images then differ by less than a tenth of their
/// separation in height, too little to stand for "below" and "above".
const VERTICAL_NORMAL_Z: f64 = 0.1;
/// Levenberg-Marquardt iteration limit; from a linear or closed-form start it takes 3-8.
const MAX_ITERATIONS: usize = 100;
/// Relative step length at which LM stops (a nanometre at a metre from the origin).
const STEP_TOL: f64 = 1e-10;
/// Relative gradient at which LM stops, against `sum w_k * max(rho_k, 1 m)`.
const GRADIENT_TOL: f64 = 1e-13;
/// Initial LM damping relative to the largest diagonal of `J^T W J` (Nielsen's tau).
const INITIAL_DAMPING: f64 = 1e-3;

/// Checks lengths, count, finiteness and signs shared by every solver.
fn check_inputs(
    anchors: &[Vector3<f64>],
    ranges_m: &[f64],
    weights: Option<&[f64]>,
    needed: usize,
) -> Result<(), SolveError> {
    let n = anchors.len();
    if ranges_m.len() != n || weights.is_some_and(|w| w.len() != n) {
        return Err(SolveError::LengthMismatch);
    }
    if n < needed {
        return Err(SolveError::TooFewAnchors { needed, got: n });
    }
    if anchors.iter().any(|a| !a.iter().all(|v| v.is_finite())) {
        return Err(SolveError::NotFinite);
    }
    for (index, &range_m) in ranges_m.iter().enumerate() {
        if !range_m.is_finite() {
            return Err(SolveError::NotFinite);
        }
        if range_m < 0.0 {
            return Err(SolveError::NegativeRange { index, range_m });
        }
    }
    for (index, &weight) in weights.unwrap_or(&[]).iter().enumerate() {
        if !weight.is_finite() {
            return Err(SolveError::NotFinite);
        }
        if weight <= 0.0 {
            return Err(SolveError::InvalidWeight { index, weight });
        }
    }
    Ok(())
}

fn finite(v: &Vector3<f64>) -> bool {
    v.iter().all(|c| c.is_finite())
}

/// Eigenvalues of a symmetric 3x3 matrix, descending, in closed form (the trigonometric
/// method of Smith, 1961): an iterative decomposition would cost more than the whole solve.
fn symmetric_eigenvalues(m: &Matrix3<f64>) -> [f64; 3] {
    let p1 = m[(0, 1)].powi(2) + m[(0, 2)].powi(2) + m[(1, 2)].powi(2);
    let q = m.trace() / 3.0;
    let p2 = (m[(0, 0)] - q).powi(2) + (m[(1, 1)] - q).powi(2) + (m[(2, 2)] - q).powi(2) + 2.0 * p1;
    let p = (p2 / 6.0).sqrt();
    if p <= f64::MIN_POSITIVE {
        // A multiple of the identity.
        return [q, q, q];
    }
    let b = (m - Matrix3::identity() * q) / p;
    let r = (b.determinant() / 2.0).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    let l1 = q + 2.0 * p * phi.cos();
    let l3 = q + 2.0 * p * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos();
    let l2 = 3.0 * q - l1 - l3;
    [l1, l2, l3]
}

/// The shape of an anchor layout: centroid, principal spreads and best-fit plane.
#[derive(Debug, Clone, Copy)]
struct Layout {
    /// Mean anchor position.
    centroid: Vector3<f64>,
    /// Eigenvalues of the scatter matrix divided by n (variances along the principal axes),
    /// descending, m^2.
    variance: [f64; 3],
    /// Unit normal of the best-fit plane (the axis of least spread), oriented with z >= 0.
    normal: Vector3<f64>,
}

impl Layout {
    /// Analyses the layout; collinear or coincident anchors are an error.
    fn of(anchors: &[Vector3<f64>]) -> Result<Self, SolveError> {
        let n = anchors.len() as f64;
        let centroid = anchors.iter().sum::<Vector3<f64>>() / n;
        let mut scatter = Matrix3::zeros();
        for a in anchors {
            let d = a - centroid;
            scatter += d * d.transpose();
        }
        scatter /= n;
        let variance = symmetric_eigenvalues(&scatter);
        if !variance.iter().all(|v| v.is_finite()) {
            return Err(SolveError::NotFinite);
        }
        if variance[0] <= 0.0 || variance[1] <= EXACT_SPREAD_RATIO.powi(2) * variance[0] {
            return Err(SolveError::Collinear);
        }
        // The null vector of (S - l3 I): the largest cross product of two of its rows.
        let shifted = scatter - Matrix3::identity() * variance[2];
        let rows = [
            shifted.row(0).transpose(),
            shifted.row(1).transpose(),
            shifted.row(2).transpose(),
        ];
        let mut normal = Vector3::z();
        let mut best = 0.0;
        for (i, j) in [(0, 1), (0, 2), (1, 2)] {
            let c = rows[i].cross(&rows[j]);
            let len = c.norm();
            if len > best {
                best = len;
                normal = c / len;
            }
        }
        if normal.z < 0.0 {
            normal = -normal;
        }
        Ok(Self {
            centroid,
            variance,
            normal,
        })
    }

    /// Root mean square distance of the anchors from their centroid, metres.
    fn rms_radius_m(&self) -> f64 {
        self.variance.iter().sum::<f64>().sqrt()
    }

    /// Exactly coplanar: no 3-D linear solve.
    fn coplanar(&self) -> bool {
        self.variance[2] <= EXACT_SPREAD_RATIO.powi(2) * self.variance[0]
    }

    /// Thin enough that the mirror ambiguity is settled by side, not by residuals.
    fn thin(&self) -> bool {
        self.variance[2] <= THIN_SPREAD_RATIO.powi(2) * self.variance[0]
    }

    /// The best-fit plane is (nearly) vertical.
    fn vertical(&self) -> bool {
        self.normal.z < VERTICAL_NORMAL_Z
    }

    /// Signed distance of `p` from the best-fit plane, positive upwards, metres.
    fn height_above_plane_m(&self, p: &Vector3<f64>) -> f64 {
        (p - self.centroid).dot(&self.normal)
    }
}

/// The direct inverse of spec §2 in a working frame whose origin is `origin`: returns the
/// two candidates (facility frame), in the order of the quadratic's roots.
fn direct_inverse_in_frame(
    anchors: &[Vector3<f64>],
    ranges_m: &[f64],
    origin: Vector3<f64>,
) -> Result<[Vector3<f64>; 2], SolveError> {
    // Normal equations of H X = C + u D with rows h_k = -2 a_k, C_k = rho_k^2 - s_k,
    // D_k = -1, accumulated without storing H.
    let mut hth = Matrix3::zeros();
    let mut htc = Vector3::zeros();
    let mut htd = Vector3::zeros();
    for (a, &rho) in anchors.iter().zip(ranges_m) {
        let p = a - origin;
        let h = p * -2.0;
        let c = rho * rho - p.norm_squared();
        hth += h * h.transpose();
        htc += h * c;
        htd -= h;
    }
    let chol = hth.cholesky().ok_or(SolveError::Collinear)?;
    let m = chol.solve(&htc);
    let n = chol.solve(&htd);
    // (n.n) u^2 + (2 m.n - 1) u + m.m = 0
    let qa = n.norm_squared();
    let qb = 2.0 * m.dot(&n) - 1.0;
    let qc = m.norm_squared();
    // A negative discriminant (inconsistent ranges) is clamped to zero (spec choice).
    let disc = (qb * qb - 4.0 * qa * qc).max(0.0);
    let (u1, u2) = if qa <= f64::MIN_POSITIVE {
        // n = 0: the quadratic is linear in u.
        let u = -qc / qb;
        (u, u)
    } else {
        // The cancellation-free form: q = -(b + sign(b) sqrt(disc)) / 2, roots q/a and c/q.
        let q = -0.5 * (qb + qb.signum() * disc.sqrt());
        let u1 = q / qa;
        let u2 = if q == 0.0 { u1 } else { qc / q };
        (u1, u2)
    };
    let x1 = origin + m + n * u1;
    let x2 = origin + m + n * u2;
    if !(finite(&x1) && finite(&x2)) {
        return Err(SolveError::NotFinite);
    }
    Ok([x1, x2])
}

/// The direct inverse's candidates, sorted by z, for an analysed layout.
fn candidates_for(
    anchors: &[Vector3<f64>],
    ranges_m: &[f64],
    layout: &Layout,
) -> Result<[Vector3<f64>; 2], SolveError> {
    // Put the working origin off the anchors' best-fit plane, at a distance comparable to
    // their spread, so that H has full column rank even for coplanar anchors (a ceiling at
    // z = 0 would otherwise contain the origin) and stays well conditioned.
    let origin = layout.centroid + layout.normal * layout.rms_radius_m();
    let [a, b] = direct_inverse_in_frame(anchors, ranges_m, origin)?;
    Ok(if a.z <= b.z { [a, b] } else { [b, a] })
}

fn sum_squared_residuals(anchors: &[Vector3<f64>], ranges_m: &[f64], x: &Vector3<f64>) -> f64 {
    anchors
        .iter()
        .zip(ranges_m)
        .map(|(a, &rho)| (rho - (a - x).norm()).powi(2))
        .sum()
}

/// Both roots of the direct inverse (spec §2), sorted by z (the lower one first).
///
/// For coplanar anchors (three anchors always are) both are exact solutions, mirror images
/// across the anchors' plane. For anchors spanning three dimensions one is the solution and
/// the other an artefact of the method (it depends on the working frame); [`direct_inverse`]
/// picks the one with the smaller range residuals. The computation runs in a frame whose
/// origin lies off the anchors' plane, so that three or more non-collinear anchors suffice
/// (the spec's "n >= 4" is the condition for the untranslated frame).
///
/// # Errors
/// [`SolveError::LengthMismatch`], [`SolveError::TooFewAnchors`] (fewer than 3),
/// [`SolveError::NotFinite`], [`SolveError::NegativeRange`], [`SolveError::Collinear`].
pub fn direct_inverse_candidates(
    anchors: &[Vector3<f64>],
    ranges_m: &[f64],
) -> Result<[Vector3<f64>; 2], SolveError> {
    check_inputs(anchors, ranges_m, None, 3)?;
    let layout = Layout::of(anchors)?;
    candidates_for(anchors, ranges_m, &layout)
}

fn direct_inverse_with(
    anchors: &[Vector3<f64>],
    ranges_m: &[f64],
    side: Side,
    layout: &Layout,
) -> Result<Vector3<f64>, SolveError> {
    if layout.thin() && layout.vertical() {
        return Err(SolveError::CoplanarNoSide);
    }
    let [low, high] = candidates_for(anchors, ranges_m, layout)?;
    if layout.thin() {
        return Ok(match side {
            Side::Below => low,
            Side::Above => high,
        });
    }
    let r_low = sum_squared_residuals(anchors, ranges_m, &low);
    let r_high = sum_squared_residuals(anchors, ranges_m, &high);
    Ok(if r_low <= r_high { low } else { high })
}

/// Closed-form 3-D position from three or more ranges (spec §2, direct inverse).
///
/// When the anchors lie in one plane, or within 1 % of their extent of one plane, the two
/// mirror-image candidates are told apart by `side` (`Below`: the smaller z); otherwise by
/// the smaller sum of squared range residuals, and `side` is ignored.
///
/// # Errors
/// As [`direct_inverse_candidates`], and [`SolveError::CoplanarNoSide`] when the anchors'
/// plane is vertical.
pub fn direct_inverse(
    anchors: &[Vector3<f64>],
    ranges_m: &[f64],
    side: Side,
) -> Result<Vector3<f64>, SolveError> {
    check_inputs(anchors, ranges_m, None, 3)?;
    let layout = Layout::of(anchors)?;
    direct_inverse_with(anchors, ranges_m, side, &layout)
}

/// 2-D linear least squares at a known tag height (spec §2).
///
/// With the tag at height h, `|p - q_k|^2 = rho_k^2 - (h - z_k)^2` for the horizontal
/// positions p of the tag and q_k of the anchors. Each equation minus the *mean* of all
/// equations is linear in p *(choice: against the mean rather than the first anchor, so the
/// result does not depend on the anchors' order and no single anchor's noise enters every
/// row)*. In a frame centred on the anchors' horizontal centroid this reduces to
/// `(sum q_k q_k^T) p = -1/2 sum q_k e_k` with `e_k = rho_k^2 - (h - z_k)^2 - |q_k|^2`.
/// The result's z is `tag_height_m`.
///
/// # Errors
/// [`SolveError::LengthMismatch`], [`SolveError::TooFewAnchors`] (fewer than 3),
/// [`SolveError::NotFinite`] (also for a non-finite `tag_height_m`),
/// [`SolveError::NegativeRange`], [`SolveError::Collinear`] when the anchors are collinear in
/// the x-y plane.
pub fn linear_2d(
    anchors: &[Vector3<f64>],
    ranges_m: &[f64],
    tag_height_m: f64,
) -> Result<Vector3<f64>, SolveError> {
    check_inputs(anchors, ranges_m, None, 3)?;
    if !tag_height_m.is_finite() {
        return Err(SolveError::NotFinite);
    }
    let n = anchors.len() as f64;
    let centroid = anchors.iter().map(|a| a.xy()).sum::<Vector2<f64>>() / n;
    let mut qqt = Matrix2::zeros();
    let mut rhs = Vector2::zeros();
    for (a, &rho) in anchors.iter().zip(ranges_m) {
        let q = a.xy() - centroid;
        let e = rho * rho - (tag_height_m - a.z).powi(2) - q.norm_squared();
        qqt += q * q.transpose();
        rhs += q * (-0.5 * e);
    }
    // Collinear in x-y: the smaller eigenvalue of the 2x2 scatter is ~0.
    let half_trace = 0.5 * qqt.trace();
    let root = (0.25 * (qqt[(0, 0)] - qqt[(1, 1)]).powi(2) + qqt[(0, 1)].powi(2)).sqrt();
    let (l1, l2) = (half_trace + root, half_trace - root);
    if !(l1.is_finite() && l2.is_finite()) {
        return Err(SolveError::NotFinite);
    }
    if l1 <= 0.0 || l2 <= EXACT_SPREAD_RATIO.powi(2) * l1 {
        return Err(SolveError::Collinear);
    }
    let p = qqt.cholesky().ok_or(SolveError::Collinear)?.solve(&rhs) + centroid;
    let x = Vector3::new(p.x, p.y, tag_height_m);
    if finite(&x) {
        Ok(x)
    } else {
        Err(SolveError::NotFinite)
    }
}

fn linear_3d_with(
    anchors: &[Vector3<f64>],
    ranges_m: &[f64],
    layout: &Layout,
) -> Result<Vector3<f64>, SolveError> {
    if layout.coplanar() {
        return Err(SolveError::Coplanar);
    }
    let mut qqt = Matrix3::zeros();
    let mut rhs = Vector3::zeros();
    for (a, &rho) in anchors.iter().zip(ranges_m) {
        let q = a - layout.centroid;
        let e = rho * rho - q.norm_squared();
        qqt += q * q.transpose();
        rhs += q * (-0.5 * e);
    }
    let x = qqt.cholesky().ok_or(SolveError::Coplanar)?.solve(&rhs) + layout.centroid;
    if finite(&x) {
        Ok(x)
    } else {
        Err(SolveError::NotFinite)
    }
}

/// 3-D linear least squares by differencing (spec §2, without the known height).
///
/// As [`linear_2d`] in three dimensions: each equation `|X - a_k|^2 = rho_k^2` minus the mean
/// of all of them, solved in the frame of the anchors' centroid. Unlike the direct inverse it
/// has a unique solution, but it needs anchors that span three dimensions.
///
/// # Errors
/// [`SolveError::LengthMismatch`], [`SolveError::TooFewAnchors`] (fewer than 4),
/// [`SolveError::NotFinite`], [`SolveError::NegativeRange`], [`SolveError::Collinear`],
/// [`SolveError::Coplanar`].
pub fn linear_3d(anchors: &[Vector3<f64>], ranges_m: &[f64]) -> Result<Vector3<f64>, SolveError> {
    check_inputs(anchors, ranges_m, None, 4)?;
    let layout = Layout::of(anchors)?;
    linear_3d_with(anchors, ranges_m, &layout)
}

/// Weighted cost, `J^T W J` and `J^T W r` at `x`; for 2-D the z column of J is zero.
fn normal_equations(
    anchors: &[Vector3<f64>],
    ranges_m: &[f64],
    weights: Option<&[f64]>,
    x: &Vector3<f64>,
    two_d: bool,
) -> (f64, Matrix3<f64>, Vector3<f64>) {
    let mut cost = 0.0;
    let mut jtj = Matrix3::zeros();
    let mut g = Vector3::zeros();
    for (k, (a, &rho)) in anchors.iter().zip(ranges_m).enumerate() {
        let w = weights.map_or(1.0, |w| w[k]);
        let d = x - a;
        let dist = d.norm();
        let r = rho - dist;
        cost += w * r * r;
        // d|x - a|/dx = (x - a)^T / |x - a|; undefined at the anchor itself, where the row
        // is left out (the damping keeps the step defined).
        if dist > 0.0 {
            let mut j = d / dist;
            if two_d {
                j.z = 0.0;
            }
            jtj += j * j.transpose() * w;
            g += j * (w * r);
        }
    }
    (cost, jtj, g)
}

/// Weighted nonlinear least squares (spec §2): minimises `sum_k w_k (rho_k - |a_k - X|)^2`
/// by Gauss-Newton steps with Levenberg-Marquardt damping (Nielsen's update of the damping
/// factor), started at `start`.
///
/// For [`Dims::Two`] only x and y move; z is `tag_height_m`. Without weights every anchor
/// weighs 1; weights are usually `1 / range variance`. The solver does not reject collinear or
/// coplanar anchors: started on the right side (for example from the previous position) it
/// converges to the right one of the mirror images, which is how a tracker in a corridor
/// keeps its fix. It stops when a step is shorter than 1e-10 of the distance from the origin
/// (plus a metre), when the gradient vanishes, or after 100 iterations (`converged = false`).
///
/// # Errors
/// [`SolveError::LengthMismatch`], [`SolveError::TooFewAnchors`] (fewer than the estimated
/// coordinates), [`SolveError::NotFinite`] (input, start or tag height, or a residual that
/// overflowed), [`SolveError::NegativeRange`], [`SolveError::InvalidWeight`].
pub fn nlls(
    anchors: &[Vector3<f64>],
    ranges_m: &[f64],
    weights: Option<&[f64]>,
    start: Vector3<f64>,
    dims: Dims,
) -> Result<NllsFit, SolveError> {
    check_inputs(anchors, ranges_m, weights, dims.count())?;
    nlls_checked(anchors, ranges_m, weights, start, dims).map(|(fit, _)| fit)
}

/// [`nlls`] after the input checks; also returns the final weighted cost.
fn nlls_checked(
    anchors: &[Vector3<f64>],
    ranges_m: &[f64],
    weights: Option<&[f64]>,
    start: Vector3<f64>,
    dims: Dims,
) -> Result<(NllsFit, f64), SolveError> {
    let mut x = start;
    let two_d = if let Dims::Two { tag_height_m } = dims {
        x.z = tag_height_m;
        true
    } else {
        false
    };
    if !finite(&x) {
        return Err(SolveError::NotFinite);
    }
    let gradient_scale: f64 = ranges_m
        .iter()
        .enumerate()
        .map(|(k, &rho)| weights.map_or(1.0, |w| w[k]) * rho.max(1.0))
        .sum();
    let (mut cost, mut jtj, mut g) = normal_equations(anchors, ranges_m, weights, &x, two_d);
    let max_diag = jtj.diagonal().max();
    let mut mu = (INITIAL_DAMPING * max_diag).max(f64::MIN_POSITIVE.sqrt());
    let mut nu = 2.0;
    let mut converged = false;
    let mut iterations = 0;
    while iterations < MAX_ITERATIONS {
        if g.amax() <= GRADIENT_TOL * gradient_scale {
            converged = true;
            break;
        }
        iterations += 1;
        let mut m = jtj + Matrix3::identity() * mu;
        if two_d {
            m[(2, 2)] = 1.0;
        }
        let Some(chol) = m.cholesky() else {
            mu *= nu;
            nu *= 2.0;
            continue;
        };
        let step = chol.solve(&g);
        if step.norm() <= STEP_TOL * (1.0 + x.norm()) {
            converged = true;
            break;
        }
        let x_new = x + step;
        let (cost_new, jtj_new, g_new) =
            normal_equations(anchors, ranges_m, weights, &x_new, two_d);
        // Reduction predicted by the linearised model: step . (mu step + g).
        let predicted = step.dot(&(step * mu + g));
        let gain = (cost - cost_new) / predicted;
        if predicted > 0.0 && gain > 0.0 {
            x = x_new;
            cost = cost_new;
            jtj = jtj_new;
            g = g_new;
            mu *= (1.0 - (2.0 * gain - 1.0).powi(3)).max(1.0 / 3.0);
            nu = 2.0;
        } else {
            mu *= nu;
            nu *= 2.0;
        }
        if !mu.is_finite() {
            // No step, however short, lowers the cost any more: a minimum to rounding.
            converged = true;
            break;
        }
    }
    let sum_sq = sum_squared_residuals(anchors, ranges_m, &x);
    let rms_residual_m = (sum_sq / anchors.len() as f64).sqrt();
    if !(finite(&x) && rms_residual_m.is_finite() && cost.is_finite()) {
        return Err(SolveError::NotFinite);
    }
    let fit = NllsFit {
        position: x,
        iterations,
        rms_residual_m,
        converged,
    };
    Ok((fit, cost))
}

/// The better of two fits: converged before not, then the lower weighted cost.
fn better(a: Option<(NllsFit, f64)>, b: (NllsFit, f64)) -> Option<(NllsFit, f64)> {
    match a {
        None => Some(b),
        Some(a) => {
            let key = |f: &(NllsFit, f64)| (!f.0.converged, f.1);
            if key(&b) < key(&a) { Some(b) } else { Some(a) }
        }
    }
}

/// The best first fix from one epoch: a closed-form or linear start refined by [`nlls`].
///
/// - [`Dims::Two`]: starts from [`linear_2d`] and from the anchors' centroid at the tag
///   height, refines both and keeps the lower cost.
/// - [`Dims::Three`]: starts from [`direct_inverse`] (with `side`), from [`linear_3d`] when the
///   anchors span three dimensions, and from the centroid (for a thin layout, moved to the
///   tag's side of the plane by the depth the mean squared range implies); refines each and
///   keeps the lowest cost. For a thin layout only fits on the requested side of the plane
///   count; if every fit ended on the other side, the best one is mirrored across the plane
///   and refined again.
///
/// # Errors
/// The input errors of [`nlls`] (at least 3 anchors either way), [`SolveError::Collinear`],
/// [`SolveError::CoplanarNoSide`] (3-D, vertical plane), and [`SolveError::NoConvergence`]
/// when no refined start converged.
pub fn snapshot(
    anchors: &[Vector3<f64>],
    ranges_m: &[f64],
    weights: Option<&[f64]>,
    dims: Dims,
    side: Side,
) -> Result<NllsFit, SolveError> {
    check_inputs(anchors, ranges_m, weights, 3)?;
    let best = match dims {
        Dims::Two { tag_height_m } => {
            let linear = linear_2d(anchors, ranges_m, tag_height_m)?;
            let n = anchors.len() as f64;
            let centroid = anchors.iter().sum::<Vector3<f64>>() / n;
            let mut best = None;
            for start in [linear, centroid] {
                best = better(best, nlls_checked(anchors, ranges_m, weights, start, dims)?);
            }
            best
        }
        Dims::Three => snapshot_3d(anchors, ranges_m, weights, side)?,
    };
    match best {
        Some((fit, _)) if fit.converged => Ok(fit),
        _ => Err(SolveError::NoConvergence),
    }
}

fn snapshot_3d(
    anchors: &[Vector3<f64>],
    ranges_m: &[f64],
    weights: Option<&[f64]>,
    side: Side,
) -> Result<Option<(NllsFit, f64)>, SolveError> {
    let layout = Layout::of(anchors)?;
    let thin = layout.thin();
    if thin && layout.vertical() {
        return Err(SolveError::CoplanarNoSide);
    }
    let sign = match side {
        Side::Below => -1.0,
        Side::Above => 1.0,
    };
    let fallback = if thin {
        // Below a plane of anchors at depth h, mean(rho^2) = h^2 + mean |a_k - c|^2 + (the
        // tag's horizontal offset)^2, so this depth is a slight underestimate; keep it off
        // the plane, where the z gradient vanishes.
        let n = anchors.len() as f64;
        let mean_sq = ranges_m.iter().map(|r| r * r).sum::<f64>() / n;
        let spread_sq = layout.variance.iter().sum::<f64>();
        let depth = (mean_sq - spread_sq).max(0.01 * spread_sq).sqrt();
        layout.centroid + layout.normal * (sign * depth)
    } else {
        layout.centroid
    };
    let starts = [
        direct_inverse_with(anchors, ranges_m, side, &layout).ok(),
        if thin {
            None
        } else {
            linear_3d_with(anchors, ranges_m, &layout).ok()
        },
        Some(fallback),
    ];
    // Fits within the layout's own thickness of the plane count as on either side.
    let slack = 3.0 * layout.variance[2].max(0.0).sqrt() + 1e-9 * layout.rms_radius_m();
    let on_side = |p: &Vector3<f64>| !thin || sign * layout.height_above_plane_m(p) >= -slack;
    let mut best = None;
    let mut best_any = None;
    for start in starts.into_iter().flatten() {
        let fit = nlls_checked(anchors, ranges_m, weights, start, Dims::Three)?;
        if on_side(&fit.0.position) {
            best = better(best, fit);
        }
        best_any = better(best_any, fit);
    }
    if best.is_none()
        && let Some((fit, _)) = best_any
    {
        let p = fit.position;
        let mirrored = p - layout.normal * (2.0 * layout.height_above_plane_m(&p));
        best = Some(nlls_checked(
            anchors,
            ranges_m,
            weights,
            mirrored,
            Dims::Three,
        )?);
    }
    Ok(best)
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use proptest::prelude::*;

    fn v(x: f64, y: f64, z: f64) -> Vector3<f64> {
        Vector3::new(x, y, z)
    }

    fn ranges(anchors: &[Vector3<f64>], x: &Vector3<f64>) -> Vec<f64> {
        anchors.iter().map(|a| (a - x).norm()).collect()
    }

    /// Four ceiling anchors at z = 3 over a 4 m square.
    fn ceiling() -> Vec<Vector3<f64>> {
        vec![
            v(0.0, 0.0, 3.0),
            v(4.0, 0.0, 3.0),
            v(0.0, 4.0, 3.0),
            v(4.0, 4.0, 3.0),
        ]
    }

    #[test]
    fn side_parses_and_prints() {
        assert_eq!("below".parse::<Side>(), Ok(Side::Below));
        assert_eq!("above".parse::<Side>(), Ok(Side::Above));
        assert!("up".parse::<Side>().is_err());
        assert_eq!(Side::default(), Side::Below);
        assert_eq!(Side::Above.to_string(), "above");
        assert_eq!(serde_json::to_string(&Side::Above).unwrap(), "\"above\"");
        assert_eq!(
            serde_json::from_str::<Side>("\"below\"").unwrap(),
            Side::Below
        );
    }

    #[test]
    fn eigenvalues_match_nalgebra() {
        let m = Matrix3::new(4.0, 1.0, -2.0, 1.0, 3.0, 0.5, -2.0, 0.5, 1.0);
        let mine = symmetric_eigenvalues(&m);
        let mut theirs: Vec<f64> = m.symmetric_eigen().eigenvalues.iter().copied().collect();
        theirs.sort_by(|a, b| b.total_cmp(a));
        for (a, b) in mine.iter().zip(&theirs) {
            assert_relative_eq!(a, b, epsilon = 1e-12);
        }
        assert_eq!(
            symmetric_eigenvalues(&(Matrix3::identity() * 2.0)),
            [2.0; 3]
        );
    }

    /// The spec's formula in the untranslated frame, checked by hand.
    ///
    /// Anchors at the origin and at the three unit points, tag at (1,1,1): ranges
    /// (sqrt3, sqrt2, sqrt2, sqrt2). H rows: 0, (-2,0,0), (0,-2,0), (0,0,-2), so H^T H = 4 I;
    /// C = rho^2 - s = (3, 1, 1, 1); m = H^T C / 4 = (-1/2, -1/2, -1/2);
    /// n = H^T D / 4 = (1/2, 1/2, 1/2). Quadratic: (3/4) u^2 + (2 (-3/4) - 1) u + 3/4 = 0,
    /// i.e. 3u^2 - 10u + 3 = 0, u = 3 or 1/3: X = m + 3n = (1,1,1) and
    /// X = m + n/3 = (-1/3, -1/3, -1/3).
    #[test]
    fn direct_inverse_by_hand_in_the_spec_frame() {
        let anchors = [
            v(0.0, 0.0, 0.0),
            v(1.0, 0.0, 0.0),
            v(0.0, 1.0, 0.0),
            v(0.0, 0.0, 1.0),
        ];
        let r = [3f64.sqrt(), 2f64.sqrt(), 2f64.sqrt(), 2f64.sqrt()];
        let [a, b] = direct_inverse_in_frame(&anchors, &r, Vector3::zeros()).unwrap();
        let (low, high) = if a.z < b.z { (a, b) } else { (b, a) };
        assert_relative_eq!(low, v(-1.0 / 3.0, -1.0 / 3.0, -1.0 / 3.0), epsilon = 1e-12);
        assert_relative_eq!(high, v(1.0, 1.0, 1.0), epsilon = 1e-12);
        // The public solver (working frame moved off the origin) picks the exact root: the
        // other has range residuals of about 1.2 m.
        let x = direct_inverse(&anchors, &r, Side::Below).unwrap();
        assert_relative_eq!(x, v(1.0, 1.0, 1.0), epsilon = 1e-9);
    }

    /// Tag at (1,2,1) under the ceiling square: ranges 3, sqrt17, 3, sqrt17 (e.g.
    /// |(0,0,3) - (1,2,1)|^2 = 1 + 4 + 4 = 9). The mirror image across z = 3 is (1,2,5).
    #[test]
    fn coplanar_ceiling_gives_mirror_candidates() {
        let anchors = ceiling();
        let r = [3.0, 17f64.sqrt(), 3.0, 17f64.sqrt()];
        let [low, high] = direct_inverse_candidates(&anchors, &r).unwrap();
        assert_relative_eq!(low, v(1.0, 2.0, 1.0), epsilon = 1e-9);
        assert_relative_eq!(high, v(1.0, 2.0, 5.0), epsilon = 1e-9);
        assert_relative_eq!(
            direct_inverse(&anchors, &r, Side::Below).unwrap(),
            low,
            epsilon = 1e-12
        );
        assert_relative_eq!(
            direct_inverse(&anchors, &r, Side::Above).unwrap(),
            high,
            epsilon = 1e-12
        );
    }

    /// Three floor anchors at z = 0 (the plane through the origin the spec's frame cannot
    /// handle): tag at (1,1,2) above them, mirror (1,1,-2).
    #[test]
    fn three_anchors_in_the_origin_plane() {
        let anchors = [v(0.0, 0.0, 0.0), v(3.0, 0.0, 0.0), v(0.0, 3.0, 0.0)];
        let truth = v(1.0, 1.0, 2.0);
        let r = ranges(&anchors, &truth);
        assert_relative_eq!(
            direct_inverse(&anchors, &r, Side::Above).unwrap(),
            truth,
            epsilon = 1e-9
        );
        assert_relative_eq!(
            direct_inverse(&anchors, &r, Side::Below).unwrap(),
            v(1.0, 1.0, -2.0),
            epsilon = 1e-9
        );
    }

    /// Inconsistent ranges: all equal. Differencing leaves the point equidistant from all
    /// anchors (every equation minus the mean loses rho). For the tetrahedron at the origin
    /// and the unit points that is the circumcentre (1/2, 1/2, 1/2): centroid c = (1/4)(1,1,1),
    /// sum q q^T = I - J/4 (J all ones) with inverse I + J, e = rho^2 - |q|^2 =
    /// (13/16, 5/16, 5/16, 5/16), sum q_k e_k = q_1 (13/16 - 5/16) = -(1/8)(1,1,1),
    /// p = -1/2 (I + J)(-(1/8)(1,1,1)) = (1/4)(1,1,1), X = c + p.
    #[test]
    fn linear_3d_by_hand() {
        let anchors = [
            v(0.0, 0.0, 0.0),
            v(1.0, 0.0, 0.0),
            v(0.0, 1.0, 0.0),
            v(0.0, 0.0, 1.0),
        ];
        let x = linear_3d(&anchors, &[1.0; 4]).unwrap();
        assert_relative_eq!(x, v(0.5, 0.5, 0.5), epsilon = 1e-12);
    }

    /// Square (+-2, +-2, 0), tag height 0, ranges (2, 3, 3, 3) to the corners (2,2),
    /// (-2,2), (-2,-2), (2,-2). The centroid is 0, sum q q^T = 16 I, sum q_k |q_k|^2 = 0, so
    /// p = -(1/32) sum q_k rho_k^2: p_x = -(1/16)(rho1^2 + rho4^2 - rho2^2 - rho3^2)
    /// = -(1/16)(4 + 9 - 9 - 9) = 5/16, and p_y = -(1/16)(4 + 9 - 9 - 9) = 5/16 likewise.
    /// (Differencing against the first anchor would give a different point.)
    #[test]
    fn linear_2d_by_hand() {
        let anchors = [
            v(2.0, 2.0, 0.0),
            v(-2.0, 2.0, 0.0),
            v(-2.0, -2.0, 0.0),
            v(2.0, -2.0, 0.0),
        ];
        let x = linear_2d(&anchors, &[2.0, 3.0, 3.0, 3.0], 0.0).unwrap();
        assert_relative_eq!(x, v(0.3125, 0.3125, 0.0), epsilon = 1e-12);
        // Known height: anchors on a 3 m ceiling, tag at (1, 1, 0.5) -> exact.
        let anchors = [v(0.0, 0.0, 3.0), v(5.0, 0.0, 3.0), v(0.0, 5.0, 3.0)];
        let truth = v(1.0, 1.0, 0.5);
        let x = linear_2d(&anchors, &ranges(&anchors, &truth), 0.5).unwrap();
        assert_relative_eq!(x, truth, epsilon = 1e-12);
    }

    /// Ranges all 3 to the corners of the square (+-2, +-2, 0): by symmetry the minimum is
    /// the centre (the Hessian there is 4I - 2 (3 - 2 sqrt2) / (2 sqrt2) * 2I > 0), with every
    /// residual 3 - 2 sqrt2.
    #[test]
    fn nlls_by_hand_symmetric() {
        let anchors = [
            v(2.0, 2.0, 0.0),
            v(-2.0, 2.0, 0.0),
            v(-2.0, -2.0, 0.0),
            v(2.0, -2.0, 0.0),
        ];
        let dims = Dims::Two { tag_height_m: 0.0 };
        let fit = nlls(&anchors, &[3.0; 4], None, v(0.3, -0.2, 7.0), dims).unwrap();
        assert!(fit.converged);
        assert_relative_eq!(fit.position, v(0.0, 0.0, 0.0), epsilon = 1e-8);
        assert_relative_eq!(fit.rms_residual_m, 3.0 - 8f64.sqrt(), epsilon = 1e-9);
        assert!(fit.iterations >= 1);
    }

    /// Two anchors 10 m apart with ranges 4 and 5 that do not meet: on the axis the cost is
    /// w1 (4 - x)^2 + w2 (x - 5)^2, minimised at x = (4 w1 + 5 w2) / (w1 + w2) = 19/4 for
    /// weights (1, 3); off the axis both distances grow, so y = 0.
    #[test]
    fn nlls_by_hand_weighted() {
        let anchors = [v(0.0, 0.0, 0.0), v(10.0, 0.0, 0.0)];
        let dims = Dims::Two { tag_height_m: 0.0 };
        let fit = nlls(
            &anchors,
            &[4.0, 5.0],
            Some(&[1.0, 3.0]),
            v(3.0, 1.0, 0.0),
            dims,
        )
        .unwrap();
        assert!(fit.converged);
        assert_relative_eq!(fit.position, v(4.75, 0.0, 0.0), epsilon = 1e-7);
        // Unweighted residuals 4 - 4.75 and 5 - 5.25: rms sqrt((0.5625 + 0.0625) / 2).
        assert_relative_eq!(fit.rms_residual_m, (0.3125f64).sqrt(), epsilon = 1e-7);
        let fit = nlls(&anchors, &[4.0, 5.0], None, v(3.0, 1.0, 0.0), dims).unwrap();
        assert_relative_eq!(fit.position, v(4.5, 0.0, 0.0), epsilon = 1e-7);
    }

    #[test]
    fn nlls_keeps_the_side_of_its_start_with_collinear_anchors() {
        // A corridor along x: the mirror images across the line are both exact.
        let anchors = [v(0.0, 0.0, 2.0), v(5.0, 0.0, 2.0), v(10.0, 0.0, 2.0)];
        let truth = v(3.0, 1.5, 0.0);
        let r = ranges(&anchors, &truth);
        let dims = Dims::Two { tag_height_m: 0.0 };
        let fit = nlls(&anchors, &r, None, v(2.0, 1.0, 0.0), dims).unwrap();
        assert_relative_eq!(fit.position, truth, epsilon = 1e-7);
        let fit = nlls(&anchors, &r, None, v(2.0, -1.0, 0.0), dims).unwrap();
        assert_relative_eq!(fit.position, v(3.0, -1.5, 0.0), epsilon = 1e-7);
    }

    #[test]
    fn snapshot_solves_the_ceiling_in_2d_and_3d() {
        let anchors = ceiling();
        let truth = v(1.0, 2.0, 1.0);
        let r = ranges(&anchors, &truth);
        let fit = snapshot(&anchors, &r, None, Dims::Three, Side::Below).unwrap();
        assert!(fit.converged);
        assert_relative_eq!(fit.position, truth, epsilon = 1e-7);
        assert!(fit.rms_residual_m < 1e-9);
        let fit = snapshot(&anchors, &r, None, Dims::Three, Side::Above).unwrap();
        assert_relative_eq!(fit.position, v(1.0, 2.0, 5.0), epsilon = 1e-7);
        let fit = snapshot(
            &anchors,
            &r,
            None,
            Dims::Two { tag_height_m: 1.0 },
            Side::Below,
        )
        .unwrap();
        assert_relative_eq!(fit.position, truth, epsilon = 1e-7);
    }

    #[test]
    fn thin_layout_is_resolved_by_side() {
        // Ceiling mounts within 3 cm of 3 m over 8 m (thin: the spread in z is 0.5 % of that in
        // x), noisy ranges.
        let anchors = [
            v(0.0, 0.0, 3.0),
            v(8.0, 0.0, 3.03),
            v(0.0, 8.0, 2.98),
            v(8.0, 8.0, 3.01),
        ];
        let truth = v(2.0, 5.0, 1.0);
        let noise = [0.05, -0.04, 0.03, -0.02];
        let r: Vec<f64> = ranges(&anchors, &truth)
            .iter()
            .zip(noise)
            .map(|(r, e)| r + e)
            .collect();
        let below = snapshot(&anchors, &r, None, Dims::Three, Side::Below).unwrap();
        assert!((below.position - truth).norm() < 0.5, "{below:?}");
        let above = snapshot(&anchors, &r, None, Dims::Three, Side::Above).unwrap();
        assert!(above.position.z > 4.0, "{above:?}");
        let x = direct_inverse(&anchors, &r, Side::Below).unwrap();
        assert!((x - truth).norm() < 0.5, "{x:?}");
    }

    #[test]
    fn degenerate_inputs_return_their_errors() {
        let anchors = ceiling();
        let r = [3.0, 17f64.sqrt(), 3.0, 17f64.sqrt()];
        let two = Dims::Two { tag_height_m: 0.0 };
        // Too few.
        assert_eq!(
            direct_inverse(&anchors[..2], &r[..2], Side::Below),
            Err(SolveError::TooFewAnchors { needed: 3, got: 2 })
        );
        assert_eq!(
            linear_3d(&anchors[..3], &r[..3]),
            Err(SolveError::TooFewAnchors { needed: 4, got: 3 })
        );
        assert_eq!(
            linear_2d(&anchors[..2], &r[..2], 0.0),
            Err(SolveError::TooFewAnchors { needed: 3, got: 2 })
        );
        assert_eq!(
            nlls(&anchors[..2], &r[..2], None, Vector3::zeros(), Dims::Three),
            Err(SolveError::TooFewAnchors { needed: 3, got: 2 })
        );
        assert_eq!(
            snapshot(&anchors[..2], &r[..2], None, two, Side::Below),
            Err(SolveError::TooFewAnchors { needed: 3, got: 2 })
        );
        // Mismatched lengths.
        assert_eq!(
            direct_inverse(&anchors, &r[..3], Side::Below),
            Err(SolveError::LengthMismatch)
        );
        assert_eq!(
            nlls(&anchors, &r, Some(&[1.0; 3]), Vector3::zeros(), Dims::Three),
            Err(SolveError::LengthMismatch)
        );
        assert_eq!(
            linear_2d(&anchors, &r[..3], 0.0),
            Err(SolveError::LengthMismatch)
        );
        // NaN and infinity anywhere.
        let mut bad = r;
        bad[1] = f64::NAN;
        assert_eq!(
            direct_inverse(&anchors, &bad, Side::Below),
            Err(SolveError::NotFinite)
        );
        assert_eq!(linear_2d(&anchors, &bad, 0.0), Err(SolveError::NotFinite));
        assert_eq!(
            snapshot(&anchors, &bad, None, Dims::Three, Side::Below),
            Err(SolveError::NotFinite)
        );
        let mut bad_anchors = anchors.clone();
        bad_anchors[0].x = f64::INFINITY;
        assert_eq!(linear_3d(&bad_anchors, &r), Err(SolveError::NotFinite));
        assert_eq!(
            nlls(&anchors, &r, None, v(f64::NAN, 0.0, 0.0), Dims::Three),
            Err(SolveError::NotFinite)
        );
        assert_eq!(
            linear_2d(&anchors, &r, f64::NAN),
            Err(SolveError::NotFinite)
        );
        // Overflowing ranges are finite input but not a finite solution.
        assert_eq!(
            direct_inverse(&anchors, &[1e200; 4], Side::Below),
            Err(SolveError::NotFinite)
        );
        // Negative ranges and bad weights.
        let mut neg = r;
        neg[2] = -1.0;
        assert_eq!(
            direct_inverse(&anchors, &neg, Side::Below),
            Err(SolveError::NegativeRange {
                index: 2,
                range_m: -1.0
            })
        );
        assert_eq!(
            nlls(
                &anchors,
                &r,
                Some(&[1.0, 0.0, 1.0, 1.0]),
                Vector3::zeros(),
                Dims::Three
            ),
            Err(SolveError::InvalidWeight {
                index: 1,
                weight: 0.0
            })
        );
        // Collinear (3-D) and collinear in x-y (2-D).
        let line = [
            v(0.0, 0.0, 3.0),
            v(1.0, 1.0, 3.0),
            v(2.0, 2.0, 3.0),
            v(3.0, 3.0, 3.0),
        ];
        assert_eq!(
            direct_inverse(&line, &r, Side::Below),
            Err(SolveError::Collinear)
        );
        assert_eq!(linear_3d(&line, &r), Err(SolveError::Collinear));
        assert_eq!(
            snapshot(&line, &r, None, Dims::Three, Side::Below),
            Err(SolveError::Collinear)
        );
        let wall = [
            v(0.0, 0.0, 1.0),
            v(0.0, 4.0, 1.0),
            v(0.0, 0.0, 3.0),
            v(0.0, 4.0, 3.0),
        ];
        assert_eq!(linear_2d(&wall, &r, 0.0), Err(SolveError::Collinear));
        assert_eq!(
            snapshot(&wall, &r, None, two, Side::Below),
            Err(SolveError::Collinear)
        );
        let same = [v(1.0, 1.0, 1.0); 4];
        assert_eq!(
            direct_inverse(&same, &r, Side::Below),
            Err(SolveError::Collinear)
        );
        // Coplanar for linear_3d; vertical plane for side selection.
        assert_eq!(linear_3d(&anchors, &r), Err(SolveError::Coplanar));
        assert_eq!(
            direct_inverse(&wall, &r, Side::Below),
            Err(SolveError::CoplanarNoSide)
        );
        assert_eq!(
            snapshot(&wall, &r, None, Dims::Three, Side::Above),
            Err(SolveError::CoplanarNoSide)
        );
        // ... but the raw candidates of a wall exist: mirror images across x = 0.
        let truth = v(2.0, 1.0, 1.5);
        let [a, b] = direct_inverse_candidates(&wall, &ranges(&wall, &truth)).unwrap();
        let (front, back) = if a.x > b.x { (a, b) } else { (b, a) };
        assert_relative_eq!(front, truth, epsilon = 1e-9);
        assert_relative_eq!(back, v(-2.0, 1.0, 1.5), epsilon = 1e-9);
        // Messages are readable.
        assert_eq!(
            SolveError::TooFewAnchors { needed: 3, got: 2 }.to_string(),
            "need at least 3 anchors, got 2"
        );
    }

    /// Anchor layouts spanning three dimensions (thickness at least 10 % of the extent, so
    /// the residual test is not at the edge of the thin tolerance) and well conditioned.
    fn solid_layout() -> impl Strategy<Value = Vec<Vector3<f64>>> {
        prop::collection::vec((-10.0..10.0f64, -10.0..10.0f64, 0.0..6.0f64), 4..9)
            .prop_map(|ps| {
                ps.into_iter()
                    .map(|(x, y, z)| v(x, y, z))
                    .collect::<Vec<_>>()
            })
            .prop_filter("solid", |a| {
                Layout::of(a).is_ok_and(|l| l.variance[2] >= 0.01 * l.variance[0])
            })
    }

    /// Ceiling layouts: every anchor at the same height, well spread in x-y.
    fn ceiling_layout() -> impl Strategy<Value = (Vec<Vector3<f64>>, f64)> {
        (
            prop::collection::vec((-10.0..10.0f64, -10.0..10.0f64), 3..9),
            2.0..6.0f64,
        )
            .prop_map(|(ps, h)| {
                (
                    ps.into_iter().map(|(x, y)| v(x, y, h)).collect::<Vec<_>>(),
                    h,
                )
            })
            .prop_filter("spread", |(a, _)| {
                Layout::of(a)
                    .is_ok_and(|l| l.variance[1] >= 0.05 * l.variance[0] && l.variance[1] > 1.0)
            })
    }

    fn tag() -> impl Strategy<Value = Vector3<f64>> {
        (-8.0..8.0f64, -8.0..8.0f64, 0.0..6.0f64).prop_map(|(x, y, z)| v(x, y, z))
    }

    proptest! {
        #[test]
        fn noise_free_solid_layouts_give_the_truth(anchors in solid_layout(), truth in tag(), seed in 0usize..1000) {
            // Gauss-Newton is local: started 0.45 m off, a tag much closer than that to an
            // anchor (where the range surface bends sharply) can converge to a nearby local
            // minimum with a nonzero residual (a found case: 0.27 m from an anchor, 4.5 cm
            // RMS). Real tags are not within a metre of a ceiling or wall anchor.
            prop_assume!(anchors.iter().all(|a| (a - truth).norm() > 1.0));
            let r = ranges(&anchors, &truth);
            let tol = 1e-6;
            prop_assert!((direct_inverse(&anchors, &r, Side::Below).unwrap() - truth).norm() < tol);
            prop_assert!((linear_3d(&anchors, &r).unwrap() - truth).norm() < tol);
            let fit = snapshot(&anchors, &r, None, Dims::Three, Side::Below).unwrap();
            prop_assert!((fit.position - truth).norm() < tol, "{:?}", fit);
            let start = truth + v(0.3, -0.2, 0.25);
            let fit = nlls(&anchors, &r, None, start, Dims::Three).unwrap();
            prop_assert!(fit.converged && (fit.position - truth).norm() < tol, "{:?}", fit);
            // 2-D at the known height.
            let two = Dims::Two { tag_height_m: truth.z };
            prop_assert!((linear_2d(&anchors, &r, truth.z).unwrap() - truth).norm() < tol);
            let fit = snapshot(&anchors, &r, None, two, Side::Below).unwrap();
            prop_assert!((fit.position - truth).norm() < tol, "{:?}", fit);
            // Anchor order does not matter.
            let mut order: Vec<usize> = (0..anchors.len()).collect();
            order.rotate_left(seed % anchors.len());
            order.swap(0, seed % anchors.len());
            let pa: Vec<_> = order.iter().map(|&i| anchors[i]).collect();
            let pr: Vec<_> = order.iter().map(|&i| r[i]).collect();
            let noisy: Vec<f64> = r.iter().enumerate().map(|(i, r)| r + 0.01 * ((i * 7 + seed) % 5) as f64).collect();
            let pn: Vec<_> = order.iter().map(|&i| noisy[i]).collect();
            prop_assert!((direct_inverse(&pa, &pr, Side::Below).unwrap() - truth).norm() < tol);
            let a = linear_3d(&anchors, &noisy).unwrap();
            let b = linear_3d(&pa, &pn).unwrap();
            prop_assert!((a - b).norm() < 1e-9);
            let a = linear_2d(&anchors, &noisy, 1.0).unwrap();
            let b = linear_2d(&pa, &pn, 1.0).unwrap();
            prop_assert!((a - b).norm() < 1e-9);
            let a = snapshot(&anchors, &noisy, None, Dims::Three, Side::Below).unwrap();
            let b = snapshot(&pa, &pn, None, Dims::Three, Side::Below).unwrap();
            prop_assert!((a.position - b.position).norm() < 1e-6);
        }

        #[test]
        fn noise_free_ceiling_layouts_give_both_mirrors((anchors, h) in ceiling_layout(), truth in tag(), weights in prop::collection::vec(0.5..2.0f64, 8)) {
            prop_assume!((truth.z - h).abs() > 0.2);
            let r = ranges(&anchors, &truth);
            let mirror = v(truth.x, truth.y, 2.0 * h - truth.z);
            let (low, high) = if truth.z < h { (truth, mirror) } else { (mirror, truth) };
            let tol = 1e-6;
            let [a, b] = direct_inverse_candidates(&anchors, &r).unwrap();
            prop_assert!((a - low).norm() < tol && (b - high).norm() < tol, "{a:?} {b:?}");
            prop_assert!((direct_inverse(&anchors, &r, Side::Below).unwrap() - low).norm() < tol);
            prop_assert!((direct_inverse(&anchors, &r, Side::Above).unwrap() - high).norm() < tol);
            let w = &weights[..anchors.len()];
            let fit = snapshot(&anchors, &r, Some(w), Dims::Three, Side::Below).unwrap();
            prop_assert!((fit.position - low).norm() < tol, "{fit:?}");
            let fit = snapshot(&anchors, &r, Some(w), Dims::Three, Side::Above).unwrap();
            prop_assert!((fit.position - high).norm() < tol, "{fit:?}");
            let coplanar = matches!(
                linear_3d(&anchors, &r),
                Err(SolveError::Coplanar | SolveError::TooFewAnchors { .. })
            );
            prop_assert!(coplanar);
            let two = Dims::Two { tag_height_m: truth.z };
            prop_assert!((linear_2d(&anchors, &r, truth.z).unwrap() - truth).norm() < tol);
            let fit = snapshot(&anchors, &r, Some(w), two, Side::Below).unwrap();
            prop_assert!((fit.position - truth).norm() < tol, "{fit:?}");
        }

        #[test]
        fn solvers_never_return_nan(
            (anchors, r) in (0usize..7).prop_flat_map(|n| (
                prop::collection::vec((-1e3..1e3f64, -1e3..1e3f64, -1e3..1e3f64), n),
                prop::collection::vec(0.0..1e4f64, n),
            )),
            flat in any::<bool>(),
        ) {
            let anchors: Vec<_> = anchors.into_iter().map(|(x, y, z)| v(x, y, if flat { 0.0 } else { z })).collect();
            let ok = |x: &Vector3<f64>| x.iter().all(|c| c.is_finite());
            if let Ok(x) = direct_inverse(&anchors, &r, Side::Below) { prop_assert!(ok(&x)); }
            if let Ok(x) = linear_2d(&anchors, &r, 0.0) { prop_assert!(ok(&x)); }
            if let Ok(x) = linear_3d(&anchors, &r) { prop_assert!(ok(&x)); }
            if let Ok(f) = snapshot(&anchors, &r, None, Dims::Three, Side::Below) {
                prop_assert!(ok(&f.position) && f.rms_residual_m.is_finite());
            }
        }
    }
}
