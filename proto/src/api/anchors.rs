//! An anchor of the facility ([`Anchor`], an `[[anchors]]` entry of the facility file and
//! the body of `/api/v1/anchors`), its [`Ranging`] technology and [`TwrFormula`].

use serde::{Deserialize, Serialize};

use crate::AnchorId;

/// Ranging technology of an anchor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum Ranging {
    /// Ultrasonic time of arrival (RF pulse as time zero).
    Ultrasonic,
    /// IEEE 802.15.4a chirp spread spectrum two-way ranging.
    Css,
    /// Ultra-wideband two-way ranging.
    Uwb,
}

/// Which double-sided two-way ranging formula turns a `twr` frame into a time of flight.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum TwrFormula {
    /// `(Tr1*Tr2 - Tp1*Tp2) / (Tr1 + Tr2 + Tp1 + Tp2)` (the default): exact for any reply
    /// delays and, to first order, under clock drift (see `belfry_core::ranging`).
    #[default]
    Asymmetric,
    /// `(Tr1 - Tp1 + Tr2 - Tp2) / 4`: the classic symmetric formula; its drift error grows
    /// with the difference of the two reply delays.
    Symmetric,
}

/// One anchor (beacon) of the facility: the keys of an `[[anchors]]` entry of the facility
/// file, and the same keys as JSON in the anchors API: the body and answer of
/// `PUT /api/v1/anchors/{id}`, the answer of `GET /api/v1/anchors/{id}` and an element of
/// `GET /api/v1/anchors`. Unknown keys are refused (in the file and in a `PUT` body), so a
/// typo (`range_varaince`) is an error rather than a silently ignored setting.
// The OpenAPI schema keeps the API's name, `AnchorBody`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[cfg_attr(feature = "openapi", schema(as = AnchorBody))]
#[serde(deny_unknown_fields)]
pub struct Anchor {
    /// The anchor's id, as frames name it; must equal the path's `{id}` in a `PUT`.
    pub id: AnchorId,
    /// Position `[x, y, z]` in the facility frame, metres, each within +-1e6 (1,000 km).
    #[cfg_attr(feature = "openapi", schema(schema_with = position_schema))]
    pub position: [f64; 3],
    /// Ranging technology.
    pub ranging: Ranging,
    /// Range variance of this anchor's measurements, m^2 (> 0); default
    /// `tracking.range_variance`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(exclusive_minimum = 0))]
    pub range_variance: Option<f64>,
    /// Worst-case range error for the geometry bound, metres; default one ultrasonic
    /// wavelength (`c / frequency_hz`) for ultrasonic anchors, `3 * sqrt(range_variance)`
    /// otherwise; > 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(exclusive_minimum = 0))]
    pub range_error_m: Option<f64>,
    /// Air temperature at this anchor when frames carry none, degrees Celsius, -60 to 90
    /// (default 20).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(minimum = -60, maximum = 90))]
    pub temperature_c: Option<f64>,
    /// Ultrasonic carrier frequency, Hz (> 0; default 25 kHz); sets the default range error.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(exclusive_minimum = 0))]
    pub frequency_hz: Option<f64>,
    /// Two-way ranging formula for `twr` frames (default `asymmetric`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub twr_formula: Option<TwrFormula>,
    /// Override of `tracking.scale_correction` for this anchor.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale_correction: Option<bool>,
}

/// Largest coordinate of an anchor's position, metres (the facility's validation refuses
/// more).
pub const MAX_ANCHOR_COORDINATE_M: f64 = 1e6;

/// The schema of [`Anchor::position`]: three numbers within +-[`MAX_ANCHOR_COORDINATE_M`].
#[cfg(feature = "openapi")]
fn position_schema() -> utoipa::openapi::schema::Array {
    use utoipa::openapi::schema::{ArrayBuilder, ObjectBuilder, Type};
    ArrayBuilder::new()
        .items(
            ObjectBuilder::new()
                .schema_type(Type::Number)
                .format(Some(utoipa::openapi::SchemaFormat::KnownFormat(
                    utoipa::openapi::KnownFormat::Double,
                )))
                .minimum(Some(-MAX_ANCHOR_COORDINATE_M))
                .maximum(Some(MAX_ANCHOR_COORDINATE_M)),
        )
        .min_items(Some(3))
        .max_items(Some(3))
        .description(Some(
            "Position `[x, y, z]` in the facility frame, metres, each within +-1e6 (1,000 km).",
        ))
        .build()
}
