//! The dashboard at facility scale, in headless Chromium: a benchmark, not a test (ignored;
//! it asserts nothing about time, the machine is shared). `scripts/bench-dashboard.sh` runs
//! it with release binaries; docs/performance.md has its figures.
//!
//! Per load (`BELFRY_DASH_LOADS`, default `3000x1,500x10`: tags x Hz) and run
//! (`BELFRY_DASH_REPEAT`, default 3): a fresh `belfryd serve` (the release build in
//! `BELFRY_BENCH_BIN`, default `target/release`) fed by `belfry-loadgen` (4 anchors, 4
//! gateways, the tags circling in a 30 m square), the page loaded at 1280 x 800 with the whole
//! facility in view; once it knows every tag, `BELFRY_DASH_SECONDS` (default 20) of
//! measurement while a row of the tag list is clicked every 2 s (real input events through
//! WebDriver). Read from the page (`belfry.perf`): frames per second (animation frames the
//! page ran), the age of each estimate when a frame first drew it (browser clock minus its
//! `t`: the server's latency plus the page's), split into its age when the page handled its
//! message and the time from there to the frame (the page's own part), messages the server dropped for the page
//! (`lagged` notices), the time from a click's event to the end of the frame that drew the
//! selection, the share of the time in long tasks, the badge. Medians over the runs.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use belfry_testkit::repo_root;
use serde_json::{Value, json};

use crate::common::temp_dir;
use crate::dashboard::Browser;

fn bin(name: &str) -> PathBuf {
    let dir = std::env::var_os("BELFRY_BENCH_BIN")
        .map_or_else(|| repo_root().join("target/release"), PathBuf::from);
    let p = dir.join(name);
    assert!(
        p.exists(),
        "{} missing: cargo build --release -p belfry-server -p belfry-loadgen",
        p.display()
    );
    p
}

fn env_or<T: std::str::FromStr>(key: &str, default: T) -> T {
    std::env::var(key)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// A child process ended when dropped.
struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        f64::midpoint(v[n / 2 - 1], v[n / 2])
    }
}

