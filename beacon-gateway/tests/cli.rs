//! The `belfry-gateway` binary's command line: settings errors and the file-writing
//! simulator. (Its presence also makes `cargo test --workspace` build the binary before the
//! end-to-end suite, which runs it against a real server.)

use std::process::Command;

use belfry_testkit::{KEY_HEX, bin, repo_root, temp_dir};

fn gateway(args: &[&str]) -> std::process::Output {
    Command::new(bin("belfry-gateway"))
        .args(args)
        .current_dir(repo_root())
        .env("BELFRY_LOG", "warn")
        .env_remove("BELFRY_GATEWAY_KEY_HEX")
        .output()
        .expect("run belfry-gateway")
}

#[test]
fn missing_or_bad_settings_are_named_and_exit_1() {
    // (gateway id and key flags after `udp --listen ... --server ...`, what stderr must say)
    let cases: [(&[&str], &str); 3] = [
        (&["--gateway-id", "G1"], "no key"),
        (
            &["--gateway-id", "G1", "--key-hex", "abc"],
            "invalid --key-hex",
        ),
        (
            &["--gateway-id", "bad id!", "--key-hex", KEY_HEX],
            "invalid gateway id",
        ),
    ];
    for (tail, says) in cases {
        let mut args = vec!["udp", "--listen", "127.0.0.1:0", "--server", "127.0.0.1:9"];
        args.extend_from_slice(tail);
        let o = gateway(&args);
        assert_eq!(o.status.code(), Some(1), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(says), "{args:?}: {err}");
    }

    let dir = temp_dir("gw-cli");
    let cfg = dir.join("gw.toml");
    std::fs::write(
        &cfg,
        "server = \"127.0.0.1:9\"\ngateway_id = \"G1\"\nkey_hexx = \"00\"\n",
    )
    .unwrap();
    let o = gateway(&[
        "udp",
        "--listen",
        "127.0.0.1:0",
        "--config",
        cfg.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("key_hexx"));

    // Files or a server, not both.
    let o = gateway(&[
        "simulate",
        "--scenario",
        "scenarios/css-floor.toml",
        "--out",
        "/tmp/x.jsonl",
        "--truth",
        "/tmp/x.csv",
        "--server",
        "127.0.0.1:9",
    ]);
    assert_eq!(o.status.code(), Some(2), "a usage error");
    assert!(String::from_utf8_lossy(&o.stderr).contains("--server"));

    let o = gateway(&[
        "replay",
        "--input",
        "/nonexistent.jsonl",
        "--server",
        "127.0.0.1:9",
        "--gateway-id",
        "G1",
        "--key-hex",
        KEY_HEX,
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent.jsonl"));
}

/// `belfry-gateway simulate --out` and `belfryd simulate` are one simulator and one writer:
/// the same scenario and seed give byte-identical files, and another seed different ones.
#[test]
fn simulate_to_files_matches_belfryd_simulate() {
    let dir = temp_dir("gw-sim");
    let scenario = repo_root().join("scenarios/ultrasonic-room.toml");
    let s = scenario.to_str().unwrap();
    let path = |n: &str| dir.join(n).to_str().unwrap().to_owned();
    let o = gateway(&[
        "simulate",
        "--scenario",
        s,
        "--out",
        &path("g.jsonl"),
        "--truth",
        &path("g.csv"),
        "--seed",
        "5",
        "--duration",
        "10",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = Command::new(bin("belfryd"))
        .args([
            "simulate",
            "--scenario",
            s,
            "--out",
            &path("d.jsonl"),
            "--truth",
            &path("d.csv"),
            "--seed",
            "5",
            "--duration",
            "10",
        ])
        .output()
        .unwrap();
    assert!(o.status.success());
    let read = |n: &str| std::fs::read_to_string(dir.join(n)).unwrap();
    assert_eq!(read("g.jsonl"), read("d.jsonl"));
    assert_eq!(read("g.csv"), read("d.csv"));
    assert!(read("g.csv").starts_with("t,x,y,z,tag\n"));
    assert!(read("g.jsonl").lines().count() > 10);
    let o = gateway(&[
        "simulate",
        "--scenario",
        s,
        "--out",
        &path("h.jsonl"),
        "--truth",
        &path("h.csv"),
        "--seed",
        "6",
        "--duration",
        "10",
    ]);
    assert!(o.status.success());
    assert_ne!(read("g.jsonl"), read("h.jsonl"));
}
