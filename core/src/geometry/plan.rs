//! A facility's anchor layout prepared for geometry analysis: the figures at one point
//! ([`Planner::report`], a [`GeometryPoint`]) and over a grid of the floor ([`Planner::grid`]).
//!
//! This is the computation of `belfryd plan` and of `GET /api/v1/geometry[/grid]`; both call
//! it here, so the command and the API cannot disagree. Every figure uses each anchor's own
//! error: the bound its worst-case range error ([`super::max_position_error_m`]; one
//! `range_error` asked for applies to all), the Cramer-Rao bound its range noise (see
//! [`range_sigma_m`]), so that a coarse CSS anchor among UWB or ultrasonic ones does not
//! make the whole floor look as coarse as it.

use belfry_proto::api::{Anchor, AnchorError, GeometryPoint, Ranging};
use belfry_proto::{AnchorId, Bounds};
use nalgebra::Vector3;

use super::{Geometry, GeometryError, analyze, crlb_covariance, max_position_error_m};
use crate::config::{Facility, TrackingConfig};
use crate::{Dims, HasPosition};

/// Most grid points one [`Planner::grid`] may analyse (a 250 m x 250 m floor at the default
/// step of `belfryd plan`).
pub const MAX_GRID_POINTS: usize = 1_000_000;

/// Why a layout cannot be analysed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    /// The facility has no anchors.
    #[error("the facility has no anchors")]
    NoAnchors,
    /// The point is on an anchor, where the direction to it (and so the geometry) is
    /// undefined.
    #[error(
        "cannot analyse the geometry {at}: it is the position of anchor {anchor}, where the \
         line of sight to it is undefined (pick a point off the anchor)"
    )]
    AtAnchor {
        /// `at (x, y, z)`.
        at: String,
        /// The anchor's id.
        anchor: AnchorId,
    },
    /// The geometry at the point cannot be analysed (singular).
    #[error("cannot analyse the geometry {at}: {reason}")]
    Analyse {
        /// `at (x, y, z)`.
        at: String,
        /// Why.
        reason: GeometryError,
    },
    /// The Cramer-Rao bound at the point cannot be computed.
    #[error("cannot compute the Cramer-Rao bound {at}: {reason}")]
    Crlb {
        /// `at (x, y, z)`.
        at: String,
        /// Why.
        reason: GeometryError,
    },
    /// A grid height that is not a finite number.
    #[error("z must be a finite number")]
    BadHeight,
    /// A grid step that is not a positive number.
    #[error("step must be a positive number")]
    BadStep,
    /// A grid of no point or of more than [`MAX_GRID_POINTS`].
    #[error(
        "the grid would have {nx} x {ny} points, more than {MAX_GRID_POINTS} (or none): use a larger step or other bounds"
    )]
    GridSize {
        /// Columns.
        nx: f64,
        /// Rows.
        ny: f64,
    },
}

/// A grid of geometry figures over the floor.
#[derive(Debug)]
pub struct Grid {
    /// First column's x, metres.
    pub xmin: f64,
    /// First row's y, metres.
    pub ymin: f64,
    /// Spacing, metres.
    pub step: f64,
    /// Columns.
    pub nx: usize,
    /// Rows.
    pub ny: usize,
    /// Height of the grid, metres.
    pub z: f64,
    /// Row-major cells; `None` where the geometry is singular.
    pub cells: Vec<Option<Geometry>>,
}

/// The standard deviation of anchor `a`'s range noise in the Cramer-Rao bound, metres: the
/// root of its own `range_variance`; without one, a third of its range error for an
/// ultrasonic anchor (its default range error, one wavelength, taken as three standard
/// deviations: millimetres) and the root of `tracking.range_variance` for CSS and UWB.
///
/// `tracking.range_variance` is not used for an ultrasonic anchor: in a facility that mixes
/// technologies it is the RF anchors' (metres), and would make millimetre ranges look
/// like metre ones. Give an ultrasonic anchor its own `range_variance` to set its noise.
#[must_use]
pub fn range_sigma_m(t: &TrackingConfig, a: &Anchor) -> f64 {
    match (a.range_variance, a.ranging) {
        (Some(v), _) => v.sqrt(),
        (None, Ranging::Ultrasonic) => t.range_error_m(a) / 3.0,
        (None, Ranging::Css | Ranging::Uwb) => t.range_variance.sqrt(),
    }
}

