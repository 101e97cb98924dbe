//! Reports over stored events: time in zone ([`ZoneTimeQuery`], [`ZoneTimeReport`]) of
//! `GET /api/v1/reports/zone-time`, as JSON or CSV ([`ZONE_TIME_CSV_HEADER`]).
//!
//! A visit is the span from a tag's `enter` into a zone to its `exit`; a visit still open
//! (no `exit` yet) lasts until the period's end or now, whichever is first. A lost tag keeps
//! its visits, as the zone engine does (a tag gone silent in a room is most likely still
//! there). Each visit counts with its overlap with the period.

use serde::{Deserialize, Serialize};

use crate::time::When;
use crate::{TagId, ZoneId};

/// How the rows of a time-in-zone report are grouped.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum ZoneTimeBy {
    /// One row per tag and zone.
    #[default]
    TagZone,
    /// One row per zone (all tags): `seconds` is tag-seconds, `tags` the distinct tags.
    Zone,
    /// One row per tag (all zones): `seconds` is zone-seconds (a tag in two overlapping
    /// zones counts twice), `zones` the distinct zones.
    Tag,
}

/// A report's format.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum ReportFormat {
    /// A [`ZoneTimeReport`] (`application/json`).
    #[default]
    Json,
    /// CSV (`text/csv`): [`ZONE_TIME_CSV_HEADER`], then one line per row.
    Csv,
}

/// The query string of `GET /api/v1/reports/zone-time`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::IntoParams))]
#[cfg_attr(feature = "openapi", into_params(parameter_in = Query))]
pub struct ZoneTimeQuery {
    /// The period's start, a time (`Time`: Unix seconds, RFC 3339, a date, `now`, `today`,
    /// `yesterday` or `-15m`) not after `to`; default `to` minus 24 h.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub from: Option<When>,
    /// The period's end, a time; default now.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub to: Option<When>,
    /// One tag only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", param(value_type = Option<TagId>))]
    pub tag: Option<String>,
    /// One zone only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", param(value_type = Option<ZoneId>))]
    pub zone: Option<String>,
    /// The grouping; default `tag_zone`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub by: Option<ZoneTimeBy>,
    /// `json` (default) or `csv`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub format: Option<ReportFormat>,
}

/// One row of a time-in-zone report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ZoneTimeRow {
    /// The tag (absent when grouped by zone).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tag: Option<TagId>,
    /// The zone (absent when grouped by tag).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub zone: Option<ZoneId>,
    /// Visits that overlap the period.
    pub visits: u64,
    /// Time inside within the period, seconds.
    pub seconds: f64,
    /// `seconds` over the period's length (above 1 for a zone several tags were in at once).
    pub fraction: f64,
    /// Distinct tags (grouped by zone).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tags: Option<u64>,
    /// Distinct zones (grouped by tag).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub zones: Option<u64>,
}

/// `GET /api/v1/reports/zone-time` as JSON.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ZoneTimeReport {
    /// The period's start, Unix seconds.
    pub from: f64,
    /// The period's end, Unix seconds.
    pub to: f64,
    /// The grouping.
    pub by: ZoneTimeBy,
    /// The rows, most time first (then by tag and zone id).
    pub rows: Vec<ZoneTimeRow>,
}

/// The header line of a time-in-zone report as CSV, without the line end (a column a
/// grouping does not have is empty).
pub const ZONE_TIME_CSV_HEADER: &str = "tag,zone,visits,seconds,fraction,tags,zones";
