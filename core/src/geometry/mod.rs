//! Geometry quality of an anchor layout at a tag position (`positioning.md` §3).
//!
//! This module owns the linearisation `d rho = A dR` and the figures derived from the
//! singular values of the line-of-sight matrix A: the worst-case position error for a given
//! range error, the interval of the position sensitivity, the GDOP and the Cramer-Rao bound.
//! They tell an installer, before any tag moves, how good a layout is at each point of the
//! floor (`belfryd plan`), and they are the yardstick of the accuracy benchmarks.
//!
//! The point `at` is always a full 3-D position; [`Dims`] only selects which coordinates are
//! estimated (for [`Dims::Two`] the x and y columns of A; its `tag_height_m` is not used, the
//! height is `at.z`).
//!
//! [`plan`] applies these figures to a facility's layout (`belfryd plan`, `/api/v1/geometry`).

use nalgebra::{DMatrix, Vector3};
use serde::Serialize;

use crate::Dims;

pub mod plan;
pub mod sight;

pub use plan::{Grid, PlanError, Planner, range_sigma_m};

/// A tag closer to an anchor than this has no defined line of sight to it, metres.
const MIN_RANGE_M: f64 = 1e-9;
/// A smallest singular value below this makes the geometry singular. The rows of A are unit
/// vectors, so s_1 >= 1 and this is also a bound on 1 / condition number: a layout this bad
/// amplifies range errors more than a billion times.
const SINGULAR_TOL: f64 = 1e-9;
/// A tag closer than this to the facility origin has no defined relative sensitivity.
const MIN_POSITION_NORM_M: f64 = 1e-9;

/// Why the geometry cannot be analysed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeometryError {
    /// Fewer anchors than estimated coordinates.
    #[error("need at least {needed} anchors, got {got}")]
    TooFewAnchors {
        /// The estimated coordinates.
        needed: usize,
        /// How many anchors were given.
        got: usize,
    },
    /// The tag is at an anchor: the direction to that anchor is undefined.
    #[error("the tag is at anchor {index}: the line of sight is undefined")]
    TagAtAnchor {
        /// Position of the anchor in the input.
        index: usize,
    },
    /// The smallest singular value is (nearly) zero: some direction of motion does not
    /// change any range to first order (collinear or coplanar anchors, or a tag in their
    /// plane in 3-D).
    #[error("the geometry is singular here (smallest singular value {s_min:e})")]
    Singular {
        /// The smallest singular value.
        s_min: f64,
    },
    /// An anchor position or the tag position is not finite.
    #[error("an anchor or tag position is not a finite number")]
    NotFinite,
    /// `sigmas_m` does not have one entry per anchor.
    #[error("need one range standard deviation per anchor: {anchors} anchors, {sigmas} sigmas")]
    LengthMismatch {
        /// Number of anchors.
        anchors: usize,
        /// Number of standard deviations.
        sigmas: usize,
    },
    /// A range error or standard deviation is negative, zero where it must be positive, or
    /// not finite.
    #[error("`{name}` must be a finite {requirement} number, is {value}")]
    InvalidArgument {
        /// Which argument.
        name: &'static str,
        /// "positive" or "non-negative".
        requirement: &'static str,
        /// The offending value.
        value: f64,
    },
}

/// The geometry figures of a layout at one tag position.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Geometry {
    /// Singular values of the line-of-sight matrix A, descending (dimensionless).
    pub singular_values: Vec<f64>,
    /// `range_error_m * sqrt(n) / s_min`: the largest position error, to first order, when
    /// every range is wrong by at most `range_error_m`, metres.
    pub max_position_error_m: f64,
    /// Lower end of the position sensitivity, `(1/|R|) / (s_1/|rho|)`; `None` (JSON `null`)
    /// at the facility origin, where the relative position error `|dR|/|R|` is undefined.
    /// R is the vector of the estimated coordinates (x, y for 2-D), rho the true ranges.
    pub sensitivity_min: Option<f64>,
    /// Upper end of the position sensitivity, `(1/|R|) / (s_min/|rho|)`; `None` at the origin.
    pub sensitivity_max: Option<f64>,
    /// Geometric dilution of precision, `sqrt(trace((A^T A)^-1))` (dimensionless).
    pub gdop: f64,
    /// Cramer-Rao bound `sigma^2 (A^T A)^-1` for independent range noise of standard
    /// deviation `sigma_m`, m^2, rows and columns in the order x, y (, z).
    pub crlb_covariance: Vec<Vec<f64>>,
}

