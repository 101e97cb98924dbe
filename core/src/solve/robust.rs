//! Robust (re-)acquisition: a snapshot fix from one epoch of ranges of which some are NLOS
//! (`nlos-tracking.md` §5).
//!
//! This module owns [`robust_snapshot`], its options, its result and its errors. Where
//! [`snapshot`](super::snapshot) fits every range as if it were line of sight, so that one or two
//! ranges that are 1-2 m too long drag the fix (or tip it to a mirror image), this solver
//! gives each range a choice between two explanations and takes the cheaper one:
//!
//! ```text
//! cost(x) = sum_j min( r_j^2 / sigma_j^2 ,  c_N + d(r_j, [lo_j, hi_j])^2 / sigma_j^2 )
//! r_j     = y_j - |p(x) - a_j|
//! ```
//!
//! The first branch is LOS (the residual is noise); the second is NLOS: the range is the true
//! distance plus a positive excess in `[lo_j, hi_j]`, so the residual is free anywhere in the
//! interval (`d` is its distance from the interval, 0 inside) at the fixed price `c_N`. The
//! cost is not convex, so the solver starts from a grid over the floor (the anchors' bounding
//! box without bounds), from the linear least-squares solution and from any caller-supplied
//! starts (the filter's last position), refines each by a Levenberg-Marquardt iteration on the
//! cost and keeps the cheapest. Each iteration relabels every range by the cheaper branch at
//! the current point and solves the weighted least squares with the NLOS ranges' residual
//! target moved to the interval's nearest point; a start has converged when a step no longer
//! moves the point (so the labels no longer change either).
//!
//! Nothing here allocates: labels are a bit set ([`Labels`], at most 64 ranges) and the
//! normal equations are 3x3 static matrices, as in the parent module.

use belfry_proto::Bounds;
use nalgebra::{Matrix2, Matrix3, Vector3};

use super::{Layout, Side, SolveError, check_inputs, finite, linear_2d, linear_3d_with};
use crate::Dims;

/// The default NLOS price `c_N` *(choice)*: an NLOS label costs as much as a 2-sigma LOS
/// residual, so a range is called NLOS only when its residual is positive and beyond about
/// 2 sigma. The likelihood of the mixture gives the same order: with NLOS probability p and a
/// uniform excess of width w, the difference of the two branches' negative log-likelihoods
/// is `2 ln(w / (sigma sqrt(2 pi))) + 2 ln((1 - p) / p)`, 5.5 for UWB (sigma 0.1 m,
/// w = 1.7 m, p = 0.3). A lower price lets a wrong point explain more ranges away; a higher
/// one lets the NLOS ranges drag the fix like plain least squares.
pub const DEFAULT_NLOS_COST: f64 = 4.0;

/// The default start grid, columns x rows over the floor bounds: 20 starts, about one per
/// 8 m x 6 m on a 40 m x 25 m floor, closer than the spacing of the cost's basins there.
pub const DEFAULT_GRID: [usize; 2] = [5, 4];

/// The most ranges one solve takes (the labels are a 64-bit set).
pub const MAX_RANGES: usize = 64;

/// The most starts one solve refines (grid plus caller's): a bound on its running time.
pub const MAX_STARTS: usize = 1024;

/// Default iteration limit per start; a grid start takes 6-8 on the benchmark's epoch.
const DEFAULT_MAX_ITERATIONS: usize = 50;
/// A step that moves the point less than this (metres) ends a start: far below the noise of
/// any ranging technology, and the iteration is quadratic near a minimum, so a tighter
/// tolerance costs a step and buys nothing.
const STEP_TOL_M: f64 = 1e-7;
/// Relative gradient at which a start has converged, against `sum_j max(y_j, 1 m) / sigma_j^2`.
const GRADIENT_TOL: f64 = 1e-12;
/// Initial damping relative to the largest diagonal of the normal matrix (Nielsen's tau). A
/// grid start is far from its minimum, so start with more damping than `nlls` does.
const INITIAL_DAMPING: f64 = 1e-2;
/// Two minima closer than this (metres) are the same when checking the mirror side.
const SIDE_SLACK_M: f64 = 1e-6;

