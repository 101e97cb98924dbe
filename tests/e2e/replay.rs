//! `belfryd replay` end to end: simulated frames through the real binary, against the truth.

use crate::common::{belfryd, stderr, stdout, temp_dir};

fn simulate(dir: &std::path::Path, scenario: &str, duration: &str) -> (String, String) {
    let frames = dir.join("frames.jsonl");
    let truth = dir.join("truth.csv");
    let o = belfryd(
        &[
            "simulate",
            "--scenario",
            scenario,
            "--out",
            frames.to_str().unwrap(),
            "--truth",
            truth.to_str().unwrap(),
            "--duration",
            duration,
        ],
        "",
    );
    assert!(o.status.success(), "{}", stderr(&o));
    (frames.display().to_string(), truth.display().to_string())
}

/// Parses `accuracy TAG: n N mean X m, ...` lines of the replay report.
fn accuracy_mean(report: &str, tag: &str) -> f64 {
    let line = report
        .lines()
        .find(|l| l.starts_with(&format!("accuracy {tag}:")))
        .unwrap_or_else(|| panic!("no accuracy line for {tag} in:\n{report}"));
    let mean = line
        .split("mean ")
        .nth(1)
        .unwrap()
        .split(' ')
        .next()
        .unwrap();
    mean.parse().unwrap()
}

#[test]
fn replay_reaches_the_published_css_accuracy_and_counts_bad_lines() {
    let dir = temp_dir("replay");
    let (frames, truth) = simulate(&dir, "scenarios/css-floor.toml", "120");
    let o = belfryd(
        &[
            "replay",
            "--config",
            "scenarios/css-floor.toml",
            "--input",
            &frames,
            "--truth",
            &truth,
        ],
        "",
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    let ests: Vec<serde_json::Value> = out
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    // 2 Hz for 120 s, one estimate per epoch.
    assert!((239..=241).contains(&ests.len()), "{}", ests.len());
    for e in &ests {
        for key in ["tag", "t", "x", "y", "z", "cov", "status", "ranges"] {
            assert!(e.get(key).is_some(), "estimate lacks {key}: {e}");
        }
        assert_eq!(e["ranges"].as_array().unwrap().len(), 4);
    }
    let mean = accuracy_mean(&stderr(&o), "R1");
    assert!(mean < 0.4, "mean {mean}");

    // The same recording with corrupt lines: they are reported by line number and skipped,
    // and every estimate is the same as before.
    let text = std::fs::read_to_string(&frames).unwrap();
    let mut lines: Vec<&str> = text.lines().collect();
    lines.insert(10, "{\"type\":\"range\",\"t\":1,\"tag\":\"R1\"");
    lines.insert(
        20,
        "{\"type\":\"twr\",\"t\":1767225600,\"tag\":\"R1\",\"anchor\":\"A1\",\"round_a_s\":\"x\"}",
    );
    let corrupt = dir.join("corrupt.jsonl");
    std::fs::write(&corrupt, lines.join("\n")).unwrap();
    let o2 = belfryd(
        &[
            "replay",
            "--config",
            "scenarios/css-floor.toml",
            "--input",
            corrupt.to_str().unwrap(),
        ],
        "",
    );
    assert!(o2.status.success());
    let report = stderr(&o2);
    assert!(report.contains("skipped line 11: invalid JSON"), "{report}");
    assert!(
        report.contains("skipped line 21: field `round_a_s`: expected a number"),
        "{report}"
    );
    assert!(report.contains("2 bad lines"), "{report}");
    assert_eq!(stdout(&o2), out);
}

#[test]
fn replay_without_etoa_fails_in_the_nlos_room_and_with_it_does_not() {
    let dir = temp_dir("replay-nlos");
    let (frames, truth) = simulate(&dir, "scenarios/ultrasonic-room.toml", "60");
    let run = |config: &str| {
        let o = belfryd(
            &[
                "replay", "--config", config, "--input", &frames, "--truth", &truth, "--quiet",
            ],
            "",
        );
        assert!(o.status.success(), "{}", stderr(&o));
        accuracy_mean(&stderr(&o), "M1")
    };
    let etoa = run("scenarios/ultrasonic-room.toml");
    let text = std::fs::read_to_string("scenarios/ultrasonic-room.toml").unwrap();
    let plain_cfg = dir.join("plain.toml");
    std::fs::write(
        &plain_cfg,
        text.replace("method = \"etoa\"", "method = \"none\""),
    )
    .unwrap();
    let plain = run(plain_cfg.to_str().unwrap());
    assert!(etoa < 0.05, "ETOA mean {etoa}");
    assert!(plain > 0.3, "plain mean {plain}");
}

#[test]
fn replay_refuses_a_bad_facility_file_naming_the_key() {
    let dir = temp_dir("replay-bad");
    let cfg = dir.join("bad.toml");
    std::fs::write(&cfg, "[tracking]\ndims = 5\n").unwrap();
    let o = belfryd(
        &["replay", "--config", cfg.to_str().unwrap(), "--input", "-"],
        "",
    );
    assert!(!o.status.success());
    assert!(stderr(&o).contains("tracking.dims"), "{}", stderr(&o));
}
