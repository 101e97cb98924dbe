//! The serde types of the HTTP and WebSocket API (`/api/v1/...`, `/healthz`).
//!
//! This module owns the JSON shape of every request and response body, query string and
//! stream message of the API, so that the server (which serialises them) and clients (which
//! deserialise them) cannot drift apart. `docs/api.md` describes the API for people; the
//! server's OpenAPI document (`GET /api/v1/openapi.json`) is generated from these types: with
//! the `openapi` feature each type derives `utoipa::ToSchema` (bodies) or `utoipa::IntoParams`
//! (query strings), and the id newtypes get a string schema with the id pattern.
//!
//! Conventions: SI units, named in the field (`_m`, `_s`, `_m2`); times are Unix seconds
//! (`f64`); a covariance is the upper triangle `[xx, xy, xz, yy, yz, zz]` in m^2. Optional
//! fields are left out when absent unless a field's doc says it is `null`. Unknown fields are
//! ignored when deserialising, so a client keeps working when the server adds fields.
//!
//! Some of these types mirror types of `belfry-core` or the server (an estimate, an anchor of
//! the facility file, a geometry report), because this crate has no dependency on them; the
//! tests below and the server's tests check that each mirror reads exactly what the original
//! writes.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::{AnchorId, GatewayId, TagId};

// -------------------------------------------------------------------------------------------
// Estimates

/// A tag's tracking status.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// The estimate used at least one measured range.
    Ok,
    /// No measured range was usable this epoch; the estimate coasts on odometry or prediction.
    DeadReckoning,
    /// No measured range has been usable for `tracking.nlos.degraded_after_s`.
    Degraded,
    /// No measured range has been usable for `tracking.lost_after_s`.
    Lost,
}

impl Status {
    /// Every status, in order of increasing trouble.
    pub const ALL: [Status; 4] = [
        Status::Ok,
        Status::DeadReckoning,
        Status::Degraded,
        Status::Lost,
    ];

    /// The JSON name: `ok`, `dead_reckoning`, `degraded` or `lost`.
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Ok => "ok",
            Status::DeadReckoning => "dead_reckoning",
            Status::Degraded => "degraded",
            Status::Lost => "lost",
        }
    }
}

impl fmt::Display for Status {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A string that is not one of the [`Status`] names.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown status {0:?} (expected ok, dead_reckoning, degraded or lost)")]
pub struct UnknownStatus(pub String);

impl FromStr for Status {
    type Err = UnknownStatus;

    fn from_str(s: &str) -> Result<Self, UnknownStatus> {
        Status::ALL
            .into_iter()
            .find(|st| st.as_str() == s)
            .ok_or_else(|| UnknownStatus(s.to_owned()))
    }
}

/// What became of one range of an epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Fate {
    /// Measured and used.
    Used,
    /// Outside the ETOA window: replaced by the range to the dead-reckoned position.
    ReplacedNlos,
    /// Refused by the innovation (chi-square) gate.
    Gated,
}

/// One range of an estimate and what became of it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct RangeReport {
    /// The anchor.
    pub anchor: AnchorId,
    /// The measured range, metres.
    pub measured_m: f64,
    /// The value that entered the filter (scale-corrected or replaced), metres; for a gated
    /// range the corrected value that was refused.
    pub used_m: f64,
    /// Used, replaced as NLOS, or refused by the gate.
    pub fate: Fate,
}

/// One position estimate of one tag, as `GET /api/v1/tags/{id}/position` returns it and the
/// WebSocket stream sends it: the JSON form of the tracker's estimate (and of a line of
/// `belfryd replay` output).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct PositionMessage {
    /// The tag.
    pub tag: TagId,
    /// The epoch's time, Unix seconds.
    pub t: f64,
    /// Position, metres, facility frame.
    pub x: f64,
    /// Position, metres.
    pub y: f64,
    /// Position, metres (the configured tag height when tracking in 2-D).
    pub z: f64,
    /// Position covariance, upper triangle `[xx, xy, xz, yy, yz, zz]`, m^2.
    #[cfg_attr(feature = "openapi", schema(min_items = 6, max_items = 6))]
    pub cov: [f64; 6],
    /// Velocity `[vx, vy, vz]`, m/s; only with the constant-velocity model.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(min_items = 3, max_items = 3))]
    pub velocity: Option<[f64; 3]>,
    /// Tracking status.
    pub status: Status,
    /// The CSS scale factor applied this epoch; only when scale correction applied.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale_factor: Option<f64>,
    /// Whether this estimate is a (re-)acquisition from a snapshot fix; left out when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub snapshot: bool,
    /// The epoch's ranges.
    pub ranges: Vec<RangeReport>,
}

