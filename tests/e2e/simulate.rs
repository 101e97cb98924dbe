//! `belfryd simulate`: every shipped scenario runs, its output parses and matches the
//! scenario's rates, the ranges agree with the truth file, and the seed decides the bytes.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use belfry_core::config::Facility;
use belfry_core::sim::{OdometrySpec, Scenario, SimulationSpec};
use belfry_proto::{Body, Frame};

use crate::common::{belfryd, repo_root, stderr, temp_dir};

const SCENARIOS: [&str; 4] = ["ceiling-room", "css-floor", "ultrasonic-room", "warehouse"];

struct Output {
    frames: String,
    truth: String,
}

fn simulate(dir: &Path, scenario: &Path, name: &str, extra: &[&str]) -> Output {
    let out = dir.join(format!("{name}.jsonl"));
    let truth = dir.join(format!("{name}.csv"));
    let (s, o, t) = (
        scenario.to_str().unwrap(),
        out.to_str().unwrap(),
        truth.to_str().unwrap(),
    );
    let mut args = vec!["simulate", "--scenario", s, "--out", o, "--truth", t];
    args.extend_from_slice(extra);
    let run = belfryd(&args, "");
    assert!(run.status.success(), "{args:?}: {}", stderr(&run));
    Output {
        frames: std::fs::read_to_string(&out).unwrap(),
        truth: std::fs::read_to_string(&truth).unwrap(),
    }
}

fn scenario_path(name: &str) -> PathBuf {
    repo_root().join("scenarios").join(format!("{name}.toml"))
}

fn spec(name: &str) -> (Facility, SimulationSpec) {
    let text = std::fs::read_to_string(scenario_path(name)).unwrap();
    let sc = Scenario::from_toml(&text).unwrap();
    let s = sc.simulation.clone().expect("a [simulation] table");
    (sc.facility, s)
}

/// Truth rows: (t, [x, y, z], tag).
fn truth_rows(csv: &str) -> Vec<(f64, [f64; 3], String)> {
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some("t,x,y,z,tag"));
    lines
        .map(|l| {
            let c: Vec<&str> = l.split(',').collect();
            assert_eq!(c.len(), 5, "{l}");
            let n = |i: usize| c[i].parse::<f64>().unwrap_or_else(|e| panic!("{l}: {e}"));
            (n(0), [n(1), n(2), n(3)], c[4].to_owned())
        })
        .collect()
}

/// Epochs `phase + k / rate` before `d`: `rate * d` give or take one.
fn near(count: usize, rate_hz: f64, d: f64) -> bool {
    (count as f64 - rate_hz * d).abs() <= 1.0
}

#[test]
fn every_shipped_scenario_gives_consistent_frames_and_truth() {
    let dir = temp_dir("simulate");
    for name in SCENARIOS {
        let (facility, sim) = spec(name);
        let d = if name == "warehouse" { 4.0 } else { 10.0 };
        let out = simulate(
            &dir,
            &scenario_path(name),
            name,
            &["--duration", &d.to_string()],
        );

        let frames: Vec<Frame> = out
            .frames
            .lines()
            .enumerate()
            .map(|(i, l)| {
                Frame::from_json(l).unwrap_or_else(|e| panic!("{name} line {}: {e}", i + 1))
            })
            .collect();
        assert!(
            frames.windows(2).all(|w| w[0].t <= w[1].t),
            "{name}: frames out of order"
        );
        let rows = truth_rows(&out.truth);
        assert!(
            rows.windows(2).all(|w| w[0].0 <= w[1].0),
            "{name}: truth out of order"
        );

        let (start, end) = (sim.start_t, sim.start_t + d);
        assert!(rows.iter().all(|r| r.0 >= start && r.0 < end), "{name}");
        // Staggered frames of the last epoch may follow the end by a few ms.
        assert!(
            frames.iter().all(|f| f.t >= start && f.t < end + 0.05),
            "{name}"
        );

        let mut by_tag: HashMap<&str, (usize, usize, usize)> = HashMap::new();
        for r in &rows {
            by_tag.entry(r.2.as_str()).or_default().0 += 1;
        }
        for f in &frames {
            let e = by_tag.entry(f.tag.as_str()).or_default();
            if matches!(f.body, Body::Odom(_)) {
                e.2 += 1;
            } else {
                e.1 += 1;
            }
        }
        assert_eq!(
            by_tag.len(),
            sim.tags.len(),
            "{name}: every tag and no other"
        );
        for tag in &sim.tags {
            let (epochs, ranging, odom) = by_tag[tag.id.as_str()];
            assert!(
                near(epochs, tag.rate_hz, d),
                "{name} {}: {epochs} epochs",
                tag.id
            );
            assert!(
                ranging <= epochs * facility.anchors.len(),
                "{name} {}",
                tag.id
            );
            assert!(ranging > 0, "{name} {}: no ranging frames", tag.id);
            match tag.odometry {
                OdometrySpec::None => assert_eq!(odom, 0),
                OdometrySpec::Displacement { rate_hz, .. }
                | OdometrySpec::Velocity { rate_hz, .. } => {
                    // Counted from the first epoch, which is within one epoch period.
                    let lo = rate_hz * (d - 1.0 / tag.rate_hz) - 1.0;
                    assert!(
                        odom as f64 >= lo && odom as f64 <= rate_hz * d,
                        "{name} {}: {odom} odom",
                        tag.id
                    );
                }
            }
        }
        // Without NLOS, every epoch of these has one frame per anchor.
        if name == "ceiling-room" || name == "css-floor" {
            let (epochs, ranging, _) = by_tag[sim.tags[0].id.as_str()];
            assert_eq!(ranging, 4 * epochs, "{name}");
        }
    }
}