fn check_positions(anchors: &[Vector3<f64>], at: &Vector3<f64>) -> Result<(), GeometryError> {
    let finite = |v: &Vector3<f64>| v.iter().all(|c| c.is_finite());
    if finite(at) && anchors.iter().all(finite) {
        Ok(())
    } else {
        Err(GeometryError::NotFinite)
    }
}

fn check_scalar(name: &'static str, value: f64, positive: bool) -> Result<(), GeometryError> {
    let ok = value.is_finite() && if positive { value > 0.0 } else { value >= 0.0 };
    if ok {
        Ok(())
    } else {
        Err(GeometryError::InvalidArgument {
            name,
            requirement: if positive { "positive" } else { "non-negative" },
            value,
        })
    }
}

/// The line-of-sight matrix A at `at`: one row per anchor, the unit vector
/// `(a_k - X)^T / rho_k`, with only the x and y columns for [`Dims::Two`].
///
/// The sign convention (towards the anchor) does not matter for anything derived here:
/// `d rho = -A dR` has the same singular values.
///
/// # Errors
/// [`GeometryError::NotFinite`], [`GeometryError::TooFewAnchors`] (fewer than the estimated
/// coordinates), [`GeometryError::TagAtAnchor`].
pub fn line_of_sight_matrix(
    anchors: &[Vector3<f64>],
    at: Vector3<f64>,
    dims: Dims,
) -> Result<DMatrix<f64>, GeometryError> {
    check_positions(anchors, &at)?;
    let d = dims.count();
    if anchors.len() < d {
        return Err(GeometryError::TooFewAnchors {
            needed: d,
            got: anchors.len(),
        });
    }
    let mut a = DMatrix::zeros(anchors.len(), d);
    for (k, anchor) in anchors.iter().enumerate() {
        let los = anchor - at;
        let rho = los.norm();
        if rho < MIN_RANGE_M {
            return Err(GeometryError::TagAtAnchor { index: k });
        }
        for j in 0..d {
            a[(k, j)] = los[j] / rho;
        }
    }
    Ok(a)
}

/// Singular values of A, descending, and the error for a singular one.
fn singular_values(a: &DMatrix<f64>) -> Result<Vec<f64>, GeometryError> {
    let mut s: Vec<f64> = a.singular_values().iter().copied().collect();
    s.sort_by(|x, y| y.total_cmp(x));
    let s_min = s.last().copied().unwrap_or(0.0);
    if s_min.is_finite() && s_min >= SINGULAR_TOL {
        Ok(s)
    } else {
        Err(GeometryError::Singular { s_min })
    }
}

/// `(A^T W A)^-1` for the diagonal weights `w` (all 1 when `None`), after the singularity
/// check (so the Cholesky factorisation of a positive definite matrix cannot fail).
fn inverse_information(a: &DMatrix<f64>, w: Option<&[f64]>) -> Result<DMatrix<f64>, GeometryError> {
    let mut wa = a.clone();
    if let Some(w) = w {
        for (k, mut row) in wa.row_iter_mut().enumerate() {
            row *= w[k];
        }
    }
    let info = a.transpose() * wa;
    info.cholesky()
        .map(|c| c.inverse())
        .ok_or(GeometryError::Singular { s_min: 0.0 })
}

fn to_rows(m: &DMatrix<f64>) -> Vec<Vec<f64>> {
    m.row_iter().map(|r| r.iter().copied().collect()).collect()
}

