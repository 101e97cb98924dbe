//! Scenario tests: seeded simulations of the published setups with ground truth, tracked by
//! the real tracker, asserting both sides of each published claim (the method helps, and
//! without it the error is what the papers report). Three seeds each, so a lucky draw cannot
//! carry a test.

use std::collections::BTreeMap;
use std::sync::Arc;

use belfry_core::Vector3;
use belfry_core::accuracy::{ConsistencySummary, ErrorSummary, Tally, TruthTrack};
use belfry_core::config::{Facility, NlosMethod};
use belfry_core::sim::{self, Scenario};
use belfry_core::tracker::{Layout, TrackerSet};
use belfry_proto::api::Status;

fn scenario(text: &str) -> Scenario {
    Scenario::from_toml(text).expect("scenario parses")
}

/// Tracks the scenario's frames with `facility`'s settings and summarises the error, the
/// statuses, and the consistency of the reported covariance.
fn track(
    facility: &Facility,
    frames: &[belfry_proto::Frame],
    truth: &[sim::TruthSample],
) -> (ErrorSummary, Vec<Status>, ConsistencySummary) {
    let mut tracks: BTreeMap<String, Vec<(f64, Vector3<f64>)>> = BTreeMap::new();
    for s in truth {
        tracks
            .entry(s.tag.to_string())
            .or_default()
            .push((s.t, Vector3::from(s.position)));
    }
    let tracks: BTreeMap<String, TruthTrack> = tracks
        .into_iter()
        .map(|(k, v)| (k, TruthTrack::new(v)))
        .collect();
    let mut set = TrackerSet::new(Arc::new(Layout::new(facility)));
    let mut out = Vec::new();
    for f in frames {
        set.push(f.clone(), &mut out);
    }
    set.flush(&mut out);
    // The same scoring as `belfryd accuracy` and `belfryd replay --truth`.
    let mut tally = Tally::new();
    for e in &out {
        if let Some(p) = tracks.get(e.tag.as_str()).and_then(|t| t.at(e.t)) {
            tally.push(e, p);
        }
    }
    assert!(
        tally.len() > out.len() * 9 / 10,
        "most estimates fall within the truth span"
    );
    (
        tally.errors().expect("errors"),
        out.iter().map(|e| e.status).collect(),
        tally.consistency().expect("covariances"),
    )
}

#[test]
fn css_floor_scale_correction_removes_the_proportional_bias() {
    let sc = scenario(include_str!("../../scenarios/css-floor.toml"));
    let base = sc.facility.clone();
    for seed in 1..=3 {
        let (frames, truth) = sim::run_all(&sc, Some(seed)).expect("simulate");
        let mut plain = base.clone();
        plain.tracking.scale_correction = false;
        let (p, _, _) = track(&plain, &frames, &truth);
        let (c, _, consistency) = track(&base, &frames, &truth);
        // Published: 1-2 m off without the correction, about 0.2-0.5 m with it.
        assert!(
            p.mean_m > 0.8,
            "seed {seed}: plain mean {:.3} m should be far off",
            p.mean_m
        );
        assert!(
            c.mean_m < 0.35,
            "seed {seed}: corrected mean {:.3} m",
            c.mean_m
        );
        assert!(c.p95_m < 0.6, "seed {seed}: corrected p95 {:.3} m", c.p95_m);
        assert!(c.mean_m < p.mean_m / 3.0);
        assert!(
            (90.0..=98.0).contains(&consistency.coverage_95_pct),
            "seed {seed}: {:.1} % in the 95 % ellipse",
            consistency.coverage_95_pct
        );
    }
}

