//! The per-tag tracking state machine: frames in, estimates out.
//!
//! A [`Tracker`] owns everything about one tag between frames: the reorder buffer, the open
//! epoch, the odometry accumulated since the last epoch, the ETOA memory of each anchor's last
//! used range, the filter and the tag's status. It is deterministic and clock-free: time is
//! the frames' `t`, plus an explicit [`Tracker::advance_to`] the server calls from its own
//! wall-clock timer so that the last epoch of a tag that falls silent is still processed.
//! The same code runs in `belfryd replay`, the server and the tests.
//!
//! **Order.** Frames are buffered and released in `t` order once the newest `t` seen is
//! `reorder_window_s` past them; a frame older than the last one released is late: dropped
//! and counted. **Epochs.** Released ranges within `epoch_window_s` of the first range of the
//! open epoch join it (a repeated anchor replaces its earlier range); the first released frame
//! beyond the window closes it. Odometry up to the epoch's `t` enters its prediction.
//! **Status.** `ok` when the epoch used a measured range; `dead_reckoning` when it used none
//! (all replaced or gated) but one was used within `nlos.degraded_after_s`; `degraded`
//! after that, and `lost` after `lost_after_s`. A degraded tag is re-acquired from a snapshot
//! fix of its raw ranges as soon as they agree with each other again.

use std::collections::VecDeque;
use std::sync::Arc;

use belfry_proto::api::{Estimate, Fate, RangeReport, Status};
use belfry_proto::{Body, Frame, Odometry, TagId};
use serde::Serialize;

use crate::config::{Init, Model, NlosMethod, TrackingConfig};
use crate::filter::{Ekf, EpochInput, EpochRange, EpochSummary, RangeOutcome};
use crate::ranging;
use crate::{Dims, Vector3};

mod bias;
mod layout;
mod set;
mod sight;
mod snapshot;

pub use layout::Layout;
pub use set::TrackerSet;
pub use snapshot::{SnapshotError, TrackerSetSnapshot};

/// Most ranges one epoch holds; more anchors than this in one epoch are counted and ignored.
pub const MAX_EPOCH_RANGES: usize = 32;

/// Counters of what a tracker did with its input.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct TrackerStats {
    /// Frames accepted into the reorder buffer.
    pub frames: u64,
    /// Frames older than the last released one.
    pub late: u64,
    /// Ranging frames for an anchor not in the layout.
    pub unknown_anchor: u64,
    /// Ranging frames whose timings give no range (or do not fit the anchor's technology).
    pub bad_range: u64,
    /// Ranges beyond [`MAX_EPOCH_RANGES`] in one epoch.
    pub overflow: u64,
    /// Epochs processed into an estimate.
    pub epochs: u64,
    /// Epochs that could not start a track (snapshot init without a solvable epoch).
    pub unsolved: u64,
    /// Re-acquisitions from a snapshot fix.
    pub reacquired: u64,
    /// Ranges replaced by ETOA.
    pub replaced: u64,
    /// Ranges refused by the gate.
    pub gated: u64,
    /// Estimates withheld because the filter had diverged to a non-finite state (extreme
    /// anchor settings can do that); the tag's filter then starts afresh.
    #[serde(default)]
    pub diverged: u64,
}

impl TrackerStats {
    fn add(&mut self, o: &TrackerStats) {
        self.frames += o.frames;
        self.late += o.late;
        self.unknown_anchor += o.unknown_anchor;
        self.bad_range += o.bad_range;
        self.overflow += o.overflow;
        self.epochs += o.epochs;
        self.unsolved += o.unsolved;
        self.reacquired += o.reacquired;
        self.replaced += o.replaced;
        self.gated += o.gated;
        self.diverged += o.diverged;
    }
}

/// The filter in one of its six shapes.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
enum AnyEkf {
    P2(Ekf<2>),
    P3(Ekf<3>),
    Cv2(Ekf<4>),
    Cv3(Ekf<6>),
    Od2(Ekf<3>),
    Od3(Ekf<4>),
}

