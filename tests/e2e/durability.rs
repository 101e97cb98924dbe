//! Acknowledged means stored: a real `belfryd serve` killed with SIGKILL in the middle of a
//! real gateway's stream, restarted on the same database and journal, and the store checked
//! afterwards against what the gateway read and against `belfryd replay` of the stored
//! frames. Also: captured datagrams sent again after a restart are refused, and the count of
//! refused frames the acks report survives a crash and a restart exactly.

use std::net::UdpSocket;
use std::path::Path;
use std::time::Duration;

use belfry_proto::codec;
use belfry_proto::codec::GatewayKey;
use belfry_testkit::{KEY_HEX, Server, css_floor_frames, datagrams, send_paced, temp_dir};

use crate::common::{belfryd, stderr, stdout};
use crate::gateway::{Gateway, css_floor_config_on_port, free_udp_port, wait_stored};

/// The css-floor facility on a fixed UDP port (a restarted server must be where the gateway
/// sends), with a checkpoint every second so that restarts restore one.
fn config(dir: &Path, port: u16) -> std::path::PathBuf {
    let cfg = css_floor_config_on_port(dir, port);
    let text = std::fs::read_to_string(&cfg).unwrap().replace(
        "store_frames = true",
        "store_frames = true\ncheckpoint_interval_s = 1.0",
    );
    std::fs::write(&cfg, text).unwrap();
    cfg
}

use crate::common::db_query as query;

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
    let served: Vec<(String, f64, f64, f64)> = query(
        &db,
        "SELECT tag, t, x, y FROM tag_positions ORDER BY tag, t",
    );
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
    let metrics = crate::common::agent()
        .get(&server.url("/metrics"))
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

/// `GET /healthz`: the status code and the body.
fn health(s: &Server) -> (u16, serde_json::Value) {
    match crate::server::get(&s.url("/healthz"), None) {
        Ok(v) => (200, v),
        Err((code, v)) => (code, v),
    }
}

