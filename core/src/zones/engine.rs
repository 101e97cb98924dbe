//! The zone engine: position estimates in, `enter` / `exit` / `dwell` / `lost` / `found`
//! events out, per tag, with the tags' zone memberships as serialisable state.
//!
//! Sans-IO like the tracker: time comes in as the estimates' `t` and as `tick(now_t)`, the
//! events go out into a caller's `Vec` (as `TrackerSet::push` does with estimates, so that a
//! worker reuses one buffer and an observation that changes nothing allocates nothing).

use std::collections::{BTreeMap, HashMap};
use std::hash::{BuildHasherDefault, Hasher};

use belfry_proto::api::{Estimate, Event, EventKind, Status, Zone};
use belfry_proto::{TagId, ZoneId};
use serde::{Deserialize, Serialize};

use super::geometry::{Polygon, ZoneGrid};
use crate::config::{ConfigError, TrackingConfig};

/// One-sided 95 % quantile of the standard normal: an estimate `k * sigma` inside a boundary
/// (along its normal) is inside with 95 % probability.
pub const Z95_ONE_SIDED: f64 = 1.645;

/// How the engine decides.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EngineOptions {
    /// A tag without an estimate for this long is `lost`, seconds (> 0). Default 10, the
    /// tracker's own `tracking.lost_after_s` default ([`EngineOptions::for_tracking`] takes
    /// the configured one).
    pub lost_after_s: f64,
    /// The least distance past a boundary for a transition, metres (>= 0): a tag enters only
    /// this far inside and exits only this far outside, so an estimate that wanders around
    /// the boundary does not flap even when its covariance claims centimetres.
    pub hysteresis_m: f64,
    /// The margin in standard deviations of the position along the boundary's normal (>= 0):
    /// the margin is `max(hysteresis_m, confidence_sigmas * sigma_n)`. Default 1.645, a
    /// one-sided 95 %: the tag is on the new side with 95 % probability.
    pub confidence_sigmas: f64,
}

impl Default for EngineOptions {
    fn default() -> Self {
        Self {
            lost_after_s: 10.0,
            hysteresis_m: 0.3,
            confidence_sigmas: Z95_ONE_SIDED,
        }
    }
}

impl EngineOptions {
    /// The defaults, with `lost_after_s` from the tracking settings (the tag is lost for the
    /// zone engine when the tracker would call it lost).
    #[must_use]
    pub fn for_tracking(t: &TrackingConfig) -> Self {
        Self {
            lost_after_s: t.lost_after_s,
            ..Self::default()
        }
    }

    /// Checks the values.
    ///
    /// # Errors
    /// [`ConfigError::Invalid`] naming the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |key: &str, reason: &str| ConfigError::Invalid {
            key: key.into(),
            reason: reason.into(),
        };
        if !(self.lost_after_s.is_finite() && self.lost_after_s > 0.0) {
            return Err(bad("lost_after_s", "must be a positive number of seconds"));
        }
        if !(self.hysteresis_m.is_finite() && self.hysteresis_m >= 0.0) {
            return Err(bad("hysteresis_m", "must be zero or a positive distance"));
        }
        if !(self.confidence_sigmas.is_finite() && self.confidence_sigmas >= 0.0) {
            return Err(bad("confidence_sigmas", "must be zero or positive"));
        }
        Ok(())
    }
}

/// A tag's visit of one zone.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Visit {
    zone: ZoneId,
    since_t: f64,
    dwell_fired: bool,
    /// The zone's index in the engine's list: runtime only, rebuilt from `zone` when zones
    /// are set or the state restored.
    #[serde(skip)]
    index: usize,
}

/// Equal visits are of the same zone since the same time with the same dwell; the runtime
/// index does not count (a restored state equals the checkpointed one).
impl PartialEq for Visit {
    fn eq(&self, other: &Self) -> bool {
        self.zone == other.zone
            && self.since_t.total_cmp(&other.since_t).is_eq()
            && self.dwell_fired == other.dwell_fired
    }
}

impl Visit {
    /// The zone.
    #[must_use]
    pub fn zone(&self) -> &ZoneId {
        &self.zone
    }

    /// When the tag entered, Unix seconds.
    #[must_use]
    pub fn since_t(&self) -> f64 {
        self.since_t
    }

    /// Whether this visit's `dwell` has fired.
    #[must_use]
    pub fn dwell_fired(&self) -> bool {
        self.dwell_fired
    }
}

