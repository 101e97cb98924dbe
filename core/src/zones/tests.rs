//! Tests of the zone geometry and engine: hand-derived distances, the event rules one by
//! one, the alternation property, and the end-to-end claim that hysteresis by uncertainty
//! turns a noisy track into exactly the true crossings.

use std::sync::Arc;

use approx::assert_relative_eq;
use belfry_proto::api::{Event, EventKind, Zone};
use belfry_proto::{TagId, ZoneId};
use proptest::prelude::*;

use super::*;
use crate::sim::{self, Scenario};
use crate::tracker::{Layout, TrackerSet};

const SQUARE: [[f64; 2]; 4] = [[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]];
/// The square without its upper right quarter: the notch is x, y in (2, 4].
const L_SHAPE: [[f64; 2]; 6] = [
    [0.0, 0.0],
    [4.0, 0.0],
    [4.0, 2.0],
    [2.0, 2.0],
    [2.0, 4.0],
    [0.0, 4.0],
];

fn zone(id: &str, polygon: &[[f64; 2]]) -> Zone {
    Zone {
        id: ZoneId::new(id).unwrap(),
        name: id.to_uppercase(),
        polygon: polygon.to_vec(),
        z_min_m: None,
        z_max_m: None,
        kind: None,
        colour: None,
        dwell_s: None,
    }
}

