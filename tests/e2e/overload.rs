//! Backpressure instead of drops: `belfry-loadgen` drives a real `belfryd serve` at several
//! times what it can track and store for a while, then at a light load; the server
//! acknowledges only what is in its journal and stops reading while a queue behind it is full,
//! so the load generator's gateways keep what is not acknowledged and send it later, and in the end every frame sent is stored once and every
//! epoch of every tag has its position (none dropped as late: each tag's frames arrived in
//! order).

use std::path::Path;
use std::process::Command;

use belfry_testkit::{Server, bin, temp_dir};

/// Runs a query on the database file (read-only) and returns one number.
fn count(db: &Path, sql: &str) -> u64 {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let url = format!("sqlite://{}?mode=ro", db.display());
        let pool = sqlx::SqlitePool::connect(&url).await.expect("open the db");
        let n: i64 = sqlx::query_scalar(sql).fetch_one(&pool).await.expect(sql);
        pool.close().await;
        u64::try_from(n).unwrap()
    })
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
    // 100 tags (4,000 frames/s) for 16 s, and 900 more (40,000 frames/s in all) for the first
    // 6 s: a debug build on this machine tracks and stores ~20,000 frames/s, so the burst
    // builds a backlog the light load then drains.
    let out = Command::new(bin("belfry-loadgen"))
        .args(common)
        .args(["--server", &server.udp, "--http", &server.http])
        .args(["--server-pid", &server.child.id().to_string()])
        .args(["--tags", "100", "--burst-tags", "900", "--burst-s", "6"])
        .args(["--duration", "16", "--subscribers", "1"])
        // Bounded, and generous: the suite's other tests share the two cores.
        .args(["--drain-s", "120", "--settle-s", "60"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let problems = &r["problems"];
    assert_eq!(problems, &serde_json::json!([]), "{r:#}");
    // Overloaded indeed: the gateways had to hold thousands of frames back (the server's acks
    // pace them; a server queue that fills stops the acks too, `backpressure_s`).
    let queued = r["sender"]["max_queued_datagrams"].as_u64().unwrap();
    assert!(
        queued > 200,
        "the burst never backed up in the gateways ({queued} datagrams at most): no overload \
         was tested"
    );
    // The schedule, by hand: tag i of 1,000 at (k + i/1000)/10 s. Steady tags over 16 s: tag 0
    // has k = 0..=160, tags 1..99 k = 0..=159; burst tags 100..999 over 6 s: k = 0..=59.
    let epochs = 161 + 99 * 160 + 900 * 60;
    assert_eq!(r["expected_estimates"], epochs);
    let frames = r["sender"]["frames_sent"].as_u64().unwrap();
    assert_eq!(frames, 4 * epochs);
    server.stop();
    // In the database: every frame sent, once; a position for every epoch.
    assert_eq!(count(&db, "SELECT count(*) FROM frames"), frames);
    assert_eq!(count(&db, "SELECT count(*) FROM positions"), epochs);
    assert_eq!(
        count(&db, "SELECT count(DISTINCT tag) FROM positions"),
        1_000
    );
}
