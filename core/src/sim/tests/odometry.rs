//! The simulated odometry and the frame stream.

use super::*;

fn one_tag(path: &str, odometry: &str, extra: &str) -> Scenario {
    noiseless(&format!(
        r#"
[[anchors]]
id = "A"
position = [0.0, 0.0, 3.0]
ranging = "uwb"
[simulation]
duration_s = 8.0
[[simulation.tags]]
id = "R1"
rate_hz = 2.0
phase_s = 0.0
speed_mps = 0.5
path = {path}
odometry = {odometry}
{extra}
"#
    ))
}

fn odometry(f: &Scenario) -> (Vec<(f64, Odometry)>, Vec<TruthSample>) {
    let (frames, truth) = run(f, None);
    let start = f.simulation.as_ref().unwrap().start_t;
    let odo = frames
        .into_iter()
        .filter_map(|fr| match fr.body {
            Body::Odom(o) => Some((fr.t - start, o)),
            _ => None,
        })
        .collect();
    (odo, truth)
}

const LINE: &str = r#"{ kind = "line", from = [1.0, 1.0], to = [5.0, 4.0] }"#;
const SQUARE: &str =
    r#"{ kind = "loop", waypoints = [[1.0, 1.0], [3.0, 1.0], [3.0, 2.5], [1.0, 2.5]] }"#;