fn rect(id: &str, x0: f64, y0: f64, x1: f64, y1: f64) -> Zone {
    zone(id, &[[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
}

fn tag(id: &str) -> TagId {
    TagId::new(id).unwrap()
}

/// An isotropic covariance of standard deviation `sigma_m`.
fn cov(sigma_m: f64) -> [f64; 6] {
    let v = sigma_m * sigma_m;
    [v, 0.0, 0.0, v, 0.0, v]
}

fn kinds(events: &[Event]) -> Vec<EventKind> {
    events.iter().map(|e| e.kind).collect()
}

#[test]
fn signed_distance_of_a_square_by_hand() {
    // The square as a rectangle (closed form) and with a fifth, collinear vertex on its
    // bottom edge (the general edge loop): the same answers.
    let p = Polygon::new(&SQUARE);
    assert!(p.is_rect());
    let five = Polygon::new(&[[0.0, 0.0], [2.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]]);
    assert!(!five.is_rect());
    let cases: [([f64; 2], f64, [f64; 2]); 6] = [
        // Inside, nearest the left edge: 1 m in, the normal points out through it.
        ([1.0, 2.0], 1.0, [-1.0, 0.0]),
        // Outside to the right.
        ([5.0, 2.0], -1.0, [1.0, 0.0]),
        // Outside beyond the corner (4, 4): sqrt(2) away along the diagonal.
        ([5.0, 5.0], -2f64.sqrt(), [0.5f64.sqrt(), 0.5f64.sqrt()]),
        // On an edge and on a vertex: zero, the edge's outward normal.
        ([4.0, 2.0], 0.0, [1.0, 0.0]),
        ([2.0, 0.0], 0.0, [0.0, -1.0]),
        // Below the centre: 1.5 m above the bottom edge, 2 m from the others.
        ([2.0, 1.5], 1.5, [0.0, -1.0]),
    ];
    for poly in [&p, &five] {
        for (pt, d, n) in cases {
            let b = poly.boundary_distance(pt);
            assert_relative_eq!(b.signed_m, d, epsilon = 1e-12);
            assert_relative_eq!(b.normal[0], n[0], epsilon = 1e-12);
            assert_relative_eq!(b.normal[1], n[1], epsilon = 1e-12);
        }
        // The centre: 2 m from every edge (which normal is a tie).
        assert_eq!(poly.boundary_distance([2.0, 2.0]).signed_m, 2.0);
    }
    // Clockwise input is the same polygon.
    let mut cw = SQUARE;
    cw.reverse();
    assert_eq!(
        Polygon::new(&cw).boundary_distance([1.0, 2.0]).signed_m,
        1.0
    );
    assert_eq!(
        Polygon::new(&cw).boundary_distance([1.0, 2.0]).normal,
        [-1.0, 0.0]
    );
    // Closed: edges and vertices are inside.
    for pt in [[0.0, 0.0], [4.0, 4.0], [4.0, 2.0], [2.0, 4.0], [2.0, 2.0]] {
        assert!(p.contains(pt), "{pt:?}");
    }
    for pt in [[-0.001, 2.0], [4.001, 4.0], [2.0, 4.5], [9.0, 9.0]] {
        assert!(!p.contains(pt), "{pt:?}");
    }
    assert_eq!(p.half_size_m(), 2.0);
}

#[test]
fn signed_distance_of_a_concave_l_by_hand() {
    let p = Polygon::new(&L_SHAPE);
    // In the notch, 1 m from both of its edges (y = 2 first in counter-clockwise order):
    // outside by 1, the normal from (3, 2) up to the point.
    let b = p.boundary_distance([3.0, 3.0]);
    assert_relative_eq!(b.signed_m, -1.0, epsilon = 1e-12);
    assert_relative_eq!(b.normal[1], 1.0, epsilon = 1e-12);
    assert!(!p.contains([3.0, 3.0]));
    // Inside, diagonally below-left of the reflex vertex (2, 2): nearest is the vertex,
    // sqrt(0.5) away; the outward normal points from the point to the vertex.
    let b = p.boundary_distance([1.5, 1.5]);
    assert_relative_eq!(b.signed_m, 0.5f64.sqrt(), epsilon = 1e-12);
    assert_relative_eq!(b.normal[0], 0.5f64.sqrt(), epsilon = 1e-12);
    assert_relative_eq!(b.normal[1], 0.5f64.sqrt(), epsilon = 1e-12);
    // Inside each arm.
    assert_relative_eq!(p.boundary_distance([1.0, 1.0]).signed_m, 1.0);
    assert_relative_eq!(p.boundary_distance([3.0, 1.0]).signed_m, 1.0);
    // In the upper arm, 0.5 m from the notch's vertical edge x = 2, whose normal is +x.
    let b = p.boundary_distance([1.5, 3.0]);
    assert_relative_eq!(b.signed_m, 0.5, epsilon = 1e-12);
    assert_relative_eq!(b.normal[0], 1.0, epsilon = 1e-12);
    // Right of the L's upper arm, level with it: 1 m from x = 2 (outside).
    assert_relative_eq!(
        p.boundary_distance([3.0, 3.5]).signed_m,
        -1.0,
        epsilon = 1e-12
    );
    // On the notch's edges and the reflex vertex: inside (closed), distance 0.
    for pt in [[2.0, 3.0], [3.0, 2.0], [2.0, 2.0]] {
        assert_eq!(p.boundary_distance(pt).signed_m, 0.0, "{pt:?}");
        assert!(p.contains(pt), "{pt:?}");
    }
    // A horizontal ray through a vertex (y = 2 passes (4, 2) and (2, 2)) counts correctly.
    assert!(p.contains([1.0, 2.0]));
    assert!(!p.contains([5.0, 2.0]));
    assert!(!p.contains([-1.0, 2.0]));
    assert!(p.contains([3.0, 1.999]));
    assert!(!p.contains([3.0, 2.001]));
}

#[test]
fn enter_and_exit_need_the_margin_on_their_side() {
    // hysteresis 0.3 m, sigma 0.1 m: the margin is max(0.3, 0.1645) = 0.3 m.
    let mut e = ZoneEngine::new(vec![zone("sq", &SQUARE)], EngineOptions::default());
    let t1 = tag("T1");
    let mut out = Vec::new();
    let at = |e: &mut ZoneEngine, t: f64, x: f64, sigma: f64, out: &mut Vec<Event>| {
        e.observe(&t1, t, [x, 2.0, 0.0], cov(sigma), out);
    };
    // The left edge is x = 0: inside by 0.25 (< 0.3) is not enough.
    at(&mut e, 0.0, -1.0, 0.1, &mut out);
    at(&mut e, 1.0, 0.25, 0.1, &mut out);
    assert!(out.is_empty());
    at(&mut e, 2.0, 0.31, 0.1, &mut out);
    assert_eq!(kinds(&out), [EventKind::Enter]);
    assert_eq!((out[0].t, out[0].x, out[0].y), (2.0, Some(0.31), Some(2.0)));
    out.clear();
    // Back out by 0.25: still inside; by 0.31: exit after 3 s.
    at(&mut e, 3.0, -0.25, 0.1, &mut out);
    assert!(out.is_empty());
    at(&mut e, 5.0, -0.31, 0.1, &mut out);
    assert_eq!(kinds(&out), [EventKind::Exit]);
    assert_eq!(out[0].duration_s, Some(3.0));
    out.clear();
    // With sigma 0.5 m the margin is 1.645 * 0.5 = 0.8225 m.
    at(&mut e, 6.0, 0.8, 0.5, &mut out);
    assert!(out.is_empty());
    at(&mut e, 7.0, 0.83, 0.5, &mut out);
    assert_eq!(kinds(&out), [EventKind::Enter]);
    out.clear();
    // A covariance elongated along y (the left edge's tangent) does not widen the margin
    // along x at the left edge, but sigma_max = 1.3 m puts 1.645 * 1.3 = 2.14 m > 2 m (half
    // the square): it never enters, even at the centre.
    let t2 = tag("T2");
    let long = [0.01, 0.0, 0.0, 1.69, 0.0, 0.0];
    e.observe(&t2, 0.0, [-1.0, 2.0, 0.0], long, &mut out);
    e.observe(&t2, 1.0, [2.0, 2.0, 0.0], long, &mut out);
    assert!(out.is_empty());
    // sigma_max 1.2 m: 1.974 m < 2 m, at the centre 2 m > 1.974: enters.
    e.observe(
        &t2,
        2.0,
        [2.0, 2.0, 0.0],
        [0.01, 0.0, 0.0, 1.44, 0.0, 0.0],
        &mut out,
    );
    assert_eq!(kinds(&out), [EventKind::Enter]);
}

#[test]
fn a_huge_covariance_never_enters_but_a_confident_exit_still_happens() {
    let zones = vec![
        rect("hall", 0.0, 0.0, 60.0, 40.0),
        rect("bay", 10.0, 10.0, 14.0, 14.0),
    ];
    let mut e = ZoneEngine::new(zones, patient());
    let t = tag("T");
    let mut out = Vec::new();
    // sigma 5 m, bigger than the bay (4 m): the bay is never entered, the hall is.
    for i in 0..20 {
        e.observe(&t, f64::from(i), [12.0, 12.0, 0.0], cov(5.0), &mut out);
    }
    assert_eq!(kinds(&out), [EventKind::Enter]);
    assert_eq!(out[0].zone.as_ref().unwrap().as_str(), "hall");
    out.clear();
    // Far outside with the same sigma: 1.645 * 5 = 8.2 m < 20 m outside: exit.
    e.observe(&t, 30.0, [-20.0, 20.0, 0.0], cov(5.0), &mut out);
    assert_eq!(kinds(&out), [EventKind::Exit]);
}

#[test]
fn moving_between_neighbours_exits_before_it_enters() {
    let zones = vec![
        rect("a", 0.0, 0.0, 5.0, 5.0),
        rect("b", 5.0, 0.0, 10.0, 5.0),
    ];
    let mut e = ZoneEngine::new(zones, EngineOptions::default());
    let t = tag("T");
    let mut out = Vec::new();
    e.observe(&t, 0.0, [2.5, 2.5, 0.0], cov(0.1), &mut out);
    out.clear();
    e.observe(&t, 1.0, [7.5, 2.5, 0.0], cov(0.1), &mut out);
    let got: Vec<(EventKind, &str)> = out
        .iter()
        .map(|e| (e.kind, e.zone.as_ref().unwrap().as_str()))
        .collect();
    assert_eq!(got, [(EventKind::Exit, "a"), (EventKind::Enter, "b")]);
}

#[test]
fn dwell_fires_once_per_visit_after_dwell_s_and_not_before() {
    let mut z = rect("dock", 0.0, 0.0, 10.0, 10.0);
    z.dwell_s = Some(30.0);
    let mut e = ZoneEngine::new(vec![z], patient());
    let t = tag("T");
    let mut out = Vec::new();
    e.observe(&t, 100.0, [5.0, 5.0, 0.0], cov(0.1), &mut out);
    assert_eq!(kinds(&out), [EventKind::Enter]);
    out.clear();
    // 1 Hz for 29 s: nothing; at 130 (30 s after the enter): dwell, once.
    for i in 1..=29 {
        e.observe(
            &t,
            100.0 + f64::from(i),
            [5.0, 5.0, 0.0],
            cov(0.1),
            &mut out,
        );
    }
    assert!(out.is_empty(), "{out:?}");
    e.observe(&t, 130.0, [5.0, 5.0, 0.0], cov(0.1), &mut out);
    assert_eq!(kinds(&out), [EventKind::Dwell]);
    assert_eq!(out[0].duration_s, Some(30.0));
    out.clear();
    for i in 131..200 {
        e.observe(&t, f64::from(i), [5.0, 5.0, 0.0], cov(0.1), &mut out);
    }
    assert!(out.is_empty());
    // A new visit dwells again.
    e.observe(&t, 200.0, [20.0, 5.0, 0.0], cov(0.1), &mut out);
    e.observe(&t, 201.0, [5.0, 5.0, 0.0], cov(0.1), &mut out);
    e.observe(&t, 231.5, [5.0, 5.0, 0.0], cov(0.1), &mut out);
    assert_eq!(
        kinds(&out),
        [EventKind::Exit, EventKind::Enter, EventKind::Dwell]
    );
    assert_eq!(out[0].duration_s, Some(100.0));
    assert_eq!(out[2].duration_s, Some(30.5));
}

#[test]
fn lost_after_lost_after_s_of_silence_and_found_on_return() {
    let opts = EngineOptions {
        lost_after_s: 10.0,
        ..EngineOptions::default()
    };
    let mut e = ZoneEngine::new(vec![rect("a", 0.0, 0.0, 10.0, 10.0)], opts);
    let (t1, t2) = (tag("T1"), tag("T2"));
    let mut out = Vec::new();
    e.observe(&t1, 0.0, [5.0, 5.0, 0.0], cov(0.1), &mut out);
    e.observe(&t2, 4.0, [50.0, 5.0, 0.0], cov(0.1), &mut out);
    out.clear();
    assert_eq!(e.next_deadline(), Some(10.0));
    e.tick(9.99, &mut out);
    assert!(out.is_empty());
    e.tick(12.0, &mut out);
    assert_eq!(kinds(&out), [EventKind::Lost]);
    // Stamped at the last sighting plus lost_after_s, not at the tick.
    assert_eq!((out[0].t, out[0].tag.as_ref()), (10.0, Some(&t1)));
    assert_eq!((out[0].x, out[0].duration_s), (Some(5.0), Some(10.0)));
    assert!(e.tag("T1").unwrap().is_lost());
    // Still inside its zone while lost, and lost only once.
    assert_eq!(e.occupants("a").len(), 1);
    out.clear();
    e.tick(13.0, &mut out);
    assert!(out.is_empty());
    assert_eq!(e.next_deadline(), Some(14.0));
    e.tick(100.0, &mut out);
    assert_eq!(kinds(&out), [EventKind::Lost]);
    assert_eq!(out[0].tag.as_ref(), Some(&t2));
    out.clear();
    assert_eq!(e.next_deadline(), None);
    // Back inside: found (silent 30 s), and no second enter.
    e.observe(&t1, 30.0, [5.0, 5.0, 0.0], cov(0.1), &mut out);
    assert_eq!(kinds(&out), [EventKind::Found]);
    assert_eq!(out[0].duration_s, Some(30.0));
    out.clear();
    // T2 returns inside the zone: found, then enter.
    e.observe(&t2, 101.0, [5.0, 5.0, 0.0], cov(0.1), &mut out);
    assert_eq!(kinds(&out), [EventKind::Found, EventKind::Enter]);
    out.clear();
    // An observation older than the last one is ignored.
    e.observe(&t2, 50.0, [50.0, 5.0, 0.0], cov(0.1), &mut out);
    assert!(out.is_empty());
    assert_eq!(e.tag("T2").unwrap().last_seen_t(), 101.0);
    // An estimate the tracker calls lost is no sighting: T2 is lost 10 s after 101.
    let coasting = belfry_proto::api::Estimate {
        tag: t2.clone(),
        t: 105.0,
        x: 50.0,
        y: 5.0,
        z: 0.0,
        cov: cov(0.1),
        velocity: None,
        status: belfry_proto::api::Status::Lost,
        scale_factor: None,
        snapshot: false,
        ranges: Vec::new(),
    };
    e.observe_estimate(&coasting, &mut out);
    assert!(out.is_empty());
    e.tick(111.0, &mut out);
    assert_eq!(kinds(&out), [EventKind::Lost, EventKind::Lost]);
    assert_eq!((out[1].tag.as_ref(), out[1].t), (Some(&t2), 111.0));
}

#[test]
fn the_height_range_is_respected() {
    let mut z = rect("mezz", 0.0, 0.0, 10.0, 10.0);
    z.z_min_m = Some(2.5);
    z.z_max_m = Some(4.0);
    let mut e = ZoneEngine::new(vec![z], EngineOptions::default());
    let t = tag("T");
    let mut out = Vec::new();
    // Below the mezzanine: no enter.
    e.observe(&t, 0.0, [5.0, 5.0, 1.0], cov(0.05), &mut out);
    assert!(out.is_empty());
    // On it: enter; exactly at z_min counts as inside.
    e.observe(&t, 1.0, [5.0, 5.0, 2.5], cov(0.05), &mut out);
    assert_eq!(kinds(&out), [EventKind::Enter]);
    out.clear();
    // 0.2 m below z_min (margin max(0.3, 1.645 * 0.05) = 0.3): stays; 0.4 m below: exit.
    e.observe(&t, 2.0, [5.0, 5.0, 2.3], cov(0.05), &mut out);
    assert!(out.is_empty());
    e.observe(&t, 3.0, [5.0, 5.0, 2.1], cov(0.05), &mut out);
    assert_eq!(kinds(&out), [EventKind::Exit]);
    out.clear();
    // Above z_max: no enter.
    e.observe(&t, 4.0, [5.0, 5.0, 4.1], cov(0.05), &mut out);
    assert!(out.is_empty());
}

#[test]
fn removed_zones_exit_their_visitors_and_changed_ones_keep_them() {
    let mut e = ZoneEngine::new(
        vec![
            rect("a", 0.0, 0.0, 10.0, 10.0),
            rect("b", 20.0, 0.0, 30.0, 10.0),
        ],
        patient(),
    );
    let (t1, t2) = (tag("T1"), tag("T2"));
    let mut out = Vec::new();
    e.observe(&t1, 0.0, [5.0, 5.0, 0.0], cov(0.1), &mut out);
    e.observe(&t2, 1.0, [25.0, 5.0, 0.0], cov(0.1), &mut out);
    out.clear();
    // "a" shrinks so that T1 (at x = 5) is now 1 m outside; "b" goes; "c" is new around T1.
    e.set_zones(
        vec![
            rect("a", 0.0, 0.0, 4.0, 10.0),
            rect("c", 4.5, 4.5, 5.5, 5.5),
        ],
        50.0,
        &mut out,
    );
    assert_eq!(kinds(&out), [EventKind::Exit]);
    assert_eq!(out[0].tag.as_ref(), Some(&t2));
    assert_eq!(out[0].zone.as_ref().unwrap().as_str(), "b");
    assert_eq!((out[0].t, out[0].duration_s), (50.0, Some(49.0)));
    assert_eq!(e.occupants("a"), [(&t1, 0.0)]);
    out.clear();
    // T1's next estimate: it leaves the shrunk "a" and enters "c".
    e.observe(&t1, 51.0, [5.0, 5.0, 0.0], cov(0.1), &mut out);
    let got: Vec<(EventKind, &str)> = out
        .iter()
        .map(|e| (e.kind, e.zone.as_ref().unwrap().as_str()))
        .collect();
    assert_eq!(got, [(EventKind::Exit, "a"), (EventKind::Enter, "c")]);
    assert!(e.forget("T1"));
    assert!(!e.forget("T1"));
}

#[test]
fn the_state_survives_a_checkpoint() {
    let mut z = rect("a", 0.0, 0.0, 10.0, 10.0);
    z.dwell_s = Some(5.0);
    let zones = vec![z, rect("b", 20.0, 0.0, 30.0, 10.0)];
    let mut e = ZoneEngine::new(zones.clone(), EngineOptions::default());
    let (t1, t2) = (tag("T1"), tag("T2"));
    let mut out = Vec::new();
    e.observe(&t1, 0.0, [5.0, 5.0, 0.0], cov(0.1), &mut out);
    e.observe(&t2, 2.0, [25.0, 5.0, 0.0], cov(0.1), &mut out);
    out.clear();
    let json = serde_json::to_string(&e.state()).unwrap();
    let state: EngineState = serde_json::from_str(&json).unwrap();
    assert_eq!(state, e.state());
    // Restored with the same zones: nothing happens, and T1's dwell comes on time.
    let mut r = ZoneEngine::restore(
        zones.clone(),
        EngineOptions::default(),
        state.clone(),
        &mut out,
    );
    assert!(out.is_empty());
    r.observe(&t1, 5.0, [5.0, 5.0, 0.0], cov(0.1), &mut out);
    assert_eq!(kinds(&out), [EventKind::Dwell]);
    out.clear();
    // Restored without "b": T2 exits at its last sighting.
    let _ = ZoneEngine::restore(
        zones[..1].to_vec(),
        EngineOptions::default(),
        state,
        &mut out,
    );
    assert_eq!(kinds(&out), [EventKind::Exit]);
    assert_eq!((out[0].t, out[0].tag.as_ref()), (2.0, Some(&t2)));
}

/// A gap of `lost_after_s` between two estimates is a `lost` (at the last sighting plus
/// `lost_after_s`) and a `found`, with or without a tick in the gap, and with the tick at any
/// instant in it: the events follow from the estimates, so frames re-processed after a
/// restart (when the clock is far ahead of them) give the same events as the first run.
#[test]
fn a_gap_in_the_estimates_is_lost_and_found_whenever_the_ticks_come() {
    let opts = EngineOptions {
        lost_after_s: 10.0,
        ..EngineOptions::default()
    };
    let zones = vec![rect("a", 0.0, 0.0, 10.0, 10.0)];
    let t1 = tag("T1");
    let run = |tick_at: Option<f64>| {
        let mut e = ZoneEngine::new(zones.clone(), opts);
        let mut out = Vec::new();
        e.observe(&t1, 0.0, [5.0, 5.0, 0.0], cov(0.1), &mut out);
        e.observe(&t1, 3.0, [5.0, 5.0, 0.0], cov(0.1), &mut out);
        if let Some(t) = tick_at {
            e.tick(t, &mut out);
        }
        e.observe(&t1, 25.0, [6.0, 5.0, 0.0], cov(0.1), &mut out);
        e.observe(&t1, 26.0, [6.0, 5.0, 0.0], cov(0.1), &mut out);
        out
    };
    let without = run(None);
    assert_eq!(
        kinds(&without),
        [EventKind::Enter, EventKind::Lost, EventKind::Found]
    );
    assert_eq!((without[1].t, without[1].x), (13.0, Some(5.0)));
    assert_eq!((without[2].t, without[2].duration_s), (25.0, Some(22.0)));
    for tick in [13.0, 20.0, 24.9] {
        assert_eq!(run(Some(tick)), without, "tick at {tick}");
    }
    // A gap just short of it is neither.
    let mut e = ZoneEngine::new(zones.clone(), opts);
    let mut out = Vec::new();
    e.observe(&t1, 0.0, [5.0, 5.0, 0.0], cov(0.1), &mut out);
    e.observe(&t1, 9.99, [5.0, 5.0, 0.0], cov(0.1), &mut out);
    assert_eq!(kinds(&out), [EventKind::Enter]);
}

#[test]
fn options_are_validated() {
    assert!(EngineOptions::default().validate().is_ok());
    for o in [
        EngineOptions {
            lost_after_s: 0.0,
            ..EngineOptions::default()
        },
        EngineOptions {
            hysteresis_m: -0.1,
            ..EngineOptions::default()
        },
        EngineOptions {
            confidence_sigmas: f64::NAN,
            ..EngineOptions::default()
        },
    ] {
        assert!(o.validate().is_err(), "{o:?}");
    }
}

/// Per (tag, zone): enters and exits alternate, starting with an enter.
fn assert_alternation(events: &[Event]) -> Result<(), TestCaseError> {
    let mut inside = std::collections::BTreeSet::new();
    for ev in events {
        let key = (ev.tag.clone(), ev.zone.clone());
        match ev.kind {
            EventKind::Enter => prop_assert!(inside.insert(key), "two enters: {ev:?}"),
            EventKind::Exit => prop_assert!(inside.remove(&key), "exit without enter: {ev:?}"),
            EventKind::Dwell => prop_assert!(inside.contains(&key), "dwell outside: {ev:?}"),
            _ => {}
        }
    }
    Ok(())
}

proptest! {
    /// Random walks of three tags with random covariances over overlapping zones, zone
    /// changes and silences: enters and exits alternate per (tag, zone), never two enters in
    /// a row, and a dwell only inside.
    #[test]
    fn enters_and_exits_alternate(
        steps in proptest::collection::vec(
            (0usize..3, -1.0f64..1.0, -1.0f64..1.0, 0.0f64..0.5, 0.0f64..3.0, 0u8..40),
            1..300,
        ),
    ) {
        let mut z = rect("a", 0.0, 0.0, 4.0, 4.0);
        z.dwell_s = Some(2.0);
        let zones = vec![
            z,
            zone("l", &L_SHAPE.map(|[x, y]| [x + 2.0, y + 1.0])),
            rect("thin", 1.0, 1.9, 5.0, 2.1),
        ];
        let mut e = ZoneEngine::new(zones.clone(), EngineOptions { lost_after_s: 2.0, ..EngineOptions::default() });
        let tags = [tag("T0"), tag("T1"), tag("T2")];
        let mut pos = [[2.0, 2.0]; 3];
        let mut t = 0.0;
        let mut out = Vec::new();
        for (who, dx, dy, sigma, dt, op) in steps {
            t += dt;
            match op {
                0 => e.tick(t, &mut out),
                1 => e.set_zones(zones[..2].to_vec(), t, &mut out),
                2 => e.set_zones(zones.clone(), t, &mut out),
                _ => {
                    pos[who] = [pos[who][0] + dx, pos[who][1] + dy];
                    e.observe(&tags[who], t, [pos[who][0], pos[who][1], 0.0], cov(sigma), &mut out);
                }
            }
        }
        assert_alternation(&out)?;
    }
}

/// A facility of four UWB anchors around a 20 m x 10 m room with a tag walking back and forth
/// across x = 10 (from x = 3 to 17 and back), pausing 2 s at the ends; 5 Hz epochs.
const CORRIDOR: &str = r#"
[[anchors]]
id = "A1"
position = [0.0, 0.0, 3.0]
ranging = "uwb"

[[anchors]]
id = "A2"
position = [20.0, 0.0, 3.0]
ranging = "uwb"

[[anchors]]
id = "A3"
position = [20.0, 10.0, 3.0]
ranging = "uwb"

[[anchors]]
id = "A4"
position = [0.0, 10.0, 3.0]
ranging = "uwb"

[tracking]
dims = 2
tag_height_m = 1.0
process_noise = 0.5
range_variance = 0.04
initial_position = [3.0, 5.0]

[simulation]
start_t = 1767225600.0
duration_s = 300.0
rf_frames = "range"

[simulation.noise.uwb]
variance_m2 = 0.04

[[simulation.tags]]
id = "W1"
rate_hz = 10.0
speed_mps = 0.3
height_m = 1.0
path = { kind = "line", from = [3.0, 5.0], to = [17.0, 5.0], pause_s = 2.0 }
"#;

/// Tracks a scenario and returns the truth samples and the estimates.
fn track(sc: &Scenario, seed: u64) -> (Vec<sim::TruthSample>, Vec<belfry_proto::api::Estimate>) {
    let (frames, truth) = sim::run_all(sc, Some(seed)).expect("simulate");
    let mut set = TrackerSet::new(Arc::new(Layout::new(&sc.facility)));
    let mut estimates = Vec::new();
    for f in frames {
        set.push(f, &mut estimates);
    }
    set.flush(&mut estimates);
    (truth, estimates)
}

/// Transitions of a plain point-in-polygon test along a sequence of points: the first point
/// sets the state, every change after it counts.
fn naive_transitions(polygon: &Polygon, points: impl Iterator<Item = [f64; 2]>) -> usize {
    let mut state = None;
    let mut n = 0;
    for p in points {
        let inside = polygon.contains(p);
        if state.is_some_and(|s| s != inside) {
            n += 1;
        }
        state = Some(inside);
    }
    n
}

/// THE target: on the simulator's estimates of tags crossing a zone boundary with realistic
/// noise, the engine gives exactly the true number of enters and exits (the truth counted
/// independently, by a plain polygon test on the ground truth), while the plain test on the
/// same estimates flaps, so the margins are what makes the difference. Three seeds each.
///
/// Two setups: the shipped CSS floor (the published 0.85 m^2 ranging, a robot with odometry
/// at 0.3 m/s, 2 Hz) with a zone over the right half of its loop, which shows the margins
/// miss no crossing under big noise; and the UWB corridor (a person at 0.3 m/s, 10 Hz), where
/// the estimate wanders around the boundary for seconds at each crossing and the plain test
/// flaps (12-32 transitions for 6 crossings on seeds 1-10). The margin from the covariance
/// alone (`hysteresis_m = 0`) is exact too: the tracker's covariance is honest, and the
/// engine's `k * sigma_n` is what holds.
#[test]
fn a_noisy_track_across_a_boundary_gives_exactly_the_true_crossings() {
    let css = Scenario::from_toml(include_str!("../../../scenarios/css-floor.toml")).unwrap();
    let corridor = Scenario::from_toml(CORRIDOR).unwrap();
    let cases = [
        (css, rect("east", 4.5, -5.0, 20.0, 15.0), false),
        (corridor, rect("far", 10.0, -5.0, 30.0, 15.0), true),
    ];
    for (sc, z, plain_flaps) in cases {
        let polygon = Polygon::new(&z.polygon);
        for seed in 1..=3 {
            let (truth, estimates) = track(&sc, seed);
            let truth_crossings = naive_transitions(
                &polygon,
                truth.iter().map(|s| [s.position[0], s.position[1]]),
            );
            assert!(truth_crossings >= 6, "the path crosses: {truth_crossings}");
            // The first truth sample is outside, so the enters are the odd crossings.
            assert!(!polygon.contains([truth[0].position[0], truth[0].position[1]]));
            for hysteresis_m in [EngineOptions::default().hysteresis_m, 0.0] {
                let options = EngineOptions {
                    hysteresis_m,
                    ..EngineOptions::default()
                };
                let mut engine = ZoneEngine::new(vec![z.clone()], options);
                let mut events = Vec::new();
                for e in &estimates {
                    engine.observe_estimate(e, &mut events);
                }
                let count = |k| events.iter().filter(|e| e.kind == k).count();
                let what = format!("{} seed {seed} hysteresis {hysteresis_m}", z.id);
                assert_eq!(
                    count(EventKind::Enter),
                    truth_crossings.div_ceil(2),
                    "{what}"
                );
                assert_eq!(count(EventKind::Exit), truth_crossings / 2, "{what}");
            }
            let plain = naive_transitions(&polygon, estimates.iter().map(|e| [e.x, e.y]));
            if plain_flaps {
                assert!(
                    plain > truth_crossings,
                    "{} seed {seed}: the plain test should flap: {plain} vs {truth_crossings}",
                    z.id
                );
            } else {
                assert!(plain >= truth_crossings, "{} seed {seed}", z.id);
            }
        }
    }
}

proptest! {
    /// The grid never loses a zone: every box that holds a point is among its candidates,
    /// in ascending order, including points on the boxes' edges and corners.
    #[test]
    fn the_grid_finds_every_box_that_holds_a_point(
        boxes in proptest::collection::vec((-50.0f64..50.0, -50.0f64..50.0, 0.0f64..30.0, 0.0f64..30.0), 1..40),
        points in proptest::collection::vec((-60.0f64..90.0, -60.0f64..90.0), 1..50),
    ) {
        let boxes: Vec<Bbox> = boxes
            .into_iter()
            .map(|(x, y, w, h)| Bbox { min_x: x, min_y: y, max_x: x + w, max_y: y + h })
            .collect();
        let grid = ZoneGrid::new(&boxes);
        let corners = boxes.iter().flat_map(|b| [(b.min_x, b.min_y), (b.max_x, b.max_y), (b.min_x, b.max_y)]);
        for (x, y) in points.into_iter().chain(corners) {
            let c = grid.candidates([x, y]);
            prop_assert!(c.windows(2).all(|w| w[0] < w[1]));
            for (i, b) in boxes.iter().enumerate() {
                if b.contains_with_margin([x, y], 0.0) {
                    prop_assert!(c.contains(&(i as u32)), "box {i} {b:?} holds ({x}, {y})");
                }
            }
        }
    }
}

proptest! {
    /// The closed form of a rectangle agrees with the edge loop: the same signed distance,
    /// and the same normal wherever the nearest side is unique.
    #[test]
    fn a_rectangle_s_closed_form_agrees_with_the_edge_loop(
        x0 in -20.0f64..20.0, y0 in -20.0f64..20.0, w in 0.1f64..30.0, h in 0.1f64..30.0,
        start in 0usize..4, clockwise: bool,
        points in proptest::collection::vec((-40.0f64..60.0, -40.0f64..60.0), 1..40),
    ) {
        let mut v = vec![[x0, y0], [x0 + w, y0], [x0 + w, y0 + h], [x0, y0 + h]];
        v.rotate_left(start);
        if clockwise {
            v.reverse();
        }
        let p = Polygon::new(&v);
        prop_assert!(p.is_rect());
        for (x, y) in points {
            let fast = p.boundary_distance([x, y]);
            let slow = p.edge_distance_for_test([x, y]);
            prop_assert!((fast.signed_m - slow.signed_m).abs() < 1e-9, "{fast:?} {slow:?}");
            let sides = [x - x0, x0 + w - x, y - y0, y0 + h - y];
            let mut sorted = sides;
            sorted.sort_by(f64::total_cmp);
            let unique = fast.signed_m < 0.0 || sorted[1] - sorted[0] > 1e-9;
            if unique {
                prop_assert!((fast.normal[0] - slow.normal[0]).abs() < 1e-9, "{fast:?} {slow:?}");
                prop_assert!((fast.normal[1] - slow.normal[1]).abs() < 1e-9, "{fast:?} {slow:?}");
            }
        }
    }
}

#[test]
fn events_for_many_tags_come_in_tag_order() {
    let mut e = ZoneEngine::new(
        vec![rect("a", 0.0, 0.0, 10.0, 10.0)],
        EngineOptions::default(),
    );
    let ids: Vec<TagId> = (0..50).rev().map(|i| tag(&format!("T{i:02}"))).collect();
    let mut out = Vec::new();
    for id in &ids {
        e.observe(id, 0.0, [5.0, 5.0, 0.0], cov(0.1), &mut out);
    }
    let sorted = |out: &[Event]| out.windows(2).all(|w| w[0].tag < w[1].tag);
    out.clear();
    e.tick(100.0, &mut out);
    assert_eq!(out.len(), 50);
    assert!(sorted(&out));
    out.clear();
    e.set_zones(Vec::new(), 101.0, &mut out);
    assert_eq!(out.len(), 50);
    assert!(sorted(&out));
    let state = e.state();
    assert!(
        state
            .tags
            .keys()
            .zip(state.tags.keys().skip(1))
            .all(|(a, b)| a < b)
    );
}

/// Options that never call a tag lost in these tests' gaps between estimates (a gap of
/// `lost_after_s` in the estimates themselves is a `lost`).
fn patient() -> EngineOptions {
    EngineOptions {
        lost_after_s: 1e6,
        ..EngineOptions::default()
    }
}