/// What the engine knows of one tag.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TagState {
    last_seen_t: f64,
    position: [f64; 3],
    lost: bool,
    /// The zones it is inside, in the order it entered them.
    inside: Vec<Visit>,
}

impl TagState {
    /// The last estimate's time, Unix seconds.
    #[must_use]
    pub fn last_seen_t(&self) -> f64 {
        self.last_seen_t
    }

    /// The last estimate's position, metres.
    #[must_use]
    pub fn position(&self) -> [f64; 3] {
        self.position
    }

    /// Whether `lost` has fired and no estimate came since.
    #[must_use]
    pub fn is_lost(&self) -> bool {
        self.lost
    }

    /// The zones the tag is inside, in the order it entered them.
    #[must_use]
    pub fn visits(&self) -> &[Visit] {
        &self.inside
    }
}

/// Everything the engine remembers, for a checkpoint: every tag's last sighting and zone
/// visits. The zones themselves are not in it (they are configuration, stored apart);
/// [`ZoneEngine::restore`] joins the two again.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EngineState {
    /// Per tag, in id order (so that a checkpoint's bytes are deterministic).
    pub tags: BTreeMap<TagId, TagState>,
}

/// FNV-1a, for the tag map: a lookup per estimate is the engine's largest fixed cost, and
/// FNV hashes a short id in a few nanoseconds where SipHash takes tens (a `BTreeMap` spent a
/// quarter of `observe` comparing ids). Not flood-resistant, and need not be: tag ids come
/// from authenticated gateways, one tracker each.
#[derive(Debug, Clone, Copy)]
struct Fnv(u64);

impl Default for Fnv {
    fn default() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }
}

impl Hasher for Fnv {
    fn finish(&self) -> u64 {
        self.0
    }

    fn write(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.0 = (self.0 ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3);
        }
    }
}

type TagMap = HashMap<TagId, TagState, BuildHasherDefault<Fnv>>;

/// A zone and its prepared polygon.
#[derive(Debug, Clone)]
struct Prepared {
    zone: Zone,
    polygon: Polygon,
    /// The largest `confidence_sigmas * sigma` an estimate may have in its worst direction to
    /// enter: half the bounding box's smaller side. A position that uncertain cannot be said
    /// to be in a zone that small, whatever the covariance along the nearest normal says.
    max_enter_spread_m: f64,
}

impl Prepared {
    fn new(zone: Zone) -> Self {
        let polygon = Polygon::new(&zone.polygon);
        Prepared {
            max_enter_spread_m: polygon.half_size_m(),
            polygon,
            zone,
        }
    }
}

/// The position's uncertainty as the engine uses it; the square roots are taken when a
/// decision needs them (most observations need none, or one).
#[derive(Debug, Clone, Copy)]
struct Spread {
    cxx: f64,
    cxy: f64,
    cyy: f64,
    czz: f64,
}

impl Spread {
    fn new(cov: [f64; 6]) -> Self {
        let [cxx, cxy, _, cyy, _, czz] = cov;
        Spread { cxx, cxy, cyy, czz }
    }

    /// Standard deviation in the worst horizontal direction (the larger eigenvalue of the
    /// 2x2 covariance), metres.
    fn sigma_max_m(&self) -> f64 {
        let half_sum = 0.5 * (self.cxx + self.cyy);
        let half_diff = 0.5 * (self.cxx - self.cyy);
        let lambda_max = half_sum + (half_diff * half_diff + self.cxy * self.cxy).sqrt();
        lambda_max.max(0.0).sqrt()
    }

    /// Standard deviation of the height, metres.
    fn sigma_z_m(&self) -> f64 {
        self.czz.max(0.0).sqrt()
    }

    /// Variance along the unit vector `n`, m^2.
    fn variance_along(&self, n: [f64; 2]) -> f64 {
        n[0] * n[0] * self.cxx + 2.0 * n[0] * n[1] * self.cxy + n[1] * n[1] * self.cyy
    }
}

