//! Profiles, the NLOS hypotheses and what builds on them: re-acquisition, the range-bias
//! floor, body shadowing, the mirror watch, the obstacle map, profiles by registry kind and the
//! snapshot start.

use std::collections::HashMap;

use super::*;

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