/// One run: returns the page's figures.
fn run(tags: usize, rate_hz: f64, seconds: u64) -> Value {
    let dir = temp_dir("dashboard-bench");
    let facility = dir.join("facility.toml");
    let status = Command::new(bin("belfry-loadgen"))
        .args(["--write-facility"])
        .arg(&facility)
        .args(["--anchors", "4", "--gateways", "4", "--db"])
        .arg(dir.join("unused.db"))
        .stdout(Stdio::null())
        .status()
        .expect("loadgen --write-facility");
    assert!(status.success());
    let mut serve = Command::new(bin("belfryd"))
        .args(["serve", "--config"])
        .arg(&facility)
        .arg("--db")
        .arg(dir.join("run.db"))
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("belfryd serve");
    let out = serve.stdout.take().expect("stdout");
    let serve = Proc(serve);
    let mut line = String::new();
    let mut reader = BufReader::new(out);
    let (http, udp) = loop {
        line.clear();
        assert!(
            reader.read_line(&mut line).expect("read") > 0,
            "no listening line"
        );
        if let Some(rest) = line.trim().strip_prefix("listening: http=") {
            let (h, u) = rest.split_once(" udp=").expect("listening line");
            break (h.to_owned(), u.to_owned());
        }
    };
    // Keep reading the server's stdout so that it never blocks on a full pipe.
    std::thread::spawn(move || for _ in reader.lines() {});

    let warm_s = 25.0;
    let load_s = warm_s + seconds as f64 + 10.0;
    let load = Proc(
        Command::new(bin("belfry-loadgen"))
            .args(["--server", &udp, "--http", &http])
            .args([
                "--tags",
                &tags.to_string(),
                "--rate-hz",
                &rate_hz.to_string(),
            ])
            .args(["--anchors", "4", "--gateways", "4", "--duration"])
            .arg(format!("{load_s}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("loadgen"),
    );

    let b = Browser::start(1280, 800);
    b.goto(&format!("http://{http}/?token=belfry-loadgen"));
    let started = Instant::now();
    b.wait("every tag on the page", 60, |b| {
        let n = b.js("return belfry.state.tags.size;", json!([]));
        (n.as_u64()? >= tags as u64).then_some(())
    });
    // The page settles (the first picture, the registry names); then the measurement.
    let left = Duration::from_secs_f64(10.0).saturating_sub(started.elapsed());
    std::thread::sleep(left.max(Duration::from_secs(3)));
    b.js("belfry.perf.reset();", json!([]));
    let t_end = Instant::now() + Duration::from_secs(seconds);
    let mut i = 0;
    while Instant::now() < t_end {
        std::thread::sleep(Duration::from_secs(2));
        // The i-th row of the list that is in the page (virtualised): a real click.
        let c = b.js(
            "const li = document.querySelectorAll('#tag-list li')[arguments[0] % 8];
             if (!li) return null; const r = li.getBoundingClientRect();
             return [Math.round(r.left + r.width / 2), Math.round(r.top + r.height / 2)];",
            json!([i]),
        );
        if let Some(c) = c.as_array() {
            b.click_at(c[0].as_i64().unwrap(), c[1].as_i64().unwrap(), 1);
        }
        i += 1;
    }
    let mut summary = b.js(
        "return belfry.perf.summary(arguments[0]);",
        json!([seconds]),
    );
    summary["load"] = json!(format!("{tags} x {rate_hz} Hz"));
    let shot = repo_root().join(format!(
        "target/test-artifacts/dashboard-bench-{tags}x{rate_hz}.png"
    ));
    b.screenshot(&shot);
    drop(b);
    drop(load);
    drop(serve);
    let _ = std::fs::remove_dir_all(&dir);
    summary
}

#[test]
#[ignore = "a benchmark: scripts/bench-dashboard.sh"]
fn dashboard_benchmark() {
    let loads = std::env::var("BELFRY_DASH_LOADS").unwrap_or_else(|_| "3000x1,500x10".into());
    let repeat: usize = env_or("BELFRY_DASH_REPEAT", 3);
    let seconds: u64 = env_or("BELFRY_DASH_SECONDS", 20);
    let out_dir = repo_root().join("target/bench-dashboard");
    std::fs::create_dir_all(&out_dir).expect("out dir");
    for load in loads.split(',') {
        let (tags, rate) = load.split_once('x').expect("TAGSxHZ");
        let (tags, rate): (usize, f64) = (tags.parse().expect("tags"), rate.parse().expect("Hz"));
        let runs: Vec<Value> = (0..repeat).map(|_| run(tags, rate, seconds)).collect();
        for r in &runs {
            println!("run {r}");
        }
        let m = |key: &str| median(runs.iter().filter_map(|r| r[key].as_f64()).collect());
        let report = json!({
            "load": load, "runs": runs.len(), "seconds": seconds,
            "fps": m("fps"), "lag_p50_s": m("lag_p50_s"), "lag_p95_s": m("lag_p95_s"),
            "recv_age_p50_s": m("recv_age_p50_s"), "recv_age_p95_s": m("recv_age_p95_s"),
            "page_lag_p50_s": m("page_lag_p50_s"), "page_lag_p95_s": m("page_lag_p95_s"),
            "msgs": m("msgs"),
            "dropped": m("dropped"), "click_p50_ms": m("click_p50_ms"), "click_max_ms": m("click_max_ms"),
            "long_task_share": m("long_task_share"), "draw_ms_mean": m("draw_ms_mean"),
            "estimates": m("estimates"), "older": m("older"),
            "badges": runs.iter().map(|r| r["badge"].clone()).collect::<Vec<_>>(),
        });
        println!("median {report}");
        std::fs::write(
            out_dir.join(format!("{load}.json")),
            serde_json::to_string_pretty(&json!({"median": report, "runs": runs})).unwrap(),
        )
        .expect("write report");
    }
}
