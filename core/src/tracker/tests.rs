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
        serde_json::from_str(include_str!("../../tests/fixtures/ekf_steps.json")).unwrap();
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

/// A 4 m x 4 m ultrasonic room, beacons 2.5 m high in the corners, a robot with drifting
/// odometry on a loop whose corners touch the B2-B4 diagonal; from 20 s to 40 s B1 and B3 are
/// blocked together (reflected paths, 0.3-1.5 m long).
const BLOCKED_ROOM: &str = r#"
[[anchors]]
id = "B1"
position = [0.1, 0.1, 2.5]
ranging = "ultrasonic"
temperature_c = 20.0

[[anchors]]
id = "B2"
position = [3.9, 0.1, 2.5]
ranging = "ultrasonic"
temperature_c = 20.0

[[anchors]]
id = "B3"
position = [3.9, 3.9, 2.5]
ranging = "ultrasonic"
temperature_c = 20.0

[[anchors]]
id = "B4"
position = [0.1, 3.9, 2.5]
ranging = "ultrasonic"
temperature_c = 20.0

[tracking]
model = "position"
dims = 2
tag_height_m = 0.2
process_noise = 0.001
range_variance = 1e-4
initial_position = [1.0, 1.0]
initial_variance = 0.05
init = "fixed"
scale_correction = false

[tracking.nlos]
method = "etoa"
max_speed_mps = 0.3
window_factor = 4.0

[simulation]
seed = 1
start_t = 1767225600.0
duration_s = 80.0
temperature_c = 20.0

[simulation.noise.ultrasonic]
threshold_wavelengths = 1.0
sigma_m = 0.001

[[simulation.tags]]
id = "M1"
rate_hz = 5.0
phase_s = 0.0
height_m = 0.2
speed_mps = 0.2

[simulation.tags.path]
kind = "loop"
waypoints = [[1.0, 1.0], [3.0, 1.0], [3.0, 3.0], [1.0, 3.0]]

[simulation.tags.odometry]
form = "velocity"
rate_hz = 10.0
scale_error = 0.05
heading_bias_rad_per_s = 0.025
speed_noise_mps = 0.005
heading_noise_rad = 0.01

[[simulation.nlos]]
anchor = "B1"
from_s = 20.0
to_s = 40.0
excess_m = [0.3, 1.5]

[[simulation.nlos]]
anchor = "B3"
from_s = 20.0
to_s = 40.0
excess_m = [0.3, 1.5]
"#;

/// What one tracking run of the blocked room gives: the error summary, and the share of B1/B3
/// ranges replaced from 45 s to 55 s (well after the block ended).
fn blocked_room_run(
    window: crate::config::EtoaWindow,
    seed: u64,
    text: &str,
) -> (crate::accuracy::ErrorSummary, f64) {
    use crate::accuracy::{Tally, TruthTrack};
    let sc = crate::sim::Scenario::from_toml(text).expect("scenario parses");
    let (frames, truth) = crate::sim::run_all(&sc, Some(seed)).expect("simulate");
    let mut f = sc.facility.clone();
    f.tracking.nlos.etoa_window = window;
    let track = TruthTrack::new(
        truth
            .iter()
            .map(|s| (s.t, Vector3::from(s.position)))
            .collect(),
    );
    let mut set = TrackerSet::new(Arc::new(Layout::new(&f)));
    let mut out = Vec::new();
    for fr in frames {
        set.push(fr, &mut out);
    }
    set.flush(&mut out);
    let mut tally = Tally::new();
    let (mut after, mut replaced_after) = (0usize, 0usize);
    for e in &out {
        if let Some(p) = track.at(e.t) {
            tally.push(e, p);
        }
        let since = e.t - T0;
        if (45.0..55.0).contains(&since) {
            for r in e
                .ranges
                .iter()
                .filter(|r| matches!(r.anchor.as_str(), "B1" | "B3"))
            {
                after += 1;
                replaced_after += usize::from(r.fate == Fate::ReplacedNlos);
            }
        }
    }
    assert!(after > 50, "ranges after the block: {after}");
    assert!(tally.len() > out.len() * 9 / 10);
    (
        tally.errors().expect("errors"),
        replaced_after as f64 / after as f64,
    )
}

