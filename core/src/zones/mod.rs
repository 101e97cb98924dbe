//! Zones and their events: which zone each tag is in, and when that changes.
//!
//! This module owns the *decision* that a tag entered or left a zone, dwelt in it or went
//! silent, from the tracker's estimates; the vocabulary (`Zone`, `Event`) is
//! `belfry_proto::api`'s, the zones' validation is next to their keys there, and storing,
//! serving and publishing the events are the server's. Sans-IO: the time is the estimates'
//! `t` and the `now_t` of [`ZoneEngine::tick`]; the same engine runs in the server, in replay,
//! in tests and in the benchmark.
//!
//! The rules ([`ZoneEngine`]):
//! - **Hysteresis by uncertainty.** With `d` the signed distance of the estimate to the
//!   zone's boundary (positive inside), `n` the outward normal at the nearest boundary point
//!   and `sigma_n = sqrt(n^T C n)` the estimate's standard deviation along it (C the
//!   horizontal 2x2 covariance), the margin is `m = max(hysteresis_m, k * sigma_n)` with
//!   `k = confidence_sigmas` (1.645: one-sided 95 %). A tag outside enters when `d > m`; a tag
//!   inside exits when `d < -m`; in between nothing changes. Noise around a boundary
//!   therefore has to cross a band of width `2 m` to flap, and a tag whose estimate is
//!   uncertain needs to be further in (or out) before the engine says so.
//! - **A vague estimate never enters.** When `k * sigma_max` (the worst direction) exceeds
//!   half the zone's bounding-box's smaller side, the estimate cannot enter that zone,
//!   whatever `sigma_n` says; it still exits when it is confidently outside.
//! - **Height.** With `z_min_m` / `z_max_m` an estimate enters only inside the range (no
//!   margin: 2-D tracking reports the configured tag height, which must count as inside a
//!   range that holds it) and exits when past it by `max(hysteresis_m, k * sigma_z)`.
//! - **Dwell.** Once per visit, at the first estimate at least the zone's `dwell_s` after the
//!   `enter`; `duration_s` is the time inside so far.
//! - **Lost and found.** [`ZoneEngine::tick`] marks a tag silent for `lost_after_s` lost
//!   (stamped at its last sighting plus `lost_after_s`); its next estimate is `found`, with
//!   `duration_s` the silence. A lost tag keeps its visits (no `exit` for silence). An
//!   estimate the tracker itself calls lost is no sighting.
//! - **Changing zones.** [`ZoneEngine::set_zones`]: a removed zone's visitors `exit` then;
//!   a changed zone keeps its visitors, who re-decide at their next estimate.
//!
//! Every `enter` of a (tag, zone) is followed by its `exit` before the next `enter` (a
//! property test pins it), so a consumer can count occupancy from the events alone.
//!
//! - `geometry`: a polygon prepared for point-in-polygon and signed distance queries, and
//!   the grid that finds the few zones a point may be in;
//! - `engine`: the state machine and its serialisable state;
//! - `report`: time in zone, from the visits the events describe.

mod engine;
mod geometry;
mod report;

pub use engine::{EngineOptions, EngineState, TagState, Visit, Z95_ONE_SIDED, ZoneEngine};
pub use geometry::{Bbox, BoundaryDistance, Polygon, ZoneGrid};
pub use report::{VisitSpan, zone_time, zone_time_csv_line};

#[cfg(test)]
mod tests;