/// The layout as the geometry analysis sees it.
#[derive(Debug)]
pub struct Planner {
    ids: Vec<AnchorId>,
    anchors: Vec<Vector3<f64>>,
    /// Each anchor's worst-case range error in the bound, metres.
    errors_m: Vec<f64>,
    /// Each anchor's range noise in the Cramer-Rao bound, metres.
    sigmas_m: Vec<f64>,
    /// The largest of `errors_m`.
    range_error_m: f64,
    dims_count: usize,
}

impl Planner {
    /// The layout of `facility`, with an optional range error (applied to every anchor
    /// instead of its own) and dimension override.
    ///
    /// # Errors
    /// [`PlanError::NoAnchors`]: the facility has no anchors.
    pub fn new(
        facility: &Facility,
        range_error: Option<f64>,
        dims: Option<u8>,
    ) -> Result<Self, PlanError> {
        if facility.anchors.is_empty() {
            return Err(PlanError::NoAnchors);
        }
        let t = &facility.tracking;
        let errors_m: Vec<f64> = facility
            .anchors
            .iter()
            .map(|a| range_error.unwrap_or_else(|| t.range_error_m(a)))
            .collect();
        Ok(Self {
            ids: facility.anchors.iter().map(|a| a.id.clone()).collect(),
            anchors: facility.anchors.iter().map(HasPosition::position).collect(),
            sigmas_m: facility
                .anchors
                .iter()
                .map(|a| range_sigma_m(t, a))
                .collect(),
            range_error_m: errors_m.iter().copied().fold(0.0, f64::max),
            errors_m,
            dims_count: usize::from(dims.unwrap_or(t.dims)),
        })
    }

    fn dims(&self, z: f64) -> Dims {
        if self.dims_count == 3 {
            Dims::Three
        } else {
            Dims::Two { tag_height_m: z }
        }
    }

    /// The figures at `at`, the bound with each anchor's own error.
    fn analyze(&self, at: Vector3<f64>) -> Result<Geometry, GeometryError> {
        let dims = self.dims(at.z);
        // The uniform figures (singular values, sensitivity, GDOP) of the layout; its uniform
        // sigma is not reported (see `crlb_covariance_m2`), 0 skips nothing.
        let mut g = analyze(&self.anchors, at, dims, self.range_error_m, 0.0)?;
        g.max_position_error_m = max_position_error_m(&self.anchors, at, dims, &self.errors_m)?;
        Ok(g)
    }

    /// A geometry error at `where_`, naming the anchor by its id.
    fn plan_error(&self, where_: String, reason: GeometryError, crlb: bool) -> PlanError {
        match reason {
            GeometryError::TagAtAnchor { index } if index < self.ids.len() => PlanError::AtAnchor {
                at: where_,
                anchor: self.ids[index].clone(),
            },
            reason if crlb => PlanError::Crlb { at: where_, reason },
            reason => PlanError::Analyse { at: where_, reason },
        }
    }

    /// The anchors' positions, metres.
    #[must_use]
    pub fn anchors(&self) -> &[Vector3<f64>] {
        &self.anchors
    }