/// Issue 11, item 3, in a simulated room: B1 and B3 are blocked together for 20 s while the
/// robot's odometry drifts along the one direction B2 and B4 cannot see well. The predicted
/// window re-admits them and keeps the p95 error within the issue's 0.10 m; the published
/// window, whose replaced ranges pin the estimate to the drifting dead reckoning, is worse.
#[test]
fn predicted_etoa_window_keeps_p95_within_10_cm_when_two_beacons_are_blocked() {
    use crate::config::EtoaWindow;
    for seed in 1..=3 {
        let (published, _) = blocked_room_run(EtoaWindow::Published, seed, BLOCKED_ROOM);
        let (predicted, locked) = blocked_room_run(EtoaWindow::Predicted, seed, BLOCKED_ROOM);
        assert!(
            predicted.p95_m <= 0.10,
            "seed {seed}: predicted p95 {:.3} m",
            predicted.p95_m
        );
        assert!(
            predicted.p95_m < published.p95_m,
            "seed {seed}: predicted p95 {:.3} m, published {:.3} m",
            predicted.p95_m,
            published.p95_m
        );
        assert!(locked < 0.01, "seed {seed}: {locked:.2} still replaced");
    }
}

/// Issue 11, item 3, by hand: a tag at rest in the middle of the square; for 2 s A1 and A3
/// carry 1 m of NLOS excess while the odometry reports a false drift of 0.28 m along the A1-A3
/// diagonal, which A2 and A4 (on the other diagonal) cannot see. When the block ends the
/// published window (centred on the last used, i.e. replaced, range) keeps A1 and A3 replaced
/// for good; the predicted window, widened by the prediction's grown uncertainty, re-admits
/// them at once and the estimate returns to the truth.
#[test]
fn published_etoa_window_locks_out_and_the_predicted_one_re_admits() {
    let truth = Vector3::new(4.5, 4.5, 0.0);
    let clean = true_ranges(truth);
    let mut blocked = clean.clone();
    blocked[0] += 1.0;
    blocked[2] += 1.0;
    let mut frames = Vec::new();
    for k in 0..60 {
        let t = T0 + 0.1 * f64::from(k);
        let drift = if (10..30).contains(&k) { 0.01 } else { 0.0 };
        frames.push(odom(t - 0.01, drift, drift));
        frames.extend(epoch_frames(
            t,
            if (10..30).contains(&k) {
                &blocked
            } else {
                &clean
            },
        ));
    }
    let run_with = |window: &str| {
        let f = facility(&format!(
            "[tracking]\ninitial_position = [4.5, 4.5]\nreorder_window_s = 0.0\nrange_variance = 0.0001\nscale_correction = false\n[tracking.nlos]\nmethod = \"etoa\"\nmax_speed_mps = 0.5\netoa_window = \"{window}\""
        ));
        run(&mut tracker(&f), frames.clone())
    };
    let diagonal = |e: &Estimate| [0, 2].iter().map(|&i| e.ranges[i].fate).collect::<Vec<_>>();
    let published = run_with("published");
    let predicted = run_with("predicted");
    assert_eq!(published.len(), 60);
    assert_eq!(predicted.len(), 60);
    for out in [&published, &predicted] {
        assert_eq!(diagonal(&out[20]), [Fate::ReplacedNlos; 2], "blocked");
    }
    // Published: still replaced 2.5 s after the block ended, and the estimate stays off.
    for e in &published[30..] {
        assert_eq!(diagonal(e), [Fate::ReplacedNlos; 2], "t {:.1}", e.t - T0);
    }
    assert!((published[59].position() - truth).norm() > 0.2);
    // Predicted: re-admitted within a few epochs, back at the truth.
    let back = predicted[30..]
        .iter()
        .position(|e| diagonal(e) == [Fate::Used; 2])
        .expect("re-admitted");
    assert!(back <= 3, "re-admitted {back} epochs after the block");
    for e in &predicted[30 + back..] {
        assert_eq!(diagonal(e), [Fate::Used; 2], "t {:.1}", e.t - T0);
    }
    assert!((predicted[59].position() - truth).norm() < 0.01);
}