/// The NLOS excess interval of one range, metres: an NLOS range is `true + e` with `e` in
/// `[lo_m, hi_m]`, `0 <= lo_m <= hi_m`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExcessInterval {
    /// Smallest excess, metres.
    pub lo_m: f64,
    /// Largest excess, metres.
    pub hi_m: f64,
}

impl ExcessInterval {
    /// The interval `[lo_m, hi_m]` (unchecked; [`robust_snapshot`] checks it).
    #[must_use]
    pub const fn new(lo_m: f64, hi_m: f64) -> Self {
        Self { lo_m, hi_m }
    }

    /// The point of the interval nearest to `r`.
    #[must_use]
    pub fn nearest_m(&self, r_m: f64) -> f64 {
        r_m.clamp(self.lo_m, self.hi_m)
    }

    /// Variance of an excess uniform on the interval, `(hi - lo)^2 / 12`, m^2: what an NLOS
    /// range adds to its noise when it is kept as information (spec §2).
    #[must_use]
    pub fn variance_m2(&self) -> f64 {
        (self.hi_m - self.lo_m).powi(2) / 12.0
    }
}

/// How the solver explained one range.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RangeLabel {
    /// Line of sight: the residual is noise.
    Los,
    /// Not line of sight: the residual is a positive excess (in or near its interval).
    Nlos,
}

/// The labels of an epoch's ranges, in input order: a bit set, so that the result is `Copy`
/// and the solve allocates nothing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Labels {
    /// Bit j set: range j is NLOS.
    nlos: u64,
    /// Number of ranges.
    len: usize,
}

impl Labels {
    /// All `len` ranges LOS.
    pub(super) fn all_los(len: usize) -> Self {
        Self { nlos: 0, len }
    }

    pub(super) fn set_nlos(&mut self, j: usize) {
        self.nlos |= 1 << j;
    }

    /// Number of ranges labelled.
    #[must_use]
    pub fn len(&self) -> usize {
        self.len
    }

    /// No ranges.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The label of range `j`, `None` past the end.
    #[must_use]
    pub fn get(&self, j: usize) -> Option<RangeLabel> {
        (j < self.len).then(|| {
            if self.nlos >> j & 1 == 1 {
                RangeLabel::Nlos
            } else {
                RangeLabel::Los
            }
        })
    }

    /// Whether range `j` is labelled NLOS (`false` past the end).
    #[must_use]
    pub fn is_nlos(&self, j: usize) -> bool {
        self.get(j) == Some(RangeLabel::Nlos)
    }

    /// The labels in input order.
    pub fn iter(&self) -> impl Iterator<Item = RangeLabel> + '_ {
        (0..self.len).filter_map(|j| self.get(j))
    }

    /// Number of NLOS ranges.
    #[must_use]
    pub fn nlos_count(&self) -> usize {
        self.nlos.count_ones() as usize
    }

    /// Number of LOS ranges.
    #[must_use]
    pub fn los_count(&self) -> usize {
        self.len - self.nlos_count()
    }
}

/// The knobs of [`robust_snapshot`]. [`RobustOptions::new`] gives the defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobustOptions {
    /// 2-D at a known tag height, or 3-D.
    pub dims: Dims,
    /// The floor, metres: the starts are spread over it and every point the solver visits is
    /// clamped into it (x and y only). `None`: the starts are spread over the anchors' x-y
    /// bounding box and nothing is clamped.
    pub bounds: Option<Bounds>,
    /// Start grid, columns (x) by rows (y), at the cells' centres. `[0, 0]` uses only the
    /// linear start and the caller's.
    pub grid: [usize; 2],
    /// `c_N`, the price of an NLOS label (dimensionless, in squared sigmas); see
    /// [`DEFAULT_NLOS_COST`].
    pub nlos_cost: f64,
    /// 3-D with (nearly) coplanar anchors: which mirror image to keep ([`Side::Below`]: the
    /// tag below ceiling anchors). Ignored in 2-D and for anchors that span three dimensions.
    pub side: Side,
    /// Iteration limit per start.
    pub max_iterations: usize,
}

