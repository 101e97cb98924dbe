//! The geometry quality of the anchor layout (`/api/v1/geometry`, `belfryd plan --json`):
//! query strings and answers.

use serde::{Deserialize, Serialize};

use crate::AnchorId;

/// One number of a query parameter's comma-separated text form (`at`, `bounds`), as a
/// regular expression without anchors (ECMA-262 and Rust's `regex` read it alike): a decimal
/// with an optional sign and fraction (as Rust's `{}` prints any finite `f64` below 1e308),
/// or one with an exponent (as JavaScript prints 1e21 and above), spaces around it allowed.
/// The digit counts are bounded so that every number of this form is finite (below 1e308,
/// or 1e115 with an exponent): what matches always parses, `1e400` does not match.
macro_rules! number_pattern {
    () => {
        r" *[+-]?([0-9]{1,308}(\.[0-9]*)?|\.[0-9]+|([0-9]{1,15}(\.[0-9]*)?|\.[0-9]+)[eE](\+?[0-9]{1,2}|-[0-9]+)) *"
    };
}

/// The form of `at` (`x,y,z`): three numbers. The `at` parameter's `pattern` in the OpenAPI
/// document is this text (the server's tests compare them), and the server refuses any
/// other text with a 400.
pub const POINT_PATTERN: &str = concat!("^", number_pattern!(), "(,", number_pattern!(), "){2}$");

/// The form of `bounds` (`xmin,ymin,xmax,ymax`): four numbers; as [`POINT_PATTERN`] for the
/// `bounds` parameters of the geometry grid and the floor plan.
pub const BOUNDS_PATTERN: &str = concat!("^", number_pattern!(), "(,", number_pattern!(), "){3}$");

/// The query string of `GET /api/v1/geometry`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::IntoParams))]
#[cfg_attr(feature = "openapi", into_params(parameter_in = Query))]
pub struct GeometryQuery {
    /// The point `x,y,z`, metres (e.g. `4.5,4.5,0`): three decimal numbers.
    #[cfg_attr(
        feature = "openapi",
        param(
            example = "4.5,4.5,0",
            pattern = r"^ *[+-]?([0-9]{1,308}(\.[0-9]*)?|\.[0-9]+|([0-9]{1,15}(\.[0-9]*)?|\.[0-9]+)[eE](\+?[0-9]{1,2}|-[0-9]+)) *(, *[+-]?([0-9]{1,308}(\.[0-9]*)?|\.[0-9]+|([0-9]{1,15}(\.[0-9]*)?|\.[0-9]+)[eE](\+?[0-9]{1,2}|-[0-9]+)) *){2}$"
        )
    )]
    pub at: String,
    /// Worst-case range error of every anchor, metres (> 0); default: each anchor's own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", param(exclusive_minimum = 0))]
    pub range_error: Option<f64>,
    /// Estimated coordinates, 2 or 3; default: `tracking.dims`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", param(minimum = 2, maximum = 3))]
    pub dims: Option<u8>,
}

/// The geometry quality of the anchor layout at one point (`GET /api/v1/geometry`; also what
/// `belfryd plan --at X,Y,Z --json` prints).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct GeometryPoint {
    /// Singular values of the line-of-sight matrix, descending.
    pub singular_values: Vec<f64>,
    /// Worst-case position error, to first order, when every range is wrong by at most its
    /// anchor's own range error (`anchor_errors`), metres.
    pub max_position_error_m: f64,
    /// Lower end of the position sensitivity interval; `null` at the facility origin, where
    /// the relative position error is undefined.
    pub sensitivity_min: Option<f64>,
    /// Upper end of the position sensitivity interval; `null` at the facility origin.
    pub sensitivity_max: Option<f64>,
    /// Geometric dilution of precision.
    pub gdop: f64,
    /// Root trace of the Cramer-Rao bound with each anchor's own range noise
    /// (`anchor_errors[].sigma_m`), metres.
    pub crlb_rms_m: f64,
    /// The Cramer-Rao bound itself (`dims` x `dims`), m^2.
    pub crlb_covariance_m2: Vec<Vec<f64>>,
    /// The point analysed `[x, y, z]`, metres.
    #[cfg_attr(feature = "openapi", schema(min_items = 3, max_items = 3))]
    pub at: [f64; 3],
    /// Estimated coordinates (2 or 3).
    pub dims: u64,
    /// Anchors in the layout.
    pub anchors: u64,
    /// The largest range error the bound assumes, metres (the `range_error` asked for, which
    /// then applies to every anchor).
    pub range_error_m: f64,
    /// What the figures assume of each anchor, in the layout's order; left out by older
    /// servers.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub anchor_errors: Vec<AnchorError>,
}