/// The geometry figures at `at` (spec §3).
///
/// `range_error_m` is the worst-case error e of every range (for the bound
/// `e sqrt(n) / s_min`); `sigma_m` is the standard deviation of independent Gaussian range
/// noise (for the Cramer-Rao bound). See [`Geometry`] for each figure. The sensitivity is
/// reported as `None` at the facility origin rather than failing the whole analysis: the
/// error bound and the GDOP are meaningful there, and a floor grid often contains the origin.
///
/// # Errors
/// As [`line_of_sight_matrix`], [`GeometryError::Singular`] when s_min is below 1e-9, and
/// [`GeometryError::InvalidArgument`] for a negative or non-finite `range_error_m` or
/// `sigma_m`.
pub fn analyze(
    anchors: &[Vector3<f64>],
    at: Vector3<f64>,
    dims: Dims,
    range_error_m: f64,
    sigma_m: f64,
) -> Result<Geometry, GeometryError> {
    check_scalar("range_error_m", range_error_m, false)?;
    check_scalar("sigma_m", sigma_m, false)?;
    let a = line_of_sight_matrix(anchors, at, dims)?;
    let s = singular_values(&a)?;
    let (s_1, s_min) = (s[0], s[s.len() - 1]);
    let n = anchors.len() as f64;
    let max_position_error_m = range_error_m * n.sqrt() / s_min;
    let r_norm = at.rows(0, dims.count()).norm();
    let rho_norm = anchors
        .iter()
        .map(|a| (a - at).norm_squared())
        .sum::<f64>()
        .sqrt();
    let (sensitivity_min, sensitivity_max) = if r_norm >= MIN_POSITION_NORM_M {
        (
            Some(rho_norm / (r_norm * s_1)),
            Some(rho_norm / (r_norm * s_min)),
        )
    } else {
        (None, None)
    };
    let gdop = s.iter().map(|s| s.powi(-2)).sum::<f64>().sqrt();
    let crlb = inverse_information(&a, None)? * sigma_m.powi(2);
    Ok(Geometry {
        singular_values: s,
        max_position_error_m,
        sensitivity_min,
        sensitivity_max,
        gdop,
        crlb_covariance: to_rows(&crlb),
    })
}

/// The worst-case position error, to first order, when range k is wrong by at most its own
/// `errors_m[k]`, metres: `sqrt(n) / s_min(B)` with `B = diag(1 / e_k) A`, the line-of-sight
/// matrix whitened by the errors.
///
/// It is the bound of the estimator that weights each range by `1 / e_k^2` (as the tracker
/// weights ranges by their variance): its error is `dR = B+ diag(1/e) d rho`, and
/// `|diag(1/e) d rho| <= sqrt(n)` when every `|d rho_k| <= e_k`. With every `e_k = e` it is
/// the bound of [`analyze`], `e sqrt(n) / s_min(A)`. Unlike the largest error applied to
/// every anchor, one coarse anchor (CSS) among precise ones (UWB, ultrasonic) loosens the
/// bound only where the precise ones cannot fix the position by themselves.
///
/// # Errors
/// As [`line_of_sight_matrix`], [`GeometryError::LengthMismatch`],
/// [`GeometryError::InvalidArgument`] for an error that is not positive and finite, and
/// [`GeometryError::Singular`] when `s_min(A)` is below 1e-9.
pub fn max_position_error_m(
    anchors: &[Vector3<f64>],
    at: Vector3<f64>,
    dims: Dims,
    errors_m: &[f64],
) -> Result<f64, GeometryError> {
    if errors_m.len() != anchors.len() {
        return Err(GeometryError::LengthMismatch {
            anchors: anchors.len(),
            sigmas: errors_m.len(),
        });
    }
    for &e in errors_m {
        check_scalar("errors_m", e, true)?;
    }
    let mut b = line_of_sight_matrix(anchors, at, dims)?;
    // The singularity of the layout itself, with the same tolerance as [`analyze`]'s.
    singular_values(&b)?;
    // Rows scaled by e_min / e_k (at most 1, so nothing overflows however small an error
    // is: 1 / 5e-324 would), then s_min(B) = s_min(B') / e_min.
    let e_min = errors_m.iter().copied().fold(f64::INFINITY, f64::min);
    for (k, mut row) in b.row_iter_mut().enumerate() {
        row *= e_min / errors_m[k];
    }
    let s_min = b
        .singular_values()
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min);
    if !(s_min.is_finite() && s_min >= SINGULAR_TOL) {
        return Err(GeometryError::Singular { s_min });
    }
    Ok((anchors.len() as f64).sqrt() * e_min / s_min)
}

/// The Cramer-Rao bound `(A^T W A)^-1` with W = diag(1 / sigma_k^2), for independent range
/// noise of a different standard deviation per anchor, m^2 (rows x, y (, z)).
///
/// # Errors
/// As [`line_of_sight_matrix`], [`GeometryError::LengthMismatch`],
/// [`GeometryError::InvalidArgument`] for a sigma that is not positive and finite, and
/// [`GeometryError::Singular`].
pub fn crlb_covariance(
    anchors: &[Vector3<f64>],
    at: Vector3<f64>,
    dims: Dims,
    sigmas_m: &[f64],
) -> Result<Vec<Vec<f64>>, GeometryError> {
    if sigmas_m.len() != anchors.len() {
        return Err(GeometryError::LengthMismatch {
            anchors: anchors.len(),
            sigmas: sigmas_m.len(),
        });
    }
    for &s in sigmas_m {
        check_scalar("sigmas_m", s, true)?;
    }
    let a = line_of_sight_matrix(anchors, at, dims)?;
    singular_values(&a)?;
    let w: Vec<f64> = sigmas_m.iter().map(|s| s.powi(-2)).collect();
    Ok(to_rows(&inverse_information(&a, Some(&w))?))
}