macro_rules! with_ekf {
    ($e:expr, $f:ident => $body:expr) => {
        match $e {
            AnyEkf::P2($f) => $body,
            AnyEkf::P3($f) => $body,
            AnyEkf::Cv2($f) => $body,
            AnyEkf::Cv3($f) => $body,
            AnyEkf::Od2($f) => $body,
            AnyEkf::Od3($f) => $body,
        }
    };
}

// After the macro: `acquire` uses it.
mod acquire;

impl AnyEkf {
    /// Whether this filter is of the model and dimension `t` asks for (a restored or running
    /// filter under a profile that changed is not).
    fn fits(&self, t: &TrackingConfig) -> bool {
        matches!(
            (self, t.model, t.dims()),
            (Self::P2(_), Model::Position, Dims::Two { .. })
                | (Self::P3(_), Model::Position, Dims::Three)
                | (Self::Cv2(_), Model::ConstantVelocity, Dims::Two { .. })
                | (Self::Cv3(_), Model::ConstantVelocity, Dims::Three)
                | (Self::Od2(_), Model::Odometry, Dims::Two { .. })
                | (Self::Od3(_), Model::Odometry, Dims::Three)
        )
    }

    fn new(t: &TrackingConfig, position: Vector3<f64>, variance: f64) -> Self {
        let h = t.tag_height_m;
        match (t.model, t.dims()) {
            (Model::Position, Dims::Two { .. }) => Self::P2(Ekf::new(2, h, position, variance)),
            (Model::Position, Dims::Three) => Self::P3(Ekf::new(3, h, position, variance)),
            (Model::ConstantVelocity, Dims::Two { .. }) => {
                Self::Cv2(Ekf::new(2, h, position, variance))
            }
            (Model::ConstantVelocity, Dims::Three) => Self::Cv3(Ekf::new(3, h, position, variance)),
            (Model::Odometry, Dims::Two { .. }) => Self::Od2(Ekf::odometry(
                2,
                h,
                position,
                variance,
                t.odometry.initial_heading_variance_rad2,
            )),
            (Model::Odometry, Dims::Three) => Self::Od3(Ekf::odometry(
                3,
                h,
                position,
                variance,
                t.odometry.initial_heading_variance_rad2,
            )),
        }
    }
}

/// The epoch being collected.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
struct OpenEpoch {
    t0: f64,
    /// (anchor index, measured range).
    ranges: Vec<(usize, f64)>,
}

/// Odometry accumulated for one prediction.
#[derive(Debug, Clone, Copy, Default, Serialize, serde::Deserialize)]
struct OdoAccum {
    /// Whether any odometry frame contributed.
    reported: bool,
    displacement_m: Vector3<f64>,
    /// Largest speed seen over the interval.
    speed_mps: Option<f64>,
}

impl OdoAccum {
    fn add(&mut self, d: Vector3<f64>, speed: Option<f64>) {
        self.reported = true;
        self.displacement_m += d;
        if let Some(s) = speed {
            self.speed_mps = Some(self.speed_mps.map_or(s, |m| m.max(s)));
        }
    }
}

/// The tracker of one tag.
#[derive(Debug, Clone)]
pub struct Tracker {
    tag: TagId,
    layout: Arc<Layout>,
    /// The profile this tag takes (index into the layout's profiles).
    profile: usize,
    /// The tag's kind from the tag registry, which a profile's `kinds` can name.
    kind: Option<String>,
    filter: Option<AnyEkf>,
    buffer: VecDeque<Frame>,
    max_t_seen: f64,
    released_t: f64,
    open: Option<OpenEpoch>,
    odo_current: OdoAccum,
    odo_next: OdoAccum,
    last_odom_t: Option<f64>,
    last_epoch_t: Option<f64>,
    /// Per anchor index: the range last used and its time (ETOA memory).
    previous: Vec<Option<(f64, f64)>>,
    /// Per anchor index: the link's posterior NLOS probability at its last epoch and that
    /// epoch's time (the hypotheses method's Markov chain).
    nlos_posterior: Vec<Option<(f64, f64)>>,
    /// The walking direction (unit x-y vector) last seen at speed, for body shadowing.
    walk_heading: Option<(f64, f64)>,
    /// The consistency watch: the ranges' normalised innovation squared, averaged over
    /// `nlos.reacquire_after_s`.
    nis_avg: f64,
    /// The mirror watch: the log-likelihood ratio for the estimate's mirror image across
    /// the row of its LOS anchors, summed while the geometry is ambiguous.
    mirror_evidence: f64,
    last_measured_t: Option<f64>,
    /// The CSS scale factor applied last (smoothing memory).
    scale_factor: Option<f64>,
    status: Status,
    stats: TrackerStats,
    // Scratch buffers, kept to avoid allocating per epoch.
    scratch_ranges: Vec<EpochRange>,
    scratch_out: Vec<RangeOutcome>,
}