/// What the geometry figures assume of one anchor's ranges.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct AnchorError {
    /// The anchor.
    pub anchor: AnchorId,
    /// Its worst-case range error in the bound, metres: its `range_error_m`, else one
    /// ultrasonic wavelength (ultrasonic) or three standard deviations (CSS, UWB); or the
    /// `range_error` asked for.
    pub range_error_m: f64,
    /// Its range noise's standard deviation in the Cramer-Rao bound, metres: the square root
    /// of its `range_variance`, else a third of its range error (ultrasonic) or the root of
    /// `tracking.range_variance` (CSS, UWB).
    pub sigma_m: f64,
}

/// The query string of `GET /api/v1/geometry/grid`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::IntoParams))]
#[cfg_attr(feature = "openapi", into_params(parameter_in = Query))]
pub struct GridQuery {
    /// Spacing, metres (> 0); default 0.5. The grid may have at most 40,000 points
    /// (`(width / step + 1) * (height / step + 1)`), else 400.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", param(exclusive_minimum = 0))]
    pub step: Option<f64>,
    /// Height of the grid plane, metres; default `tracking.tag_height_m`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub z: Option<f64>,
    /// `xmin,ymin,xmax,ymax`, metres, four decimal numbers with `xmin <= xmax` and
    /// `ymin <= ymax`; default: the anchors' bounding box plus 1 m.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(
        feature = "openapi",
        param(
            example = "0,0,9,9",
            pattern = r"^ *[+-]?([0-9]{1,308}(\.[0-9]*)?|\.[0-9]+|([0-9]{1,15}(\.[0-9]*)?|\.[0-9]+)[eE](\+?[0-9]{1,2}|-[0-9]+)) *(, *[+-]?([0-9]{1,308}(\.[0-9]*)?|\.[0-9]+|([0-9]{1,15}(\.[0-9]*)?|\.[0-9]+)[eE](\+?[0-9]{1,2}|-[0-9]+)) *){3}$"
        )
    )]
    pub bounds: Option<String>,
    /// Worst-case range error of every anchor, metres (> 0); default: each anchor's own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", param(exclusive_minimum = 0))]
    pub range_error: Option<f64>,
}

/// A grid of the geometry bound over a plane (`GET /api/v1/geometry/grid`), for heat maps.
/// Cells are row-major from (`xmin`, `ymin`): cell `i` is at
/// `x = xmin + (i % nx) * step`, `y = ymin + (i / nx) * step`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct GeometryGrid {
    /// First column's x, metres.
    pub xmin: f64,
    /// First row's y, metres.
    pub ymin: f64,
    /// Spacing, metres.
    pub step: f64,
    /// Columns.
    pub nx: u64,
    /// Rows.
    pub ny: u64,
    /// Height of the plane, metres.
    pub z: f64,
    /// The largest range error assumed, metres (each anchor's own is in `GeometryPoint`'s
    /// `anchor_errors`).
    pub range_error_m: f64,
    /// Worst-case position error per cell, metres; `null` where the geometry is singular.
    pub max_position_error_m: Vec<Option<f64>>,
    /// GDOP per cell; `null` where the geometry is singular.
    pub gdop: Vec<Option<f64>>,
}