/// Profiles pick the model per tag by id pattern; the hypotheses method reports each link's
/// NLOS probability and its Markov chain carries it from epoch to epoch: a link with a
/// steady 1 m excess ends up believed NLOS, the clean ones LOS.
#[test]
fn profiles_pick_the_model_and_the_hypotheses_report_each_links_nlos_probability() {
    let f = facility(
        r#"
[tracking]
initial_position = [4.5, 4.5]
range_variance = 0.0025
[tracking.nlos]
method = "hypotheses"
[[tracking.profiles]]
name = "robots"
match = ["R*"]
model = "odometry"
process_noise = 0.0001
"#,
    );
    let layout = Arc::new(Layout::new(&f));
    let robot = Tracker::new(TagId::new("R7").unwrap(), Arc::clone(&layout));
    let mut other = Tracker::new(TagId::new("T1").unwrap(), Arc::clone(&layout));
    assert_eq!(robot.profile_name(), "robots");
    assert_eq!(other.profile_name(), "default");

    let truth = Vector3::new(3.0, 5.0, 0.0);
    let mut ranges = true_ranges(truth);
    ranges[1] += 1.0;
    let mut frames = Vec::new();
    for k in 0..40 {
        frames.extend(epoch_frames(T0 + 0.1 * f64::from(k), &ranges));
    }
    let out = run(&mut other, frames.clone());
    assert!(other.heading_offset().is_none());
    let last = out.last().unwrap();
    let gamma: Vec<f64> = last
        .ranges
        .iter()
        .map(|r| r.nlos_probability.unwrap())
        .collect();
    assert!(gamma[1] > 0.9, "{gamma:?}");
    assert!(
        gamma[0] < 0.1 && gamma[2] < 0.1 && gamma[3] < 0.1,
        "{gamma:?}"
    );
    assert!(
        (last.position() - truth).norm() < 0.1,
        "{:?}",
        last.position()
    );

    let mut robot = robot;
    let frames: Vec<Frame> = frames
        .into_iter()
        .map(|mut f| {
            f.tag = TagId::new("R7").unwrap();
            f
        })
        .collect();
    run(&mut robot, frames);
    assert!(robot.heading_offset().is_some());
}

/// Epochs (10 Hz) until the estimate is within 0.1 m of a tag that jumped from (2, 2) to
/// (7, 6.5) at 5 s (a kidnapped tag: carried away while its radio was off), with the
/// consistency watch set to `reacquire_nis` and the mirror watch on or off; `None` if it
/// never gets there in 20 s.
fn epochs_to_reacquire(reacquire_nis: f64, mirror_watch: bool) -> (Option<usize>, u64) {
    let f = facility(&format!(
        r#"
[tracking]
initial_position = [4.5, 4.5]
range_variance = 0.01
process_noise = 0.01
init = "snapshot"
[tracking.nlos]
method = "hypotheses"
reacquire_nis = {reacquire_nis:e}
mirror_watch = {mirror_watch}
"#
    ));
    let mut tr = tracker(&f);
    let (a, b) = (Vector3::new(2.0, 2.0, 0.0), Vector3::new(7.0, 6.5, 0.0));
    let mut frames = Vec::new();
    for k in 0..250 {
        let p = if k < 50 { a } else { b };
        frames.extend(epoch_frames(T0 + 0.1 * f64::from(k), &true_ranges(p)));
    }
    let out = run(&mut tr, frames);
    let after: Vec<&Estimate> = out.iter().filter(|e| e.t >= T0 + 5.0 - 1e-9).collect();
    let first_good = after.iter().position(|e| (e.position() - b).norm() < 0.1);
    (first_good, tr.stats().reacquired)
}

/// Issue 11, item 4, time to re-acquire: the watch sees the innovations stay large, a robust
/// fix over the floor finds the tag where it is now, and the track restarts there within
/// the watch's averaging time (measured: 17 epochs, 1.7 s); without the watch the filter
/// stays on the mirror image of the two ranges it still accepts, for good. (The mirror watch,
/// off here, would take it there sooner: the next test.)
#[test]
fn a_kidnapped_tag_is_reacquired_within_the_watchs_averaging_time() {
    let (with_watch, reacquired) = epochs_to_reacquire(6.0, false);
    let (without, none) = epochs_to_reacquire(1e12, false);
    let with_watch = with_watch.expect("re-acquired with the watch");
    eprintln!("epochs to re-acquire: {with_watch} with the watch, {without:?} without");
    assert_eq!(reacquired, 1, "one restart");
    assert_eq!(none, 0);
    // The watch averages over `reacquire_after_s` (2 s = 20 epochs): it trips within that.
    assert!(with_watch <= 22, "{with_watch} epochs with the watch");
    assert!(
        without.is_none_or(|w| w >= 2 * with_watch.max(1)),
        "{without:?} epochs without it, {with_watch} with"
    );
}