impl RobustOptions {
    /// The defaults for `dims`: no bounds, a [`DEFAULT_GRID`], [`DEFAULT_NLOS_COST`],
    /// [`Side::Below`], 50 iterations per start.
    #[must_use]
    pub fn new(dims: Dims) -> Self {
        Self {
            dims,
            bounds: None,
            grid: DEFAULT_GRID,
            nlos_cost: DEFAULT_NLOS_COST,
            side: Side::Below,
            max_iterations: DEFAULT_MAX_ITERATIONS,
        }
    }

    /// These options with the floor `bounds`.
    #[must_use]
    pub fn with_bounds(self, bounds: Bounds) -> Self {
        Self {
            bounds: Some(bounds),
            ..self
        }
    }
}

/// The result of [`robust_snapshot`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobustFit {
    /// The estimate, metres (for 2-D, z is the tag height), inside the bounds if any.
    pub position: Vector3<f64>,
    /// The robust cost at `position` (dimensionless: squared sigmas plus `c_N` per NLOS
    /// label). With every range LOS it is chi-square with `n - d` degrees of freedom.
    pub cost: f64,
    /// Each range's label at `position`.
    pub labels: Labels,
    /// Number of LOS ranges (`labels.los_count()`).
    pub los_count: usize,
    /// Iterations of the winning start.
    pub iterations: usize,
    /// Whether the winning start converged (a step stopped moving the point, or the gradient
    /// vanished) before the iteration limit.
    pub converged: bool,
    /// How many starts were refined.
    pub starts: usize,
    /// Approximate covariance of `position`, m^2: the inverse of the Gauss-Newton normal
    /// matrix `sum_j H_j^T H_j / s_j^2` with `s_j^2 = sigma_j^2` for LOS ranges and
    /// `sigma_j^2 + (hi_j - lo_j)^2 / 12` for NLOS ones (an NLOS range still tells where the
    /// tag is, to within its excess's spread). For 2-D the z row and column are zero. It is
    /// local: it knows nothing of the clamp or of other minima.
    pub covariance_m2: Matrix3<f64>,
}

/// Why a robust solve failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RobustError {
    /// An input or geometry error shared with the other snapshot solvers (too few ranges,
    /// lengths, NaN or infinity, a negative range, collinear anchors, a vertical plane).
    #[error(transparent)]
    Solve(#[from] SolveError),
    /// More ranges than [`MAX_RANGES`].
    #[error("at most {MAX_RANGES} ranges, got {got}")]
    TooManyRanges {
        /// How many were given.
        got: usize,
    },
    /// A range's noise standard deviation is not positive.
    #[error("sigma {index} must be positive, is {sigma_m} m")]
    InvalidSigma {
        /// Position of the range in the input.
        index: usize,
        /// The offending value, metres.
        sigma_m: f64,
    },
    /// A range's excess interval is not `0 <= lo <= hi`.
    #[error("excess interval {index} must satisfy 0 <= lo <= hi, is [{lo_m}, {hi_m}] m")]
    InvalidExcess {
        /// Position of the range in the input.
        index: usize,
        /// The interval's lower end, metres.
        lo_m: f64,
        /// The interval's upper end, metres.
        hi_m: f64,
    },
    /// `c_N` is not a positive finite number.
    #[error("the NLOS cost must be positive and finite, is {0}")]
    InvalidNlosCost(f64),
    /// The bounds are not finite or are reversed.
    #[error("bounds must be finite with xmin <= xmax and ymin <= ymax")]
    InvalidBounds,
    /// No start at all, or more than [`MAX_STARTS`].
    #[error("{got} starts: need at least one and at most {MAX_STARTS}")]
    InvalidStarts {
        /// Grid starts plus the caller's (saturating).
        got: usize,
    },
    /// The normal matrix at the solution is singular: the ranges do not determine the
    /// position there (for 2-D, a tag at an anchor's foot with the others in line).
    #[error("the position is not determined at the solution (singular normal matrix)")]
    Undetermined,
}

/// One epoch's ranges and their models, checked.
#[derive(Debug, Clone, Copy)]
struct Problem<'a> {
    anchors: &'a [Vector3<f64>],
    ranges_m: &'a [f64],
    sigmas_m: &'a [f64],
    excess: &'a [ExcessInterval],
    nlos_cost: f64,
    /// `Some(h)` for 2-D at tag height h.
    tag_height_m: Option<f64>,
    bounds: Option<Bounds>,
}

