//! The ETOA windows in a room where two beacons are blocked together: Belfry's predicted
//! window against the published one.

use super::*;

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
