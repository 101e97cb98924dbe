//! A facility's anchor layout prepared for geometry analysis: the figures at one point
//! ([`Planner::report`], a [`GeometryPoint`]) and over a grid of the floor ([`Planner::grid`]).
//!
//! This is the computation of `belfryd plan` and of `GET /api/v1/geometry[/grid]`; both call
//! it here, so the command and the API cannot disagree. The range error of the bound defaults
//! to the largest of the anchors' (so the bound holds for every anchor); the Cramer-Rao bound
//! uses each anchor's own range variance.

use belfry_proto::Bounds;
use belfry_proto::api::GeometryPoint;
use nalgebra::Vector3;

use super::{Geometry, GeometryError, analyze, crlb_covariance};
use crate::config::Facility;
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
    /// The geometry at the point cannot be analysed (singular, tag at an anchor).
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

/// The layout as the geometry analysis sees it.
#[derive(Debug)]
pub struct Planner {
    anchors: Vec<Vector3<f64>>,
    sigmas_m: Vec<f64>,
    range_error_m: f64,
    dims_count: usize,
}

impl Planner {
    /// The layout of `facility`, with an optional range error and dimension override.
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
        let range_error_m = match range_error {
            Some(e) => e,
            None => facility
                .anchors
                .iter()
                .map(|a| t.range_error_m(a))
                .fold(0.0, f64::max),
        };
        Ok(Self {
            anchors: facility.anchors.iter().map(HasPosition::position).collect(),
            sigmas_m: facility
                .anchors
                .iter()
                .map(|a| t.range_variance_m2(a).sqrt())
                .collect(),
            range_error_m,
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

    fn analyze(&self, at: Vector3<f64>) -> Result<Geometry, GeometryError> {
        // The uniform sigma is not reported (see `crlb_covariance_m2`); 0 skips nothing.
        analyze(&self.anchors, at, self.dims(at.z), self.range_error_m, 0.0)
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
        let g = self.analyze(x).map_err(|reason| PlanError::Analyse {
            at: where_(),
            reason,
        })?;
        let crlb = crlb_covariance(&self.anchors, x, self.dims(x.z), &self.sigmas_m).map_err(
            |reason| PlanError::Crlb {
                at: where_(),
                reason,
            },
        )?;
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
        })
    }

    /// The range error the bound assumes, metres.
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
