//! The tag list, a tag's latest position and its stored track (`/api/v1/tags...`): bodies,
//! query string, paging limits and the track's CSV header.

use serde::{Deserialize, Serialize};

use super::{Estimate, Status, TrackRow};
use crate::TagId;
use crate::time::When;

/// One row of the tag list (`GET /api/v1/tags`): a tag's latest position, and what the tag
/// registry says about it (`name`, `kind`, `group`, `colour`: each left out when absent, so a
/// row of a tag without an entry is what it was before the registry existed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct TagSummary {
    /// The tag.
    pub id: TagId,
    /// Time of its last estimate, Unix seconds.
    pub t: f64,
    /// Last position, metres.
    pub x: f64,
    /// Last position, metres.
    pub y: f64,
    /// Last position, metres.
    pub z: f64,
    /// Last status.
    pub status: Status,
    /// The registry's name of the tag (`/api/v1/tags/{id}/info`); left out when it has none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// The registry's kind of the tag; left out when it has none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kind: Option<String>,
    /// The registry's group of the tag; left out when it has none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub group: Option<String>,
    /// The registry's colour of the tag (`#rrggbb`); left out when it has none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub colour: Option<String>,
}

/// The answer of `GET /api/v1/tags/{id}/position`: the latest estimate when this server
/// process has tracked the tag, otherwise (a tag known only from the database, e.g. after a
/// restart) its last stored summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(untagged)]
pub enum PositionResponse {
    /// The latest estimate.
    Estimate(Estimate),
    /// The last stored position of a tag not tracked since the server started.
    Stored(TagSummary),
}

/// One page of a tag's stored track (`GET /api/v1/tags/{id}/track`, `format=json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct TrackPage {
    /// The tag.
    pub tag: TagId,
    /// The rows, in increasing `t`.
    pub rows: Vec<TrackRow>,
    /// Cursor of the next page: pass it as `after=`; left out on the last page.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub next: Option<f64>,
}

/// Output format of a track.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum TrackFormat {
    /// A [`TrackPage`] (`application/json`).
    #[default]
    Json,
    /// CSV (`text/csv`): the header [`TRACK_CSV_HEADER`], then one row per estimate.
    Csv,
    /// A GeoJSON `FeatureCollection` (`application/geo+json`): a `LineString` of the path and
    /// one `Point` per estimate, coordinates in facility metres `[x, y, z]` (not WGS84).
    Geojson,
}

impl TrackFormat {
    /// The query-string name: `json`, `csv` or `geojson`.
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            TrackFormat::Json => "json",
            TrackFormat::Csv => "csv",
            TrackFormat::Geojson => "geojson",
        }
    }
}

/// The header line of a track as CSV (`format=csv`), without the line end: the
/// covariance's upper triangle in columns, `scale_factor` empty when absent.
pub const TRACK_CSV_HEADER: &str =
    "t,x,y,z,status,cov_xx,cov_xy,cov_xz,cov_yy,cov_yz,cov_zz,scale_factor";

/// Largest `limit` of a track page.
pub const MAX_TRACK_LIMIT: u32 = 10_000;
/// The `limit` of a track page when none is given.
pub const DEFAULT_TRACK_LIMIT: u32 = 1_000;
const _: () = assert!(DEFAULT_TRACK_LIMIT <= MAX_TRACK_LIMIT);
/// The response header that carries the next page's cursor (also for CSV and GeoJSON).
pub const NEXT_HEADER: &str = "x-belfry-next";

/// The query string of `GET /api/v1/tags/{id}/track`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::IntoParams))]
#[cfg_attr(feature = "openapi", into_params(parameter_in = Query))]
pub struct TrackQuery {
    /// Start, inclusive, a time (`Time`: Unix seconds, RFC 3339, a date, `now`, `today`,
    /// `yesterday` or `-15m`) not after `to`; default: the beginning.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub from: Option<When>,
    /// End, inclusive, a time not before `from`; default: no end.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub to: Option<When>,
    /// Rows per page, 1..=10000; default 1000.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", param(minimum = 1, maximum = 10000))]
    pub limit: Option<u32>,
    /// Cursor: the `next` of the previous page (or its `X-Belfry-Next` header); the page
    /// holds rows strictly after this time (a finite number).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub after: Option<f64>,
    /// `json` (default), `csv` or `geojson`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", param(value_type = Option<TrackFormat>))]
    pub format: Option<String>,
}