#[test]
fn displacement_odometry_without_drift_integrates_to_the_true_motion() {
    let f = one_tag(LINE, r#"{ form = "displacement", rate_hz = 10.0 }"#, "");
    let (odo, _) = odometry(&f);
    // Frames at j / 10 s for j = 1..=79 (8.0 is the end); the line (length 5 m, direction
    // (0.8, 0.6)) takes 10 s one way, so the tag is still on its way out at 7.9 s.
    assert_eq!(odo.len(), 79);
    let (sx, sy) = odo.iter().fold((0.0, 0.0), |(x, y), (_, o)| match o {
        Odometry::Displacement {
            dx_m,
            dy_m,
            dz_m: None,
        } => (x + dx_m, y + dy_m),
        other => panic!("{other:?}"),
    });
    assert!(
        (sx - 0.5 * 7.9 * 0.8).abs() < 1e-9 && (sy - 0.5 * 7.9 * 0.6).abs() < 1e-9,
        "{sx} {sy}"
    );

    // Round the corners of a loop: at every epoch, the odometry so far equals the truth's
    // displacement since the first epoch.
    let f = one_tag(SQUARE, r#"{ form = "displacement", rate_hz = 10.0 }"#, "");
    let (odo, truth) = odometry(&f);
    let start = f.simulation.as_ref().unwrap().start_t;
    let p0 = truth[0].position;
    for s in &truth {
        let (sx, sy) = odo.iter().filter(|(t, _)| *t <= s.t - start + 1e-6).fold(
            (0.0, 0.0),
            |(x, y), (_, o)| match o {
                Odometry::Displacement { dx_m, dy_m, .. } => (x + dx_m, y + dy_m),
                Odometry::Velocity { .. } => unreachable!(),
            },
        );
        assert!((p0[0] + sx - s.position[0]).abs() < 1e-9, "{s:?}");
        assert!((p0[1] + sy - s.position[1]).abs() < 1e-9, "{s:?}");
    }
    assert_eq!(truth.len(), 16);
}

#[test]
fn velocity_odometry_speed_times_dt_is_the_motion() {
    let f = one_tag(LINE, r#"{ form = "velocity", rate_hz = 10.0 }"#, "");
    let (odo, _) = odometry(&f);
    assert_eq!(odo.len(), 79);
    for (_, o) in &odo {
        let Odometry::Velocity {
            speed_mps,
            heading_rad,
        } = *o
        else {
            panic!("{o:?}")
        };
        assert!((speed_mps - 0.5).abs() < 1e-9, "{speed_mps}");
        assert!(
            (heading_rad - 0.6_f64.atan2(0.8)).abs() < 1e-9,
            "{heading_rad}"
        );
    }
    let f = one_tag(SQUARE, r#"{ form = "velocity", rate_hz = 10.0 }"#, "");
    let (odo, truth) = odometry(&f);
    let (mut x, mut y, mut prev) = (truth[0].position[0], truth[0].position[1], 0.0);
    let start = f.simulation.as_ref().unwrap().start_t;
    let mut k = 1;
    for (t, o) in &odo {
        let Odometry::Velocity {
            speed_mps,
            heading_rad,
        } = *o
        else {
            panic!("{o:?}")
        };
        let dt = t - prev;
        prev = *t;
        x += speed_mps * dt * heading_rad.cos();
        y += speed_mps * dt * heading_rad.sin();
        if k < truth.len() && (truth[k].t - start - t).abs() < 1e-6 {
            assert!(
                (x - truth[k].position[0]).abs() < 1e-9,
                "{t}: {x} vs {:?}",
                truth[k]
            );
            assert!(
                (y - truth[k].position[1]).abs() < 1e-9,
                "{t}: {y} vs {:?}",
                truth[k]
            );
            k += 1;
        }
    }
    assert_eq!(k, truth.len());
}

#[test]
fn odometry_drift_scales_and_turns() {
    let f = one_tag(
        LINE,
        r#"{ form = "displacement", rate_hz = 10.0, scale_error = 0.1 }"#,
        "",
    );
    let (odo, _) = odometry(&f);
    let sx: f64 = odo
        .iter()
        .map(|(_, o)| {
            if let Odometry::Displacement { dx_m, .. } = o {
                *dx_m
            } else {
                0.0
            }
        })
        .sum();
    assert!((sx - 1.1 * 0.5 * 7.9 * 0.8).abs() < 1e-9, "{sx}");
    let f = one_tag(
        r#"{ kind = "line", from = [0.0, 0.0], to = [9.0, 0.0] }"#,
        r#"{ form = "velocity", rate_hz = 10.0, heading_bias_rad_per_s = 0.01 }"#,
        "",
    );
    for (t, o) in odometry(&f).0 {
        let Odometry::Velocity { heading_rad, .. } = o else {
            panic!()
        };
        assert!((heading_rad - 0.01 * t).abs() < 1e-9, "{t}: {heading_rad}");
    }
}

#[test]
fn stream_is_time_ordered_and_epochs_are_counted() {
    let f = facility(MIXED);
    let (frames, truth) = run(&f, None);
    assert!(frames.windows(2).all(|w| w[0].t <= w[1].t));
    assert!(truth.windows(2).all(|w| w[0].t <= w[1].t));
    for fr in &frames {
        // Every frame is valid input; values come back to within an ulp (serde_json's
        // default float parser is not exactly round-trip).
        let back = Frame::from_json(&fr.to_json()).unwrap_or_else(|e| panic!("{e}"));
        let (a, b): (serde_json::Value, serde_json::Value) = (
            serde_json::from_str(&fr.to_json()).unwrap(),
            serde_json::from_str(&back.to_json()).unwrap(),
        );
        for (key, va) in a.as_object().unwrap() {
            let vb = &b[key];
            match (va.as_f64(), vb.as_f64()) {
                (Some(x), Some(y)) => assert!((x - y).abs() <= 4.0 * f64::EPSILON * x.abs()),
                _ => assert_eq!(va, vb),
            }
        }
    }
    let sim = f.simulation.as_ref().unwrap();
    for tag in &sim.tags {
        let n = truth.iter().filter(|s| s.tag == tag.id).count();
        // 20 s at rate_hz, one more or less depending on the phase.
        let expected = sim.duration_s * tag.rate_hz;
        assert!((n as f64 - expected).abs() <= 1.0, "{}: {n}", tag.id);
        let ranging = frames
            .iter()
            .filter(|fr| fr.tag == tag.id && fr.anchor().is_some())
            .count();
        assert_eq!(ranging, 4 * n, "{}: one frame per anchor and epoch", tag.id);
    }
    // The frames of one epoch are 1 ms apart, within the epoch window.
    let l1: Vec<_> = frames
        .iter()
        .filter(|fr| fr.tag.as_str() == "L1" && fr.anchor().is_some())
        .collect();
    for chunk in l1.chunks(4) {
        assert!((chunk[3].t - chunk[0].t - 0.003).abs() < 1e-6);
    }
}

#[test]
fn batches_cover_the_same_stream() {
    let f = facility(MIXED);
    let (frames, truth) = run(&f, None);
    let mut sim = Simulator::new(&f, None).unwrap();
    sim.set_batch_s(0.25);
    let (mut bf, mut bt) = (Vec::new(), Vec::new());
    let mut n = 0;
    while let Some(b) = sim.next_batch() {
        n += 1;
        assert!(b.frames.iter().all(|fr| fr.t < b.until_t));
        assert!(
            b.truth
                .iter()
                .all(|s| s.t < b.until_t && s.t >= b.until_t - 0.25 - 1e-6)
        );
        bf.extend(b.frames);
        bt.extend(b.truth);
    }
    assert!((80..=81).contains(&n), "{n}");
    assert_eq!(bf, frames);
    assert_eq!(bt, truth);
    assert!(sim.next_batch().is_none());
}