/// The cost, labels and normal equations at one point.
#[derive(Debug, Clone, Copy)]
struct Eval {
    cost: f64,
    labels: Labels,
    jtj: Matrix3<f64>,
    g: Vector3<f64>,
}

/// One refined start.
#[derive(Debug, Clone, Copy)]
struct Refined {
    x: Vector3<f64>,
    eval: Eval,
    iterations: usize,
    converged: bool,
}

impl Problem<'_> {
    /// `x` clamped to the bounds, at the tag height for 2-D.
    fn project(&self, mut x: Vector3<f64>) -> Vector3<f64> {
        if let Some(b) = self.bounds {
            x.x = x.x.clamp(b.xmin, b.xmax);
            x.y = x.y.clamp(b.ymin, b.ymax);
        }
        if let Some(h) = self.tag_height_m {
            x.z = h;
        }
        x
    }

    fn evaluate(&self, x: &Vector3<f64>) -> Eval {
        let mut cost = 0.0;
        let mut labels = Labels::all_los(self.anchors.len());
        let mut jtj = Matrix3::zeros();
        let mut g = Vector3::zeros();
        for (j, (a, &y)) in self.anchors.iter().zip(self.ranges_m).enumerate() {
            let w = 1.0 / (self.sigmas_m[j] * self.sigmas_m[j]);
            let d = x - a;
            let dist = d.norm();
            let r = y - dist;
            let los = r * r * w;
            // The residual left after the NLOS branch has taken what its interval allows.
            let rest = r - self.excess[j].nearest_m(r);
            let nlos = self.nlos_cost + rest * rest * w;
            // Ties go to LOS: an NLOS label must be earned.
            let (target, flat) = if nlos < los {
                labels.set_nlos(j);
                cost += nlos;
                (rest, rest == 0.0)
            } else {
                cost += los;
                (r, false)
            };
            // Inside its interval an NLOS range's cost is flat: no gradient and no curvature,
            // so it must not stiffen the step either (the damping keeps the step defined).
            if dist > 0.0 && !flat {
                let mut h = d / dist;
                if self.tag_height_m.is_some() {
                    h.z = 0.0;
                }
                jtj += h * h.transpose() * w;
                g += h * (w * target);
            }
        }
        Eval {
            cost,
            labels,
            jtj,
            g,
        }
    }

    /// Levenberg-Marquardt on the robust cost from `start` (projected into the bounds), with
    /// the labels re-chosen at every point evaluated.
    fn refine(&self, start: Vector3<f64>, max_iterations: usize) -> Refined {
        let two_d = self.tag_height_m.is_some();
        let gradient_scale: f64 = self
            .ranges_m
            .iter()
            .zip(self.sigmas_m)
            .map(|(&y, &s)| y.max(1.0) / (s * s))
            .sum();
        let mut x = self.project(start);
        let mut eval = self.evaluate(&x);
        let mut mu = (INITIAL_DAMPING * eval.jtj.diagonal().max()).max(f64::MIN_POSITIVE.sqrt());
        let mut nu = 2.0;
        let mut converged = false;
        let mut iterations = 0;
        while iterations < max_iterations {
            if eval.g.amax() <= GRADIENT_TOL * gradient_scale {
                converged = true;
                break;
            }
            iterations += 1;
            let mut m = eval.jtj + Matrix3::identity() * mu;
            if two_d {
                m[(2, 2)] = 1.0;
            }
            let Some(chol) = m.cholesky() else {
                mu *= nu;
                nu *= 2.0;
                continue;
            };
            let step = chol.solve(&eval.g);
            let x_new = self.project(x + step);
            // Also ends a start pinned against a wall: the clamp undoes the step.
            if (x_new - x).norm() <= STEP_TOL_M {
                converged = true;
                break;
            }
            let eval_new = self.evaluate(&x_new);
            if eval_new.cost < eval.cost {
                // Gain against the reduction the (unclamped, fixed-label) model predicted.
                let predicted = step.dot(&(step * mu + eval.g));
                let gain = if predicted > 0.0 {
                    (eval.cost - eval_new.cost) / predicted
                } else {
                    0.0
                };
                x = x_new;
                eval = eval_new;
                mu *= (1.0 - (2.0 * gain - 1.0).powi(3)).clamp(1.0 / 3.0, 2.0);
                nu = 2.0;
            } else {
                mu *= nu;
                nu *= 2.0;
            }
            if !mu.is_finite() {
                // No step, however short, lowers the cost: a minimum to rounding.
                converged = true;
                break;
            }
        }
        Refined {
            x,
            eval,
            iterations,
            converged,
        }
    }

    /// `sum_j H_j^T H_j / s_j^2` at `x` with the given labels (see [`RobustFit`]).
    fn information(&self, x: &Vector3<f64>, labels: &Labels) -> Matrix3<f64> {
        let mut info = Matrix3::zeros();
        for (j, a) in self.anchors.iter().enumerate() {
            let d = x - a;
            let dist = d.norm();
            if dist <= 0.0 {
                continue;
            }
            let mut h = d / dist;
            if self.tag_height_m.is_some() {
                h.z = 0.0;
            }
            let mut s2 = self.sigmas_m[j] * self.sigmas_m[j];
            if labels.is_nlos(j) {
                s2 += self.excess[j].variance_m2();
            }
            info += h * h.transpose() / s2;
        }
        info
    }

    fn covariance(&self, x: &Vector3<f64>, labels: &Labels) -> Result<Matrix3<f64>, RobustError> {
        let info = self.information(x, labels);
        let mut cov = Matrix3::zeros();
        if self.tag_height_m.is_some() {
            let m2: Matrix2<f64> = info.fixed_view::<2, 2>(0, 0).into_owned();
            let inv = m2.cholesky().ok_or(RobustError::Undetermined)?.inverse();
            cov.fixed_view_mut::<2, 2>(0, 0).copy_from(&inv);
        } else {
            cov = info.cholesky().ok_or(RobustError::Undetermined)?.inverse();
        }
        if cov.iter().all(|v| v.is_finite()) {
            Ok(cov)
        } else {
            Err(RobustError::Undetermined)
        }
    }
}

