//! The serde types of the HTTP and WebSocket API (`/api/v1/...`, `/healthz`), and the
//! vocabulary every Belfry crate shares.
//!
//! This module owns the JSON shape of every request and response body, query string and
//! stream message of the API, so that the server (which serialises them) and clients (which
//! deserialise them) cannot drift apart. `docs/api.md` describes the API for people; the
//! server's OpenAPI document (`GET /api/v1/openapi.json`) is generated from these types: with
//! the `openapi` feature each type derives `utoipa::ToSchema` (bodies) or `utoipa::IntoParams`
//! (query strings), and the id newtypes get a string schema with the id pattern.
//!
//! The types are defined here once and used as they are by `belfry-core` and the server:
//! the tracker emits an [`Estimate`], the facility file's `[[anchors]]` are [`Anchor`]s, a
//! tag's state is a [`Status`], and the geometry tool reports a [`GeometryPoint`]. There are
//! no mirrors to keep in step.
//!
//! Conventions: SI units, named in the field (`_m`, `_s`, `_m2`); times are Unix seconds
//! (`f64`); a covariance is the upper triangle `[xx, xy, xz, yy, yz, zz]` in m^2. Optional
//! fields are left out when absent unless a field's doc says it is `null`. Unknown fields are
//! ignored when deserialising, so a client keeps working when the server adds fields; the one
//! exception is [`Anchor`], the facility file's keys, where a typo must be an error.
//!
//! One concept per file: [`estimate`] (an estimate, its status and ranges, a track row),
//! [`tags`] (the tag list and tracks), [`registry`] (what a facility says about a tag: name,
//! kind, group, colour, metadata), [`anchors`], [`geometry`], [`floorplan`], [`stream`]
//! (the WebSocket), [`system`] (health, gateways, the error body), [`zone`] (a zone, the
//! body that changes one, their validation), [`event`] (zone, presence and equipment
//! events), [`report`] (time in zone).

pub mod anchors;
pub mod estimate;
pub mod event;
pub mod floorplan;
pub mod geometry;
pub mod registry;
pub mod report;
#[cfg(feature = "openapi")]
mod schema;
pub mod stream;
pub mod system;
pub mod tags;
pub mod zone;

pub use anchors::{Anchor, MAX_ANCHOR_COORDINATE_M, Ranging, TwrFormula};
pub use estimate::{Estimate, Fate, RangeReport, Status, TrackRow, UnknownStatus};
pub use event::{
    DEFAULT_EVENT_LIMIT, Event, EventKind, EventPage, EventQuery, MAX_EVENT_LIMIT, UnknownEventKind,
};
pub use floorplan::{BOUNDS_HEADER, FLOORPLAN_SOURCE_HEADER, FloorplanGetQuery, FloorplanQuery};
pub use geometry::{
    AnchorError, BOUNDS_PATTERN, GeometryGrid, GeometryPoint, GeometryQuery, GridQuery,
    POINT_PATTERN,
};
pub use registry::{
    ImportSummary, MAX_IMPORT_ROWS, MAX_TAG_METADATA_BYTES, MAX_TAG_NAME_CHARS, MAX_TAG_WORD_CHARS,
    RegistryEntry, RegistryImport, RegistryRow, TAG_COLOUR_PATTERN, TAG_NAME_PATTERN,
    TAG_WORD_PATTERN, TagInfo, TagInfoError,
};
pub use report::{
    ReportFormat, ZONE_TIME_CSV_HEADER, ZoneTimeBy, ZoneTimeQuery, ZoneTimeReport, ZoneTimeRow,
};
#[cfg(feature = "openapi")]
pub use schema::ID_PATTERN;
pub use stream::{StreamMessage, StreamNotice, StreamQuery};
pub use system::{ErrorBody, GatewayStatus, HealthBody, HealthStatus, StoreHealthBody};
pub use tags::{
    DEFAULT_TRACK_LIMIT, MAX_TRACK_LIMIT, NEXT_HEADER, PositionResponse, TRACK_CSV_HEADER,
    TagSummary, TrackFormat, TrackPage, TrackQuery,
};
pub use zone::{
    MAX_ZONE_KIND_LEN, MAX_ZONE_NAME_LEN, MAX_ZONE_VERTICES, MIN_ZONE_AREA_M2, Zone, ZoneBody,
    ZoneError, is_css_hex_colour, polygon_signed_area_m2, validate_polygon,
};

#[cfg(test)]
mod tests;