// -------------------------------------------------------------------------------------------
// Tags and tracks

/// One row of the tag list (`GET /api/v1/tags`): a tag's latest position.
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
}

/// The answer of `GET /api/v1/tags/{id}/position`: the latest estimate when this server
/// process has tracked the tag, otherwise (a tag known only from the database, e.g. after a
/// restart) its last stored summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(untagged)]
pub enum PositionResponse {
    /// The latest estimate.
    Estimate(PositionMessage),
    /// The last stored position of a tag not tracked since the server started.
    Stored(TagSummary),
}

/// One stored estimate of a track: a [`PositionMessage`] without the tag.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct TrackRow {
    /// The epoch's time, Unix seconds.
    pub t: f64,
    /// Position, metres.
    pub x: f64,
    /// Position, metres.
    pub y: f64,
    /// Position, metres.
    pub z: f64,
    /// Position covariance, upper triangle `[xx, xy, xz, yy, yz, zz]`, m^2.
    #[cfg_attr(feature = "openapi", schema(min_items = 6, max_items = 6))]
    pub cov: [f64; 6],
    /// Velocity `[vx, vy, vz]`, m/s; only with the constant-velocity model.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(min_items = 3, max_items = 3))]
    pub velocity: Option<[f64; 3]>,
    /// Tracking status.
    pub status: Status,
    /// The CSS scale factor applied this epoch.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale_factor: Option<f64>,
    /// Whether the estimate was a (re-)acquisition from a snapshot fix; left out when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub snapshot: bool,
    /// The epoch's ranges.
    pub ranges: Vec<RangeReport>,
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
    /// CSV (`text/csv`): header
    /// `t,x,y,z,status,cov_xx,cov_xy,cov_xz,cov_yy,cov_yz,cov_zz,scale_factor`.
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
    /// Start, Unix seconds, inclusive; default: the beginning.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub from: Option<f64>,
    /// End, Unix seconds, inclusive; default: no end.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub to: Option<f64>,
    /// Rows per page, 1..=10000; default 1000.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", param(minimum = 1, maximum = 10000))]
    pub limit: Option<u32>,
    /// Cursor: the `next` of the previous page (or its `X-Belfry-Next` header); the page
    /// holds rows strictly after this time.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub after: Option<f64>,
    /// `json` (default), `csv` or `geojson`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", param(value_type = Option<TrackFormat>))]
    pub format: Option<String>,
}

// -------------------------------------------------------------------------------------------
// The floor plan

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
    /// The rectangle of the facility frame the image covers, `xmin,ymin,xmax,ymax`, metres:
    /// the image's left edge is at `xmin`, its bottom edge at `ymin`.
    #[cfg_attr(feature = "openapi", param(example = "0,0,9,9"))]
    pub bounds: String,
}

/// The query string of `GET /api/v1/floorplan`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::IntoParams))]
#[cfg_attr(feature = "openapi", into_params(parameter_in = Query))]
pub struct FloorplanGetQuery {
    /// `true`: answer `204 No Content` instead of `404` when there is no floor plan (a page
    /// that merely asks whether there is one, and browsers log every 404 as an error).
    #[serde(default)]
    pub optional: Option<bool>,
}

// -------------------------------------------------------------------------------------------
// The WebSocket stream

/// The query string of `GET /api/v1/stream` (WebSocket).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::IntoParams))]
#[cfg_attr(feature = "openapi", into_params(parameter_in = Query))]
pub struct StreamQuery {
    /// Comma-separated tag ids to receive (e.g. `R1,R2`); absent or empty: every tag.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tags: Option<String>,
    /// A read or admin token, for clients that cannot set the `Authorization` header
    /// (browsers opening a WebSocket).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub token: Option<String>,
}