/// Checks what [`check_inputs`] does not: sigmas, intervals, options, starts.
fn check_robust_inputs(
    ranges_m: &[f64],
    sigmas_m: &[f64],
    excess: &[ExcessInterval],
    starts: &[Vector3<f64>],
    options: &RobustOptions,
) -> Result<(), RobustError> {
    let n = ranges_m.len();
    if sigmas_m.len() != n || excess.len() != n {
        return Err(SolveError::LengthMismatch.into());
    }
    if n > MAX_RANGES {
        return Err(RobustError::TooManyRanges { got: n });
    }
    for (index, &sigma_m) in sigmas_m.iter().enumerate() {
        if !sigma_m.is_finite() {
            return Err(SolveError::NotFinite.into());
        }
        // Also refuses a sigma so small that 1/sigma^2 overflows.
        if sigma_m <= 0.0 || !(1.0 / (sigma_m * sigma_m)).is_finite() {
            return Err(RobustError::InvalidSigma { index, sigma_m });
        }
    }
    for (index, e) in excess.iter().enumerate() {
        if !(e.lo_m.is_finite() && e.hi_m.is_finite()) {
            return Err(SolveError::NotFinite.into());
        }
        if !(0.0 <= e.lo_m && e.lo_m <= e.hi_m) {
            return Err(RobustError::InvalidExcess {
                index,
                lo_m: e.lo_m,
                hi_m: e.hi_m,
            });
        }
    }
    if !(options.nlos_cost.is_finite() && options.nlos_cost > 0.0) {
        return Err(RobustError::InvalidNlosCost(options.nlos_cost));
    }
    if let Some(b) = options.bounds
        && !(b.to_array().iter().all(|v| v.is_finite()) && b.xmin <= b.xmax && b.ymin <= b.ymax)
    {
        return Err(RobustError::InvalidBounds);
    }
    if let Dims::Two { tag_height_m } = options.dims
        && !tag_height_m.is_finite()
    {
        return Err(SolveError::NotFinite.into());
    }
    if starts.iter().any(|s| !finite(s)) {
        return Err(SolveError::NotFinite.into());
    }
    let got = options.grid[0]
        .saturating_mul(options.grid[1])
        .saturating_add(starts.len());
    if got > MAX_STARTS {
        return Err(RobustError::InvalidStarts { got });
    }
    Ok(())
}