/// The zone engine. See the module documentation of [`crate::zones`] for the rules.
///
/// # Examples
/// ```
/// use belfry_core::zones::{EngineOptions, ZoneEngine};
/// use belfry_proto::api::{EventKind, Zone};
/// use belfry_proto::{TagId, ZoneId};
///
/// let dock = Zone {
///     id: ZoneId::new("dock").unwrap(),
///     name: "Dock".into(),
///     polygon: vec![[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]],
///     z_min_m: None, z_max_m: None, kind: None, colour: None, dwell_s: None,
/// };
/// let mut engine = ZoneEngine::new(vec![dock], EngineOptions::default());
/// let tag = TagId::new("R1").unwrap();
/// let cov = [0.01, 0.0, 0.0, 0.01, 0.0, 0.0];
/// let mut events = Vec::new();
/// engine.observe(&tag, 0.0, [-2.0, 5.0, 0.0], cov, &mut events);
/// engine.observe(&tag, 1.0, [5.0, 5.0, 0.0], cov, &mut events);
/// assert_eq!(events.len(), 1);
/// assert_eq!(events[0].kind, EventKind::Enter);
/// ```
#[derive(Debug, Clone)]
pub struct ZoneEngine {
    zones: Vec<Prepared>,
    /// Which zones' bounding boxes may hold a point.
    grid: ZoneGrid,
    options: EngineOptions,
    /// Per tag; [`ZoneEngine::state`] gives it in tag order, and every method that emits
    /// events for several tags sorts them by tag, so that nothing depends on hash order.
    tags: TagMap,
}

impl ZoneEngine {
    /// An engine over `zones` (validated: `config::validate_zones`; an invalid zone gives
    /// meaningless answers, never a panic) with no tag known yet.
    #[must_use]
    pub fn new(zones: Vec<Zone>, options: EngineOptions) -> Self {
        let mut engine = ZoneEngine {
            zones: Vec::new(),
            grid: ZoneGrid::new(&[]),
            options,
            tags: TagMap::default(),
        };
        engine.install(zones, None, &mut Vec::new());
        engine
    }

    /// An engine over `zones` continuing from a checkpointed `state`. A visit of a zone that
    /// no longer exists ends with an `exit` at the tag's last sighting (the last time the
    /// checkpoint knew it inside), so that every `enter` still gets its `exit`.
    #[must_use]
    pub fn restore(
        zones: Vec<Zone>,
        options: EngineOptions,
        state: EngineState,
        out: &mut Vec<Event>,
    ) -> Self {
        let mut engine = ZoneEngine {
            zones: Vec::new(),
            grid: ZoneGrid::new(&[]),
            options,
            tags: state.tags.into_iter().collect(),
        };
        engine.install(zones, None, out);
        engine
    }

    /// The options.
    #[must_use]
    pub fn options(&self) -> &EngineOptions {
        &self.options
    }

    /// The zones, in the order they were given.
    pub fn zones(&self) -> impl Iterator<Item = &Zone> {
        self.zones.iter().map(|p| &p.zone)
    }

    /// The state to checkpoint (a copy, in tag order).
    #[must_use]
    pub fn state(&self) -> EngineState {
        EngineState {
            tags: self
                .tags
                .iter()
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect(),
        }
    }

    /// What the engine knows of `tag`.
    #[must_use]
    pub fn tag(&self, tag: &str) -> Option<&TagState> {
        self.tags.get(tag)
    }

    /// The tags inside `zone` and since when, in tag order.
    #[must_use]
    pub fn occupants(&self, zone: &str) -> Vec<(&TagId, f64)> {
        let mut v: Vec<_> = self
            .tags
            .iter()
            .filter_map(|(id, s)| {
                s.inside
                    .iter()
                    .find(|v| v.zone.as_str() == zone)
                    .map(|v| (id, v.since_t))
            })
            .collect();
        v.sort_by(|a, b| a.0.cmp(b.0));
        v
    }

    /// Replaces the zones (the zones API changed one, or the facility was reloaded), at
    /// `now_t`. A zone whose id stays keeps its visitors, with their entry time and dwell,
    /// even if its polygon changed: the next estimate of each re-decides with the usual
    /// margins against the new outline (so a tag now clearly outside exits then, one near
    /// the new boundary does not flap). A visit of a removed zone ends now with an `exit` at
    /// the tag's last position, so that every `enter` gets its `exit` and occupancy counts
    /// stay right. A new zone is entered at its visitors' next estimates.
    pub fn set_zones(&mut self, zones: Vec<Zone>, now_t: f64, out: &mut Vec<Event>) {
        self.install(zones, Some(now_t), out);
    }