/// A control message of the stream, told apart from estimates by its `type` field.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum StreamNotice {
    /// This subscriber fell behind and lost its `dropped` oldest messages:
    /// `{"type":"lagged","dropped":N}`.
    Lagged {
        /// Estimates lost.
        dropped: u64,
    },
}

/// One text message of the WebSocket stream: an estimate or a notice.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(untagged)]
pub enum StreamMessage {
    /// A control message (it has a `type` field).
    Notice(StreamNotice),
    /// An estimate (it has no `type` field).
    Position(PositionMessage),
}

// -------------------------------------------------------------------------------------------
// Anchors

/// Ranging technology of an anchor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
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
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum TwrFormula {
    /// `(Tr1*Tr2 - Tp1*Tp2) / (Tr1 + Tr2 + Tp1 + Tp2)` (the default).
    Asymmetric,
    /// `(Tr1 - Tp1 + Tr2 - Tp2) / 4`.
    Symmetric,
}

/// One anchor: the keys of an `[[anchors]]` entry of the facility file, as JSON. The body and
/// answer of `PUT /api/v1/anchors/{id}`, the answer of `GET /api/v1/anchors/{id}` and an
/// element of `GET /api/v1/anchors`. The server refuses unknown keys in a `PUT` body.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct AnchorBody {
    /// The anchor's id, as frames name it; must equal the path's `{id}` in a `PUT`.
    pub id: AnchorId,
    /// Position `[x, y, z]` in the facility frame, metres.
    #[cfg_attr(feature = "openapi", schema(min_items = 3, max_items = 3))]
    pub position: [f64; 3],
    /// Ranging technology.
    pub ranging: Ranging,
    /// Range variance of this anchor's measurements, m^2; default `tracking.range_variance`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub range_variance: Option<f64>,
    /// Worst-case range error for the geometry bound, metres; default one ultrasonic
    /// wavelength for ultrasonic anchors, `3 * sqrt(range_variance)` otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub range_error_m: Option<f64>,
    /// Air temperature at this anchor when frames carry none, degrees Celsius (default 20).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub temperature_c: Option<f64>,
    /// Ultrasonic carrier frequency, Hz (default 25 kHz).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frequency_hz: Option<f64>,
    /// Two-way ranging formula for `twr` frames (default `asymmetric`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub twr_formula: Option<TwrFormula>,
    /// Override of `tracking.scale_correction` for this anchor.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale_correction: Option<bool>,
}

// -------------------------------------------------------------------------------------------
// Geometry

/// The query string of `GET /api/v1/geometry`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::IntoParams))]
#[cfg_attr(feature = "openapi", into_params(parameter_in = Query))]
pub struct GeometryQuery {
    /// The point `x,y,z`, metres (e.g. `4.5,4.5,0`).
    #[cfg_attr(feature = "openapi", param(example = "4.5,4.5,0"))]
    pub at: String,
    /// Worst-case range error, metres (> 0); default: the largest of the anchors'.
    #[serde(default, skip_serializing_if = "Option::is_none")]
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
    /// Worst-case position error for the range error, metres.
    pub max_position_error_m: f64,
    /// Lower end of the position sensitivity interval; `null` at the facility origin, where
    /// the relative position error is undefined.
    pub sensitivity_min: Option<f64>,
    /// Upper end of the position sensitivity interval; `null` at the facility origin.
    pub sensitivity_max: Option<f64>,
    /// Geometric dilution of precision.
    pub gdop: f64,
    /// Root trace of the Cramer-Rao bound with each anchor's configured range variance, metres.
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
    /// The range error the bound assumes, metres.
    pub range_error_m: f64,
}

/// The query string of `GET /api/v1/geometry/grid`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::IntoParams))]
#[cfg_attr(feature = "openapi", into_params(parameter_in = Query))]
pub struct GridQuery {
    /// Spacing, metres (> 0); default 0.5.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step: Option<f64>,
    /// Height of the grid plane, metres; default `tracking.tag_height_m`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub z: Option<f64>,
    /// `xmin,ymin,xmax,ymax`, metres; default: the anchors' bounding box plus 1 m.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", param(example = "0,0,9,9"))]
    pub bounds: Option<String>,
    /// Worst-case range error, metres (> 0); default: the largest of the anchors'.
    #[serde(default, skip_serializing_if = "Option::is_none")]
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
    /// The range error assumed, metres.
    pub range_error_m: f64,
    /// Worst-case position error per cell, metres; `null` where the geometry is singular.
    pub max_position_error_m: Vec<Option<f64>>,
    /// GDOP per cell; `null` where the geometry is singular.
    pub gdop: Vec<Option<f64>>,
}