/// The anchors' x-y bounding box.
fn anchor_box(anchors: &[Vector3<f64>]) -> Bounds {
    anchors.iter().fold(
        Bounds::from([
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ]),
        |b, a| Bounds {
            xmin: b.xmin.min(a.x),
            ymin: b.ymin.min(a.y),
            xmax: b.xmax.max(a.x),
            ymax: b.ymax.max(a.y),
        },
    )
}

/// The robust cost of `nlos-tracking.md` §5 at `position` (no search, no clamp): what
/// [`robust_snapshot`] minimises, to compare another estimate (a filter's) with its fix.
/// Inputs are as for [`robust_snapshot`]; lengths are not checked beyond the shortest.
#[must_use]
pub fn robust_cost(
    anchors: &[Vector3<f64>],
    ranges_m: &[f64],
    sigmas_m: &[f64],
    excess: &[ExcessInterval],
    position: &Vector3<f64>,
    nlos_cost: f64,
) -> f64 {
    let n = anchors
        .len()
        .min(ranges_m.len())
        .min(sigmas_m.len())
        .min(excess.len());
    let problem = Problem {
        anchors: &anchors[..n],
        ranges_m: &ranges_m[..n],
        sigmas_m: &sigmas_m[..n],
        excess: &excess[..n],
        nlos_cost,
        tag_height_m: None,
        bounds: None,
    };
    problem.evaluate(position).cost
}