    /// Installs `zones`, remapping every visit; `exit_t`: when a visit of a removed zone
    /// ends (`None`: at its tag's last sighting).
    fn install(&mut self, zones: Vec<Zone>, exit_t: Option<f64>, out: &mut Vec<Event>) {
        self.zones = zones.into_iter().map(Prepared::new).collect();
        let boxes: Vec<_> = self.zones.iter().map(|p| p.polygon.bbox()).collect();
        self.grid = ZoneGrid::new(&boxes);
        let index: BTreeMap<&str, usize> = self
            .zones
            .iter()
            .enumerate()
            .map(|(i, p)| (p.zone.id.as_str(), i))
            .collect();
        let first = out.len();
        for (tag, st) in &mut self.tags {
            let (last_t, position) = (st.last_seen_t, st.position);
            st.inside.retain_mut(|v| match index.get(v.zone.as_str()) {
                Some(&i) => {
                    v.index = i;
                    true
                }
                None => {
                    let t = exit_t.unwrap_or(last_t);
                    out.push(Event {
                        zone: Some(v.zone.clone()),
                        duration_s: Some(t - v.since_t),
                        ..Event::tag(t, EventKind::Exit, tag.clone(), position)
                    });
                    false
                }
            });
        }
        // Stable: a tag's exits keep the order it entered the zones.
        out[first..].sort_by(|a, b| a.tag.cmp(&b.tag));
    }

    /// Forgets `tag` (deleted, or evicted by the server), without events: whoever removes a
    /// tag decides what its history says. Returns whether it was known.
    pub fn forget(&mut self, tag: &str) -> bool {
        self.tags.remove(tag).is_some()
    }

    /// One estimate: [`ZoneEngine::observe`] with its tag, time, position and covariance.
    /// An estimate whose status is `lost` is skipped: the tracker has had no usable range for
    /// `tracking.lost_after_s`, so the position is a bare prediction and no sighting; the
    /// engine's own `lost` then follows from the last estimate that was one.
    pub fn observe_estimate(&mut self, e: &Estimate, out: &mut Vec<Event>) {
        if e.status == Status::Lost {
            return;
        }
        self.observe(&e.tag, e.t, [e.x, e.y, e.z], e.cov, out);
    }

    /// One position of `tag` at `t` (Unix seconds) with its covariance (upper triangle
    /// `[xx, xy, xz, yy, yz, zz]`, m^2): appends, in this order, `found` (if the tag was
    /// lost), `exit`s (in the order the zones were entered), `enter`s (in zone order) and
    /// `dwell`s to `out`.
    ///
    /// An observation older than the tag's last one is ignored (the tracker emits in time
    /// order; a straggler must not move a tag back in time). One with a non-finite position
    /// or covariance only counts as a sighting (it says the tag is alive, not where).
    pub fn observe(
        &mut self,
        tag: &TagId,
        t: f64,
        position: [f64; 3],
        cov: [f64; 6],
        out: &mut Vec<Event>,
    ) {
        let st = match self.tags.get_mut(tag.as_str()) {
            Some(st) => st,
            None => self.tags.entry(tag.clone()).or_insert(TagState {
                last_seen_t: t,
                position,
                lost: false,
                inside: Vec::new(),
            }),
        };
        if t < st.last_seen_t || t.is_nan() {
            return;
        }
        // A gap in the estimates themselves as long as `lost_after_s` is a silence whether
        // or not a tick saw it: the same events follow from the same estimates (frames
        // re-processed after a restart, `belfryd replay`), not from when the clock looked.
        let after = self.options.lost_after_s;
        if !st.lost && t - st.last_seen_t >= after {
            out.push(Event {
                duration_s: Some(after),
                ..Event::tag(
                    st.last_seen_t + after,
                    EventKind::Lost,
                    tag.clone(),
                    st.position,
                )
            });
            st.lost = true;
        }
        if st.lost {
            st.lost = false;
            out.push(Event {
                duration_s: Some(t - st.last_seen_t),
                ..Event::tag(t, EventKind::Found, tag.clone(), position)
            });
        }
        st.last_seen_t = t;
        if !(position.iter().all(|v| v.is_finite()) && cov.iter().all(|v| v.is_finite())) {
            return;
        }
        st.position = position;
        let spread = Spread::new(cov);
        let o = &self.options;
        let xy = [position[0], position[1]];
        let z = position[2];

        // Exits first: a tag moving from one zone into its neighbour leaves before it enters.
        let mut i = 0;
        while i < st.inside.len() {
            let p = &self.zones[st.inside[i].index];
            if leaves(p, o, xy, z, &spread) {
                let v = st.inside.remove(i);
                out.push(Event {
                    zone: Some(v.zone),
                    duration_s: Some(t - v.since_t),
                    ..Event::tag(t, EventKind::Exit, tag.clone(), position)
                });
            } else {
                i += 1;
            }
        }
        for &index in self.grid.candidates(xy) {
            let index = index as usize;
            let p = &self.zones[index];
            // The cheap rejections first (a tag must be hysteresis_m inside the bounding box
            // and within the height range), then the visit list, then the edges.
            if !p.polygon.bbox().contains_with_margin(xy, o.hysteresis_m)
                || p.zone.z_min_m.is_some_and(|m| z < m)
                || p.zone.z_max_m.is_some_and(|m| z > m)
                || st.inside.iter().any(|v| v.index == index)
            {
                continue;
            }
            if enters(p, o, xy, &spread) {
                st.inside.push(Visit {
                    zone: p.zone.id.clone(),
                    since_t: t,
                    dwell_fired: false,
                    index,
                });
                out.push(Event {
                    zone: Some(p.zone.id.clone()),
                    ..Event::tag(t, EventKind::Enter, tag.clone(), position)
                });
            }
        }
        for v in &mut st.inside {
            if !v.dwell_fired
                && let Some(d) = self.zones[v.index].zone.dwell_s
                && t - v.since_t >= d
            {
                v.dwell_fired = true;
                out.push(Event {
                    zone: Some(v.zone.clone()),
                    duration_s: Some(t - v.since_t),
                    ..Event::tag(t, EventKind::Dwell, tag.clone(), position)
                });
            }
        }
    }