/// `tracking.range_bias_m` by hand: at the centre of the square the four unit rows are at
/// 45 degrees, `sum_j h_j h_j^T = 2 I`, so the reported x-y covariance grows by
/// `(2 I / b^2 + C^-1 / 25)^-1`, `C` the filter's own x-y covariance (the bound where the
/// links leave a direction open; about `b^2 / 2` here, where they do not); the estimate
/// itself does not change.
#[test]
fn range_bias_adds_its_geometric_floor_to_the_reported_covariance() {
    let truth = Vector3::new(4.5, 4.5, 0.0);
    let frames: Vec<Frame> = (0..20)
        .flat_map(|k| epoch_frames(T0 + 0.1 * f64::from(k), &true_ranges(truth)))
        .collect();
    let plain = facility("[tracking]\ninitial_position = [4.5, 4.5]\nscale_correction = false");
    let biased = facility(
        "[tracking]\ninitial_position = [4.5, 4.5]\nscale_correction = false\nrange_bias_m = 0.1",
    );
    let a = run(&mut tracker(&plain), frames.clone());
    let b = run(&mut tracker(&biased), frames);
    assert_eq!(a.len(), b.len());
    let (ea, eb) = (a.last().unwrap(), b.last().unwrap());
    assert_eq!((ea.x, ea.y), (eb.x, eb.y));
    let c = nalgebra::Matrix2::new(ea.cov[0], ea.cov[1], ea.cov[1], ea.cov[3]);
    let j = nalgebra::Matrix2::identity() * (2.0 / 0.01) + c.try_inverse().unwrap() / 25.0;
    let floor = j.try_inverse().unwrap();
    assert_relative_eq!(eb.cov[0] - ea.cov[0], floor[(0, 0)], epsilon = 1e-9);
    assert_relative_eq!(eb.cov[3] - ea.cov[3], floor[(1, 1)], epsilon = 1e-9);
    assert_relative_eq!(eb.cov[1] - ea.cov[1], floor[(0, 1)], epsilon = 1e-9);
    // Close to b^2 / 2 = 0.005 m^2: the filter's own information is small beside the bound's.
    assert!((0.004..0.005).contains(&floor[(0, 0)]), "{floor}");
}

/// Body shadowing: a person walks along +x at 1 m/s through the square; the anchors within
/// 60 degrees of straight behind them read 0.45 m long (the mean of the default 0.1-0.8 m).
/// With `body_shadowing` those ranges enter less that mean and the track stays on the truth;
/// without it the two behind ranges push it forward.
#[test]
fn body_shadowing_takes_the_wearers_excess_off_the_anchors_behind() {
    let run_with = |extra: &str| {
        let f = facility(&format!(
            r#"
[tracking]
model = "constant_velocity"
process_noise = 0.5
initial_position = [2.0, 4.5]
range_variance = 0.0025
scale_correction = false
[tracking.nlos]
method = "none"
{extra}
"#
        ));
        let anchors = FourAnchors {
            width_m: 9.0,
            depth_m: 9.0,
            z_m: 0.0,
            ranging: Ranging::Css,
            corners: Corners::Around,
        }
        .anchors();
        let mut tr = tracker(&f);
        let mut frames = Vec::new();
        let mut truth = Vec::new();
        for k in 0..50 {
            let t = T0 + 0.1 * f64::from(k);
            let p = Vector3::new(2.0 + 0.1 * f64::from(k), 4.5, 0.0);
            truth.push((t, p));
            let ranges: Vec<f64> = anchors
                .iter()
                .map(|a| {
                    let d = (p - a.position()).norm();
                    let (dx, dy) = (a.position().x - p.x, a.position().y - p.y);
                    let behind = -dx / dx.hypot(dy) >= 60f64.to_radians().cos();
                    d + if behind { 0.45 } else { 0.0 }
                })
                .collect();
            frames.extend(epoch_frames(t, &ranges));
        }
        let out = run(&mut tr, frames);
        // The second half of the walk: the velocity, so the walking direction, is known.
        let errs: Vec<f64> = out
            .iter()
            .filter(|e| e.t > T0 + 2.5)
            .map(|e| {
                let (_, p) = truth.iter().find(|(t, _)| (t - e.t).abs() < 0.02).unwrap();
                (e.position() - p).norm()
            })
            .collect();
        errs.iter().sum::<f64>() / errs.len() as f64
    };
    let without = run_with("");
    let with = run_with("[tracking.body_shadowing]");
    assert!(with < 0.03, "with body shadowing: {with:.3} m");
    assert!(
        without > 3.0 * with && without > 0.1,
        "without: {without:.3} m, with {with:.3} m"
    );
}

