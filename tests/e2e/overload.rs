//! Backpressure instead of drops: `belfry-loadgen` drives a real `belfryd serve` at a burst of
//! 80,000 frames/s while another process holds the database's write lock for 9 s, then at a
//! light load. The server acknowledges only what is in its journal and stops reading while a
//! queue behind it is full, so the load generator's gateways keep what is not acknowledged and
//! send it later; in the end every frame sent is stored once and every epoch of every tag has
//! its position (none dropped as late: each tag's frames arrived in order).

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use belfry_testkit::{Server, bin, temp_dir};

use crate::common::hold_write_lock;

/// One number from the database file.
fn count(db: &Path, sql: &str) -> u64 {
    let rows: Vec<(i64,)> = crate::common::db_query(db, sql);
    u64::try_from(rows[0].0).unwrap()
}

#[test]
fn an_overload_then_a_light_load_loses_nothing_and_keeps_every_tag_in_order() {
    let dir = temp_dir("overload");
    let cfg = dir.join("facility.toml");
    let db = dir.join("belfry.db");
    let common = ["--gateways", "2", "--anchors", "4", "--rate-hz", "10"];
    let st = Command::new(bin("belfry-loadgen"))
        .args(common)
        .args(["--write-facility", cfg.to_str().unwrap()])
        .args(["--db", db.to_str().unwrap(), "--store-frames"])
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let server = Server::start(&cfg);
    // 100 tags (4,000 frames/s) for 8 s, and 1,900 more (80,000 frames/s in all) for the
    // first 5 s. A faster build can track and store that, so the overload is made certain:
    // another process (as an operator's `sqlite3` backup would) holds the database's write
    // lock for 9 s from the load's first frames, longer than the server's busy timeout, so
    // the store's writes fail and are retried, its queue fills, and ingest must stop reading
    // and acknowledging while the gateways keep sending.
    // The lock is taken as soon as the load has begun (the server counts its first frames)
    // and held 9 s, past the end of the 8 s load wherever the load generator's start falls.
    let metrics_url = format!("http://{}/metrics", server.http);
    let lock_db = db.clone();
    let locker = std::thread::spawn(move || {
        let deadline = std::time::Instant::now() + Duration::from_secs(120);
        while std::time::Instant::now() < deadline {
            let text = crate::common::agent()
                .get(&metrics_url)
                .call()
                .ok()
                .and_then(|r| r.into_string().ok())
                .unwrap_or_default();
            let received = text
                .lines()
                .find(|l| l.starts_with("belfry_frames_received_total"))
                .and_then(|l| l.split_whitespace().last()?.parse::<f64>().ok())
                .unwrap_or(0.0);
            if received > 0.0 {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let (holder, _) = hold_write_lock(&lock_db, Duration::ZERO, Duration::from_secs(9));
        holder.join().expect("the lock holder")
    });
    let out = Command::new(bin("belfry-loadgen"))
        .args(common)
        .args(["--server", &server.udp, "--http", &server.http])
        .args(["--server-pid", &server.child.id().to_string()])
        .args(["--tags", "100", "--burst-tags", "1900", "--burst-s", "5"])
        .args(["--duration", "8", "--subscribers", "1"])
        // Bounded, and generous: the suite's other tests share the two cores.
        .args(["--drain-s", "120", "--settle-s", "60"])
        .output()
        .unwrap();
    let held = locker.join().expect("the lock holder");
    assert!(held >= Duration::from_secs(9), "the lock was held {held:?}");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let problems = &r["problems"];
    assert_eq!(problems, &serde_json::json!([]), "{r:#}");
    // Overloaded indeed: the server was still working through the backlog (acknowledging it
    // as its queues emptied) well after the last epoch was generated.
    let drain = r["sender"]["drain_s"].as_f64().unwrap();
    assert!(
        drain > 1.0,
        "everything was acknowledged {drain:.2} s after the load: no overload was tested"
    );
    // The schedule, by hand: tag i of 2,000 at (k + i/2000)/10 s. Steady tags over 8 s: tag 0
    // has k = 0..=80, tags 1..99 k = 0..=79; burst tags 100..1999 over 5 s: k = 0..=49.
    let epochs = 81 + 99 * 80 + 1_900 * 50;
    assert_eq!(r["expected_estimates"], epochs);
    let frames = r["sender"]["frames_sent"].as_u64().unwrap();
    assert_eq!(frames, 4 * epochs);
    server.stop();
    // In the database: every frame sent, once; a position for every epoch.
    assert_eq!(count(&db, "SELECT count(*) FROM frames"), frames);
    assert_eq!(count(&db, "SELECT count(*) FROM positions"), epochs);
    assert_eq!(
        count(&db, "SELECT count(DISTINCT tag_num) FROM positions"),
        2_000
    );
}