    /// The full report at one point.
    ///
    /// # Errors
    /// [`PlanError::Analyse`] or [`PlanError::Crlb`]: the geometry there cannot be analysed
    /// (singular, tag at an anchor).
    pub fn report(&self, at: [f64; 3]) -> Result<GeometryPoint, PlanError> {
        let x = Vector3::from(at);
        let where_ = || format!("at ({}, {}, {})", at[0], at[1], at[2]);
        let g = self
            .analyze(x)
            .map_err(|reason| self.plan_error(where_(), reason, false))?;
        let crlb = crlb_covariance(&self.anchors, x, self.dims(x.z), &self.sigmas_m)
            .map_err(|reason| self.plan_error(where_(), reason, true))?;
        let crlb_rms_m = crlb
            .iter()
            .enumerate()
            .map(|(i, r)| r[i])
            .sum::<f64>()
            .sqrt();
        Ok(GeometryPoint {
            singular_values: g.singular_values,
            max_position_error_m: g.max_position_error_m,
            sensitivity_min: g.sensitivity_min,
            sensitivity_max: g.sensitivity_max,
            gdop: g.gdop,
            crlb_rms_m,
            crlb_covariance_m2: crlb,
            at,
            dims: self.dims_count as u64,
            anchors: self.anchors.len() as u64,
            range_error_m: self.range_error_m,
            anchor_errors: self
                .ids
                .iter()
                .zip(self.errors_m.iter().zip(&self.sigmas_m))
                .map(|(id, (&range_error_m, &sigma_m))| AnchorError {
                    anchor: id.clone(),
                    range_error_m,
                    sigma_m,
                })
                .collect(),
        })
    }

    /// The largest range error the bound assumes, metres.
    #[must_use]
    pub fn range_error_m(&self) -> f64 {
        self.range_error_m
    }

    /// The anchors' xy bounding box plus 1 m: the default grid bounds.
    #[must_use]
    pub fn default_bounds(&self) -> Bounds {
        let (mut b0, mut b1, mut b2, mut b3) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for a in &self.anchors {
            (b0, b1, b2, b3) = (b0.min(a.x), b1.min(a.y), b2.max(a.x), b3.max(a.y));
        }
        Bounds::from([b0 - 1.0, b1 - 1.0, b2 + 1.0, b3 + 1.0])
    }

    /// Every grid point's geometry over `bounds` at height `z`, `step` apart.
    ///
    /// # Errors
    /// A non-finite `z`, a step that is not positive, or more than [`MAX_GRID_POINTS`]
    /// points.
    pub fn grid(&self, bounds: Bounds, step: f64, z: f64) -> Result<Grid, PlanError> {
        if !z.is_finite() {
            return Err(PlanError::BadHeight);
        }
        if !(step.is_finite() && step > 0.0) {
            return Err(PlanError::BadStep);
        }
        let Bounds {
            xmin,
            ymin,
            xmax,
            ymax,
        } = bounds;
        // The tolerance keeps a bound that is a whole number of steps away on the grid.
        let count = |lo: f64, hi: f64| ((hi - lo) / step + 1e-9).floor() + 1.0;
        let (nx, ny) = (count(xmin, xmax), count(ymin, ymax));
        let points = nx * ny;
        if !points.is_finite() || nx < 1.0 || ny < 1.0 || points > MAX_GRID_POINTS as f64 {
            return Err(PlanError::GridSize { nx, ny });
        }
        // Both are at least 1 and their product is bounded, so the conversion is exact.
        let (nx, ny) = (nx as usize, ny as usize);
        let mut cells = Vec::with_capacity(nx * ny);
        for j in 0..ny {
            let y = ymin + j as f64 * step;
            for i in 0..nx {
                let x = xmin + i as f64 * step;
                cells.push(self.analyze(Vector3::new(x, y, z)).ok());
            }
        }
        Ok(Grid {
            xmin,
            ymin,
            step,
            nx,
            ny,
            z,
            cells,
        })
    }
}

#[cfg(test)]
mod tests {
    use approx::assert_relative_eq;

    use super::*;