// -------------------------------------------------------------------------------------------
// System

/// One gateway's status (`GET /api/v1/gateways`): counters since the server started.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct GatewayStatus {
    /// The gateway.
    pub id: GatewayId,
    /// Unix time of its last authentic datagram, seconds; `null`: never seen.
    pub last_seen_t: Option<f64>,
    /// Authentic datagrams accepted.
    pub datagrams: u64,
    /// Frames accepted.
    pub frames: u64,
    /// Duplicate datagrams dropped.
    pub duplicates: u64,
    /// Datagrams refused after authentication.
    pub refused: u64,
    /// Highest cumulative sequence number acknowledged.
    pub acked: u64,
}

/// Overall health in `/healthz`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum HealthStatus {
    /// Everything works (HTTP 200).
    Ok,
    /// The store is failing to write (HTTP 503); tracking and the live API still work.
    Degraded,
}

/// The store writer's health in `/healthz`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct StoreHealthBody {
    /// Whether the last write succeeded (or none failed yet).
    pub healthy: bool,
    /// Failed write attempts since the last success.
    pub consecutive_failures: u64,
    /// Failed write attempts since start.
    pub failures: u64,
    /// Rows given up after the last retry since start.
    pub dropped_rows: u64,
    /// The last write error, also after recovery; `null`: none.
    pub last_error: Option<String>,
    /// When it happened, Unix seconds; `null`: never.
    pub last_error_t: Option<f64>,
}

/// The body of `GET /healthz` (unauthenticated).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct HealthBody {
    /// `ok` (HTTP 200) or `degraded` (HTTP 503).
    pub status: HealthStatus,
    /// The store writer.
    pub store: StoreHealthBody,
    /// Tags tracked by this process.
    pub tags: u64,
    /// Frame batches queued in front of the pipeline workers.
    pub queue_depth: u64,
}

/// The body of every error response: `{"error": "..."}`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ErrorBody {
    /// What went wrong, for people.
    pub error: String,
}

impl ErrorBody {
    /// An error body with this message.
    #[must_use]
    pub fn new(error: impl Into<String>) -> Self {
        Self {
            error: error.into(),
        }
    }
}

// -------------------------------------------------------------------------------------------
// OpenAPI schemas of the id newtypes

#[cfg(feature = "openapi")]
mod schema {
    //! `utoipa` schemas of the id newtypes: strings of 1-64 characters from `[A-Za-z0-9._:-]`.

    use std::borrow::Cow;

    use utoipa::openapi::RefOr;
    use utoipa::openapi::schema::{ObjectBuilder, Schema, Type};

    use crate::ids::MAX_ID_LEN;
    use crate::{AnchorId, GatewayId, TagId};

    /// The id pattern, as an ECMA-262 regular expression.
    pub const ID_PATTERN: &str = "^[A-Za-z0-9._:-]{1,64}$";

    fn id_schema(what: &str, example: &str) -> RefOr<Schema> {
        ObjectBuilder::new()
            .schema_type(Type::String)
            .description(Some(format!(
                "A {what} id: 1-64 characters from `[A-Za-z0-9._:-]`."
            )))
            .min_length(Some(1))
            .max_length(Some(MAX_ID_LEN))
            .pattern(Some(ID_PATTERN))
            .examples([example])
            .into()
    }

    macro_rules! id_schema {
        ($ty:ty, $name:literal, $what:literal, $example:literal) => {
            impl utoipa::PartialSchema for $ty {
                fn schema() -> RefOr<Schema> {
                    id_schema($what, $example)
                }
            }

            impl utoipa::ToSchema for $ty {
                fn name() -> Cow<'static, str> {
                    Cow::Borrowed($name)
                }
            }
        };
    }

    id_schema!(TagId, "TagId", "tag", "R1");
    id_schema!(AnchorId, "AnchorId", "anchor", "A1");
    id_schema!(GatewayId, "GatewayId", "gateway", "G1");
}