/// A row of UWB anchors on x = 3 and one CSS anchor across the hall at x = 15, whose range
/// crosses racks (0.8 m excess). The tag walks north along x = 1 at 1 m/s, 10 Hz; the filter
/// starts on the mirror side of the row, at x = 5, confident. Returns the mean x-y error over
/// the last 5 s and the re-acquisitions.
fn mirror_run(watch: bool) -> (f64, u64) {
    let text = format!(
        r#"
[[anchors]]
id = "A1"
position = [3.0, 2.0, 6.0]
ranging = "uwb"
[[anchors]]
id = "A2"
position = [3.0, 10.0, 6.0]
ranging = "uwb"
[[anchors]]
id = "A3"
position = [3.0, 18.0, 6.0]
ranging = "uwb"
[[anchors]]
id = "B"
position = [15.0, 10.0, 6.0]
ranging = "css"
range_variance = 1.2
[tracking]
model = "position"
dims = 2
tag_height_m = 1.0
process_noise = 0.1
range_variance = 0.01
initial_position = [5.0, 4.0]
initial_variance = 0.05
init = "fixed"
scale_correction = false
[tracking.nlos]
method = "hypotheses"
mirror_watch = {watch}
"#
    );
    let f = Facility::from_toml(&text).unwrap();
    let mut tr = tracker(&f);
    let truth = |k: u32| Vector3::new(1.0, 4.0 + 0.1 * f64::from(k), 1.0);
    let mut frames = Vec::new();
    for k in 0..120 {
        let t = T0 + 0.1 * f64::from(k);
        let p = truth(k);
        for (j, (id, a, excess)) in [
            ("A1", Vector3::new(3.0, 2.0, 6.0), 0.0),
            ("A2", Vector3::new(3.0, 10.0, 6.0), 0.0),
            ("A3", Vector3::new(3.0, 18.0, 6.0), 0.0),
            ("B", Vector3::new(15.0, 10.0, 6.0), 0.8),
        ]
        .into_iter()
        .enumerate()
        {
            #[allow(clippy::cast_precision_loss)]
            let dt = 0.001 * j as f64;
            frames.push(range(t + dt, id, (a - p).norm() + excess));
        }
    }
    let out = run(&mut tr, frames);
    let tail: Vec<f64> = out
        .iter()
        .filter(|e| e.t >= T0 + 7.0)
        .map(|e| {
            let k = ((e.t - T0) / 0.1).round() as u32;
            let p = truth(k);
            (e.x - p.x).hypot(e.y - p.y)
        })
        .collect();
    assert!(tail.len() >= 45, "{} estimates in the last 5 s", tail.len());
    #[allow(clippy::cast_precision_loss)]
    let mean = tail.iter().sum::<f64>() / tail.len() as f64;
    (mean, tr.stats().reacquired)
}

/// Issue 11, the warehouse's largest errors: beside a row of anchors the row's ranges fit the
/// tag and its mirror image alike. Without the mirror watch the filter stays on the wrong
/// side (the one range from across the hall is taken as NLOS and cannot pull it through the
/// row); with it, the robust cost of that range (4 m too long for the mirror side, beyond
/// its excess interval) moves the track across, once.
#[test]
fn the_mirror_watch_moves_a_track_to_the_side_of_the_row_the_ranges_explain() {
    let (with, flips) = mirror_run(true);
    let (without, none) = mirror_run(false);
    eprintln!("mean error over the last 5 s: {with:.3} m with the watch, {without:.3} m without");
    assert_eq!(none, 0);
    assert_eq!(flips, 1, "one reflection");
    assert!(with < 0.2, "with the watch: {with:.3} m");
    assert!(without > 3.0, "without the watch: {without:.3} m");
}