impl Tracker {
    /// A tracker for `tag` against `layout`.
    #[must_use]
    pub fn new(tag: TagId, layout: Arc<Layout>) -> Self {
        Self::with_kind(tag, layout, None)
    }

    /// A tracker for `tag` of registry kind `kind` against `layout`: the profile is the
    /// first that matches the id or names the kind.
    #[must_use]
    pub fn with_kind(tag: TagId, layout: Arc<Layout>, kind: Option<&str>) -> Self {
        let n = layout.anchor_count();
        Self {
            profile: layout.profile_index(tag.as_str(), kind),
            kind: kind.map(str::to_owned),
            tag,
            layout,
            filter: None,
            buffer: VecDeque::new(),
            max_t_seen: f64::NEG_INFINITY,
            released_t: f64::NEG_INFINITY,
            open: None,
            odo_current: OdoAccum::default(),
            odo_next: OdoAccum::default(),
            last_odom_t: None,
            last_epoch_t: None,
            previous: vec![None; n],
            nlos_posterior: vec![None; n],
            walk_heading: None,
            nis_avg: 0.0,
            mirror_evidence: 0.0,
            last_measured_t: None,
            scale_factor: None,
            status: Status::Ok,
            stats: TrackerStats::default(),
            scratch_ranges: Vec::with_capacity(8),
            scratch_out: Vec::with_capacity(8),
        }
    }

    /// The tag.
    #[must_use]
    pub fn tag(&self) -> &TagId {
        &self.tag
    }

    /// What this tracker has counted.
    #[must_use]
    pub fn stats(&self) -> &TrackerStats {
        &self.stats
    }

    /// The status of the last estimate.
    #[must_use]
    pub fn status(&self) -> Status {
        self.status
    }

    /// The name of the profile this tag takes.
    #[must_use]
    pub fn profile_name(&self) -> &str {
        self.layout.profile_name(self.profile)
    }

    /// The odometry frame's estimated heading offset and its variance (rad, rad^2), for a
    /// tag on the odometry-driven model.
    #[must_use]
    pub fn heading_offset(&self) -> Option<(f64, f64)> {
        self.filter
            .as_ref()
            .and_then(|f| with_ekf!(f, ekf => ekf.heading_offset()))
    }

    /// Switches to a new layout (anchors changed); ETOA memory follows the anchors by id and
    /// an open epoch is re-mapped, dropping ranges of removed anchors.
    pub fn set_layout(&mut self, layout: Arc<Layout>) {
        let old = std::mem::replace(&mut self.layout, layout);
        self.rematch_profile();
        self.remap_anchors(|i| (old.anchor(i).id.as_str(), old.anchors[i].position));
    }

    /// Sets the tag's registry kind (`None`: no entry, or an entry without a kind) and
    /// re-matches its profile. A tag whose profile changes keeps its position, but a filter of
    /// another model (a cart that turns out to be a robot) starts again from the next epoch's
    /// fix: its state means something else under the new model.
    pub fn set_kind(&mut self, kind: Option<&str>) {
        if self.kind.as_deref() != kind {
            self.kind = kind.map(str::to_owned);
            self.rematch_profile();
        }
    }

    /// The tag's registry kind, as last set.
    #[must_use]
    pub fn kind(&self) -> Option<&str> {
        self.kind.as_deref()
    }

