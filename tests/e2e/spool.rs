//! The gateway's on-disk spool end to end: a `udp` gateway reads frames while no server
//! listens, is killed with SIGKILL (its newest segment then torn like a write cut short by a
//! power cut), restarts on the same spool, reads more, and only then does `belfryd serve`
//! start on the address it sends to. Every frame either gateway process read must be in the
//! server's store, bit for bit, and the spooled ones must have been sent before the new ones.

use std::io::Write;
use std::path::Path;
use std::time::Duration;

use belfry_proto::Frame;
use belfry_testkit::{Server, temp_dir};

use crate::gateway::{
    Gateway, css_floor, css_floor_config_on_port, free_udp_port, sorted_keys, wait_stored,
};
use crate::server::metric;

/// Sends frames to a `udp` source as beacon hardware would: up to five lines a datagram.
fn feed(listen: &str, frames: &[Frame]) {
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    for chunk in frames.chunks(5) {
        let text: Vec<String> = chunk.iter().map(Frame::to_json).collect();
        sock.send_to(text.join("\n").as_bytes(), listen).unwrap();
        // A little pacing, so the test does not depend on the receive buffer's size.
        std::thread::sleep(Duration::from_micros(200));
    }
}

/// Every stored frame, decoded from the store's `frame_json`, sorted like [`sorted_keys`].
fn stored_frames_json(db: &Path) -> Vec<Frame> {
    let rows: Vec<(String,)> = crate::common::db_query(
        db,
        "SELECT frame_json FROM frames ORDER BY t, tag, kind, anchor",
    );
    rows.iter()
        .map(|(j,)| {
            let mut f = Frame::from_json(j).expect("stored frame_json is a frame");
            // The server notes which gateway sent it.
            f.gateway = None;
            f
        })
        .collect()
}

#[test]
fn a_killed_gateway_restarted_on_its_spool_delivers_every_frame_once_the_server_is_up() {
    let dir = temp_dir("gw-spool");
    // Nothing listens here until the end.
    let port = free_udp_port();
    let cfg = css_floor_config_on_port(&dir, port);
    let server_udp = format!("127.0.0.1:{port}");
    let spool = dir.join("spool");
    let args = [
        "udp",
        "--listen",
        "127.0.0.1:0",
        "--allow-from",
        "127.0.0.1",
        "--spool",
        spool.to_str().unwrap(),
    ];
    let (frames, _) = css_floor(40.0);
    let (before, after) = frames.split_at(frames.len() * 2 / 3);

    // First life: read, spool, send into the void.
    let gw = Gateway::start(&args, &server_udp);
    feed(&gw.udp_listen(), before);
    let s = gw.wait_status("every frame spooled", |s| {
        s["spool"]["frames_spooled"].as_u64() == Some(before.len() as u64)
    });
    assert_eq!(s["frames_read"].as_u64(), Some(before.len() as u64), "{s}");
    assert_eq!(s["uplink"]["frames_acked"], 0, "{s}");
    assert_eq!(
        s["spool"]["frames_held"].as_u64(),
        Some(before.len() as u64)
    );
    gw.kill();

    // The crash tore a write: half a record at the end of the newest segment.
    let mut segments: Vec<_> = std::fs::read_dir(&spool)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "seg"))
        .collect();
    segments.sort();
    let newest = segments.last().expect("a segment file");
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(newest)
        .unwrap();
    f.write_all(&[57, 0, 0, 0, 1, 2, 3, 4, b'{', b'"']).unwrap();
    drop(f);

    // Second life on the same spool: the torn tail is cut, the first life's frames are
    // recovered, more frames are read.
    let gw = Gateway::start(&args, &server_udp);
    let s = gw.status();
    assert_eq!(
        s["spool"]["frames_recovered"].as_u64(),
        Some(before.len() as u64),
        "{s}"
    );
    assert_eq!(s["spool"]["bytes_cut"], 10, "{s}");
    assert_eq!(s["spool"]["files_corrupt"], 0, "{s}");
    feed(&gw.udp_listen(), after);
    gw.wait_status("the new frames spooled", |s| {
        s["spool"]["frames_spooled"].as_u64() == Some(after.len() as u64)
    });

    // The server comes up at last.
    let server = Server::start(&cfg);
    assert_eq!(server.udp, server_udp);
    let s = gw.wait_status("everything acknowledged and released", |s| {
        s["spool"]["frames_held"] == 0
            && s["uplink"]["frames_acked"].as_u64() == Some(frames.len() as u64)
    });
    assert_eq!(s["spool"]["frames_evicted"], 0, "{s}");
    assert_eq!(s["uplink"]["frames_dropped"], 0, "{s}");

    // Every frame read by either life is stored once, bit for bit.
    let db = dir.join("belfry.db");
    let stored = wait_stored(&db, frames.len());
    assert_eq!(stored, sorted_keys(&frames));
    let mut want = frames.clone();
    want.sort_by(|a, b| {
        sorted_keys(std::slice::from_ref(a))[0]
            .partial_cmp(&sorted_keys(std::slice::from_ref(b))[0])
            .unwrap()
    });
    assert_eq!(stored_frames_json(&db), want);
    // In their original order, the spooled ones first: no tracker saw a frame older than
    // one it had already processed.
    assert_eq!(
        metric(
            &server,
            "belfry_frames_dropped_total",
            Some("reason=\"late\"")
        ),
        0.0
    );
    assert!(metric(&server, "belfry_frames_tracked_total", None) >= frames.len() as f64);

    let (code, summary) = gw.stop();
    assert_eq!(code, Some(0), "{summary}");
    server.stop();
}