/// The kidnapped tag of the consistency watch's test, with both watches on (the default):
/// the two ranges the filter still accepts after the jump fit its mirror image across their
/// anchors' diagonal, which is near where the tag went; the mirror watch moves the track
/// there in the first epochs, and the new side's four ranges place it (measured: 2 epochs,
/// against 17 for the consistency watch alone).
#[test]
fn the_mirror_watch_also_catches_a_kidnapped_tag_and_hands_it_to_its_ranges() {
    let (alone, _) = epochs_to_reacquire(6.0, false);
    let (both, restarts) = epochs_to_reacquire(6.0, true);
    let both = both.expect("re-acquired with both watches");
    eprintln!(
        "epochs to re-acquire: {both} with both watches, {alone:?} with the consistency watch"
    );
    assert!(restarts >= 1);
    assert!(both <= 5, "{both} epochs");
    assert!(alone.is_some_and(|a| a > both), "{alone:?} against {both}");
}

/// A filter driven to a non-finite state (here by a process noise of 1e300 m^2/s: valid,
/// absurd) never publishes it: those estimates are withheld and counted, and the tag starts
/// afresh with its next epoch, which is published again.
#[test]
fn a_diverged_filter_is_withheld_and_starts_afresh() {
    let f = facility(
        "[tracking]\ninitial_position = [4.5, 4.5]\nreorder_window_s = 0.0\n\
         process_noise = 1e300\n[tracking.nlos]\nmethod = \"none\"",
    );
    let mut tr = tracker(&f);
    let mut frames = Vec::new();
    for i in 0..40 {
        frames.extend(epoch_frames(
            T0 + f64::from(i),
            &true_ranges(Vector3::new(3.0, 6.0, 0.0)),
        ));
    }
    let out = run(&mut tr, frames);
    let diverged = tr.stats().diverged;
    assert!(diverged > 0, "{:?}", tr.stats());
    assert_eq!(
        out.len() as u64 + diverged,
        40,
        "every epoch published or withheld"
    );
    for e in &out {
        assert!(
            [e.x, e.y, e.z].iter().chain(&e.cov).all(|v| v.is_finite()),
            "{e:?}"
        );
    }
    assert!(
        out.last().is_some_and(|e| e.t > T0 + 35.0),
        "not published again"
    );
}

/// The obstacle map: a box declared between the tag at the square's centre and A3 (9, 9)
/// raises that link's NLOS prior, so its reported posterior, over what the same tracker
/// reports without the box; the ranges are the true (LOS) ones, so the data outvote the map
/// and the estimate stays within centimetres.
#[test]
fn a_declared_obstacle_raises_the_nlos_probability_of_the_links_it_blocks() {
    let truth = Vector3::new(4.5, 4.5, 0.0);
    let frames: Vec<Frame> = (0..10)
        .flat_map(|k| epoch_frames(T0 + 0.1 * f64::from(k), &true_ranges(truth)))
        .collect();
    let base = "[tracking]\ninitial_position = [4.5, 4.5]\ninitial_variance = 0.01\n\
                scale_correction = false\n[tracking.nlos]\nmethod = \"hypotheses\"\n";
    let blind = facility(base);
    let mapped = facility(&format!(
        "{base}[[obstacles]]\nmin = [6.5, 6.5, -1.0]\nmax = [7.5, 7.5, 1.0]\n"
    ));
    let a = run(&mut tracker(&blind), frames.clone());
    let b = run(&mut tracker(&mapped), frames);
    assert_eq!(a.len(), 10);
    assert_eq!(b.len(), 10);
    let gamma = |e: &Estimate, anchor: &str| {
        e.ranges
            .iter()
            .find(|r| r.anchor.as_str() == anchor)
            .and_then(|r| r.nlos_probability)
            .unwrap()
    };
    for (ea, eb) in a.iter().zip(&b) {
        assert!(
            gamma(eb, "A3") > gamma(ea, "A3") + 0.05,
            "A3: {} with the box, {} without",
            gamma(eb, "A3"),
            gamma(ea, "A3")
        );
        assert!((ea.position() - truth).norm() < 1e-6);
        // The box is wrong here (the ranges are LOS): under the NLOS label A3's range is
        // taken shorter, so the estimate leans towards A3, by centimetres, as the LOS
        // ranges outvote the prior.
        let d = eb.position() - truth;
        assert!(d.norm() < 0.1, "{d}");
        assert!(d.x > 0.0 && d.y > 0.0, "{d}");
    }
    // With the box, A3 is the least LOS-looking link.
    let last = b.last().unwrap();
    for other in ["A1", "A2", "A4"] {
        assert!(gamma(last, "A3") > gamma(last, other));
    }
}