fn wait_health(s: &Server, what: &str, pred: impl Fn(u16, &serde_json::Value) -> bool) {
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    loop {
        let (code, body) = health(s);
        if pred(code, &body) {
            return;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "timed out waiting for {what}: {code} {body}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// A small real filesystem (tmpfs), unmounted when dropped. Tests run as root (CI does).
struct SmallFs(std::path::PathBuf);

impl SmallFs {
    fn mount(dir: &Path, bytes: u64) -> Self {
        std::fs::create_dir_all(dir).unwrap();
        let st = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={bytes}")])
            .arg("tmpfs")
            .arg(dir)
            .status()
            .expect("run mount");
        assert!(st.success(), "mounting a tmpfs needs root: {st}");
        Self(dir.to_owned())
    }
}

impl Drop for SmallFs {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount")
            .arg("-l")
            .arg(&self.0)
            .status();
    }
}

/// Fills the filesystem of `path` until a write fails for want of space.
fn fill(path: &Path) {
    use std::io::Write;
    let mut f = std::fs::File::create(path).unwrap();
    let block = vec![0xa5_u8; 64 * 1024];
    loop {
        if f.write_all(&block).and_then(|()| f.sync_data()).is_err() {
            return;
        }
    }
}

/// The disk fills up while a gateway streams: `/healthz` turns 503 and says why, nothing is
/// acknowledged that is not on disk, and once space is freed everything recovers without a
/// restart: every frame the gateway read is stored.
#[test]
fn a_full_disk_stops_acks_and_everything_recovers_when_space_returns() {
    let dir = temp_dir("disk-full");
    let small = dir.join("small");
    let _fs = SmallFs::mount(&small, 24 << 20);
    let port = free_udp_port();
    let cfg = config(&dir, port);
    let db = small.join("belfry.db");
    let text = std::fs::read_to_string(&cfg).unwrap().replace(
        &format!("path = \"{}\"", dir.join("belfry.db").display()),
        &format!("path = \"{}\"", db.display()),
    );
    std::fs::write(&cfg, text).unwrap();
    let server = Server::start(&cfg);
    let gw = Gateway::start(
        &[
            "simulate",
            "--scenario",
            "scenarios/css-floor.toml",
            "--speed",
            "10",
            "--duration",
            "60",
            "--seed",
            "9",
        ],
        &server.udp,
    );
    gw.wait_status("frames acked", |s| {
        s["uplink"]["frames_acked"].as_u64() > Some(200)
    });
    let filler = small.join("filler");
    fill(&filler);
    wait_health(&server, "degraded by the full disk", |code, body| {
        let text = body.to_string().to_lowercase();
        code == 503 && (text.contains("full") || text.contains("space"))
    });
    // While the disk is full the gateway holds what it read: acks stop.
    let a = gw.status()["uplink"]["frames_acked"].as_u64().unwrap();
    std::thread::sleep(Duration::from_secs(1));
    let s = gw.status();
    let b = s["uplink"]["frames_acked"].as_u64().unwrap();
    assert!(b - a < 50, "acks went on with a full disk: {a} -> {b}, {s}");
    assert!(s["uplink"]["frames_buffered"].as_u64() > Some(0), "{s}");
    std::fs::remove_file(&filler).unwrap();
    wait_health(&server, "healthy again", |code, _| code == 200);

    let (code, summary) = gw.wait_exit(Duration::from_secs(60));
    assert_eq!(code, Some(0), "the gateway drained: {summary}");
    let read = summary["frames_read"].as_u64().unwrap();
    assert_eq!(summary["uplink"]["frames_acked"].as_u64(), Some(read));
    let stored = wait_stored(&db, read as usize);
    assert_eq!(
        stored.len() as u64,
        read,
        "every frame stored after the recovery"
    );
    server.stop();
    let ok: Vec<(String,)> = query(&db, "PRAGMA integrity_check");
    assert_eq!(ok, [("ok".to_owned(),)]);
}

/// The database file is deleted under a running server: detected, `/healthz` 503 naming it;
/// the frames acknowledged since are in the journal, and a restart stores them in the new
/// file.
#[test]
fn a_deleted_database_is_detected_and_acknowledged_frames_survive_in_the_journal() {
    let dir = temp_dir("db-deleted");
    let port = free_udp_port();
    let cfg = config(&dir, port);
    let db = dir.join("belfry.db");
    let frames = css_floor_frames(20.0);
    let grams = datagrams(&frames, 77, KEY_HEX);
    let half = grams.len() / 2;
    let server = Server::start(&cfg);
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    send_paced(&sock, &server.udp, &grams[..half], KEY_HEX);
    // A checkpoint covers the first half (one a second).
    std::thread::sleep(Duration::from_millis(2_500));
    for suffix in ["", "-wal", "-shm"] {
        let _ = std::fs::remove_file(format!("{}{suffix}", db.display()));
    }
    wait_health(&server, "the deletion noticed", |code, body| {
        code == 503 && body.to_string().contains("deleted or replaced")
    });
    // The second half is acknowledged (the journal is fine) though nothing can be stored.
    let key = GatewayKey::from_hex(KEY_HEX).unwrap();
    for g in &grams[half..] {
        sock.send_to(g, &server.udp).unwrap();
    }
    sock.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let mut buf = [0_u8; 2048];
    let mut acked = 0;
    while acked < grams.len() as u64 {
        let (n, _) = sock.recv_from(&mut buf).expect("ack");
        acked = acked.max(codec::decode_ack(&buf[..n], &key).unwrap().cumulative);
    }
    drop(server); // SIGKILL: a graceful stop would wait for writes that cannot succeed
    let server = Server::start(&cfg);
    // The new file gets the frames acknowledged after the last checkpoint of the old one:
    // at least the whole second half.
    let second: std::collections::BTreeSet<u64> = frames
        .iter()
        .filter(|f| f.t >= frames[frames.len() * half / grams.len()].t + 0.5)
        .map(|f| f.t.to_bits())
        .collect();
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    loop {
        let stored: std::collections::BTreeSet<u64> =
            wait_stored(&db, 1).iter().map(|r| r.0.to_bits()).collect();
        let missing = second.difference(&stored).count();
        if missing == 0 {
            break;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "{missing} frames acknowledged after the deletion are not stored"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    assert_eq!(health(&server).0, 200);
    server.stop();
}

/// Sends each datagram and waits for the acks that cover it (stop and wait); returns the
/// highest refusal count the acks reported (0: none reported).
fn send_counting_refusals(sock: &UdpSocket, to: &str, grams: &[(u64, Vec<u8>)]) -> u64 {
    let key = GatewayKey::from_hex(KEY_HEX).unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let mut buf = [0_u8; 2048];
    let mut refused = 0;
    for (seq, g) in grams {
        sock.send_to(g, to).unwrap();
        loop {
            let (n, _) = sock.recv_from(&mut buf).expect("an ack");
            let ack = codec::decode_ack(&buf[..n], &key).unwrap();
            if let Some(r) = ack.refusals {
                refused = refused.max(r.frames);
            }
            // The short form comes last: it ends what this datagram gets.
            if ack.refusals.is_none() && ack.covers(*seq) {
                break;
            }
        }
    }
    refused
}

/// The refusal count of a session survives the server: killed (SIGKILL, no checkpoint, so
/// the restart re-handles every journal record), the next server reports the same count,
/// not twice it, and goes on counting; stopped (SIGTERM, a final checkpoint), the one after
/// restores it from the checkpoint with nothing to re-handle, and goes on again. The
/// expected counts come from the datagrams: every frame two hours in the future.
#[test]
fn the_refusal_count_survives_a_crash_and_a_restart_exactly() {
    let dir = temp_dir("refused-restart");
    let port = free_udp_port();
    let cfg = config(&dir, port);
    // No checkpoint but the one a graceful stop takes.
    let text = std::fs::read_to_string(&cfg).unwrap().replace(
        "checkpoint_interval_s = 1.0",
        "checkpoint_interval_s = 3600.0",
    );
    std::fs::write(&cfg, text).unwrap();
    let mut frames = css_floor_frames(20.0);
    for f in frames.iter_mut().skip(2).step_by(3) {
        f.t += 7_200.0;
    }
    let now = belfry_proto::time::now_unix_s();
    let session = 9_000;
    let key = GatewayKey::from_hex(KEY_HEX).unwrap();
    let grams: Vec<(u64, Vec<u8>, u64)> = datagrams(&frames, session, KEY_HEX)
        .into_iter()
        .map(|g| {
            let d = codec::decode_data(&g, &key).unwrap();
            let future = d.frames.iter().filter(|f| f.t > now + 3_600.0).count() as u64;
            (d.header.seq.get(), g, future)
        })
        .collect();
    assert!(grams.len() >= 6, "{}", grams.len());
    let (a, b) = (grams.len() / 3, 2 * grams.len() / 3);
    let part = |r: std::ops::Range<usize>| -> Vec<(u64, Vec<u8>)> {
        grams[r].iter().map(|(s, g, _)| (*s, g.clone())).collect()
    };
    let want = |upto: usize| grams[..upto].iter().map(|g| g.2).sum::<u64>();
    assert!(want(a) > 0);
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    let udp = format!("127.0.0.1:{port}");

    let server = Server::start(&cfg);
    assert_eq!(send_counting_refusals(&sock, &udp, &part(0..a)), want(a));
    drop(server); // SIGKILL

    let server = Server::start(&cfg);
    let replayed = crate::server::metric(&server, "belfry_journal_replayed_total", None);
    assert_eq!(replayed, a as f64, "every record re-handled");
    // The last datagram again (its ack lost, say): the same count.
    assert_eq!(
        send_counting_refusals(&sock, &udp, &part(a - 1..a)),
        want(a),
        "counted once, not once per life"
    );
    assert_eq!(send_counting_refusals(&sock, &udp, &part(a..b)), want(b));
    server.stop(); // SIGTERM: a final checkpoint

    let server = Server::start(&cfg);
    let replayed = crate::server::metric(&server, "belfry_journal_replayed_total", None);
    assert_eq!(replayed, 0.0, "the checkpoint covers everything");
    assert_eq!(
        send_counting_refusals(&sock, &udp, &part(b - 1..b)),
        want(b)
    );
    let all = grams.len();
    assert_eq!(
        send_counting_refusals(&sock, &udp, &part(b..all)),
        want(all)
    );
    let future = crate::server::metric(
        &server,
        "belfry_frames_dropped_total",
        Some("reason=\"time_future\""),
    );
    assert_eq!(future, (want(all) - want(b)) as f64, "this life's own");
    server.stop();
}
