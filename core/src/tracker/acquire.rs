//! Starting and restarting a track: the snapshot fix of the published method, the robust
//! multi-start fix of the hypotheses method, and the consistency watch that decides when a
//! running track has been lost.

use belfry_proto::api::{Estimate, Fate, RangeReport, Status};

use super::layout::Profile;
use super::{AnyEkf, Layout, OpenEpoch, Tracker};
use crate::config::TrackingConfig;
use crate::filter::RangeOutcome;
use crate::solve::{self, Side};
use crate::{Dims, Vector3};

impl Tracker {
    /// What both fixes start from: this tag's profile, its dimensions and the epoch's anchor
    /// positions; `None` when the epoch has too few ranges to fix a position.
    fn fix_inputs<'a>(
        &self,
        layout: &'a Layout,
        open: &OpenEpoch,
    ) -> Option<(&'a Profile, Dims, Vec<Vector3<f64>>)> {
        let profile = &layout.profiles[self.profile];
        let dims = profile.tracking.dims();
        (open.ranges.len() > dims.count()).then(|| (profile, dims, epoch_anchors(layout, open)))
    }

    /// The estimate of an epoch that (re)started the track from a fix: the track counts as
    /// measured now, status `ok`, flagged `snapshot`.
    fn emit_fix(&mut self, t0: f64, reports: Vec<RangeReport>, out: &mut Vec<Estimate>) {
        self.last_measured_t = Some(t0);
        self.last_epoch_t = Some(t0);
        self.status = Status::Ok;
        self.stats.epochs += 1;
        let mut est = self.estimate(t0, None, reports);
        est.snapshot = true;
        out.push(est);
    }

    /// Starts or restarts the track from a snapshot solve of the epoch's raw ranges; `false`
    /// when they are too few or do not agree (residual beyond 3 sigma).
    pub(super) fn snapshot_fix(
        &mut self,
        layout: &Layout,
        open: &OpenEpoch,
        out: &mut Vec<Estimate>,
    ) -> bool {
        let Some((profile, dims, anchors)) = self.fix_inputs(layout, open) else {
            return false;
        };
        let t = &profile.tracking;
        let ranges: Vec<f64> = open.ranges.iter().map(|&(_, r)| r).collect();
        let weights: Vec<f64> = open
            .ranges
            .iter()
            .map(|&(i, _)| 1.0 / profile.links[i].variance_m2)
            .collect();
        let Ok(fit) = solve::snapshot(&anchors, &ranges, Some(&weights), dims, Side::Below) else {
            return false;
        };
        let sigma = open
            .ranges
            .iter()
            .map(|&(i, _)| profile.links[i].variance_m2.sqrt())
            .fold(0.0, f64::max);
        if !fit.converged || fit.rms_residual_m > 3.0 * sigma + 1e-3 {
            return false;
        }
        let p = fit.position;
        // Start from the fix's own covariance (the CRLB of its geometry at the fix, scaled up
        // by a residual beyond the noise), never tighter than the largest range variance (a
        // snapshot cannot tell an NLOS range) and never looser than the initial variance:
        // the first estimate of a track then says what the fix knows, not 100 m^2.
        let sigmas: Vec<f64> = open
            .ranges
            .iter()
            .map(|&(i, _)| profile.links[i].variance_m2.sqrt())
            .collect();
        let scale = (fit.rms_residual_m / sigma.max(1e-9)).powi(2).max(1.0);
        let d = dims.count();
        #[allow(clippy::cast_precision_loss)]
        let fix_variance = crate::geometry::crlb_covariance(&anchors, p, dims, &sigmas)
            .ok()
            .map(|c| (0..d).map(|k| c[k][k]).sum::<f64>() / d as f64 * scale)
            .filter(|v| v.is_finite());
        let variance = fix_variance
            .map_or(t.initial_variance, |v| v.min(t.initial_variance))
            .max(profile.max_range_variance_m2);
        self.filter = Some(AnyEkf::new(t, p, variance));
        for prev in &mut self.previous {
            *prev = None;
        }
        let mut reports = Vec::with_capacity(open.ranges.len());
        for &(i, r) in &open.ranges {
            self.previous[i] = Some((r, open.t0));
            reports.push(RangeReport {
                anchor: layout.anchors[i].config.id.clone(),
                measured_m: r,
                used_m: r,
                fate: Fate::Used,
                nlos_probability: None,
            });
        }
        self.emit_fix(open.t0, reports, out);
        true
    }

    /// Folds this epoch's normalised innovations (used and refused ranges) into the
    /// consistency watch.
    pub(super) fn watch_consistency(
        &mut self,
        t: &TrackingConfig,
        dt_s: Option<f64>,
        out: &[RangeOutcome],
    ) {
        // Refused ranges count too: a filter that has lost the tag refuses the very ranges
        // that say so, and what it keeps may fit a wrong (mirror) position well.
        let (sum, n) = out
            .iter()
            .filter(|o| matches!(o.fate, Fate::Used | Fate::Gated) && o.variance_m2.is_finite())
            // Capped, so that one wild range (an outlier, refused) cannot trip the watch alone.
            .fold((0.0, 0usize), |(s, n), o| {
                (s + o.nis.min(4.0 * t.nlos.reacquire_nis), n + 1)
            });
        if n == 0 {
            return;
        }
        #[allow(clippy::cast_precision_loss)]
        let mean = sum / n as f64;
        let w = dt_s.map_or(1.0, |dt| (dt / t.nlos.reacquire_after_s).min(1.0));
        self.nis_avg += w * (mean - self.nis_avg);
    }

    /// Starts or restarts the track from a robust multi-start fix of the epoch's ranges
    /// ([`solve::robust_snapshot`] on the LOS/NLOS cost, over the floor): at the start of a
    /// track, and when the consistency watch says the filter has lost it. `false` (nothing
    /// changed) when the ranges are too few, the fix leaves fewer LOS ranges than fix a
    /// position or a poor fit, or (a running track) the fix agrees with the filter.
    pub(super) fn robust_fix(
        &mut self,
        layout: &Layout,
        open: &OpenEpoch,
        out: &mut Vec<Estimate>,
    ) -> bool {
        let Some((profile, dims, anchors)) = self.fix_inputs(layout, open) else {
            return false;
        };
        let t = &profile.tracking;
        let (ranges, sigmas, excess) = self.robust_inputs(layout, profile, open);
        let current = self
            .filter
            .as_ref()
            .map(|f| with_ekf!(f, ekf => (ekf.position(), ekf.position_covariance())));
        let starts: Vec<Vector3<f64>> = current.iter().map(|(p, _)| *p).collect();
        let mut options = solve::RobustOptions::new(dims);
        if let Some(b) = profile.floor {
            options = options.with_bounds(b);
        }
        let Ok(fit) =
            solve::robust_snapshot(&anchors, &ranges, &sigmas, &excess, &starts, &options)
        else {
            return false;
        };
        #[allow(clippy::cast_precision_loss)]
        let los_cost = fit.cost - options.nlos_cost * fit.labels.nlos_count() as f64;
        #[allow(clippy::cast_precision_loss)]
        let fits = los_cost <= 9.0 + 3.0 * fit.los_count as f64;
        if !fit.converged || fit.los_count <= dims.count() || !fits {
            return false;
        }
        if let Some((p, c)) = current {
            let spread = c.trace().max(0.0).sqrt();
            // Restart only for a fix that is elsewhere and explains the ranges clearly better
            // than the filter's position does (a wild range alone trips the watch, but does
            // not make the filter's position expensive: it is NLOS or outlier either way).
            let here =
                solve::robust_cost(&anchors, &ranges, &sigmas, &excess, &p, options.nlos_cost);
            if (fit.position - p).norm() < (3.0 * spread).max(1.0) || here - fit.cost < 16.0 {
                // The filter agrees with the fix: it was noise, not a lost track.
                self.nis_avg = 0.0;
                return false;
            }
        }
        let c = fit.covariance_m2;
        let d = dims.count();
        #[allow(clippy::cast_precision_loss)]
        let variance = ((0..d).map(|i| c[(i, i)]).sum::<f64>() / d as f64).max(0.05);
        match self.filter.as_mut() {
            // The odometry model keeps its heading offset: the fix says nothing about it.
            Some(f) => with_ekf!(f, ekf => ekf.reset(fit.position, variance)),
            None => self.filter = Some(AnyEkf::new(t, fit.position, variance)),
        }
        let mut reports = Vec::with_capacity(open.ranges.len());
        for (j, (&(i, r), used)) in open.ranges.iter().zip(&ranges).enumerate() {
            self.previous[i] = Some((r, open.t0));
            // The fix's labels seed the links' chains, short of certainty.
            let g = if fit.labels.is_nlos(j) { 0.8 } else { 0.2 };
            self.nlos_posterior[i] = Some((g, open.t0));
            reports.push(RangeReport {
                anchor: layout.anchors[i].config.id.clone(),
                measured_m: r,
                used_m: *used,
                fate: Fate::Used,
                nlos_probability: Some(g),
            });
        }
        self.nis_avg = 0.0;
        self.emit_fix(open.t0, reports, out);
        true
    }

    /// The inputs of the robust cost for this epoch's ranges: the ranges (CSS ones corrected
    /// by the last scale factor applied), their noise sigmas and their NLOS excess intervals.
    fn robust_inputs(
        &self,
        layout: &Layout,
        profile: &Profile,
        open: &OpenEpoch,
    ) -> (Vec<f64>, Vec<f64>, Vec<solve::ExcessInterval>) {
        let t = &profile.tracking;
        // CSS ranges carry their scale error: correct them with the last factor applied.
        let ranges: Vec<f64> = open
            .ranges
            .iter()
            .map(|&(i, r)| {
                if profile.links[i].scale_corrected {
                    r * self.scale_factor.unwrap_or(1.0)
                } else {
                    r
                }
            })
            .collect();
        let sigmas: Vec<f64> = open
            .ranges
            .iter()
            .map(|&(i, _)| profile.links[i].variance_m2.sqrt())
            .collect();
        let excess: Vec<solve::ExcessInterval> = open
            .ranges
            .iter()
            .map(|&(i, _)| {
                let [lo, hi] = t.nlos.excess_m.of(layout.anchors[i].config.ranging);
                solve::ExcessInterval::new(lo, hi)
            })
            .collect();
        (ranges, sigmas, excess)
    }

    /// The mirror watch of the hypotheses method. Where the anchors whose ranges the filter
    /// takes as line of sight lie on one line in the floor plane (an aisle along a row of
    /// anchors), their ranges fit the tag's position and its mirror image across that line
    /// equally well, and a track that has crossed to the wrong side (after a stretch of NLOS
    /// links, say) stays there: nothing in the filter pulls it back. Each such epoch the
    /// robust cost of the epoch's ranges (all of them, NLOS ones with their excess interval,
    /// the cost [`solve::robust_snapshot`] minimises) is compared at the estimate and at its
    /// mirror image; the half difference is a log-likelihood ratio, summed as a CUSUM (never
    /// below zero, reset when the geometry is no longer ambiguous). When the mirror side
    /// leads by [`MIRROR_SWITCH_LLR`], the filter's state is reflected across the line
    /// ([`crate::filter::Ekf::reflect_xy`]) and the epoch counts as a re-acquisition. Returns
    /// whether it reflected. 2-D position and constant-velocity models only: the odometry
    /// model's heading offset ties its position to the odometry frame, which a reflection
    /// would break (and its odometry keeps it on its side).
    pub(super) fn watch_mirror(
        &mut self,
        layout: &Layout,
        open: &OpenEpoch,
        outcomes: &[RangeOutcome],
    ) -> bool {
        let profile = &layout.profiles[self.profile];
        let t = &profile.tracking;
        let Dims::Two { .. } = t.dims() else {
            return false;
        };
        let Some(p) = self.filter.as_ref().and_then(|f| {
            with_ekf!(f, ekf => (ekf.shape() != crate::filter::Shape::Odometry).then(|| ekf.position()))
        }) else {
            return false;
        };
        let Some((centre, normal)) = los_line(layout, open, outcomes) else {
            self.mirror_evidence = 0.0;
            return false;
        };
        let off = (p.x - centre[0]) * normal[0] + (p.y - centre[1]) * normal[1];
        let mirror = Vector3::new(
            p.x - 2.0 * off * normal[0],
            p.y - 2.0 * off * normal[1],
            p.z,
        );
        let off_floor = profile.floor.is_some_and(|b| {
            !(b.xmin..=b.xmax).contains(&mirror.x) || !(b.ymin..=b.ymax).contains(&mirror.y)
        });
        if 2.0 * off.abs() < MIRROR_MIN_SEPARATION_M || off_floor {
            self.mirror_evidence = 0.0;
            return false;
        }
        let (ranges, sigmas, excess) = self.robust_inputs(layout, profile, open);
        let anchors = epoch_anchors(layout, open);
        let cost = |x: &Vector3<f64>| {
            solve::robust_cost(
                &anchors,
                &ranges,
                &sigmas,
                &excess,
                x,
                solve::DEFAULT_NLOS_COST,
            )
        };
        let (here_cost, mirror_cost) = (cost(&p), cost(&mirror));
        // The mirror must explain the ranges itself (each at worst at the NLOS price, plus
        // 3 sigma of slack), not merely less badly than a lost track: that is the
        // consistency watch's case, and the robust fix's. (Whether the consistency watch is
        // tripping does not matter: the ranges a mirrored track refuses trip it, and its
        // robust fix needs more LOS ranges than a row gives.)
        #[allow(clippy::cast_precision_loss)]
        let acceptable = solve::DEFAULT_NLOS_COST * ranges.len() as f64 + 9.0;
        if mirror_cost > acceptable {
            self.mirror_evidence = 0.0;
            return false;
        }
        let llr = (here_cost - mirror_cost) / 2.0;
        self.mirror_evidence = (self.mirror_evidence + llr).max(0.0);
        if self.mirror_evidence < MIRROR_SWITCH_LLR {
            return false;
        }
        self.mirror_evidence = 0.0;
        let reflected = self
            .filter
            .as_mut()
            .is_some_and(|f| with_ekf!(f, ekf => ekf.reflect_xy(centre, normal)));
        // The consistency watch goes on: if neither side fits (a tag carried elsewhere), it
        // still trips and the robust fix searches the floor.
        if reflected {
            self.stats.reacquired += 1;
            // The links' LOS/NLOS memory belongs to the side the track left, and the
            // reflected covariance to where it was confident: both start again, so the next
            // epochs settle the position on the new side from all of its ranges.
            for g in &mut self.nlos_posterior {
                *g = None;
            }
            if let Some(f) = self.filter.as_mut() {
                with_ekf!(f, ekf => ekf.inflate_xy(MIRROR_RESET_VARIANCE_M2));
            }
        }
        reflected
    }
}

