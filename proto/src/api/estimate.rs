//! One position estimate of one tag ([`Estimate`]): what the tracker emits, what
//! `GET /api/v1/tags/{id}/position` returns, what the WebSocket stream sends and what
//! `belfryd replay` prints, as one type; its [`Status`], its ranges ([`RangeReport`] with
//! their [`Fate`]), and the stored form without the tag ([`TrackRow`]), with the one
//! conversion between the two.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::{AnchorId, TagId};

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
    /// With `tracking.nlos.method = "hypotheses"`: the posterior probability that this link
    /// was NLOS (its range carried a positive excess) this epoch; absent otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nlos_probability: Option<f64>,
}

/// One position estimate of one tag: what the tracker emits for an epoch, what
/// `GET /api/v1/tags/{id}/position` returns, what the WebSocket stream sends and what a line
/// of `belfryd replay` output is.
// The OpenAPI schema keeps the API's name, `PositionMessage`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[cfg_attr(feature = "openapi", schema(as = PositionMessage))]
pub struct Estimate {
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

/// One stored estimate of a track: a position message ([`Estimate`]) without the tag.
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

impl From<Estimate> for TrackRow {
    /// The stored form: everything but the tag.
    fn from(e: Estimate) -> Self {
        let Estimate {
            tag: _,
            t,
            x,
            y,
            z,
            cov,
            velocity,
            status,
            scale_factor,
            snapshot,
            ranges,
        } = e;
        TrackRow {
            t,
            x,
            y,
            z,
            cov,
            velocity,
            status,
            scale_factor,
            snapshot,
            ranges,
        }
    }
}

impl TrackRow {
    /// The estimate of `tag` this row stores.
    #[must_use]
    pub fn into_estimate(self, tag: TagId) -> Estimate {
        let TrackRow {
            t,
            x,
            y,
            z,
            cov,
            velocity,
            status,
            scale_factor,
            snapshot,
            ranges,
        } = self;
        Estimate {
            tag,
            t,
            x,
            y,
            z,
            cov,
            velocity,
            status,
            scale_factor,
            snapshot,
            ranges,
        }
    }
}
