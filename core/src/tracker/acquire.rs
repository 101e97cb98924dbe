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
        // Start with the initial variance, but never tighter than the ranges' own noise.
        let variance = t.initial_variance.max(profile.max_range_variance_m2);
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
}

/// The positions of the anchors of an epoch's ranges, in order.
fn epoch_anchors(layout: &Layout, open: &OpenEpoch) -> Vec<Vector3<f64>> {
    open.ranges
        .iter()
        .map(|&(i, _)| layout.anchors[i].position)
        .collect()
}
