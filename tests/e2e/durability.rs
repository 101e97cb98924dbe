//! Acknowledged means stored: a real `belfryd serve` killed with SIGKILL in the middle of a
//! real gateway's stream, restarted on the same database and journal, and the store checked
//! afterwards against what the gateway read and against `belfryd replay` of the stored
//! frames. Also: captured datagrams sent again after a restart are refused.

use std::net::UdpSocket;
use std::path::Path;
use std::time::Duration;

use belfry_proto::codec;
use belfry_proto::codec::GatewayKey;
use belfry_testkit::{
    KEY_HEX, Server, css_floor_config, css_floor_frames, datagrams, send_paced, temp_dir,
};

use crate::common::{belfryd, stderr, stdout};
use crate::gateway::{Gateway, free_udp_port, wait_stored};

/// The css-floor facility on a fixed UDP port (a restarted server must be where the gateway
/// sends), with a checkpoint every second so that restarts restore one.
fn config(dir: &Path, port: u16) -> std::path::PathBuf {
    let cfg = css_floor_config(dir);
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace(
            "udp_listen = \"127.0.0.1:0\"",
            &format!("udp_listen = \"127.0.0.1:{port}\""),
        )
        .replace(
            "store_frames = true",
            "store_frames = true\ncheckpoint_interval_s = 1.0",
        );
    std::fs::write(&cfg, text).unwrap();
    cfg
}

/// Runs a query on the database file (read-only) and returns its rows.
fn query<T>(db: &Path, sql: &str) -> Vec<T>
where
    T: for<'r> sqlx::FromRow<'r, sqlx::sqlite::SqliteRow> + Send + Unpin,
{
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let url = format!("sqlite://{}?mode=ro", db.display());
        let pool = sqlx::SqlitePool::connect(&url).await.expect("open the db");
        let rows = sqlx::query_as(sql).fetch_all(&pool).await.expect(sql);
        pool.close().await;
        rows
    })
}

#[test]
fn kill_9_three_times_mid_stream_loses_nothing_and_positions_equal_the_offline_replay() {
    let dir = temp_dir("kill9");
    let port = free_udp_port();
    let cfg = config(&dir, port);
    let db = dir.join("belfry.db");
    let mut server = Server::start(&cfg);
    let udp = server.udp.clone();

    // 80 simulated seconds at 10x: eight seconds of streaming.
    let gw = Gateway::start(
        &[
            "simulate",
            "--scenario",
            "scenarios/css-floor.toml",
            "--speed",
            "10",
            "--duration",
            "80",
            "--seed",
            "5",
        ],
        &udp,
    );
    for k in 1..=3_u64 {
        gw.wait_status("frames acked", |s| {
            s["uplink"]["frames_acked"].as_u64() > Some(k * 350)
        });
        // SIGKILL: no drain, no final checkpoint, acks in flight lost.
        drop(server);
        std::thread::sleep(Duration::from_millis(300));
        server = Server::start(&cfg);
        assert_eq!(server.udp, udp);
    }
    let (code, summary) = gw.wait_exit(Duration::from_secs(60));
    assert_eq!(code, Some(0), "the gateway drained: {summary}");
    let read = summary["frames_read"].as_u64().unwrap();
    assert!(read >= 1_300, "{read}");
    assert_eq!(summary["uplink"]["frames_acked"].as_u64(), Some(read));
    assert_eq!(summary["uplink"]["frames_dropped"], 0);
    assert!(
        summary["uplink"]["datagrams_resent"].as_u64() > Some(0),
        "the kills interrupted the stream: {summary}"
    );
    // Every frame read is stored, once (the table is keyed by measurement).
    let stored = wait_stored(&db, read as usize);
    assert_eq!(stored.len() as u64, read);
    server.stop();

    // A checkpoint was committed and covers the journal it left.
    let cp: Vec<(i64, i64)> = query(&db, "SELECT number, journal_seq FROM checkpoint");
    assert_eq!(cp.len(), 1);
    assert!(cp[0].1 > 1, "{cp:?}");
    let ok: Vec<(String,)> = query(&db, "PRAGMA integrity_check");
    assert_eq!(ok, [("ok".to_owned(),)]);

    // The positions, across four server lifetimes and three crashes, are exactly those of
    // one uninterrupted offline run over the same frames.
    let o = belfryd(
        &[
            "replay",
            "--config",
            cfg.to_str().unwrap(),
            "--db",
            db.to_str().unwrap(),
        ],
        "",
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let mut reference: Vec<(String, f64, f64, f64)> = stdout(&o)
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (
                v["tag"].as_str().unwrap().to_owned(),
                v["t"].as_f64().unwrap(),
                v["x"].as_f64().unwrap(),
                v["y"].as_f64().unwrap(),
            )
        })
        .collect();
    reference.sort_by(|a, b| (&a.0, a.1).partial_cmp(&(&b.0, b.1)).unwrap());
    let served: Vec<(String, f64, f64, f64)> =
        query(&db, "SELECT tag, t, x, y FROM positions ORDER BY tag, t");
    assert!(reference.len() > 150, "{}", reference.len());
    assert_eq!(
        served.len(),
        reference.len(),
        "stored rows vs offline replay"
    );
    for (s, r) in served.iter().zip(&reference) {
        assert_eq!(s, r, "stored vs offline replay");
    }
}