/// Robust multi-start snapshot fix from one epoch where NLOS ranges (positive excess) are
/// common (`nlos-tracking.md` §5; the module doc gives the cost).
///
/// - `anchors`, `ranges_m`: as for [`snapshot`](super::snapshot); `sigmas_m`: each range's noise
///   standard deviation; `excess`: each range's NLOS excess interval.
/// - `starts`: extra starts tried besides the grid and the linear solution (for example the
///   filter's last position); for 2-D their z is ignored.
/// - `options`: dimensions, floor bounds, grid, `c_N`, side, iteration limit.
///
/// For 2-D the grid starts sit at the tag height; for 3-D at the anchors' mean height, or,
/// for (nearly) coplanar anchors, on `options.side` of their plane at the depth the ranges
/// imply; a 3-D fit that ends on the other side is mirrored across the plane and refined
/// again. The cheapest refined start wins; its position is inside the bounds, since every
/// point visited is clamped into them.
///
/// # Errors
/// [`SolveError`] (wrapped) for too few ranges (fewer than `d + 1`: with fewer there is no
/// redundancy to tell an NLOS range by, use [`snapshot`](super::snapshot)), mismatched lengths,
/// NaN or infinity anywhere (ranges, anchors, sigmas, intervals, tag height, starts), a
/// negative range, anchors collinear (for 2-D, in the x-y plane) and, for 3-D, anchors in a
/// vertical plane; [`RobustError::TooManyRanges`], [`RobustError::InvalidSigma`],
/// [`RobustError::InvalidExcess`], [`RobustError::InvalidNlosCost`],
/// [`RobustError::InvalidBounds`], [`RobustError::InvalidStarts`] (more than [`MAX_STARTS`]),
/// and [`RobustError::Undetermined`] when the covariance at the solution does not exist.
///
/// # Examples
/// ```
/// use belfry_core::solve::{ExcessInterval, RangeLabel, RobustOptions, robust_snapshot};
/// use belfry_core::{Dims, Vector3};
///
/// let anchors = [
///     Vector3::new(0.0, 0.0, 6.0),
///     Vector3::new(20.0, 0.0, 6.0),
///     Vector3::new(0.0, 15.0, 6.0),
///     Vector3::new(20.0, 15.0, 6.0),
///     Vector3::new(10.0, 7.0, 6.0),
/// ];
/// let tag = Vector3::new(6.0, 4.0, 1.0);
/// let mut ranges: Vec<f64> = anchors.iter().map(|a| (a - tag).norm()).collect();
/// ranges[1] += 1.2; // one NLOS range
/// let sigmas = [0.1; 5];
/// let excess = [ExcessInterval::new(0.3, 2.0); 5];
/// let options = RobustOptions::new(Dims::Two { tag_height_m: 1.0 });
/// let fit = robust_snapshot(&anchors, &ranges, &sigmas, &excess, &[], &options)?;
/// assert!((fit.position - tag).norm() < 1e-6);
/// assert_eq!(fit.labels.get(1), Some(RangeLabel::Nlos));
/// assert_eq!(fit.los_count, 4);
/// # Ok::<(), belfry_core::solve::RobustError>(())
/// ```
pub fn robust_snapshot(
    anchors: &[Vector3<f64>],
    ranges_m: &[f64],
    sigmas_m: &[f64],
    excess: &[ExcessInterval],
    starts: &[Vector3<f64>],
    options: &RobustOptions,
) -> Result<RobustFit, RobustError> {
    check_inputs(anchors, ranges_m, None, options.dims.count() + 1)?;
    check_robust_inputs(ranges_m, sigmas_m, excess, starts, options)?;
    let tag_height_m = match options.dims {
        Dims::Two { tag_height_m } => Some(tag_height_m),
        Dims::Three => None,
    };
    let problem = Problem {
        anchors,
        ranges_m,
        sigmas_m,
        excess,
        nlos_cost: options.nlos_cost,
        tag_height_m,
        bounds: options.bounds,
    };
    // The linear solution is a start (cheap, and right whenever the LOS ranges dominate) and
    // the check of the geometry: it refuses collinear anchors.
    let (linear, plane, start_z) = match tag_height_m {
        Some(h) => (Some(linear_2d(anchors, ranges_m, h)?), None, h),
        None => {
            let layout = Layout::of(anchors)?;
            if layout.thin() && layout.vertical() {
                return Err(SolveError::CoplanarNoSide.into());
            }
            let linear = linear_3d_with(anchors, ranges_m, &layout).ok();
            if layout.thin() {
                let sign = match options.side {
                    Side::Below => -1.0,
                    Side::Above => 1.0,
                };
                // As `snapshot_3d`: the depth below (above) the plane that the mean squared
                // range implies, at least a tenth of the layout's radius.
                let n = anchors.len() as f64;
                let mean_sq = ranges_m.iter().map(|r| r * r).sum::<f64>() / n;
                let spread_sq = layout.variance.iter().sum::<f64>();
                let depth = (mean_sq - spread_sq).max(0.01 * spread_sq).sqrt();
                let z = (layout.centroid + layout.normal * (sign * depth)).z;
                (linear, Some((layout, sign)), z)
            } else {
                (linear, None, layout.centroid.z)
            }
        }
    };
    let [nx, ny] = options.grid;
    let area = options.bounds.unwrap_or_else(|| anchor_box(anchors));
    let grid = (0..ny).flat_map(|iy| {
        (0..nx).map(move |ix| {
            Vector3::new(
                area.xmin + area.width_m() * (ix as f64 + 0.5) / nx as f64,
                area.ymin + area.height_m() * (iy as f64 + 0.5) / ny as f64,
                start_z,
            )
        })
    });
    let mut best: Option<Refined> = None;
    let mut count = 0;
    for start in linear.into_iter().chain(starts.iter().copied()).chain(grid) {
        count += 1;
        let fit = problem.refine(start, options.max_iterations);
        if best.is_none_or(|b| fit.eval.cost < b.eval.cost) {
            best = Some(fit);
        }
    }
    let Some(mut best) = best else {
        return Err(RobustError::InvalidStarts { got: 0 });
    };
    if let Some((layout, sign)) = plane
        && sign * layout.height_above_plane_m(&best.x) < -SIDE_SLACK_M
    {
        // The mirror image of a minimum is (nearly) a minimum for (nearly) coplanar anchors;
        // refine it on the requested side.
        let p = best.x;
        let mirrored = p - layout.normal * (2.0 * layout.height_above_plane_m(&p));
        count += 1;
        best = problem.refine(mirrored, options.max_iterations);
    }
    let Refined {
        x,
        eval,
        iterations,
        converged,
    } = best;
    if !(finite(&x) && eval.cost.is_finite()) {
        return Err(SolveError::NotFinite.into());
    }
    let covariance_m2 = problem.covariance(&x, &eval.labels)?;
    Ok(RobustFit {
        position: x,
        cost: eval.cost,
        labels: eval.labels,
        los_count: eval.labels.los_count(),
        iterations,
        converged,
        starts: count,
        covariance_m2,
    })
}