#[test]
fn ultrasonic_ranges_agree_with_the_truth_file() {
    let dir = temp_dir("simulate-truth");
    let (facility, sim) = spec("ceiling-room");
    let out = simulate(
        &dir,
        &scenario_path("ceiling-room"),
        "c",
        &["--duration", "5"],
    );
    let rows = truth_rows(&out.truth);
    let anchors: HashMap<&str, [f64; 3]> = facility
        .anchors
        .iter()
        .map(|a| (a.id.as_str(), a.position))
        .collect();
    // Independent arithmetic: c = 331.5 + 0.607 T; lambda = c / 25 kHz.
    let lambda = (331.5 + 0.607 * sim.temperature_c) / 25_000.0;
    let mut n = 0;
    for line in out.frames.lines() {
        let f = Frame::from_json(line).unwrap();
        let Body::Toa {
            anchor,
            tof_s,
            temp_c,
        } = &f.body
        else {
            panic!("{line}")
        };
        let temp = temp_c.expect("the scenario reports the temperature");
        let range = (331.5 + 0.607 * temp) * tof_s;
        // The epoch's truth: the latest row at or before the frame.
        let row = rows
            .iter()
            .rev()
            .find(|r| r.0 <= f.t + 1e-9)
            .expect("truth before frame");
        assert!(f.t - row.0 < 0.01, "{line}");
        let a = anchors[anchor.as_str()];
        let d = ((a[0] - row.1[0]).powi(2) + (a[1] - row.1[1]).powi(2) + (a[2] - row.1[2]).powi(2))
            .sqrt();
        // Late detection within a wavelength, plus 2 mm Gaussian noise (5 sigma).
        let e = range - d;
        assert!(e > -0.01 && e < lambda + 0.01, "{line}: error {e}");
        n += 1;
    }
    assert_eq!(n, 4 * rows.len());
}

#[test]
fn the_seed_decides_the_bytes() {
    let dir = temp_dir("simulate-seed");
    let path = scenario_path("ultrasonic-room");
    let a = simulate(&dir, &path, "a", &["--duration", "20", "--seed", "7"]);
    let b = simulate(&dir, &path, "b", &["--duration", "20", "--seed", "7"]);
    let c = simulate(&dir, &path, "c", &["--duration", "20", "--seed", "8"]);
    let file_seed = simulate(&dir, &path, "d", &["--duration", "20"]);
    assert_eq!(a.frames, b.frames);
    assert_eq!(a.truth, b.truth);
    assert_ne!(a.frames, c.frames);
    assert_ne!(a.frames, file_seed.frames, "the file's seed is 1, not 7");
    // The robot's loop is not random: only the measurements change with the seed.
    assert_eq!(a.truth, c.truth);
}

#[test]
fn bad_scenarios_are_refused_with_the_key() {
    let dir = temp_dir("simulate-bad");
    let out = dir.join("f.jsonl");
    let truth = dir.join("t.csv");
    let run = |scenario: &Path, extra: &[&str]| {
        let mut args = vec![
            "simulate",
            "--scenario",
            scenario.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--truth",
            truth.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        belfryd(&args, "")
    };
    let missing = dir.join("missing.toml");
    let r = run(&missing, &[]);
    assert!(!r.status.success());
    assert!(stderr(&r).contains("missing.toml"), "{}", stderr(&r));

    let no_sim = dir.join("no-sim.toml");
    std::fs::write(
        &no_sim,
        "[[anchors]]\nid = 'A'\nposition = [0, 0, 0]\nranging = 'uwb'\n",
    )
    .unwrap();
    let r = run(&no_sim, &[]);
    assert!(!r.status.success());
    assert!(stderr(&r).contains("[simulation]"), "{}", stderr(&r));

    let text = std::fs::read_to_string(scenario_path("css-floor")).unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, text.replace("speed_mps = 0.3", "speed_mps = 0.0")).unwrap();
    let r = run(&bad, &[]);
    assert!(!r.status.success());
    assert!(
        stderr(&r).contains("simulation.tags[0].speed_mps"),
        "{}",
        stderr(&r)
    );

    let r = run(&scenario_path("css-floor"), &["--duration", "0"]);
    assert!(!r.status.success());
    assert!(stderr(&r).contains("--duration"), "{}", stderr(&r));
}
