//! Tests of the simulator: determinism, noise statistics per technology, NLOS, odometry, the
//! event stream and batches, validation errors, and what the shipped scenarios promise.

use super::*;
use crate::ranging::range_m;
use crate::testing::{Corners, FourAnchors};
use belfry_proto::{AnchorId, Body, Odometry};

fn facility(text: &str) -> Scenario {
    Scenario::from_toml(text).unwrap_or_else(|e| panic!("{e}\n{text}"))
}

fn run(f: &Scenario, seed: Option<u64>) -> (Vec<Frame>, Vec<TruthSample>) {
    run_all(f, seed).unwrap()
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Pairs every ranging frame with the truth of its epoch (the latest truth sample of its
/// tag before it) and its measured and true range.
fn ranges(f: &Scenario, seed: Option<u64>) -> Vec<(Frame, TruthSample, f64, f64)> {
    let mut last: HashMap<TagId, TruthSample> = HashMap::new();
    let mut out = Vec::new();
    for e in Simulator::new(f, seed).unwrap() {
        match e {
            Event::Truth(s) => {
                last.insert(s.tag.clone(), s);
            }
            Event::Frame(fr) => {
                let Some(id) = fr.anchor() else { continue };
                let a = f.facility.anchor(id.as_str()).unwrap();
                let truth = last[&fr.tag].clone();
                let measured = range_m(&fr.body, a).unwrap();
                let true_m = dist(a.position, truth.position);
                out.push((fr, truth, measured, true_m));
            }
        }
    }
    out
}

const MIXED: &str = r#"
[[anchors]]
id = "U1"
position = [0.0, 0.0, 3.0]
ranging = "ultrasonic"

[[anchors]]
id = "C1"
position = [8.0, 0.0, 3.0]
ranging = "css"

[[anchors]]
id = "W1"
position = [8.0, 6.0, 3.0]
ranging = "uwb"

[[anchors]]
id = "C2"
position = [0.0, 6.0, 2.5]
ranging = "css"
twr_formula = "symmetric"

[tracking]
tag_height_m = 1.0

[simulation]
seed = 42
duration_s = 20.0
temperature_c = 27.0

[[simulation.tags]]
id = "L1"
rate_hz = 5.0
speed_mps = 0.7
odometry = { form = "displacement", rate_hz = 10.0, scale_error = 0.02, heading_bias_rad_per_s = 0.001, noise_m = 0.003 }
[simulation.tags.path]
kind = "loop"
waypoints = [[1.0, 1.0], [7.0, 1.0, 1.5], [7.0, 5.0], [1.0, 5.0, 0.5]]

[[simulation.tags]]
id = "S1"
rate_hz = 4.0
speed_mps = 1.0
odometry = { form = "velocity", rate_hz = 8.0, speed_noise_mps = 0.01, heading_noise_rad = 0.02 }
path = { kind = "line", from = [1.0, 3.0], to = [7.0, 3.0], pause_s = 2.0, start_m = 1.0 }

[[simulation.tags]]
id = "P1"
rate_hz = 2.0
speed_mps = 1.2
path = { kind = "random_walk", min = [0.5, 0.5], max = [7.5, 5.5], pause_max_s = 3.0 }

[[simulation.tags]]
id = "X1"
rate_hz = 3.0
height_m = 0.2
path = { kind = "stationary", position = [4.0, 2.0] }
"#;

fn noiseless(text: &str) -> Scenario {
    let mut f = facility(text);
    let sim = f.simulation.as_mut().unwrap();
    sim.noise = NoiseSpec::noiseless();
    sim.twr.clock_drift_ppm = 0.0;
    f
}

#[test]
fn same_seed_same_bytes_other_seed_other_noise() {
    let f = facility(MIXED);
    let text = |(frames, truth): (Vec<Frame>, Vec<TruthSample>)| {
        let mut s = String::new();
        for fr in frames {
            s.push_str(&fr.to_json());
            s.push('\n');
        }
        for t in truth {
            s.push_str(&format!("{:?}\n", t));
        }
        s
    };
    let a = text(run(&f, None));
    assert_eq!(a, text(run(&f, None)));
    assert_eq!(a, text(run(&f, Some(42))), "the file's seed is 42");
    assert_ne!(a, text(run(&f, Some(43))));
    assert!(a.len() > 10_000);
}

#[test]
fn adding_a_tag_leaves_the_others_unchanged() {
    let f = facility(MIXED);
    let mut g = f.clone();
    let sim = g.simulation.as_mut().unwrap();
    let mut extra = sim.tags[2].clone();
    extra.id = TagId::new("NEW").unwrap();
    sim.tags.insert(0, extra);
    let of = |frames: Vec<Frame>, tag: &str| -> Vec<Frame> {
        frames
            .into_iter()
            .filter(|fr| fr.tag.as_str() == tag)
            .collect()
    };
    let (a, _) = run(&f, None);
    let (b, _) = run(&g, None);
    for tag in ["L1", "S1", "P1", "X1"] {
        let (x, y) = (of(a.clone(), tag), of(b.clone(), tag));
        assert!(!x.is_empty());
        assert_eq!(x, y, "{tag}");
    }
    assert!(!of(b, "NEW").is_empty());
}

#[test]
fn noiseless_ranges_are_the_true_distances() {
    for form in [RfFrames::Twr, RfFrames::Range] {
        let mut f = noiseless(MIXED);
        f.simulation.as_mut().unwrap().rf_frames = form;
        let all = ranges(&f, None);
        assert!(all.len() > 500, "{}", all.len());
        let mut kinds = HashMap::new();
        for (fr, _, measured, true_m) in &all {
            *kinds.entry(fr.type_name()).or_insert(0) += 1;
            assert!(
                ((measured - true_m) / true_m).abs() < 1e-9,
                "{form:?} {}: {measured} vs {true_m}",
                fr.to_json()
            );
            if let Body::Toa { temp_c, .. } = fr.body {
                assert_eq!(temp_c, Some(27.0));
            }
        }
        let rf = if form == RfFrames::Twr {
            "twr"
        } else {
            "range"
        };
        assert!(kinds["toa"] > 100 && kinds[rf] > 300, "{kinds:?}");
        assert_eq!(kinds.len(), 2, "{kinds:?}");
    }
}

#[test]
fn ultrasonic_error_is_within_one_wavelength_mean_half() {
    let f = facility(
        r#"
[[anchors]]
id = "U1"
position = [1.0, 2.0, 2.5]
ranging = "ultrasonic"
frequency_hz = 40000.0
[simulation]
duration_s = 40.0
temperature_c = 10.0
[[simulation.tags]]
id = "M1"
rate_hz = 100.0
path = { kind = "stationary", position = [2.0, 0.5, 0.2] }
"#,
    );
    // lambda = (331.5 + 0.607 * 10) / 40 kHz = 337.57 / 40000 = 8.43925 mm.
    let lambda = 337.57 / 40_000.0;
    let errors: Vec<f64> = ranges(&f, None).iter().map(|r| r.2 - r.3).collect();
    assert_eq!(errors.len(), 4000);
    let (lo, hi) = errors
        .iter()
        .fold((f64::MAX, f64::MIN), |(l, h), &e| (l.min(e), h.max(e)));
    assert!(
        lo >= -1e-12 && hi < lambda + 1e-12,
        "[{lo}, {hi}] vs lambda {lambda}"
    );
    // The draws fill the interval.
    assert!(lo < 0.01 * lambda && hi > 0.99 * lambda, "[{lo}, {hi}]");
    // Mean of U[0, lambda): lambda/2, standard error lambda / sqrt(12 * 4000) = 0.0046 lambda.
    let mean = errors.iter().sum::<f64>() / errors.len() as f64;
    assert!(
        (mean - lambda / 2.0).abs() < 0.02 * lambda,
        "mean {mean}, lambda {lambda}"
    );
}

#[test]
fn css_ranges_carry_the_proportional_bias_and_variance() {
    let floor = FourAnchors {
        width_m: 9.0,
        depth_m: 9.0,
        z_m: 0.0,
        ranging: Ranging::Css,
        corners: Corners::Around,
    };
    let f = facility(&format!(
        r#"{}
[simulation]
duration_s = 20.0
[[simulation.tags]]
id = "R1"
rate_hz = 100.0
path = {{ kind = "stationary", position = [3.0, 2.0] }}
"#,
        floor.toml()
    ));
    let all = ranges(&f, Some(5));
    assert_eq!(all.len(), 8000);
    let (sum_r, sum_d) = all.iter().fold((0.0, 0.0), |(r, d), x| (r + x.2, d + x.3));
    // Standard error of the ratio: 0.92 m / (sqrt(8000) * 7.2 m mean distance) = 0.0014.
    let bias = sum_r / sum_d - 1.0;
    assert!((bias - 0.18).abs() < 0.008, "bias {bias}");
    // Residual variance around 1.18 d: standard error 0.85 * sqrt(2 / 8000) = 0.013.
    let var = all.iter().map(|x| (x.2 - 1.18 * x.3).powi(2)).sum::<f64>() / all.len() as f64;
    assert!((var - 0.85).abs() < 0.06, "variance {var}");
}

#[test]
fn box_intersection_by_hand() {
    let (min, max) = ([1.0, 1.0, 0.0], [2.0, 2.0, 1.0]);
    let cases = [
        // Straight through the middle, and diagonally through.
        ([0.0, 1.5, 0.5], [3.0, 1.5, 0.5], true),
        ([0.0, 0.0, 0.5], [3.0, 3.0, 0.5], true),
        // From the ceiling straight down through the top.
        ([1.5, 1.5, 3.0], [1.5, 1.5, 0.2], true),
        // Ends inside; starts inside.
        ([0.0, 1.5, 0.5], [1.5, 1.5, 0.5], true),
        ([1.5, 1.5, 0.5], [5.0, 9.0, 3.0], true),
        // Beside, above, short of it.
        ([0.0, 2.5, 0.5], [3.0, 2.5, 0.5], false),
        ([0.0, 1.5, 1.5], [3.0, 1.5, 1.5], false),
        ([0.0, 1.5, 0.5], [0.9, 1.5, 0.5], false),
        // Touching: along the face y = 2, through the corner (1, 1) only, ending on the
        // face x = 1, grazing the top edge (x = 2, z = 1) from a ceiling anchor.
        ([0.0, 2.0, 0.5], [3.0, 2.0, 0.5], false),
        ([0.0, 2.0, 0.5], [2.0, 0.0, 0.5], false),
        ([0.0, 1.5, 0.5], [1.0, 1.5, 0.5], false),
        ([0.0, 1.5, 3.0], [3.0, 1.5, 0.0], false),
        // Slightly lower than the grazing line: through the top edge region.
        ([0.0, 1.5, 2.9], [3.0, 1.5, 0.0], true),
    ];
    for (a, b, expected) in cases {
        assert_eq!(
            segment_crosses_box(a, b, min, max),
            expected,
            "{a:?} -> {b:?}"
        );
        assert_eq!(
            segment_crosses_box(b, a, min, max),
            expected,
            "{b:?} -> {a:?}"
        );
    }
}

const TWO_ANCHORS: &str = r#"
[[anchors]]
id = "A"
position = [0.0, 0.0, 2.0]
ranging = "uwb"
[[anchors]]
id = "B"
position = [10.0, 0.0, 2.0]
ranging = "uwb"
[tracking]
tag_height_m = 1.0
[simulation]
duration_s = 30.0
rf_frames = "range"
[[simulation.tags]]
id = "T1"
rate_hz = 10.0
phase_s = 0.0
path = { kind = "stationary", position = [5.0, 0.0] }
[[simulation.tags]]
id = "T2"
rate_hz = 10.0
phase_s = 0.05
path = { kind = "stationary", position = [5.0, 0.5] }
"#;

/// The moments of the largest of uniform draws, by hand: one draw on [0.3, 2] has mean 1.15
/// and variance 1.7^2 / 12; the larger of two on [0, 1] has density 2x, so mean 2/3 and
/// E[X^2] = 1/2, variance 1/2 - 4/9 = 1/18; of [0, 1] and [2, 3] the second always wins.
#[test]
fn excess_moments_by_hand() {
    let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
    let (m, v) = world::max_uniform_moments(&[(0.3, 2.0)]);
    assert!(close(m, 1.15) && close(v, 1.7 * 1.7 / 12.0), "{m} {v}");
    let (m, v) = world::max_uniform_moments(&[(0.0, 1.0), (0.0, 1.0)]);
    assert!(close(m, 2.0 / 3.0) && close(v, 1.0 / 18.0), "{m} {v}");
    let (m, v) = world::max_uniform_moments(&[(0.0, 1.0), (2.0, 3.0)]);
    assert!(close(m, 2.5) && close(v, 1.0 / 12.0), "{m} {v}");
    // Three draws on [0, 1]: mean 3/4, variance 3/80 (Simpson is no longer exact).
    let (m, v) = world::max_uniform_moments(&[(0.0, 1.0); 3]);
    assert!(
        (m - 0.75).abs() < 1e-9 && (v - 3.0 / 80.0).abs() < 1e-6,
        "{m} {v}"
    );
    let (m, v) = world::max_uniform_moments(&[(0.5, 0.5)]);
    assert!(close(m, 0.5) && close(v, 0.0), "{m} {v}");
}

/// The link truth names exactly the links whose frames carry an excess (or are missing), and
/// asking it leaves the frames as they were.
#[test]
fn link_truth_matches_the_frames() {
    let base = format!(
        "{TWO_ANCHORS}\n[[simulation.obstacles]]\nmin = [2.0, -1.0, 0.0]\nmax = [3.0, 0.2, 3.0]\n"
    );
    let f = noiseless(&format!("{base}excess_m = [0.5, 1.0]\n"));
    let before = run(&f, None);
    let sim = Simulator::new(&f, None).unwrap();
    let truth_of = |anchor: usize, tag: usize| {
        let s = &before.1[tag];
        sim.link_truth(anchor, tag, s.t, s.position).unwrap()
    };
    // Truth samples alternate T1, T2 (phases 0 and 0.05 s); anchor 0 is A, 1 is B.
    assert_eq!(before.1[0].tag.as_str(), "T1");
    let LinkTruth::Nlos {
        excess_mean_m,
        excess_variance_m2,
        fixed_excess_m: None,
    } = truth_of(0, 0)
    else {
        panic!("T1-A crosses the box");
    };
    assert!((excess_mean_m - 0.75).abs() < 1e-12, "{excess_mean_m}");
    assert!((excess_variance_m2 - 0.25 / 12.0).abs() < 1e-12);
    assert_eq!(truth_of(1, 0), LinkTruth::Los);
    assert_eq!(truth_of(0, 1), LinkTruth::Los);
    assert_eq!(
        sim.link_truth(2, 0, before.1[0].t, before.1[0].position),
        None
    );
    assert_eq!(
        sim.link_truth(0, 2, before.1[0].t, before.1[0].position),
        None
    );
    assert_eq!(run(&f, None), before);

    // A dropping obstacle and the range limit both make the link lost.
    let f = noiseless(&format!("{base}drop = true\n"));
    let sim = Simulator::new(&f, None).unwrap();
    let s = &before.1[0];
    assert_eq!(sim.link_truth(0, 0, s.t, s.position), Some(LinkTruth::Lost));
    let mut f = noiseless(&format!("{base}excess_m = [0.5, 1.0]\n"));
    f.simulation.as_mut().unwrap().max_range_m = Some(4.0);
    let sim = Simulator::new(&f, None).unwrap();
    assert_eq!(sim.link_truth(1, 0, s.t, s.position), Some(LinkTruth::Lost));

    // An RF anchor's proportional bias scales the excess like the rest of the path.
    let mut f = noiseless(&format!("{base}excess_m = [0.5, 1.0]\n"));
    f.simulation.as_mut().unwrap().noise.uwb.bias = 0.1;
    let sim = Simulator::new(&f, None).unwrap();
    let Some(LinkTruth::Nlos {
        excess_mean_m,
        excess_variance_m2,
        ..
    }) = sim.link_truth(0, 0, s.t, s.position)
    else {
        panic!("NLOS expected");
    };
    assert!((excess_mean_m - 1.1 * 0.75).abs() < 1e-12);
    assert!((excess_variance_m2 - 1.21 * 0.25 / 12.0).abs() < 1e-12);
}

#[test]
fn obstacles_make_crossing_links_nlos() {
    let base = format!(
        "{TWO_ANCHORS}\n[[simulation.obstacles]]\nmin = [2.0, -1.0, 0.0]\nmax = [3.0, 0.2, 3.0]\n"
    );
    // T1's link to A (y = 0) crosses the box; T2's (y from 0 to 0.5, through y <= 0.2
    // only for x < 2) passes beside it: at x = 2 the link is at y = 0.2 exactly, so it
    // touches the box's edge, for x in (2, 3] it is above y = 0.2.
    let f = noiseless(&format!("{base}excess_m = [0.5, 1.0]\n"));
    let all = ranges(&f, None);
    let mut n = HashMap::new();
    for (fr, _, measured, true_m) in &all {
        let key = (
            fr.tag.as_str().to_owned(),
            fr.anchor().unwrap().as_str().to_owned(),
        );
        *n.entry(key.clone()).or_insert(0) += 1;
        let e = measured - true_m;
        if key == ("T1".into(), "A".into()) {
            assert!((0.5..=1.0).contains(&e), "{e}");
        } else {
            assert!(e.abs() < 1e-9, "{key:?} {e}");
        }
    }
    assert_eq!(n.len(), 4);
    assert!(n.values().all(|&c| c == 300), "{n:?}");
    let f = noiseless(&format!("{base}drop = true\n"));
    let all = ranges(&f, None);
    assert!(
        all.iter()
            .all(|(fr, ..)| !(fr.tag.as_str() == "T1" && fr.anchor().unwrap().as_str() == "A"))
    );
    assert_eq!(all.len(), 900);
}

#[test]
fn timed_windows_apply_only_within_their_time() {
    let f = noiseless(&format!(
        "{TWO_ANCHORS}
[[simulation.nlos]]
anchor = \"A\"
tag = \"T1\"
from_s = 10.0
to_s = 20.0
drop = true
[[simulation.nlos]]
anchor = \"B\"
from_s = 5.0
to_s = 7.0
excess_m = [1.0, 2.0]
"
    ));
    let start = f.simulation.as_ref().unwrap().start_t;
    let all = ranges(&f, None);
    let mut a_t1 = 0;
    for (fr, truth, measured, true_m) in &all {
        let rel = truth.t - start;
        let e = measured - true_m;
        match (fr.tag.as_str(), fr.anchor().unwrap().as_str()) {
            ("T1", "A") => {
                assert!(!(10.0..20.0).contains(&rel), "{rel}");
                a_t1 += 1;
            }
            (_, "B") if (5.0..7.0).contains(&rel) => assert!((1.0..=2.0).contains(&e), "{e}"),
            _ => assert!(e.abs() < 1e-9, "{} at {rel}: {e}", fr.to_json()),
        }
    }
    // Epochs at k / 10 s: those in [10, 20) are k = 100..=199 (k / 10 computed exactly
    // enough for these boundaries: 100 / 10 = 10 and 200 / 10 = 20 are exact).
    assert_eq!(a_t1, 300 - 100);
    // T2 keeps all of A; B keeps all frames of both tags.
    assert_eq!(all.len(), 1200 - 100);
}

#[test]
fn max_range_removes_far_anchors() {
    let mut f = noiseless(TWO_ANCHORS);
    let sim = f.simulation.as_mut().unwrap();
    sim.tags[0].path = PathSpec::Stationary {
        position: vec![1.0, 0.0],
    };
    sim.max_range_m = Some(8.0);
    // T1 at 1.41 m from A and 9.06 m from B; T2 at 5.15 m from both.
    let all = ranges(&f, None);
    assert!(all.iter().all(|(_, _, _, d)| *d <= 8.0));
    assert_eq!(all.len(), 900);
    // A per-anchor override wins.
    f.simulation.as_mut().unwrap().anchors.push(AnchorSimSpec {
        id: AnchorId::new("A").unwrap(),
        max_range_m: Some(2.0),
        bias: None,
        survey_error_m: None,
    });
    // T1 keeps A (1.41 m), T2 keeps only B.
    assert_eq!(ranges(&f, None).len(), 600);
}

mod fingerprint;
mod harder;
mod odometry;
mod validation;