/// Root trace of the per-anchor Cramer-Rao bound, `sqrt(trace((A^T W A)^-1))`, metres: the
/// smallest RMS position error any unbiased estimator can reach (the accuracy tables'
/// yardstick).
///
/// # Errors
/// As [`crlb_covariance`].
pub fn crlb_rms_m(
    anchors: &[Vector3<f64>],
    at: Vector3<f64>,
    dims: Dims,
    sigmas_m: &[f64],
) -> Result<f64, GeometryError> {
    let c = crlb_covariance(anchors, at, dims, sigmas_m)?;
    Ok(c.iter().enumerate().map(|(i, r)| r[i]).sum::<f64>().sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solve::nlls;
    use crate::testing::{point_in, points_in};
    use approx::assert_relative_eq;
    use proptest::prelude::*;

    fn v(x: f64, y: f64, z: f64) -> Vector3<f64> {
        Vector3::new(x, y, z)
    }

    const TWO: Dims = Dims::Two { tag_height_m: 0.0 };

    /// Tag at the centre of the square (0,0), (2,0), (0,2), (2,2), all at z = 0, in 2-D:
    /// the rows are (+-1, +-1)/sqrt2, so A^T A = 4 * (1/2) I = 2I: s = (sqrt2, sqrt2),
    /// gdop = sqrt(1/2 + 1/2) = 1, bound = e sqrt4 / sqrt2 = e sqrt2. |R| = |(1,1)| = sqrt2,
    /// |rho| = sqrt(4 * 2) = 2 sqrt2, so both sensitivities are
    /// (1/sqrt2) / (sqrt2 / (2 sqrt2)) = sqrt2. CRLB with sigma 0.1: 0.01 / 2 I.
    #[test]
    fn square_centre_by_hand() {
        let anchors = [
            v(0.0, 0.0, 0.0),
            v(2.0, 0.0, 0.0),
            v(0.0, 2.0, 0.0),
            v(2.0, 2.0, 0.0),
        ];
        let g = analyze(&anchors, v(1.0, 1.0, 0.0), TWO, 0.05, 0.1).unwrap();
        let r2 = 2f64.sqrt();
        assert_eq!(g.singular_values.len(), 2);
        assert_relative_eq!(g.singular_values[0], r2, epsilon = 1e-12);
        assert_relative_eq!(g.singular_values[1], r2, epsilon = 1e-12);
        assert_relative_eq!(g.gdop, 1.0, epsilon = 1e-12);
        assert_relative_eq!(g.max_position_error_m, 0.05 * r2, epsilon = 1e-12);
        assert_relative_eq!(g.sensitivity_min.unwrap(), r2, epsilon = 1e-12);
        assert_relative_eq!(g.sensitivity_max.unwrap(), r2, epsilon = 1e-12);
        assert_relative_eq!(g.crlb_covariance[0][0], 0.005, epsilon = 1e-12);
        assert_relative_eq!(g.crlb_covariance[1][1], 0.005, epsilon = 1e-12);
        assert_relative_eq!(g.crlb_covariance[0][1], 0.0, epsilon = 1e-12);
        let sig = [0.1; 4];
        assert_relative_eq!(
            crlb_rms_m(&anchors, v(1.0, 1.0, 0.0), TWO, &sig).unwrap(),
            0.1,
            epsilon = 1e-12
        );
    }

    /// Anchors at (3,0), (0,4), (-5,0) around a tag at the origin: rows (1,0), (0,1), (-1,0),
    /// A^T A = diag(2, 1): s = (sqrt2, 1), gdop = sqrt(1/2 + 1), bound = e sqrt3. At the origin
    /// the sensitivity is undefined. Moved by (1,1): |R| = sqrt2, rho = (3,4,5),
    /// |rho| = 5 sqrt2, sensitivity from 5 sqrt2 / (sqrt2 sqrt2) = 5/sqrt2 to 5.
    #[test]
    fn unequal_axes_by_hand() {
        let anchors = [v(3.0, 0.0, 0.0), v(0.0, 4.0, 0.0), v(-5.0, 0.0, 0.0)];
        let g = analyze(&anchors, v(0.0, 0.0, 0.0), TWO, 0.1, 1.0).unwrap();
        assert_relative_eq!(g.singular_values[0], 2f64.sqrt(), epsilon = 1e-12);
        assert_relative_eq!(g.singular_values[1], 1.0, epsilon = 1e-12);
        assert_relative_eq!(g.gdop, 1.5f64.sqrt(), epsilon = 1e-12);
        assert_relative_eq!(g.max_position_error_m, 0.1 * 3f64.sqrt(), epsilon = 1e-12);
        assert_eq!((g.sensitivity_min, g.sensitivity_max), (None, None));
        assert_relative_eq!(g.crlb_covariance[0][0], 0.5, epsilon = 1e-12);
        assert_relative_eq!(g.crlb_covariance[1][1], 1.0, epsilon = 1e-12);
        let json = serde_json::to_value(&g).unwrap();
        assert!(json["sensitivity_min"].is_null());
        let shifted: Vec<_> = anchors.iter().map(|a| a + v(1.0, 1.0, 0.0)).collect();
        let g = analyze(&shifted, v(1.0, 1.0, 0.0), TWO, 0.1, 1.0).unwrap();
        assert_relative_eq!(
            g.sensitivity_min.unwrap(),
            5.0 / 2f64.sqrt(),
            epsilon = 1e-12
        );
        assert_relative_eq!(g.sensitivity_max.unwrap(), 5.0, epsilon = 1e-12);
        // Per-anchor noise: W = diag(1/sigma^2) with sigmas (1, 2, 1):
        // A^T W A = diag(1 + 1, 1/4), trace of the inverse 1/2 + 4.
        let rms = crlb_rms_m(&shifted, v(1.0, 1.0, 0.0), TWO, &[1.0, 2.0, 1.0]).unwrap();
        assert_relative_eq!(rms, 4.5f64.sqrt(), epsilon = 1e-12);
    }

    /// The per-anchor bound by hand, on the layout of `unequal_axes_by_hand` (rows (1,0),
    /// (0,1), (-1,0) at the origin): errors (1, 2, 1) give B^T B = diag(1 + 1, 1/4), s_min
    /// 1/2, bound sqrt3 / (1/2) = 2 sqrt3; errors (0.1, 0.1, 10), one coarse anchor, give
    /// B^T B = diag(100 + 0.01, 100), s_min 10, bound sqrt3 / 10, where the largest error
    /// applied to all (10 sqrt3 / 1) would say 17.3 m. Equal errors are `analyze`'s bound.
    #[test]
    fn per_anchor_bound_by_hand() {
        let anchors = [v(3.0, 0.0, 0.0), v(0.0, 4.0, 0.0), v(-5.0, 0.0, 0.0)];
        let at = v(0.0, 0.0, 0.0);
        let b = max_position_error_m(&anchors, at, TWO, &[1.0, 2.0, 1.0]).unwrap();
        assert_relative_eq!(b, 2.0 * 3f64.sqrt(), epsilon = 1e-12);
        let b = max_position_error_m(&anchors, at, TWO, &[0.1, 0.1, 10.0]).unwrap();
        assert_relative_eq!(b, 3f64.sqrt() / 10.0, epsilon = 1e-12);
        let uniform = max_position_error_m(&anchors, at, TWO, &[0.3; 3]).unwrap();
        let g = analyze(&anchors, at, TWO, 0.3, 0.0).unwrap();
        assert_relative_eq!(uniform, g.max_position_error_m, epsilon = 1e-12);
        // The smallest error there is (Schemathesis sent 5e-324): no overflow, no NaN.
        let tiny = max_position_error_m(&anchors, at, TWO, &[5e-324; 3]).unwrap();
        assert!(tiny.is_finite() && tiny > 0.0 && tiny < 1e-300, "{tiny}");
        // Errors a billion times apart: the coarse ranges carry nothing next to the fine
        // one, which alone cannot fix x and y.
        assert!(matches!(
            max_position_error_m(&anchors, at, TWO, &[5e-324, 1.0, 1e300]),
            Err(GeometryError::Singular { .. })
        ));
        assert_eq!(
            max_position_error_m(&anchors, at, TWO, &[0.1; 2]),
            Err(GeometryError::LengthMismatch {
                anchors: 3,
                sigmas: 2
            })
        );
        assert!(matches!(
            max_position_error_m(&anchors, at, TWO, &[0.1, 0.0, 0.1]),
            Err(GeometryError::InvalidArgument {
                name: "errors_m",
                ..
            })
        ));
        assert_eq!(
            max_position_error_m(&anchors, v(3.0, 0.0, 0.0), TWO, &[0.1; 3]),
            Err(GeometryError::TagAtAnchor { index: 0 })
        );
    }

    /// Tag at the centre of a cube's eight corners, 3-D: rows (+-1, +-1, +-1)/sqrt3,
    /// A^T A = 8/3 I, s = sqrt(8/3) three times, gdop = sqrt(3 * 3/8).
    #[test]
    fn cube_centre_by_hand() {
        let mut anchors = Vec::new();
        for x in [0.0, 2.0] {
            for y in [0.0, 2.0] {
                for z in [0.0, 2.0] {
                    anchors.push(v(x, y, z));
                }
            }
        }
        let g = analyze(&anchors, v(1.0, 1.0, 1.0), Dims::Three, 0.01, 0.1).unwrap();
        for s in &g.singular_values {
            assert_relative_eq!(*s, (8.0f64 / 3.0).sqrt(), epsilon = 1e-12);
        }
        assert_relative_eq!(g.gdop, (9.0f64 / 8.0).sqrt(), epsilon = 1e-12);
        assert_relative_eq!(
            g.max_position_error_m,
            0.01 * 8f64.sqrt() / (8.0f64 / 3.0).sqrt(),
            epsilon = 1e-12
        );
        assert_eq!(g.crlb_covariance.len(), 3);
    }

    #[test]
    fn errors() {
        let square = [
            v(0.0, 0.0, 0.0),
            v(2.0, 0.0, 0.0),
            v(0.0, 2.0, 0.0),
            v(2.0, 2.0, 0.0),
        ];
        assert_eq!(
            analyze(&square[..1], v(1.0, 1.0, 0.0), TWO, 0.1, 0.1),
            Err(GeometryError::TooFewAnchors { needed: 2, got: 1 })
        );
        assert_eq!(
            analyze(&square, v(2.0, 0.0, 0.0), TWO, 0.1, 0.1),
            Err(GeometryError::TagAtAnchor { index: 1 })
        );
        // 3-D with the tag in the anchors' plane: no range changes with z to first order.
        assert!(matches!(
            analyze(&square, v(1.0, 1.0, 0.0), Dims::Three, 0.1, 0.1),
            Err(GeometryError::Singular { .. })
        ));
        // 2-D with collinear anchors and the tag on their line.
        let line = [v(0.0, 0.0, 0.0), v(1.0, 0.0, 0.0), v(3.0, 0.0, 0.0)];
        assert!(matches!(
            analyze(&line, v(2.0, 0.0, 0.0), TWO, 0.1, 0.1),
            Err(GeometryError::Singular { .. })
        ));
        assert_eq!(
            analyze(&square, v(f64::NAN, 1.0, 0.0), TWO, 0.1, 0.1),
            Err(GeometryError::NotFinite)
        );
        assert!(matches!(
            analyze(&square, v(1.0, 1.0, 0.0), TWO, -0.1, 0.1),
            Err(GeometryError::InvalidArgument {
                name: "range_error_m",
                ..
            })
        ));
        assert_eq!(
            crlb_rms_m(&square, v(1.0, 1.0, 0.0), TWO, &[0.1; 3]),
            Err(GeometryError::LengthMismatch {
                anchors: 4,
                sigmas: 3
            })
        );
        assert!(matches!(
            crlb_rms_m(&square, v(1.0, 1.0, 0.0), TWO, &[0.1, 0.0, 0.1, 0.1]),
            Err(GeometryError::InvalidArgument {
                name: "sigmas_m",
                ..
            })
        ));
    }

    /// A layout with a random tag, well inside (s_min >= 0.2) so that second-order terms
    /// stay small next to the bound.
    fn scenario() -> impl Strategy<Value = (Vec<Vector3<f64>>, Vector3<f64>, bool)> {
        (
            points_in(-10.0..10.0, -10.0..10.0, 0.0..4.0, 3..8),
            point_in(-6.0..6.0, -6.0..6.0, 0.0..2.0),
            any::<bool>(),
        )
            .prop_filter(
                "well conditioned, tag away from anchors",
                |(a, at, three)| {
                    let dims = if *three { Dims::Three } else { TWO };
                    a.iter().all(|p| (p - at).norm() > 1.0)
                        && analyze(a, *at, dims, 0.0, 0.0)
                            .is_ok_and(|g| g.singular_values.last().is_some_and(|&s| s >= 0.2))
                },
            )
    }

    proptest! {
        #[test]
        fn the_bound_bounds(
            (anchors, at, three) in scenario(),
            unit in prop::collection::vec(-1.0..1.0f64, 8),
        ) {
            let dims = if three { Dims::Three } else { Dims::Two { tag_height_m: at.z } };
            let d = dims.count();
            let e = 1e-3;
            let g = analyze(&anchors, at, dims, e, 0.0).unwrap();
            let a = line_of_sight_matrix(&anchors, at, dims).unwrap();
            let n = anchors.len();
            let d_rho = nalgebra::DVector::from_iterator(n, unit.iter().take(n).map(|u| u * e));
            // First order: d rho = -A dR, so dR = -A+ d rho (least squares).
            let pinv = a.clone().pseudo_inverse(1e-12).unwrap();
            let dr = -(&pinv * &d_rho);
            prop_assert!(dr.norm() <= g.max_position_error_m * (1.0 + 1e-9));
            // The singular-value interval of |dR| / |d rho| for the part of d rho that A can
            // explain (the projection onto its column space).
            let explained = &a * &dr;
            if explained.norm() > 1e-12 {
                let ratio = dr.norm() / explained.norm();
                prop_assert!(ratio >= 1.0 / g.singular_values[0] - 1e-9);
                prop_assert!(ratio <= 1.0 / g.singular_values[d - 1] + 1e-9);
                // The sensitivity S = (|dR|/|R|) / (|d rho|/|rho|) lies in its interval.
                if let (Some(lo), Some(hi)) = (g.sensitivity_min, g.sensitivity_max) {
                    let r = at.rows(0, d).norm();
                    let rho = anchors.iter().map(|p| (p - at).norm_squared()).sum::<f64>().sqrt();
                    let s = (dr.norm() / r) / (explained.norm() / rho);
                    prop_assert!(s >= lo * (1.0 - 1e-9) && s <= hi * (1.0 + 1e-9), "{lo} <= {s} <= {hi}");
                }
            }
            // Per-anchor errors: the first-order error of the estimator weighting range k by
            // 1/e_k^2 stays within the per-anchor bound.
            let errors: Vec<f64> = (0..n).map(|k| e * (1.0 + 9.0 * unit[(k + 3) % 8].abs())).collect();
            let bound = max_position_error_m(&anchors, at, dims, &errors).unwrap();
            let w: Vec<f64> = errors.iter().map(|e| e.powi(-2)).collect();
            let d_rho_k = nalgebra::DVector::from_iterator(n, (0..n).map(|k| unit[k] * errors[k]));
            let wa = nalgebra::DMatrix::from_fn(n, d, |i, j| a[(i, j)] * w[i]);
            let info = a.transpose() * &wa;
            let dr_w = info.cholesky().unwrap().solve(&(wa.transpose() * &d_rho_k));
            prop_assert!(dr_w.norm() <= bound * (1.0 + 1e-9), "{} > {bound}", dr_w.norm());
            // Solving for real: perturbed ranges, started from the truth.
            let ranges: Vec<f64> = anchors.iter().zip(d_rho.iter()).map(|(p, dr)| (p - at).norm() + dr).collect();
            let fit = nlls(&anchors, &ranges, None, at, dims).unwrap();
            prop_assert!(fit.converged);
            let moved = (fit.position - at).norm();
            // Second-order slack: the curvature of rho is 1/rho <= 1, so the error in the
            // linearisation is O(|dR|^2); allow 1 % of the bound plus e^2 terms.
            prop_assert!(moved <= g.max_position_error_m * 1.01 + 10.0 * e * e, "{moved} > {}", g.max_position_error_m);
            // And it agrees with the first-order change.
            let mut dr3 = Vector3::zeros();
            for j in 0..d { dr3[j] = dr[j]; }
            prop_assert!((fit.position - at - dr3).norm() <= 0.01 * g.max_position_error_m + 10.0 * e * e);
        }
    }
}
