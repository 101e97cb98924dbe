//! Tests of the per-tag tracker and the tracker set.

use super::*;
use crate::HasPosition;
use crate::config::Facility;
use crate::testing::{Corners, FourAnchors};
use approx::assert_relative_eq;
use belfry_proto::AnchorId;
use belfry_proto::api::Ranging;

const T0: f64 = 1_767_225_600.0;

/// A 9 m square of CSS floor anchors, A1 (0,0) A2 (9,0) A3 (9,9) A4 (0,9), and `extra`.
fn facility(extra: &str) -> Facility {
    FourAnchors {
        width_m: 9.0,
        depth_m: 9.0,
        z_m: 0.0,
        ranging: Ranging::Css,
        corners: Corners::Around,
    }
    .facility(extra)
}

fn tracker(f: &Facility) -> Tracker {
    Tracker::new(TagId::new("T1").unwrap(), Arc::new(Layout::new(f)))
}

fn range(t: f64, anchor: &str, d: f64) -> Frame {
    Frame {
        t,
        tag: TagId::new("T1").unwrap(),
        gateway: None,
        body: Body::Range {
            anchor: AnchorId::new(anchor).unwrap(),
            distance_m: d,
        },
    }
}

fn odom(t: f64, dx: f64, dy: f64) -> Frame {
    Frame {
        t,
        tag: TagId::new("T1").unwrap(),
        gateway: None,
        body: Body::Odom(Odometry::Displacement {
            dx_m: dx,
            dy_m: dy,
            dz_m: None,
        }),
    }
}

fn epoch_frames(t: f64, ranges: &[f64]) -> Vec<Frame> {
    ["A1", "A2", "A3", "A4"]
        .iter()
        .zip(ranges)
        .enumerate()
        .map(|(i, (a, d))| range(t + 0.001 * i as f64, a, *d))
        .collect()
}

fn run(tr: &mut Tracker, frames: Vec<Frame>) -> Vec<Estimate> {
    let mut out = Vec::new();
    for f in frames {
        tr.push(f, &mut out);
    }
    tr.flush(&mut out);
    out
}