/// The positions of the anchors of an epoch's ranges, in order.
fn epoch_anchors(layout: &Layout, open: &OpenEpoch) -> Vec<Vector3<f64>> {
    open.ranges
        .iter()
        .map(|&(i, _)| layout.anchors[i].position)
        .collect()
}

/// How far apart (metres) the estimate and its mirror image must be for the mirror watch to
/// compare them *(choice)*: closer, the two hypotheses are one within the filter's spread.
const MIRROR_MIN_SEPARATION_M: f64 = 1.0;

/// How far (metres, perpendicular) from their common line the LOS anchors may lie for the
/// geometry to count as ambiguous *(choice)*: a few times the anchors' survey error; farther,
/// the off-line anchor decides the side itself.
const MIRROR_COLLINEAR_M: f64 = 0.5;

/// The log-likelihood ratio for the mirror side at which the watch reflects the track
/// *(choice)*: e^8, about 3,000 to 1. One range from across the aisle that the estimate's
/// side cannot explain (beyond its excess interval) reaches it in an epoch; the symmetric
/// ranges of the anchor row add nothing either way.
const MIRROR_SWITCH_LLR: f64 = 8.0;

/// The x-y variance added to a reflected track, m^2 *(choice)*: half a metre of spread, so
/// that the new side's ranges place it rather than the old side's confidence.
const MIRROR_RESET_VARIANCE_M2: f64 = 0.25;