#[test]
fn ultrasonic_room_etoa_survives_nlos_where_plain_toa_fails() {
    let sc = scenario(include_str!("../../scenarios/ultrasonic-room.toml"));
    let base = sc.facility.clone();
    assert_eq!(base.tracking.nlos.method, NlosMethod::Etoa);
    for seed in 1..=3 {
        let (frames, truth) = sim::run_all(&sc, Some(seed)).expect("simulate");
        let mut plain = base.clone();
        plain.tracking.nlos.method = NlosMethod::None;
        let (p, _, _) = track(&plain, &frames, &truth);
        let (e, statuses, _) = track(&base, &frames, &truth);
        // Published: plain TOA unusable under NLOS; ETOA about 20 cm mean (10 cm LOS).
        assert!(
            p.mean_m > 0.3,
            "seed {seed}: plain TOA mean {:.3} m should fail",
            p.mean_m
        );
        assert!(e.mean_m < 0.05, "seed {seed}: ETOA mean {:.3} m", e.mean_m);
        assert!(e.p95_m < 0.15, "seed {seed}: ETOA p95 {:.3} m", e.p95_m);
        // While two of three beacons are blocked the tag still counts as tracked.
        let ok = statuses.iter().filter(|s| **s == Status::Ok).count();
        assert!(
            ok * 10 > statuses.len() * 9,
            "seed {seed}: {ok} of {} ok",
            statuses.len()
        );
    }
}

#[test]
fn ceiling_room_tracks_in_3d_to_the_wavelength() {
    let sc = scenario(include_str!("../../scenarios/ceiling-room.toml"));
    let base = sc.facility.clone();
    for seed in 1..=3 {
        let (frames, truth) = sim::run_all(&sc, Some(seed)).expect("simulate");
        let (e, _, c) = track(&base, &frames, &truth);
        // Ranges are late by up to one wavelength (1.4 cm); the 3-D position error stays at
        // that scale under the ceiling.
        assert!(e.mean_m < 0.03, "seed {seed}: mean {:.4} m", e.mean_m);
        assert!(e.max_m < 0.1, "seed {seed}: max {:.4} m", e.max_m);
        // The configured range variance is the detector's: the ellipse is honest, neither
        // overconfident nor (as with 1e-4 m^2, 100 %) needlessly wide.
        assert!(
            (90.0..=98.0).contains(&c.coverage_95_pct),
            "seed {seed}: {:.1} % in the 95 % ellipse",
            c.coverage_95_pct
        );
    }
}

#[test]
fn hard_warehouse_obstacle_map_beats_the_same_tracker_blind() {
    // The hard warehouse's racks declared as `[[obstacles]]` (what an installer reads off the
    // floor plan) against the same file without them: the map's NLOS prior on the links that
    // cross a rack is what keeps a cart in the edge aisle from being pushed towards the anchor
    // row by the rack's excess. 120 s of each of two seeds (56 tags; `docs/accuracy.md` has
    // the hour: 0.324 against 0.39 m mean).
    let mut sc = scenario(include_str!("../../scenarios/warehouse-hard.toml"));
    if let Some(s) = sc.simulation.as_mut() {
        s.duration_s = 120.0;
    }
    let with_map = sc.facility.clone();
    assert_eq!(with_map.obstacles.len(), 6, "the six rack rows");
    let mut blind = with_map.clone();
    blind.obstacles.clear();
    for seed in 1..=2 {
        let (frames, truth) = sim::run_all(&sc, Some(seed)).expect("simulate");
        let (b, _, bc) = track(&blind, &frames, &truth);
        let (m, _, mc) = track(&with_map, &frames, &truth);
        // Measured (`belfryd accuracy --duration 120`, the first minute's acquisitions
        // included): seed 1 0.394 against 0.491 m mean, p95 1.41 against 2.01 m; seed 2 0.383
        // against 0.450 m, 1.42 against 1.66 m; coverage 90.1 / 90.5 % against 81 / 80 %.
        assert!(
            m.mean_m < 0.9 * b.mean_m,
            "seed {seed}: mean {:.3} m with the map, {:.3} m blind",
            m.mean_m,
            b.mean_m
        );
        assert!(
            m.p95_m < 0.9 * b.p95_m,
            "seed {seed}: p95 {:.3} m with the map, {:.3} m blind",
            m.p95_m,
            b.p95_m
        );
        assert!(m.mean_m < 0.45, "seed {seed}: mean {:.3} m", m.mean_m);
        assert!(
            mc.coverage_95_pct >= 88.0 && mc.coverage_95_pct > bc.coverage_95_pct + 4.0,
            "seed {seed}: {:.1} % in the 95 % ellipse with the map, {:.1} % blind",
            mc.coverage_95_pct,
            bc.coverage_95_pct
        );
    }
}