/// Captured datagrams sent again after a restart are refused (the receive window survived)
/// and counted; a datagram beyond the window is answered with the ack of what is known.
#[test]
fn replayed_datagrams_are_refused_after_a_restart() {
    let dir = temp_dir("replay-protect");
    let port = free_udp_port();
    let cfg = config(&dir, port);
    let frames = css_floor_frames(10.0);
    let session = 4_242;
    let grams = datagrams(&frames, session, KEY_HEX);
    assert!(grams.len() > 3);
    let server = Server::start(&cfg);
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    send_paced(&sock, &server.udp, &grams, KEY_HEX);
    server.stop();

    let server = Server::start(&cfg);
    let key = GatewayKey::from_hex(KEY_HEX).unwrap();
    // An attacker replays everything captured, and one from an older session.
    for g in &grams {
        sock.send_to(g, &server.udp).unwrap();
    }
    let older = datagrams(&frames[..5], session - 1, KEY_HEX);
    sock.send_to(&older[0], &server.udp).unwrap();
    // Every replay gets the ack it had (duplicates are acknowledged, never re-processed).
    sock.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let mut buf = [0_u8; 2048];
    for _ in &grams {
        let (n, _) = sock.recv_from(&mut buf).expect("ack of a duplicate");
        let ack = codec::decode_ack(&buf[..n], &key).unwrap();
        assert_eq!(ack.session, session);
        assert_eq!(ack.cumulative, grams.len() as u64);
    }
    let metrics = ureq::get(&server.url("/metrics"))
        .call()
        .unwrap()
        .into_string()
        .unwrap();
    let count = |reason: &str| -> u64 {
        metrics
            .lines()
            .find(|l| {
                l.starts_with("belfry_datagrams_dropped_total")
                    && l.contains(&format!("reason=\"{reason}\""))
            })
            .and_then(|l| l.rsplit(' ').next())
            .and_then(|v| v.parse().ok())
            .unwrap_or(0)
    };
    assert_eq!(count("duplicate"), grams.len() as u64, "{metrics}");
    assert_eq!(count("stale_session"), 1, "{metrics}");
    // Nothing was tracked twice: the restarted server tracked no frame at all.
    let tracked = metrics
        .lines()
        .find(|l| l.starts_with("belfry_frames_tracked_total"))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse::<u64>().ok())
        .unwrap_or(0);
    assert_eq!(tracked, 0, "{metrics}");
    server.stop();
}