    /// Re-matches the profile (id and kind) and drops a filter the new profile's model does
    /// not fit.
    fn rematch_profile(&mut self) {
        self.profile = self
            .layout
            .profile_index(self.tag.as_str(), self.kind.as_deref());
        let t = &self.layout.profiles[self.profile].tracking;
        if self.filter.as_ref().is_some_and(|f| !f.fits(t)) {
            self.filter = None;
            self.scale_factor = None;
            self.nis_avg = 0.0;
            self.mirror_evidence = 0.0;
        }
    }

    /// Re-indexes the per-anchor memories from an old anchor list (`old(i)`: the id and
    /// position of old index `i`) to the current layout's: ETOA memory and NLOS posteriors
    /// follow their anchor by id unless it moved; an open epoch keeps the ranges of anchors
    /// that still exist.
    fn remap_anchors<'a>(&mut self, old: impl Fn(usize) -> (&'a str, Vector3<f64>)) {
        let mut previous = vec![None; self.layout.anchor_count()];
        let mut posterior = vec![None; self.layout.anchor_count()];
        for (i, (p, g)) in self.previous.iter().zip(&self.nlos_posterior).enumerate() {
            let (id, position) = old(i);
            if let Some(j) = self.layout.anchor_index(id) {
                // A moved anchor's old range says nothing about the new geometry.
                if self.layout.anchors[j].position == position {
                    previous[j] = *p;
                    posterior[j] = *g;
                }
            }
        }
        self.previous = previous;
        self.nlos_posterior = posterior;
        if let Some(open) = &mut self.open {
            open.ranges = open
                .ranges
                .iter()
                .filter_map(|&(i, r)| self.layout.anchor_index(old(i).0).map(|j| (j, r)))
                .collect();
        }
    }

    /// Takes one frame of this tag; estimates of the epochs it closes are appended to `out`.
    pub fn push(&mut self, frame: Frame, out: &mut Vec<Estimate>) {
        // Also refuses a NaN time (the parser already does; a caller building frames may not).
        if frame.t.is_nan() || frame.t < self.released_t {
            self.stats.late += 1;
            return;
        }
        self.stats.frames += 1;
        if frame.t > self.max_t_seen {
            self.max_t_seen = frame.t;
        }
        // Insert in t order; frames nearly always arrive in order, so search from the back.
        let pos = self
            .buffer
            .iter()
            .rposition(|f| f.t <= frame.t)
            .map_or(0, |p| p + 1);
        self.buffer.insert(pos, frame);
        let reorder = self.settings().reorder_window_s;
        self.release(self.max_t_seen - reorder, out);
    }

    /// Declares that time `t` has come (from the server's clock, on the frames' time base):
    /// releases buffered frames and closes an open epoch whose windows have passed.
    pub fn advance_to(&mut self, t: f64, out: &mut Vec<Estimate>) {
        let watermark = t - self.settings().reorder_window_s;
        self.release(watermark, out);
        if let Some(open) = &self.open
            && watermark > open.t0 + self.settings().epoch_window_s
        {
            self.close_epoch(out);
        }
    }

    /// Releases everything buffered and closes the open epoch (end of input).
    pub fn flush(&mut self, out: &mut Vec<Estimate>) {
        self.release(f64::INFINITY, out);
        if self.open.is_some() {
            self.close_epoch(out);
        }
    }

    /// The tracking settings of this tag's profile.
    fn settings(&self) -> &TrackingConfig {
        self.layout.profile_tracking(self.profile)
    }

    fn release(&mut self, watermark: f64, out: &mut Vec<Estimate>) {
        while self.buffer.front().is_some_and(|f| f.t <= watermark) {
            if let Some(f) = self.buffer.pop_front() {
                self.released_t = f.t;
                self.handle(f, out);
            }
        }
    }

    fn handle(&mut self, frame: Frame, out: &mut Vec<Estimate>) {
        let window = self.settings().epoch_window_s;
        if let Some(open) = &self.open
            && frame.t > open.t0 + window
        {
            self.close_epoch(out);
        }
        match &frame.body {
            Body::Odom(odo) => {
                let (d, speed) = self.odometry(frame.t, odo);
                match &self.open {
                    Some(open) if frame.t > open.t0 => self.odo_next.add(d, speed),
                    _ => self.odo_current.add(d, speed),
                }
            }
            body => {
                let Some(anchor) = frame.anchor() else { return };
                let Some(idx) = self.layout.anchor_index(anchor.as_str()) else {
                    self.stats.unknown_anchor += 1;
                    return;
                };
                let range_m = match ranging::range_m(body, &self.layout.anchors[idx].config) {
                    Ok(r) if r.is_finite() => r,
                    _ => {
                        self.stats.bad_range += 1;
                        return;
                    }
                };
                let open = self.open.get_or_insert_with(|| OpenEpoch {
                    t0: frame.t,
                    ranges: Vec::with_capacity(8),
                });
                if let Some(slot) = open.ranges.iter_mut().find(|(i, _)| *i == idx) {
                    slot.1 = range_m;
                } else if open.ranges.len() < MAX_EPOCH_RANGES {
                    open.ranges.push((idx, range_m));
                } else {
                    self.stats.overflow += 1;
                }
            }
        }
    }

    /// Displacement and speed of one odometry frame.
    fn odometry(&mut self, t: f64, odo: &Odometry) -> (Vector3<f64>, Option<f64>) {
        let dt = self.last_odom_t.map(|p| t - p).filter(|dt| *dt > 0.0);
        self.last_odom_t = Some(t);
        match *odo {
            Odometry::Displacement { dx_m, dy_m, dz_m } => {
                let d = Vector3::new(dx_m, dy_m, dz_m.unwrap_or(0.0));
                (d, dt.map(|dt| d.norm() / dt))
            }
            Odometry::Velocity {
                speed_mps,
                heading_rad,
            } => {
                // The first velocity frame only starts the clock: there is no interval yet.
                let dist = speed_mps * dt.unwrap_or(0.0);
                let d = Vector3::new(dist * heading_rad.cos(), dist * heading_rad.sin(), 0.0);
                (d, Some(speed_mps.abs()))
            }
        }
    }

    /// Closes the open epoch into `out`, never with a non-finite estimate: the API, the
    /// stream and the store hold positions as numbers, and a diverged filter (NaN or infinite
    /// state, e.g. after an anchor's `range_variance` of 1e-300 was put) would only go on
    /// diverging. Its estimate is withheld and counted, and the tag starts afresh with its
    /// next epoch (`init`), as a new tag does.
    fn close_epoch(&mut self, out: &mut Vec<Estimate>) {
        let start = out.len();
        self.close_epoch_unchecked(out);
        let finite = |e: &Estimate| {
            [e.x, e.y, e.z].iter().chain(&e.cov).all(|v| v.is_finite())
                && e.velocity.is_none_or(|v| v.iter().all(|c| c.is_finite()))
                && e.scale_factor.is_none_or(f64::is_finite)
        };
        if out[start..].iter().all(finite) {
            return;
        }
        let closed: Vec<Estimate> = out.drain(start..).collect();
        for e in closed {
            if finite(&e) {
                out.push(e);
            } else {
                self.stats.diverged += 1;
            }
        }
        self.filter = None;
        self.scale_factor = None;
    }

    fn close_epoch_unchecked(&mut self, out: &mut Vec<Estimate>) {
        let Some(open) = self.open.take() else { return };
        let odo = std::mem::take(&mut self.odo_current);
        self.odo_current = std::mem::take(&mut self.odo_next);
        let layout = Arc::clone(&self.layout);
        let t = &layout.profiles[self.profile].tracking;

        if self.filter.is_none() {
            match t.init {
                Init::Fixed => {
                    self.filter = Some(AnyEkf::new(t, t.initial_position(), t.initial_variance));
                    // First epoch: update the initial state directly, no prediction.
                    self.run_filter_epoch(&layout, &open, None, OdoAccum::default(), out);
                }
                Init::Snapshot => {
                    let solved = if t.nlos.method == NlosMethod::Hypotheses {
                        self.robust_fix(&layout, &open, out)
                    } else {
                        self.snapshot_fix(&layout, &open, out)
                    };
                    if !solved {
                        self.stats.unsolved += 1;
                    }
                }
            }
            return;
        }

        let degraded = self
            .last_measured_t
            .is_some_and(|m| open.t0 - m >= t.nlos.degraded_after_s);
        if degraded && self.snapshot_fix(&layout, &open, out) {
            self.stats.reacquired += 1;
            return;
        }
        if t.nlos.method == NlosMethod::Hypotheses
            && self.nis_avg > t.nlos.reacquire_nis
            && self.robust_fix(&layout, &open, out)
        {
            self.stats.reacquired += 1;
            return;
        }
        let dt = self.last_epoch_t.map(|p| (open.t0 - p).max(0.0));
        self.run_filter_epoch(&layout, &open, dt, odo, out);
    }

    fn run_filter_epoch(
        &mut self,
        layout: &Layout,
        open: &OpenEpoch,
        dt_s: Option<f64>,
        odo: OdoAccum,
        out: &mut Vec<Estimate>,
    ) {
        let profile = &layout.profiles[self.profile];
        let mut ranges = std::mem::take(&mut self.scratch_ranges);
        let mut outcomes = std::mem::take(&mut self.scratch_out);
        ranges.clear();
        let (p_nn, p_ln) = (
            profile.tracking.nlos.p_stay_nlos,
            profile.tracking.nlos.p_become_nlos,
        );
        // Body shadowing: the anchors behind the walking direction, seen from the estimate.
        let body = profile.tracking.body_shadowing.as_ref().and_then(|b| {
            let h = self.walk_heading?;
            let p = self
                .filter
                .as_ref()
                .map(|f| with_ekf!(f, ekf => ekf.position()))?;
            let [lo, hi] = b.excess_m;
            Some((b, h, p, (lo + hi) / 2.0, (hi - lo).powi(2) / 12.0))
        });
        // The obstacle map, at the unscented points of the estimate before the prediction.
        let map = (profile.tracking.nlos.method == NlosMethod::Hypotheses
            && !layout.obstacles.is_empty())
        .then(|| {
            let f = self.filter.as_ref()?;
            let (p, c) = with_ekf!(f, ekf => (ekf.position(), ekf.position_covariance()));
            Some(sight::sigma_points(p, c[(0, 0)], c[(0, 1)], c[(1, 1)]))
        })
        .flatten();
        for &(i, r) in &open.ranges {
            let link = &profile.links[i];
            let a = layout.anchors[i].position;
            let (mut range_m, mut variance_m2) = (r, link.variance_m2);
            if let Some((b, (hx, hy), p, mean, var)) = body {
                let (dx, dy) = (a.x - p.x, a.y - p.y);
                let d = dx.hypot(dy);
                if d > 1e-9 && -(dx * hx + dy * hy) / d >= b.half_angle_deg.to_radians().cos() {
                    range_m -= mean;
                    variance_m2 += var;
                }
            }
            // The Markov chain's prediction from the link's last posterior; a link unseen for
            // long starts again from the stationary prior.
            let prior_nlos = match self.nlos_posterior[i] {
                Some((g, t)) if open.t0 - t < profile.tracking.nlos.relax_after_s => {
                    g * p_nn + (1.0 - g) * p_ln
                }
                _ => profile.stationary_nlos,
            };
            let (prior_nlos, excess) = match &map {
                Some((pts, n)) => {
                    let s = sight::sight(&layout.obstacles, pts, *n, a);
                    let p_map = profile.tracking.nlos.map_nlos_probability;
                    (
                        s.blocked * p_map.max(prior_nlos) + (1.0 - s.blocked) * prior_nlos,
                        s.excess.filter(|_| s.blocked >= 0.5).unwrap_or(link.excess),
                    )
                }
                None => (prior_nlos, link.excess),
            };
            ranges.push(EpochRange {
                anchor: a,
                range_m,
                variance_m2,
                scale_corrected: link.scale_corrected,
                previous: self.previous[i],
                excess,
                prior_nlos,
            });
        }
        outcomes.clear();
        outcomes.resize(ranges.len(), RangeOutcome::default());
        let input = EpochInput {
            t: open.t0,
            dt_s,
            odometry_m: odo.reported.then_some(odo.displacement_m),
            odometry_speed_mps: odo.speed_mps,
            scale_prior: self.scale_factor,
        };
        let summary: EpochSummary = match self.filter.as_mut() {
            Some(f) => {
                with_ekf!(f, ekf => ekf.epoch(&profile.params, &input, &ranges, &mut outcomes))
            }
            None => return,
        };
        let mut reports = Vec::with_capacity(ranges.len());
        for (&(i, r), o) in open.ranges.iter().zip(&outcomes) {
            if o.fate != Fate::Gated {
                self.previous[i] = Some((o.used_m, open.t0));
            }
            if let Some(g) = o.nlos_probability {
                self.nlos_posterior[i] = Some((g, open.t0));
            }
            reports.push(RangeReport {
                anchor: layout.anchors[i].config.id.clone(),
                measured_m: r,
                used_m: o.used_m,
                fate: o.fate,
                nlos_probability: o.nlos_probability,
            });
        }
        self.stats.epochs += 1;
        if summary.scale_factor.is_some() {
            self.scale_factor = summary.scale_factor;
        }
        self.watch_consistency(&profile.tracking, dt_s, &outcomes);
        if let Some(b) = &profile.tracking.body_shadowing
            && let Some(v) = self
                .filter
                .as_ref()
                .and_then(|f| with_ekf!(f, ekf => ekf.velocity()))
        {
            let speed = v.x.hypot(v.y);
            if speed >= b.min_speed_mps.max(1e-6) {
                self.walk_heading = Some((v.x / speed, v.y / speed));
            }
        }
        if let (Some(floor), Some(f)) = (&profile.floor, self.filter.as_mut()) {
            with_ekf!(f, ekf => ekf.clamp_to(floor));
        }
        if profile.tracking.nlos.method == NlosMethod::Hypotheses
            && profile.tracking.nlos.mirror_watch
        {
            self.watch_mirror(layout, open, &outcomes);
        }
        self.stats.replaced += summary.replaced as u64;
        self.stats.gated += summary.gated as u64;
        if summary.used > 0 {
            self.last_measured_t = Some(open.t0);
        }
        let t = &profile.tracking;
        let since = self.last_measured_t.map_or(f64::INFINITY, |m| open.t0 - m);
        self.status = if summary.used > 0 {
            Status::Ok
        } else if since < t.nlos.degraded_after_s {
            Status::DeadReckoning
        } else if since < t.lost_after_s {
            Status::Degraded
        } else {
            Status::Lost
        };
        self.last_epoch_t = Some(open.t0);
        out.push(self.estimate(open.t0, summary.scale_factor, reports));
        self.scratch_ranges = ranges;
        self.scratch_out = outcomes;
    }

    fn estimate(&self, t: f64, scale_factor: Option<f64>, ranges: Vec<RangeReport>) -> Estimate {
        let (p, mut c, v) = match &self.filter {
            Some(f) => {
                with_ekf!(f, ekf => (ekf.position(), ekf.position_covariance(), ekf.velocity()))
            }
            None => (Vector3::zeros(), nalgebra::Matrix3::zeros(), None),
        };
        if let Some(floor) = self.bias_floor(&p, &c, &ranges) {
            c += floor;
        }
        Estimate {
            tag: self.tag.clone(),
            t,
            x: p.x,
            y: p.y,
            z: p.z,
            cov: [
                c[(0, 0)],
                c[(0, 1)],
                c[(0, 2)],
                c[(1, 1)],
                c[(1, 2)],
                c[(2, 2)],
            ],
            velocity: v.map(|v| [v.x, v.y, v.z]),
            status: self.status,
            scale_factor,
            snapshot: false,
            ranges,
        }
    }
}

#[cfg(test)]
mod tests;