#[cfg(feature = "openapi")]
pub use schema::ID_PATTERN;

#[cfg(test)]
mod tests {
    use serde_json::{Value, json};

    use super::*;

    /// Lines of `belfryd replay` output (the tracker's `Estimate` serialised), copied verbatim:
    /// css-floor (scale factor), ceiling-room (snapshot acquisition in 3-D), ultrasonic-room
    /// (a range replaced as NLOS), css-floor with the constant-velocity model (velocity).
    const REPLAY_LINES: [&str; 4] = [
        r#"{"tag":"R1","t":1767225600.0,"x":1.7886596059085278,"y":2.145364932611451,"z":0.0,"cov":[0.3078049269179422,-0.05086033673001726,0.0,0.3078049269179422,0.0,0.0],"status":"ok","scale_factor":0.8854798568497757,"ranges":[{"anchor":"A1","measured_m":2.89315703291704,"used_m":2.5618322753513025,"fate":"used"},{"anchor":"A2","measured_m":8.957944581867652,"used_m":7.932079486020393,"fate":"used"},{"anchor":"A3","measured_m":10.715948406015317,"used_m":9.488756460568025,"fate":"used"},{"anchor":"A4","measured_m":8.181428025106923,"used_m":7.244489716498421,"fate":"used"}]}"#,
        r#"{"tag":"M1","t":1767225600.014234,"x":1.50383326853968,"y":1.5041491309149484,"z":0.7872772502760148,"cov":[4.0,0.0,0.0,4.0,0.0,4.0],"status":"ok","snapshot":true,"ranges":[{"anchor":"U1","measured_m":2.628311667402079,"used_m":2.628311667402079,"fate":"used"},{"anchor":"U2","measured_m":4.678336947458903,"used_m":4.678336947458903,"fate":"used"},{"anchor":"U3","measured_m":6.067155805501584,"used_m":6.067155805501584,"fate":"used"},{"anchor":"U4","measured_m":4.677999154399204,"used_m":4.677999154399204,"fate":"used"}]}"#,
        r#"{"tag":"M1","t":1767225601.4,"x":0.8745318985880928,"y":0.804075151246332,"z":0.2,"cov":[0.00011909632617097712,3.7663083612219527e-6,0.0,0.00013549066190477545,0.0,0.0],"status":"ok","ranges":[{"anchor":"B1","measured_m":2.0867643659129747,"used_m":2.0867643659129747,"fate":"used"},{"anchor":"B2","measured_m":2.467025674657565,"used_m":2.467025674657565,"fate":"used"},{"anchor":"B3","measured_m":4.718490400071867,"used_m":3.6050757061512817,"fate":"replaced_nlos"}]}"#,
        r#"{"tag":"R1","t":1767225602.0,"x":3.009850124358771,"y":2.2357365800340827,"z":0.0,"cov":[0.08528471486266784,-0.013619207884234104,0.0,0.08989066707469667,0.0,0.0],"velocity":[0.2936898270281845,0.003906631790316657,0.0],"status":"ok","scale_factor":0.847346724484555,"ranges":[{"anchor":"A1","measured_m":4.394445895864515,"used_m":3.7236193357853926,"fate":"used"},{"anchor":"A2","measured_m":7.739873496824225,"used_m":6.558356455458825,"fate":"used"},{"anchor":"A3","measured_m":11.581648067474935,"used_m":9.813671554107762,"fate":"used"},{"anchor":"A4","measured_m":7.292079420216046,"used_m":6.178919611401299,"fate":"used"}]}"#,
    ];

    /// Deserialises `text` as `T`, serialises it again and checks that nothing was lost.
    fn roundtrip<T>(text: &str) -> T
    where
        T: serde::de::DeserializeOwned + Serialize,
    {
        let v: T = serde_json::from_str(text).expect("parses");
        let back = serde_json::to_value(&v).expect("serialises");
        let orig: Value = serde_json::from_str(text).expect("is JSON");
        assert_eq!(back, orig, "round trip of {text}");
        v
    }

