//! The floor plan image (`/api/v1/floorplan`): query strings and response headers.

use serde::{Deserialize, Serialize};

/// The response header of `GET /api/v1/floorplan` with the rectangle the image covers:
/// `xmin,ymin,xmax,ymax`, metres.
pub const BOUNDS_HEADER: &str = "x-belfry-bounds";
/// The response header of `GET /api/v1/floorplan` saying where the image came from:
/// `config` (the facility file's `[floorplan]`) or `api` (uploaded).
pub const FLOORPLAN_SOURCE_HEADER: &str = "x-belfry-floorplan-source";

/// The query string of `PUT /api/v1/floorplan` (the body is the image itself).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::IntoParams))]
#[cfg_attr(feature = "openapi", into_params(parameter_in = Query))]
pub struct FloorplanQuery {
    /// The rectangle of the facility frame the image covers, `xmin,ymin,xmax,ymax`, metres,
    /// four decimal numbers with `xmin < xmax` and `ymin < ymax`: the image's left edge is at
    /// `xmin`, its bottom edge at `ymin`.
    #[cfg_attr(
        feature = "openapi",
        param(
            example = "0,0,9,9",
            pattern = r"^ *[+-]?([0-9]{1,308}(\.[0-9]*)?|\.[0-9]+|([0-9]{1,15}(\.[0-9]*)?|\.[0-9]+)[eE](\+?[0-9]{1,2}|-[0-9]+)) *(, *[+-]?([0-9]{1,308}(\.[0-9]*)?|\.[0-9]+|([0-9]{1,15}(\.[0-9]*)?|\.[0-9]+)[eE](\+?[0-9]{1,2}|-[0-9]+)) *){3}$"
        )
    )]
    pub bounds: String,
}

/// The query string of `GET /api/v1/floorplan`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::IntoParams))]
#[cfg_attr(feature = "openapi", into_params(parameter_in = Query))]
pub struct FloorplanGetQuery {
    /// `true`: answer `204 No Content` instead of `404` when there is no floor plan (a page
    /// that merely asks whether there is one, and browsers log every 404 as an error).
    /// `true` or `false` exactly; any other text is a 400.
    #[serde(default)]
    pub optional: Option<bool>,
}