/// The line (a point on it and its unit normal, floor plane) of the anchors of the ranges the
/// filter used as line of sight this epoch (NLOS probability below one half), when there are
/// at least two and they lie within [`MIRROR_COLLINEAR_M`] of one line.
fn los_line(
    layout: &Layout,
    open: &OpenEpoch,
    outcomes: &[RangeOutcome],
) -> Option<([f64; 2], [f64; 2])> {
    let mut pts = [[0.0f64; 2]; crate::tracker::MAX_EPOCH_RANGES];
    let mut n = 0;
    for (&(i, _), o) in open.ranges.iter().zip(outcomes) {
        if o.fate == Fate::Used && o.nlos_probability.is_none_or(|g| g < 0.5) && n < pts.len() {
            let a = layout.anchors[i].position;
            pts[n] = [a.x, a.y];
            n += 1;
        }
    }
    if n < 2 {
        return None;
    }
    let pts = &pts[..n];
    #[allow(clippy::cast_precision_loss)]
    let inv = 1.0 / n as f64;
    let cx = pts.iter().map(|q| q[0]).sum::<f64>() * inv;
    let cy = pts.iter().map(|q| q[1]).sum::<f64>() * inv;
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for q in pts {
        let (dx, dy) = (q[0] - cx, q[1] - cy);
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
    }
    // The principal direction of the points: the line's direction; its normal is across.
    let angle = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let normal = [-angle.sin(), angle.cos()];
    let spread = pts
        .iter()
        .map(|q| ((q[0] - cx) * normal[0] + (q[1] - cy) * normal[1]).abs())
        .fold(0.0, f64::max);
    (spread <= MIRROR_COLLINEAR_M).then_some(([cx, cy], normal))
}