    #[test]
    fn replay_lines_are_position_messages() {
        let msgs: Vec<PositionMessage> = REPLAY_LINES.iter().map(|l| roundtrip(l)).collect();
        assert_eq!(msgs[0].tag.as_str(), "R1");
        assert_eq!(msgs[0].status, Status::Ok);
        assert_eq!(msgs[0].scale_factor, Some(0.8854798568497757));
        assert!(!msgs[0].snapshot && msgs[0].velocity.is_none());
        assert_eq!(msgs[0].ranges[3].anchor.as_str(), "A4");
        assert_eq!(msgs[0].ranges[3].used_m, 7.244489716498421);
        assert!(msgs[1].snapshot);
        assert_eq!(msgs[2].ranges[2].fate, Fate::ReplacedNlos);
        assert_eq!(
            msgs[3].velocity,
            Some([0.2936898270281845, 0.003906631790316657, 0.0])
        );
        // Exactly equal, bit for bit (serde_json's float_roundtrip).
        assert_eq!(msgs[2].cov[1], 3.7663083612219527e-6);
    }

    #[test]
    fn replay_lines_are_stream_positions() {
        for line in REPLAY_LINES {
            let m: StreamMessage = roundtrip(line);
            assert!(matches!(m, StreamMessage::Position(_)), "{line}");
        }
    }

