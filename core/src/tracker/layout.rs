//! The compiled facility a tracker works against ([`Layout`]): the anchors by id, and each
//! tracking profile with what it makes of every anchor (range variance, scale correction,
//! NLOS excess), the floor and the LOS/NLOS chain's stationary prior.

use std::collections::HashMap;

use belfry_proto::api::Anchor;
use belfry_proto::{AnchorId, Bounds};

use super::sight::MapObstacle;
use crate::config::{Facility, TrackingConfig};
use crate::filter::FilterParams;
use crate::{HasPosition, Vector3};

/// The compiled facility a tracker works against: anchors by id and the tracking settings
/// of each profile. Shared by all trackers behind an `Arc`; replaced as a whole when the
/// anchors change.
#[derive(Debug, Clone)]
pub struct Layout {
    /// `[tracking]`.
    pub tracking: TrackingConfig,
    /// The filter parameters derived from it.
    pub params: FilterParams,
    pub(super) anchors: Vec<AnchorEntry>,
    by_id: HashMap<AnchorId, usize>,
    /// `[[tracking.profiles]]` in order, then `[tracking]` itself (the default).
    pub(super) profiles: Vec<Profile>,
    /// `[[obstacles]]`, for the obstacle map.
    pub(super) obstacles: Vec<MapObstacle>,
}

#[derive(Debug, Clone)]
pub(super) struct AnchorEntry {
    pub(super) config: Anchor,
    pub(super) position: Vector3<f64>,
}

/// One profile, compiled: its patterns, its settings, and what they make of each anchor.
#[derive(Debug, Clone)]
pub(super) struct Profile {
    pub(super) name: String,
    pub(super) patterns: Vec<glob::Pattern>,
    pub(super) kinds: Vec<String>,
    pub(super) tracking: TrackingConfig,
    pub(super) params: FilterParams,
    /// Per anchor (layout order).
    pub(super) links: Vec<LinkModel>,
    pub(super) max_range_variance_m2: f64,
    /// The LOS/NLOS chain's stationary NLOS probability.
    pub(super) stationary_nlos: f64,
    /// The floor estimates are kept on (`tracking.bounds_m`, else the floor plan's).
    pub(super) floor: Option<Bounds>,
}

/// How a profile treats the ranges of one anchor.
#[derive(Debug, Clone, Copy)]
pub(super) struct LinkModel {
    pub(super) variance_m2: f64,
    pub(super) scale_corrected: bool,
    /// NLOS excess mean and variance, m and m^2 (uniform on `excess_m`).
    pub(super) excess: (f64, f64),
}

impl Profile {
    fn new(
        name: String,
        patterns: Vec<glob::Pattern>,
        kinds: Vec<String>,
        t: TrackingConfig,
        anchors: &[Anchor],
        floorplan: Option<[f64; 4]>,
    ) -> Self {
        let links: Vec<LinkModel> = anchors
            .iter()
            .map(|a| {
                let [lo, hi] = t.nlos.excess_m.of(a.ranging);
                LinkModel {
                    variance_m2: t.range_variance_m2(a),
                    scale_corrected: t.scale_corrected(a),
                    excess: ((lo + hi) / 2.0, (hi - lo).powi(2) / 12.0),
                }
            })
            .collect();
        let max_range_variance_m2 = links
            .iter()
            .map(|l| l.variance_m2)
            .fold(t.range_variance, f64::max);
        let (p_nn, p_ln) = (t.nlos.p_stay_nlos, t.nlos.p_become_nlos);
        Self {
            name,
            patterns,
            kinds,
            params: FilterParams::from_config(&t),
            links,
            max_range_variance_m2,
            stationary_nlos: p_ln / (1.0 - p_nn + p_ln),
            floor: t.bounds_m.or(floorplan).map(Bounds::from),
            tracking: t,
        }
    }
}

impl Layout {
    /// Compiles a (validated) facility. A profile that does not compile (only possible for a
    /// facility that skipped validation) is left out.
    #[must_use]
    pub fn new(facility: &Facility) -> Self {
        let t = &facility.tracking;
        let floorplan = facility.floorplan.as_ref().map(|f| f.bounds_m);
        let anchors: Vec<AnchorEntry> = facility
            .anchors
            .iter()
            .map(|a| AnchorEntry {
                position: a.position(),
                config: a.clone(),
            })
            .collect();
        let by_id = anchors
            .iter()
            .enumerate()
            .map(|(i, a)| (a.config.id.clone(), i))
            .collect();
        let mut profiles: Vec<Profile> = t
            .profiles
            .iter()
            .enumerate()
            .filter_map(|(i, p)| {
                let settings = t.profile(i).ok()?;
                let patterns = p
                    .tags
                    .iter()
                    .filter_map(|g| glob::Pattern::new(g).ok())
                    .collect();
                Some(Profile::new(
                    p.name.clone(),
                    patterns,
                    p.kinds.clone(),
                    settings,
                    &facility.anchors,
                    floorplan,
                ))
            })
            .collect();
        let mut base = t.clone();
        base.profiles.clear();
        profiles.push(Profile::new(
            "default".to_owned(),
            Vec::new(),
            Vec::new(),
            base,
            &facility.anchors,
            floorplan,
        ));
        Self {
            tracking: t.clone(),
            params: FilterParams::from_config(t),
            anchors,
            by_id,
            profiles,
            obstacles: facility.obstacles.iter().map(MapObstacle::from).collect(),
        }
    }

    /// The index of an anchor id.
    #[must_use]
    pub fn anchor_index(&self, id: &str) -> Option<usize> {
        self.by_id.get(id).copied()
    }

    /// Number of anchors.
    #[must_use]
    pub fn anchor_count(&self) -> usize {
        self.anchors.len()
    }

    /// The configuration of anchor `i`.
    #[must_use]
    pub fn anchor(&self, i: usize) -> &Anchor {
        &self.anchors[i].config
    }

    /// The profile a tag takes: the first whose `match` patterns match its id or whose
    /// `kinds` name its kind, else the default (`[tracking]`).
    #[must_use]
    pub fn profile_index(&self, tag: &str, kind: Option<&str>) -> usize {
        let last = self.profiles.len() - 1;
        self.profiles[..last]
            .iter()
            .position(|p| {
                p.patterns.iter().any(|g| g.matches(tag))
                    || kind.is_some_and(|k| p.kinds.iter().any(|pk| pk == k))
            })
            .unwrap_or(last)
    }

    /// The name of profile `i` (`"default"` for `[tracking]` itself).
    #[must_use]
    pub fn profile_name(&self, i: usize) -> &str {
        &self.profiles[i.min(self.profiles.len() - 1)].name
    }

    /// The tracking settings of profile `i`.
    #[must_use]
    pub fn profile_tracking(&self, i: usize) -> &TrackingConfig {
        &self.profiles[i.min(self.profiles.len() - 1)].tracking
    }
}
