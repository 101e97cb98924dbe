//! The WebSocket stream (`/api/v1/stream`): its query string and messages.

use serde::{Deserialize, Serialize};

use super::Estimate;

/// The query string of `GET /api/v1/stream` (WebSocket).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::IntoParams))]
#[cfg_attr(feature = "openapi", into_params(parameter_in = Query))]
pub struct StreamQuery {
    /// Comma-separated tag ids to receive (e.g. `R1,R2`); absent or empty: every tag.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tags: Option<String>,
    /// Events to receive as well, as `{"type":"event", ...}` messages: `all`, or
    /// comma-separated kinds (`enter,exit`); absent: none (positions only, as before events
    /// existed). The `tags` filter applies to them too.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(
        feature = "openapi",
        param(
            pattern = "^(all|(enter|exit|dwell|lost|found|anchor_down|anchor_up|gateway_down|gateway_up)(,(enter|exit|dwell|lost|found|anchor_down|anchor_up|gateway_down|gateway_up))*)$"
        )
    )]
    pub events: Option<String>,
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
    Position(Estimate),
}