    #[test]
    fn the_lagged_notice_has_its_fixed_form() {
        let n = StreamNotice::Lagged { dropped: 12 };
        assert_eq!(
            serde_json::to_string(&n).unwrap(),
            r#"{"type":"lagged","dropped":12}"#
        );
        let m: StreamMessage = roundtrip(r#"{"type":"lagged","dropped":3}"#);
        assert_eq!(
            m,
            StreamMessage::Notice(StreamNotice::Lagged { dropped: 3 })
        );
    }

    #[test]
    fn statuses_and_fates_have_snake_case_names() {
        for s in Status::ALL {
            assert_eq!(serde_json::to_value(s).unwrap(), json!(s.as_str()));
            assert_eq!(s.as_str().parse::<Status>(), Ok(s));
            assert_eq!(s.to_string(), s.as_str());
        }
        assert_eq!(
            "running".parse::<Status>(),
            Err(UnknownStatus("running".into()))
        );
        let fates: Vec<Fate> =
            serde_json::from_value(json!(["used", "replaced_nlos", "gated"])).unwrap();
        assert_eq!(fates, [Fate::Used, Fate::ReplacedNlos, Fate::Gated]);
        assert!(serde_json::from_value::<Status>(json!("Ok")).is_err());
    }

    #[test]
    fn unknown_fields_are_ignored_and_bad_ids_refused() {
        let mut v: Value = serde_json::from_str(REPLAY_LINES[0]).unwrap();
        v["future_field"] = json!(1);
        let m: PositionMessage = serde_json::from_value(v.clone()).unwrap();
        assert_eq!(m.t, 1767225600.0);
        v["tag"] = json!("bad id");
        assert!(serde_json::from_value::<PositionMessage>(v).is_err());
    }

    #[test]
    fn position_response_is_an_estimate_or_a_stored_summary() {
        let live: PositionResponse = roundtrip(REPLAY_LINES[0]);
        assert!(matches!(live, PositionResponse::Estimate(_)));
        let stored: PositionResponse =
            roundtrip(r#"{"id":"R1","t":1767225899.5,"x":2.1,"y":6.9,"z":0.0,"status":"lost"}"#);
        let PositionResponse::Stored(s) = stored else {
            panic!("a summary")
        };
        assert_eq!(s.status, Status::Lost);
    }

    #[test]
    fn track_pages_round_trip_and_leave_out_the_last_cursor() {
        let row = r#"{"t":1767225600.5,"x":2.3,"y":2.2,"z":0.0,"cov":[0.18,-0.03,0.0,0.18,0.0,0.0],"status":"ok","scale_factor":0.79,"ranges":[{"anchor":"A1","measured_m":5.3,"used_m":4.2,"fate":"used"}]}"#;
        let page: TrackPage = roundtrip(&format!(
            r#"{{"tag":"R1","rows":[{row},{row}],"next":1767225600.5}}"#
        ));
        assert_eq!(page.rows.len(), 2);
        assert_eq!(page.next, Some(1767225600.5));
        let last = TrackPage { next: None, ..page };
        let v = serde_json::to_value(&last).unwrap();
        assert!(v.get("next").is_none(), "{v}");
        // A row is an estimate without its tag.
        let mut est: Value = serde_json::from_str(REPLAY_LINES[1]).unwrap();
        est.as_object_mut().unwrap().remove("tag");
        let r: TrackRow = roundtrip(&est.to_string());
        assert!(r.snapshot);
    }

    #[test]
    fn track_query_names_and_formats() {
        let q = TrackQuery {
            from: Some(1.5),
            limit: Some(100),
            format: Some(TrackFormat::Csv.as_str().into()),
            ..TrackQuery::default()
        };
        assert_eq!(
            serde_json::to_value(&q).unwrap(),
            json!({"from": 1.5, "limit": 100, "format": "csv"})
        );
        for f in [TrackFormat::Json, TrackFormat::Csv, TrackFormat::Geojson] {
            assert_eq!(serde_json::to_value(f).unwrap(), json!(f.as_str()));
        }
    }

    #[test]
    fn anchor_bodies_are_facility_anchors() {
        let a: AnchorBody = roundtrip(r#"{"id":"A1","position":[0.0,0.0,0.0],"ranging":"css"}"#);
        assert_eq!(a.ranging, Ranging::Css);
        let full: AnchorBody = roundtrip(
            r#"{"id":"U1","position":[0.5,0.5,2.8],"ranging":"ultrasonic","range_variance":0.0004,"range_error_m":0.0137,"temperature_c":22.5,"frequency_hz":40000.0,"twr_formula":"symmetric","scale_correction":false}"#,
        );
        assert_eq!(full.twr_formula, Some(TwrFormula::Symmetric));
        assert!(
            serde_json::from_str::<AnchorBody>(r#"{"id":"A1","position":[0,0],"ranging":"css"}"#)
                .is_err(),
            "two coordinates"
        );
        assert!(
            serde_json::from_str::<AnchorBody>(r#"{"id":"A1","position":[0,0,0],"ranging":"ir"}"#)
                .is_err()
        );
    }

    #[test]
    fn geometry_bodies_round_trip() {
        let p: GeometryPoint = roundtrip(
            r#"{"singular_values":[1.3,1.1],"max_position_error_m":0.8,"sensitivity_min":0.7,"sensitivity_max":0.9,"gdop":1.2,"crlb_rms_m":0.6,"crlb_covariance_m2":[[0.2,0.0],[0.0,0.2]],"at":[4.5,4.5,0.0],"dims":2,"anchors":4,"range_error_m":2.77}"#,
        );
        assert_eq!(p.dims, 2);
        let at_origin: GeometryPoint = roundtrip(
            r#"{"singular_values":[1.0,0.5],"max_position_error_m":5.0,"sensitivity_min":null,"sensitivity_max":null,"gdop":2.0,"crlb_rms_m":1.0,"crlb_covariance_m2":[[1.0,0.0],[0.0,1.0]],"at":[0.0,0.0,0.0],"dims":2,"anchors":4,"range_error_m":2.77}"#,
        );
        assert_eq!(at_origin.sensitivity_min, None);
        let g: GeometryGrid = roundtrip(
            r#"{"xmin":-1.0,"ymin":-1.0,"step":5.5,"nx":3,"ny":1,"z":0.0,"range_error_m":2.77,"max_position_error_m":[4.1,null,3.9],"gdop":[1.6,null,1.5]}"#,
        );
        assert_eq!(g.max_position_error_m[1], None);
    }

    #[test]
    fn system_bodies_round_trip() {
        let gw: GatewayStatus = roundtrip(
            r#"{"id":"G1","last_seen_t":null,"datagrams":0,"frames":0,"duplicates":0,"refused":0,"acked":0}"#,
        );
        assert_eq!(gw.last_seen_t, None);
        let h: HealthBody = roundtrip(
            r#"{"status":"ok","store":{"healthy":true,"consecutive_failures":0,"failures":0,"dropped_rows":0,"last_error":null,"last_error_t":null},"tags":1,"queue_depth":0}"#,
        );
        assert_eq!(h.status, HealthStatus::Ok);
        let e: ErrorBody = roundtrip(r#"{"error":"unknown tag \"NOPE\""}"#);
        assert_eq!(e, ErrorBody::new("unknown tag \"NOPE\""));
    }
}