/// A profile chosen by the tag registry's kind: "T1" matches no id pattern, so it takes the
/// default (position model) until the registry says it is a robot; then its profile is the
/// odometry one (`kinds = ["robot"]`), and the position filter, which that model does not fit,
/// starts again at the next epoch (an odometry filter, with its heading offset). A snapshot
/// restored into a set that knows the kind keeps the odometry filter; into one that does
/// not, the filter is dropped rather than run under the wrong model.
#[test]
fn the_registry_kind_selects_the_profile() {
    let f = facility(
        "[tracking]\ninitial_position = [4.5, 4.5]\nscale_correction = false\n\
         [[tracking.profiles]]\nname = \"robots\"\nkinds = [\"robot\"]\nmodel = \"odometry\"\n",
    );
    let layout = Arc::new(Layout::new(&f));
    let truth = Vector3::new(4.5, 4.5, 0.0);
    let epochs = |from: u32, to: u32| -> Vec<Frame> {
        (from..to)
            .flat_map(|k| epoch_frames(T0 + 0.1 * f64::from(k), &true_ranges(truth)))
            .collect()
    };
    let mut set = TrackerSet::new(Arc::clone(&layout));
    let mut out = Vec::new();
    for fr in epochs(0, 5) {
        set.push(fr, &mut out);
    }
    let profile = |set: &TrackerSet| set.trackers().next().unwrap().profile_name().to_owned();
    let heading = |set: &TrackerSet| set.trackers().next().unwrap().heading_offset();
    assert_eq!(profile(&set), "default");
    assert_eq!(heading(&set), None, "a position filter");

    let robot: Arc<HashMap<TagId, String>> = Arc::new(
        [(TagId::new("T1").unwrap(), "robot".to_owned())]
            .into_iter()
            .collect(),
    );
    set.set_kinds(Arc::clone(&robot));
    assert_eq!(profile(&set), "robots");
    assert_eq!(set.trackers().next().unwrap().kind(), Some("robot"));
    assert_eq!(heading(&set), None, "the position filter is dropped");
    for fr in epochs(5, 10) {
        set.push(fr, &mut out);
    }
    assert!(heading(&set).is_some(), "an odometry filter now");
    // The estimates go on after the switch, on the truth (the LOS ranges fix it again).
    let last = out.last().unwrap();
    assert!((last.position() - truth).norm() < 0.05);

    // Restored with and without the kind.
    let snap = set.snapshot();
    let mut knows = TrackerSet::new(Arc::clone(&layout));
    knows.set_kinds(robot);
    assert_eq!(knows.restore(snap.clone(), |_| true).unwrap(), 1);
    assert_eq!(profile(&knows), "robots");
    assert_eq!(heading(&knows), heading(&set));
    let mut blind = TrackerSet::new(layout);
    assert_eq!(blind.restore(snap, |_| true).unwrap(), 1);
    assert_eq!(profile(&blind), "default");
    assert_eq!(heading(&blind), None);
}

/// A track started by a snapshot fix reports what the fix knows, not the initial state: four
/// exact ranges at the square's centre fix the position with the CRLB `sigma^2 / 2` per axis
/// (`sum_j h_j h_j^T = 2 I`), which the start floors at the largest range variance, so the
/// first estimate carries `sigma^2` = 0.25 m^2 on each axis, not `initial_variance` (100).
#[test]
fn a_snapshot_start_reports_the_fix_not_the_initial_variance() {
    let f = facility(
        "[tracking]\ninit = \"snapshot\"\ninitial_variance = 100.0\nrange_variance = 0.25\n\
         scale_correction = false\n",
    );
    let truth = Vector3::new(4.5, 4.5, 0.0);
    let out = run(&mut tracker(&f), epoch_frames(T0, &true_ranges(truth)));
    assert_eq!(out.len(), 1);
    let e = &out[0];
    assert!(e.snapshot);
    assert!((e.position() - truth).norm() < 1e-6);
    assert_relative_eq!(e.cov[0], 0.25, epsilon = 1e-12);
    assert_relative_eq!(e.cov[3], 0.25, epsilon = 1e-12);
    assert_relative_eq!(e.cov[1], 0.0, epsilon = 1e-12);
}
