//! Snapshot solvers: one epoch of ranges to one position (`positioning.md` §2).
//!
//! This module owns the three methods of the spec and the logic that combines them into a
//! first fix:
//!
//! - [`direct_inverse`] (closed form, 3-D) and its two raw roots [`direct_inverse_candidates`];
//! - [`linear_2d`] and [`linear_3d`], linear least squares by differencing;
//! - [`nlls`], weighted Gauss-Newton with Levenberg-Marquardt damping;
//! - [`snapshot`], the best first fix: a closed-form or linear start refined by [`nlls`], used
//!   by the tracker for first fixes and re-acquisition;
//! - [`robust_snapshot`] (file `robust.rs`), the multi-start fix on a cost that lets each
//!   range be NLOS (a positive excess) at a price, for epochs where NLOS is common.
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

mod robust;
pub use robust::{
    DEFAULT_GRID, DEFAULT_NLOS_COST, ExcessInterval, Labels, MAX_RANGES, MAX_STARTS, RangeLabel,
    RobustError, RobustFit, RobustOptions, robust_cost, robust_snapshot,
};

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
mod robust_tests;
#[cfg(test)]
mod tests;
