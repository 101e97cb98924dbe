//! An event ([`Event`]): something that happened to a tag, a zone, an anchor or a gateway at
//! one instant, as a row of `GET /api/v1/events`, a WebSocket message
//! (`{"type": "event", ...}`) and an MQTT payload on `belfry/{site}/events/{kind}`; and its
//! [`EventKind`].
//!
//! The shape is flat (every field at the top level, the optional ones left out when absent),
//! so that the stream can add its `type` tag beside them, and the fields an event kind does
//! not use are simply absent. The zone engine (`belfry_core::zones`) emits the tag kinds;
//! the anchor and gateway kinds are the server's, named here so that the vocabulary and the
//! `kind` query parameter are complete from the start.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::time::When;
use crate::{AnchorId, GatewayId, TagId, ZoneId};

/// What happened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    /// A tag entered a zone (`tag`, `zone`, position).
    Enter,
    /// A tag left a zone (`tag`, `zone`, position, `duration_s` spent inside).
    Exit,
    /// A tag has been inside a zone for the zone's `dwell_s` (`tag`, `zone`, position,
    /// `duration_s` inside so far); once per visit.
    Dwell,
    /// A tag has not been seen for the engine's `lost_after_s` (`tag`, its last position,
    /// `duration_s` the silence).
    Lost,
    /// A lost tag was seen again (`tag`, position, `duration_s` it was silent).
    Found,
    /// An anchor stopped ranging (`anchor`).
    AnchorDown,
    /// An anchor ranges again (`anchor`, `duration_s` it was down).
    AnchorUp,
    /// A gateway stopped sending (`gateway`).
    GatewayDown,
    /// A gateway sends again (`gateway`, `duration_s` it was down).
    GatewayUp,
}

impl EventKind {
    /// Every kind.
    pub const ALL: [EventKind; 9] = [
        EventKind::Enter,
        EventKind::Exit,
        EventKind::Dwell,
        EventKind::Lost,
        EventKind::Found,
        EventKind::AnchorDown,
        EventKind::AnchorUp,
        EventKind::GatewayDown,
        EventKind::GatewayUp,
    ];

    /// The JSON name (`enter`, `anchor_down`, ...), also the MQTT topic level.
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            EventKind::Enter => "enter",
            EventKind::Exit => "exit",
            EventKind::Dwell => "dwell",
            EventKind::Lost => "lost",
            EventKind::Found => "found",
            EventKind::AnchorDown => "anchor_down",
            EventKind::AnchorUp => "anchor_up",
            EventKind::GatewayDown => "gateway_down",
            EventKind::GatewayUp => "gateway_up",
        }
    }
}

impl fmt::Display for EventKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A string that is not one of the [`EventKind`] names.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "unknown event kind {0:?} (expected enter, exit, dwell, lost, found, anchor_down, \
     anchor_up, gateway_down or gateway_up)"
)]
pub struct UnknownEventKind(pub String);

impl FromStr for EventKind {
    type Err = UnknownEventKind;

    fn from_str(s: &str) -> Result<Self, UnknownEventKind> {
        EventKind::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| UnknownEventKind(s.to_owned()))
    }
}

/// One event. Which optional fields are present depends on the [`kind`](Event::kind) (see
/// [`EventKind`]); the rest are left out of the JSON.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Event {
    /// When it happened, Unix seconds: the time of the estimate that showed it (`enter`,
    /// `exit`, `dwell`, `found`), or the last sighting plus `lost_after_s` (`lost`).
    pub t: f64,
    /// What happened.
    pub kind: EventKind,
    /// The tag, for the tag kinds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tag: Option<TagId>,
    /// The zone, for `enter`, `exit` and `dwell`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub zone: Option<ZoneId>,
    /// The anchor, for `anchor_down` and `anchor_up`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub anchor: Option<AnchorId>,
    /// The gateway, for `gateway_down` and `gateway_up`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gateway: Option<GatewayId>,
    /// The tag's position at `t` (for `lost`: its last known one), metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub x: Option<f64>,
    /// Position, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub y: Option<f64>,
    /// Position, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub z: Option<f64>,
    /// Seconds: inside the zone (`exit`, `dwell`), silent (`lost`, `found`), down (`*_up`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_s: Option<f64>,
}

impl Event {
    /// An event of `kind` for `tag` at `t` and position `[x, y, z]`, without zone or
    /// duration (add them with struct update syntax or the fields).
    #[must_use]
    pub fn tag(t: f64, kind: EventKind, tag: TagId, position: [f64; 3]) -> Self {
        Event {
            t,
            kind,
            tag: Some(tag),
            zone: None,
            anchor: None,
            gateway: None,
            x: Some(position[0]),
            y: Some(position[1]),
            z: Some(position[2]),
            duration_s: None,
        }
    }
}

/// Events per page of `GET /api/v1/events` at most.
pub const MAX_EVENT_LIMIT: u32 = 10_000;
/// Events per page by default.
pub const DEFAULT_EVENT_LIMIT: u32 = 1_000;

/// The query string of `GET /api/v1/events`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::IntoParams))]
#[cfg_attr(feature = "openapi", into_params(parameter_in = Query))]
pub struct EventQuery {
    /// Start, inclusive, a time (`Time`: Unix seconds, RFC 3339, a date, `now`, `today`,
    /// `yesterday` or `-15m`) not after `to`; default: the beginning.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub from: Option<When>,
    /// End, inclusive, a time not before `from`; default: no end.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub to: Option<When>,
    /// One tag's events only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", param(value_type = Option<TagId>))]
    pub tag: Option<String>,
    /// One zone's events only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", param(value_type = Option<ZoneId>))]
    pub zone: Option<String>,
    /// One kind of event only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kind: Option<EventKind>,
    /// Events per page, 1..=10000; default 1000.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", param(minimum = 1, maximum = 10000))]
    pub limit: Option<u32>,
    /// Cursor: the `next` of the previous page; the page holds the events stored after it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", param(minimum = 0))]
    pub after: Option<i64>,
}

/// One page of `GET /api/v1/events`: events in the order they happened (per tag in time
/// order), and the cursor of the next page when more follow.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct EventPage {
    /// The events.
    pub events: Vec<Event>,
    /// Pass as `after=` (with the same filters) for the next page; absent on the last.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub next: Option<i64>,
}