/// The tracker's epochs, dt and odometry bookkeeping against the independent Python
/// reference of the filter (`tests/fixtures/ekf_steps.json`, its first three steps: the
/// first a direct update of the fixed initial state, then predictions with odometry).
#[test]
fn follows_the_python_reference_through_frames() {
    let fx: serde_json::Value =
        serde_json::from_str(include_str!("../../../tests/fixtures/ekf_steps.json")).unwrap();
    let f = facility(
        "[tracking]\ninitial_position = [1.0, 1.0]\ninitial_variance = 1.0\nprocess_noise = 0.01\nrange_variance = 0.8547\n[tracking.nlos]\nmethod = \"none\"",
    );
    let mut tr = tracker(&f);
    let mut frames = Vec::new();
    let mut t = T0;
    let steps = fx["steps"].as_array().unwrap();
    for step in &steps[..3] {
        if let Some(dt) = step["dt"].as_f64() {
            // The odometry arrives in two halves within the interval.
            let (dx, dy) = (
                step["odometry"][0].as_f64().unwrap(),
                step["odometry"][1].as_f64().unwrap(),
            );
            frames.push(odom(t + dt * 0.3, dx * 0.5, dy * 0.5));
            frames.push(odom(t + dt * 0.6, dx * 0.5, dy * 0.5));
            t += dt;
        }
        let ys: Vec<f64> = step["ranges"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        frames.extend(epoch_frames(t, &ys));
    }
    let out = run(&mut tr, frames);
    assert_eq!(out.len(), 3);
    for (est, step) in out.iter().zip(steps) {
        assert_relative_eq!(est.x, step["x"][0].as_f64().unwrap(), epsilon = 1e-9);
        assert_relative_eq!(est.y, step["x"][1].as_f64().unwrap(), epsilon = 1e-9);
        assert_relative_eq!(
            est.cov[0],
            step["p"][0][0].as_f64().unwrap(),
            epsilon = 1e-9
        );
        assert_relative_eq!(
            est.cov[1],
            step["p"][0][1].as_f64().unwrap(),
            epsilon = 1e-9
        );
        assert_eq!(est.status, Status::Ok);
        assert_eq!(est.ranges.len(), 4);
    }
}

fn true_ranges(p: Vector3<f64>) -> Vec<f64> {
    [[0.0, 0.0], [9.0, 0.0], [9.0, 9.0], [0.0, 9.0]]
        .iter()
        .map(|a| (p - Vector3::new(a[0], a[1], 0.0)).norm())
        .collect()
}

#[test]
fn reordering_within_the_window_changes_nothing_and_late_frames_are_dropped() {
    let f = facility("[tracking]\ninitial_position = [4.0, 4.0]\nreorder_window_s = 0.5");
    let mut frames = Vec::new();
    for k in 0..20 {
        let p = Vector3::new(4.0 + 0.05 * f64::from(k), 4.0, 0.0);
        frames.extend(epoch_frames(T0 + 0.1 * f64::from(k), &true_ranges(p)));
    }
    let in_order = run(&mut tracker(&f), frames.clone());
    // Swap neighbours a few frames apart (all within 0.5 s).
    let mut shuffled = frames.clone();
    for i in (0..shuffled.len() - 5).step_by(7) {
        shuffled.swap(i, i + 5);
    }
    assert_ne!(shuffled, frames);
    let reordered = run(&mut tracker(&f), shuffled);
    assert_eq!(in_order, reordered);
    assert_eq!(in_order.len(), 20);

    // A frame older than what was already released is late.
    let mut tr = tracker(&f);
    let mut out = Vec::new();
    for fr in frames.iter().cloned() {
        tr.push(fr, &mut out);
    }
    tr.push(range(T0, "A1", 5.0), &mut out);
    assert_eq!(tr.stats().late, 1);
}

#[test]
fn epoch_window_groups_ranges() {
    let f = facility(
        "[tracking]\ninitial_position = [4.5, 4.5]\nepoch_window_s = 0.05\nreorder_window_s = 0.0",
    );
    let r = true_ranges(Vector3::new(4.5, 4.5, 0.0));
    // 0.00, 0.03: one epoch; 0.09: a new one (0.09 - 0.03 < 0.05 but 0.09 - 0.00 > 0.05).
    let frames = vec![
        range(T0, "A1", r[0]),
        range(T0 + 0.03, "A2", r[1]),
        range(T0 + 0.09, "A3", r[2]),
    ];
    let out = run(&mut tracker(&f), frames);
    assert_eq!(out.len(), 2);
    assert_eq!(out[0].ranges.len(), 2);
    assert_eq!(out[1].ranges.len(), 1);
    assert_relative_eq!(out[1].t, T0 + 0.09);
}

#[test]
fn bad_input_is_counted_not_fatal() {
    let f = facility("[tracking]\ninitial_position = [4.5, 4.5]\nreorder_window_s = 0.0");
    let mut tr = tracker(&f);
    let mut frames = epoch_frames(T0, &true_ranges(Vector3::new(4.5, 4.5, 0.0)));
    frames.push(range(T0 + 0.01, "NOPE", 3.0));
    frames.push(Frame {
        body: Body::Toa {
            anchor: AnchorId::new("A1").unwrap(),
            tof_s: 0.01,
            temp_c: None,
        },
        ..range(T0 + 0.02, "A1", 0.0)
    });
    let out = run(&mut tr, frames);
    assert_eq!(out.len(), 1);
    assert_eq!(out[0].ranges.len(), 4);
    assert_eq!(tr.stats().unknown_anchor, 1);
    assert_eq!(tr.stats().bad_range, 1);
}

#[test]
fn advance_to_closes_the_last_epoch_of_a_silent_tag() {
    let f = facility("[tracking]\ninitial_position = [4.5, 4.5]\nreorder_window_s = 0.2");
    let mut tr = tracker(&f);
    let mut out = Vec::new();
    for fr in epoch_frames(T0, &true_ranges(Vector3::new(4.5, 4.5, 0.0))) {
        tr.push(fr, &mut out);
    }
    assert!(out.is_empty(), "still inside the reorder window");
    tr.advance_to(T0 + 0.1, &mut out);
    assert!(out.is_empty(), "reorder window not yet passed");
    tr.advance_to(T0 + 0.3, &mut out);
    assert_eq!(out.len(), 1);
}

#[test]
fn snapshot_init_starts_at_the_fix() {
    let f = facility(
        "[tracking]\ninit = \"snapshot\"\nreorder_window_s = 0.0\n[tracking.nlos]\nmethod = \"none\"",
    );
    let truth = Vector3::new(2.0, 7.0, 0.0);
    let r = true_ranges(truth);
    let mut tr = tracker(&f);
    // Two ranges: not solvable in 2-D; nothing comes out, counted.
    let mut frames = vec![range(T0, "A1", r[0]), range(T0 + 0.001, "A2", r[1])];
    frames.extend(epoch_frames(T0 + 0.5, &r));
    let out = run(&mut tr, frames);
    assert_eq!(tr.stats().unsolved, 1);
    assert_eq!(out.len(), 1);
    assert!(out[0].snapshot);
    assert!((out[0].position() - truth).norm() < 1e-6);
}

/// ETOA replaces ranges that jump; when every range stays "NLOS" (the tag was carried
/// away) the status walks ok -> dead_reckoning -> degraded, and the tag is re-acquired
/// from a snapshot fix of its consistent raw ranges.
#[test]
fn degraded_then_reacquired() {
    let f = facility(
        "[tracking]\ninitial_position = [2.0, 2.0]\nreorder_window_s = 0.0\nrange_variance = 0.0001\nscale_correction = false\n[tracking.nlos]\nmethod = \"etoa\"\nmax_speed_mps = 0.5\ndegraded_after_s = 0.95",
    );
    let mut tr = tracker(&f);
    let a = Vector3::new(2.0, 2.0, 0.0);
    let b = Vector3::new(6.0, 6.0, 0.0);
    let mut frames = Vec::new();
    for k in 0..10 {
        frames.extend(epoch_frames(T0 + 0.1 * f64::from(k), &true_ranges(a)));
    }
    for k in 10..40 {
        frames.extend(epoch_frames(T0 + 0.1 * f64::from(k), &true_ranges(b)));
    }
    let out = run(&mut tr, frames);
    assert_eq!(out[5].status, Status::Ok);
    assert_eq!(out[10].status, Status::DeadReckoning);
    assert!(out[10].ranges.iter().all(|r| r.fate == Fate::ReplacedNlos));
    assert!(
        (out[10].position() - a).norm() < 0.01,
        "coasts at the old place"
    );
    // Degraded after 1 s without a measured range: the epoch at 1.9 s re-acquires.
    let re = out.iter().position(|e| e.snapshot).expect("re-acquired");
    assert_relative_eq!(out[re].t, T0 + 1.9, epsilon = 1e-9);
    assert!((out[re].position() - b).norm() < 1e-6);
    assert_eq!(tr.stats().reacquired, 1);
    let last = out.last().unwrap();
    assert_eq!(last.status, Status::Ok);
    assert!((last.position() - b).norm() < 0.01);
}

#[test]
fn layout_change_applies_to_a_running_tracker() {
    let f = facility("[tracking]\ninitial_position = [4.5, 4.5]\nreorder_window_s = 0.0");
    let mut tr = tracker(&f);
    let r = true_ranges(Vector3::new(4.5, 4.5, 0.0));
    let mut out = Vec::new();
    for fr in epoch_frames(T0, &r) {
        tr.push(fr, &mut out);
    }
    let mut g = f.clone();
    g.anchors.retain(|a| a.id.as_str() != "A4");
    tr.set_layout(Arc::new(Layout::new(&g)));
    for fr in epoch_frames(T0 + 0.1, &r) {
        tr.push(fr, &mut out);
    }
    tr.flush(&mut out);
    assert_eq!(out.len(), 2);
    assert_eq!(out[1].ranges.len(), 3);
    assert_eq!(tr.stats().unknown_anchor, 1);
}

mod etoa;
mod nlos;