    /// The time has come to `now_t` (Unix seconds, the same clock as the estimates): appends
    /// a `lost` for every tag silent for `lost_after_s`, in tag order, stamped at its last
    /// sighting plus `lost_after_s` (so that the event's time does not depend on how often
    /// the caller ticks) with its last position. A lost tag keeps its visits: a tag that
    /// falls silent in a room (a flat battery, a shielded corner) is most likely still there,
    /// and its next estimate decides with the usual margins.
    pub fn tick(&mut self, now_t: f64, out: &mut Vec<Event>) {
        let after = self.options.lost_after_s;
        let first = out.len();
        for (tag, st) in &mut self.tags {
            if !st.lost && now_t - st.last_seen_t >= after {
                st.lost = true;
                out.push(Event {
                    duration_s: Some(after),
                    ..Event::tag(
                        st.last_seen_t + after,
                        EventKind::Lost,
                        tag.clone(),
                        st.position,
                    )
                });
            }
        }
        out[first..].sort_by(|a, b| a.tag.cmp(&b.tag));
    }

    /// When the next `lost` is due (the earliest last sighting plus `lost_after_s` of a tag
    /// not yet lost), so that a driver can sleep until then; `None` without such a tag.
    #[must_use]
    pub fn next_deadline(&self) -> Option<f64> {
        self.tags
            .values()
            .filter(|s| !s.lost)
            .map(|s| s.last_seen_t + self.options.lost_after_s)
            .min_by(f64::total_cmp)
    }
}

/// Whether an estimate outside zone `p` is confidently inside it: far enough past the
/// boundary along its normal (`max(hysteresis_m, k * sigma_n)`), and not so uncertain in
/// any direction that the zone is small next to it. The height range was checked already.
fn enters(p: &Prepared, o: &EngineOptions, xy: [f64; 2], s: &Spread) -> bool {
    if o.confidence_sigmas * s.sigma_max_m() > p.max_enter_spread_m {
        return false;
    }
    let b = p.polygon.boundary_distance(xy);
    beyond(b.signed_m, b.normal, o, s)
}

/// Whether a distance `d` past a boundary (along `normal`) is beyond the margin
/// `max(hysteresis_m, k * sigma_n)`, without the square root: `d > h` and `d^2 > k^2 n^T C n`.
fn beyond(d: f64, normal: [f64; 2], o: &EngineOptions, s: &Spread) -> bool {
    d > o.hysteresis_m
        && d * d > o.confidence_sigmas * o.confidence_sigmas * s.variance_along(normal)
}

/// Whether an estimate inside zone `p` is confidently outside it: past its height range by
/// the margin, or outside the polygon by `max(hysteresis_m, k * sigma_n)`.
fn leaves(p: &Prepared, o: &EngineOptions, xy: [f64; 2], z: f64, s: &Spread) -> bool {
    if p.zone.z_min_m.is_some() || p.zone.z_max_m.is_some() {
        let z_margin = o.hysteresis_m.max(o.confidence_sigmas * s.sigma_z_m());
        if p.zone.z_min_m.is_some_and(|m| z < m - z_margin)
            || p.zone.z_max_m.is_some_and(|m| z > m + z_margin)
        {
            return true;
        }
    }
    let b = p.polygon.boundary_distance(xy);
    beyond(-b.signed_m, b.normal, o, s)
}