    /// Two UWB anchors (range variance 0.01: error 3 * 0.1 = 0.3 m, sigma 0.1 m) and a CSS
    /// one (range variance 100: error 30 m, sigma 10 m) at (3,0), (0,4), (-5,0) around a tag
    /// at the origin: rows (1,0), (0,1), (-1,0). Whitened, B^T B = diag(1/0.09 + 1/900,
    /// 1/0.09), s_min = 1/0.3, bound sqrt3 * 0.3; the largest error applied to all would be
    /// 30 sqrt3. CRLB: diag(1/0.01 + 1/100, 1/0.01)^-1, trace 1/100.01 + 1/100.
    const MIXED: &str = r#"
[[anchors]]
id = "U1"
position = [3.0, 0.0, 0.0]
ranging = "uwb"
range_variance = 0.01

[[anchors]]
id = "U2"
position = [0.0, 4.0, 0.0]
ranging = "uwb"
range_variance = 0.01

[[anchors]]
id = "C1"
position = [-5.0, 0.0, 0.0]
ranging = "css"
range_variance = 100.0

[tracking]
dims = 2
"#;

    #[test]
    fn each_anchor_brings_its_own_error() {
        let f = Facility::from_toml(MIXED).unwrap();
        let p = Planner::new(&f, None, None).unwrap();
        let r = p.report([0.0, 0.0, 0.0]).unwrap();
        assert_relative_eq!(r.max_position_error_m, 3f64.sqrt() * 0.3, epsilon = 1e-9);
        assert_relative_eq!(r.range_error_m, 30.0, epsilon = 1e-9);
        assert_relative_eq!(
            r.crlb_rms_m,
            (1.0 / 100.01 + 1.0 / 100.0f64).sqrt(),
            epsilon = 1e-9
        );
        let ids: Vec<&str> = r.anchor_errors.iter().map(|a| a.anchor.as_str()).collect();
        assert_eq!(ids, ["U1", "U2", "C1"]);
        assert_relative_eq!(r.anchor_errors[0].range_error_m, 0.3, epsilon = 1e-12);
        assert_relative_eq!(r.anchor_errors[2].sigma_m, 10.0, epsilon = 1e-12);
        // One range error asked for applies to every anchor: e sqrt3 / s_min(A) = e sqrt3.
        let p = Planner::new(&f, Some(0.5), None).unwrap();
        let r = p.report([0.0, 0.0, 0.0]).unwrap();
        assert_relative_eq!(r.max_position_error_m, 0.5 * 3f64.sqrt(), epsilon = 1e-9);
        // On an anchor: named by its id, not its index.
        let e = p.report([0.0, 4.0, 0.0]).unwrap_err();
        assert!(matches!(&e, PlanError::AtAnchor { anchor, .. } if anchor.as_str() == "U2"));
        assert!(e.to_string().contains("anchor U2"), "{e}");
        // The grid cell on it is empty, its neighbours are not.
        let g = p
            .grid(Bounds::from([0.0, 3.0, 0.0, 5.0]), 1.0, 0.0)
            .unwrap();
        assert!(g.cells[1].is_none() && g.cells[0].is_some() && g.cells[2].is_some());
    }

    /// An ultrasonic anchor without its own variance: a third of its range error (one
    /// wavelength, millimetres), not `tracking.range_variance` (here a CSS-sized 0.8547 m^2).
    #[test]
    fn an_ultrasonic_anchor_does_not_take_the_rf_variance() {
        let text = MIXED.replacen(
            "ranging = \"uwb\"\nrange_variance = 0.01",
            "ranging = \"ultrasonic\"",
            1,
        ) + "range_variance = 0.8547\n";
        let f = Facility::from_toml(&text).unwrap();
        let (t, u1) = (&f.tracking, &f.anchors[0]);
        let wavelength = t.range_error_m(u1);
        assert!(wavelength < 0.02, "{wavelength}");
        assert_relative_eq!(range_sigma_m(t, u1), wavelength / 3.0, epsilon = 1e-15);
        // A CSS or UWB anchor without its own takes tracking.range_variance.
        let mut css = f.anchors[2].clone();
        css.range_variance = None;
        assert_relative_eq!(range_sigma_m(t, &css), 0.8547f64.sqrt(), epsilon = 1e-15);
    }
}
