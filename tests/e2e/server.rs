//! `belfryd serve` end to end: a real server process on ephemeral ports with a fresh SQLite
//! file; authenticated datagrams over real UDP; positions read back over REST and WebSocket
//! and compared with `belfryd replay` of the same frames.

use std::io::{Read as _, Write as _};
use std::net::UdpSocket;
use std::num::NonZeroU64;
use std::path::Path;
use std::time::{Duration, Instant};

use belfry_core::sim::Scenario;
use belfry_proto::codec::{self, DatagramBuilder, GatewayKey};
use belfry_proto::time::now_unix_s as now;
use belfry_proto::{Frame, GatewayId};
use belfry_testkit::{
    ADMIN, KEY_HEX, READ, Server, css_floor_config, css_floor_frames, datagrams, send_paced,
};

use crate::common::{belfryd, repo_root, stderr, stdout, temp_dir};

pub(crate) fn get(
    url: &str,
    token: Option<&str>,
) -> Result<serde_json::Value, (u16, serde_json::Value)> {
    let mut req = crate::common::agent()
        .get(url)
        .timeout(Duration::from_secs(10));
    if let Some(t) = token {
        req = req.set("Authorization", &format!("Bearer {t}"));
    }
    match req.call() {
        Ok(r) => Ok(r.into_json().unwrap()),
        Err(ureq::Error::Status(code, r)) => {
            Err((code, r.into_json().unwrap_or(serde_json::Value::Null)))
        }
        Err(e) => panic!("{url}: {e}"),
    }
}

/// Polls the stored track of `tag` until it has `n` rows (or the deadline passes).
pub(crate) fn wait_track(s: &Server, tag: &str, n: usize) -> Vec<serde_json::Value> {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let mut rows = Vec::new();
        let mut after: Option<f64> = None;
        loop {
            let mut url = s.url(&format!("/api/v1/tags/{tag}/track?limit=100"));
            if let Some(a) = after {
                url.push_str(&format!("&after={a}"));
            }
            let page = get(&url, Some(READ)).unwrap();
            rows.extend(page["rows"].as_array().unwrap().iter().cloned());
            match page.get("next").and_then(serde_json::Value::as_f64) {
                Some(a) => after = Some(a),
                None => break,
            }
        }
        if rows.len() >= n || Instant::now() > deadline {
            return rows;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The reference: `belfryd replay` of exactly `frames` with `cfg`, one JSON value per estimate.
pub(crate) fn replay_reference(dir: &Path, cfg: &Path, frames: &[Frame]) -> Vec<serde_json::Value> {
    let jsonl: String = frames.iter().map(|f| f.to_json() + "\n").collect();
    let input = dir.join("frames.jsonl");
    std::fs::write(&input, &jsonl).unwrap();
    let o = belfryd(
        &[
            "replay",
            "--config",
            cfg.to_str().unwrap(),
            "--input",
            input.to_str().unwrap(),
        ],
        "",
    );
    assert!(o.status.success(), "{}", stderr(&o));
    stdout(&o)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn served_positions_equal_replay_and_survive_a_restart() {
    let dir = temp_dir("serve");
    let cfg = css_floor_config(&dir);
    let frames = css_floor_frames(30.0);
    let reference = replay_reference(&dir, &cfg, &frames);
    assert!(reference.len() >= 55, "{}", reference.len());

    let server = Server::start(&cfg);
    // A live subscriber, filtered to the tag.
    let (mut ws, _) = tungstenite::connect(format!(
        "ws://{}/api/v1/stream?tags=R1&token={READ}",
        server.http
    ))
    .expect("websocket");
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_mut() {
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    }

    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let session = 1_000_000;
    let grams = datagrams(&frames, session, KEY_HEX);
    let key = GatewayKey::from_hex(KEY_HEX).unwrap();
    for g in &grams {
        sock.send_to(g, &server.udp).unwrap();
    }
    // Duplicates, a forged datagram and garbage must change nothing.
    sock.send_to(&grams[0], &server.udp).unwrap();
    let mut forged = grams[1].clone();
    let last = forged.len() - 1;
    forged[last] ^= 1;
    sock.send_to(&forged, &server.udp).unwrap();
    sock.send_to(b"\x01\x01garbage", &server.udp).unwrap();
    // Acks: the last one covers every datagram.
    let mut best = 0;
    let mut buf = [0u8; 2048];
    while best < grams.len() as u64 {
        let (n, _) = sock.recv_from(&mut buf).expect("ack");
        let ack = codec::decode_ack(&buf[..n], &key).expect("authentic ack");
        assert_eq!(ack.session, session);
        best = best.max(ack.cumulative);
    }

    let rows = wait_track(&server, "R1", reference.len());
    assert_eq!(rows.len(), reference.len(), "stored rows vs replay");
    for (row, want) in rows.iter().zip(&reference) {
        for k in ["t", "x", "y", "z"] {
            assert_eq!(
                row[k].as_f64(),
                want[k].as_f64(),
                "{k}: served {row} vs replay {want}"
            );
        }
        assert_eq!(row["status"], want["status"]);
    }
    // The WebSocket delivered the same estimates.
    let mut streamed = Vec::new();
    while streamed.len() < reference.len() {
        if let tungstenite::Message::Text(t) = ws.read().expect("stream message") {
            let v: serde_json::Value = serde_json::from_str(&t).unwrap();
            if v.get("tag").is_some() {
                streamed.push(v);
            }
        }
    }
    for (s, want) in streamed.iter().zip(&reference) {
        assert_eq!(s["x"].as_f64(), want["x"].as_f64());
    }
    // Latest position and tag list.
    let pos = get(&server.url("/api/v1/tags/R1/position"), Some(READ)).unwrap();
    assert_eq!(pos["t"].as_f64(), reference.last().unwrap()["t"].as_f64());
    let tags = get(&server.url("/api/v1/tags"), Some(READ)).unwrap();
    assert_eq!(tags.as_array().unwrap().len(), 1);
    // Metrics counted each kind of bad datagram once.
    let metrics = crate::common::agent()
        .get(&server.url("/metrics"))
        .call()
        .unwrap()
        .into_string()
        .unwrap();
    for (reason, n) in [("duplicate", 1), ("bad_mac", 1)] {
        let line = metrics
            .lines()
            .find(|l| {
                l.starts_with("belfry_datagrams_dropped_total")
                    && l.contains(&format!("reason=\"{reason}\""))
            })
            .unwrap_or_else(|| panic!("no {reason} counter in\n{metrics}"));
        assert!(line.ends_with(&format!(" {n}")), "{line}");
    }
    assert!(
        metrics
            .lines()
            .any(|l| l.starts_with("belfry_datagrams_dropped_total")
                && !l.contains("duplicate")
                && !l.contains("bad_mac")),
        "garbage counted"
    );
    server.stop();

    // The stored raw frames re-processed offline give the same track again.
    let db = dir.join("belfry.db");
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
    let again: Vec<serde_json::Value> = stdout(&o)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(again, reference, "replay --db reproduces the served track");

    // Restart on the same database: the track is all there.
    let server = Server::start(&cfg);
    let rows = wait_track(&server, "R1", reference.len());
    assert_eq!(rows.len(), reference.len());
    let tags = get(&server.url("/api/v1/tags"), Some(READ)).unwrap();
    assert_eq!(tags[0]["id"], "R1");
    server.stop();
}

#[test]
fn auth_and_validation_give_json_errors_and_anchor_changes_apply() {
    let dir = temp_dir("serve-auth");
    let server = Server::start(&css_floor_config(&dir));
    // No token, a wrong token: 401 with a JSON error.
    let (code, body) = get(&server.url("/api/v1/tags"), None).unwrap_err();
    assert_eq!(code, 401);
    assert!(body["error"].as_str().unwrap().contains("token"));
    assert_eq!(
        get(&server.url("/api/v1/tags"), Some("nope-nope-nope"))
            .unwrap_err()
            .0,
        401
    );
    // Bad input: 400, never 500.
    for path in [
        "/api/v1/tags/R1/track?from=abc",
        "/api/v1/tags/R1/track?limit=0",
        "/api/v1/tags/R1/track?from=10&to=5",
        "/api/v1/tags/bad%20id/position",
    ] {
        let (code, body) = get(&server.url(path), Some(READ)).unwrap_err();
        assert_eq!(code, 400, "{path}: {body}");
        assert!(body["error"].is_string(), "{path}");
    }
    assert_eq!(
        get(&server.url("/api/v1/tags/NOPE/position"), Some(READ))
            .unwrap_err()
            .0,
        404
    );
    assert_eq!(
        get(&server.url("/api/v1/nothing"), Some(READ))
            .unwrap_err()
            .0,
        404
    );

    // A read token cannot change anchors; an admin token can, with validation.
    let anchor = serde_json::json!({"id": "A5", "position": [4.5, 0.0, 0.0], "ranging": "css"});
    let put = |token: &str, id: &str, body: &serde_json::Value| match crate::common::agent()
        .put(&server.url(&format!("/api/v1/anchors/{id}")))
        .set("Authorization", &format!("Bearer {token}"))
        .send_json(body.clone())
    {
        Ok(r) => r.status(),
        Err(ureq::Error::Status(c, _)) => c,
        Err(e) => panic!("{e}"),
    };
    assert_eq!(put(READ, "A5", &anchor), 403);
    assert_eq!(put(ADMIN, "A6", &anchor), 400, "id mismatch");
    let bad = serde_json::json!({"id": "A5", "position": [1.0, 2.0], "ranging": "css"});
    assert_eq!(put(ADMIN, "A5", &bad), 400, "two coordinates");
    let huge = serde_json::json!({"id": "A5", "position": [0.0, 0.0, 0.0], "ranging": "css",
        "pad": "x".repeat(3 << 20)});
    assert_eq!(put(ADMIN, "A5", &huge), 413, "a 3 MB body");
    assert_eq!(put(ADMIN, "A5", &anchor), 201);
    assert_eq!(put(ADMIN, "A5", &anchor), 200);
    let list = get(&server.url("/api/v1/anchors"), Some(READ)).unwrap();
    assert_eq!(list.as_array().unwrap().len(), 5);
    let del = crate::common::agent()
        .delete(&server.url("/api/v1/anchors/A5"))
        .set("Authorization", &format!("Bearer {ADMIN}"))
        .call()
        .unwrap();
    assert_eq!(del.status(), 204);
    assert_eq!(
        get(&server.url("/api/v1/anchors/A5"), Some(READ))
            .unwrap_err()
            .0,
        404
    );
    // A wrong method is a JSON 405 too.
    match crate::common::agent()
        .post(&server.url("/api/v1/tags"))
        .set("Authorization", &format!("Bearer {ADMIN}"))
        .call()
    {
        Err(ureq::Error::Status(405, r)) => {
            let body: serde_json::Value = r.into_json().unwrap();
            assert!(body["error"].is_string());
        }
        other => panic!("POST /api/v1/tags: {other:?}"),
    }
    // The OpenAPI document is served without a token and lists the design's fixed paths.
    let doc = get(&server.url("/api/v1/openapi.json"), None).unwrap();
    assert!(doc["openapi"].as_str().unwrap().starts_with("3."));
    for path in [
        "/api/v1/tags",
        "/api/v1/tags/{id}/position",
        "/api/v1/tags/{id}/track",
        "/api/v1/anchors/{id}",
        "/api/v1/stream",
        "/healthz",
        "/metrics",
    ] {
        assert!(doc["paths"].get(path).is_some(), "{path} not documented");
    }
    // Health is open and says ok.
    let h = get(&server.url("/healthz"), None).unwrap();
    assert_eq!(h["status"], "ok");
    // Every anchor but one may go; the last one is refused with a reason (a facility without
    // anchors locates nothing, and a simulated one would not start again on this database).
    let delete = |id: &str| match crate::common::agent()
        .delete(&server.url(&format!("/api/v1/anchors/{id}")))
        .set("Authorization", &format!("Bearer {ADMIN}"))
        .call()
    {
        Ok(r) => (r.status(), serde_json::Value::Null),
        Err(ureq::Error::Status(c, r)) => (c, r.into_json().unwrap()),
        Err(e) => panic!("{e}"),
    };
    let ids: Vec<String> = get(&server.url("/api/v1/anchors"), Some(READ))
        .unwrap()
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["id"].as_str().unwrap().to_owned())
        .collect();
    for id in &ids[1..] {
        assert_eq!(delete(id).0, 204, "{id}");
    }
    let (status, body) = delete(&ids[0]);
    assert_eq!(status, 409);
    assert!(
        body["error"].as_str().unwrap().contains("last anchor"),
        "{body}"
    );
    let left = get(&server.url("/api/v1/anchors"), Some(READ)).unwrap();
    assert_eq!(left.as_array().unwrap().len(), 1);
    server.stop();
}

pub(crate) fn metric(s: &Server, name: &str, label: Option<&str>) -> f64 {
    let text = crate::common::agent()
        .get(&s.url("/metrics"))
        .call()
        .unwrap()
        .into_string()
        .unwrap();
    text.lines()
        .filter(|l| l.starts_with(name) && label.is_none_or(|lb| l.contains(lb)))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}

#[test]
fn reordered_frames_silent_tags_unknown_gateways_and_live_anchor_changes() {
    let dir = temp_dir("serve-order");
    let cfg = css_floor_config(&dir);
    let frames = css_floor_frames(20.0);
    let reference = replay_reference(&dir, &cfg, &frames);

    let server = Server::start(&cfg);
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    // Frames swapped with a neighbour less than 0.1 s apart (within the 0.2 s reorder
    // window): the track must not change.
    let mut shuffled = frames.clone();
    let mut swaps = 0;
    let mut i = 0;
    while i + 1 < shuffled.len() {
        if shuffled[i + 1].t - shuffled[i].t < 0.1 {
            shuffled.swap(i, i + 1);
            swaps += 1;
            i += 2;
        } else {
            i += 1;
        }
    }
    assert!(swaps > 100, "{swaps}");
    let grams = datagrams(&shuffled, 5, KEY_HEX);
    send_paced(&sock, &server.udp, &grams, KEY_HEX);
    let rows = wait_track(&server, "R1", reference.len());
    assert_eq!(rows.len(), reference.len());
    for (row, want) in rows.iter().zip(&reference) {
        assert_eq!(
            row["x"].as_f64(),
            want["x"].as_f64(),
            "reordered: {row} vs {want}"
        );
    }

    // A datagram from a gateway the server does not know: dropped and counted.
    let stranger = {
        let key = GatewayKey::from_hex(KEY_HEX).unwrap();
        let mut b = DatagramBuilder::new(GatewayId::new("G9").unwrap(), 1);
        b.try_push(&frames[0]).unwrap();
        b.finish(NonZeroU64::MIN, NonZeroU64::MIN, &key)
    };
    sock.send_to(&stranger, &server.udp).unwrap();

    // Remove an anchor live; then one more epoch for a new tag, alone, with nothing after it:
    // the silence timeout closes it, and it uses only the three remaining anchors.
    let del = crate::common::agent()
        .delete(&server.url("/api/v1/anchors/A4"))
        .set("Authorization", &format!("Bearer {ADMIN}"))
        .call()
        .unwrap();
    assert_eq!(del.status(), 204);
    // Its one epoch is 30 s old: stored as measured, but listed as lost (silent > 10 s).
    let t = now() - 30.0;
    let lonely: Vec<Frame> = ["A1", "A2", "A3", "A4"]
        .iter()
        .enumerate()
        .map(|(i, a)| {
            Frame::from_json(&format!(
                r#"{{"type":"range","t":{},"tag":"S1","anchor":"{a}","distance_m":{}}}"#,
                t + 0.001 * i as f64,
                4.0 + i as f64 * 0.1
            ))
            .unwrap()
        })
        .collect();
    for g in datagrams(&lonely, 6, KEY_HEX) {
        sock.send_to(&g, &server.udp).unwrap();
    }
    let rows = wait_track(&server, "S1", 1);
    assert_eq!(rows.len(), 1, "the silent tag's epoch was processed");
    let used: Vec<&str> = rows[0]["ranges"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["anchor"].as_str().unwrap())
        .collect();
    assert_eq!(
        used,
        ["A1", "A2", "A3"],
        "the deleted anchor is no longer used"
    );
    let tags = get(&server.url("/api/v1/tags"), Some(READ)).unwrap();
    let status = |id: &str| {
        tags.as_array()
            .unwrap()
            .iter()
            .find(|t| t["id"] == id)
            .unwrap()["status"]
            .clone()
    };
    assert_eq!(status("S1"), "lost");
    assert_eq!(status("R1"), "ok");
    assert_eq!(rows[0]["status"], "ok");
    assert_eq!(
        metric(
            &server,
            "belfry_datagrams_dropped_total",
            Some("unknown_gateway")
        ),
        1.0
    );
    assert_eq!(
        metric(
            &server,
            "belfry_frames_dropped_total",
            Some("unknown_anchor")
        ),
        1.0
    );
    // The gateway status endpoint saw G1's datagrams.
    let gws = get(&server.url("/api/v1/gateways"), Some(READ)).unwrap();
    assert_eq!(gws[0]["id"], "G1");
    assert_eq!(
        gws[0]["datagrams"].as_u64().unwrap() as usize,
        grams.len() + 1
    );
    server.stop();
}

#[test]
fn slow_subscriber_loses_oldest_and_shutdown_writes_everything_queued() {
    let dir = temp_dir("serve-slow");
    // The warehouse: 56 tags, thousands of estimates in a burst.
    let base = std::fs::read_to_string("scenarios/warehouse.toml").unwrap();
    let text = base
        .replace(
            "http_listen = \"127.0.0.1:8080\"",
            "http_listen = \"127.0.0.1:0\"",
        )
        .replace(
            "udp_listen = \"127.0.0.1:7700\"",
            "udp_listen = \"127.0.0.1:0\"",
        )
        .replace(
            "path = \"warehouse.db\"",
            &format!("path = \"{}\"", dir.join("wh.db").display()),
        )
        // The copy lives elsewhere: its floor plan stays where the scenario is.
        .replace(
            "image = \"warehouse-floorplan.svg\"",
            &format!(
                "image = \"{}\"",
                repo_root()
                    .join("scenarios/warehouse-floorplan.svg")
                    .display()
            ),
        );
    assert_ne!(text, base);
    let cfg = dir.join("wh.toml");
    std::fs::write(&cfg, &text).unwrap();
    let scenario = Scenario::from_toml(&text).unwrap();
    let facility = &scenario.facility;
    let (mut frames, _) = belfry_core::sim::run_all(
        &{
            let mut f = scenario.clone();
            f.simulation.as_mut().unwrap().duration_s = 40.0;
            f
        },
        Some(3),
    )
    .unwrap();
    let shift = now() - 40.0 - frames[0].t;
    for f in &mut frames {
        f.t += shift;
    }
    let jsonl: String = frames.iter().map(|f| f.to_json() + "\n").collect();
    let input = dir.join("frames.jsonl");
    std::fs::write(&input, &jsonl).unwrap();
    let o = belfryd(
        &[
            "replay",
            "--config",
            cfg.to_str().unwrap(),
            "--input",
            input.to_str().unwrap(),
            "--quiet",
        ],
        "",
    );
    let expected: usize = stderr(&o)
        .lines()
        .find_map(|l| {
            l.strip_prefix("replay: ")?
                .split(", ")
                .nth(2)?
                .split(' ')
                .next()?
                .parse()
                .ok()
        })
        .expect("replay count");
    assert!(expected > 5_000, "{expected}");

    let server = Server::start_with(&cfg, &["--stream-capacity", "32"]);
    // A subscriber that does not read until the burst is over.
    let (mut ws, _) = tungstenite::connect(format!("ws://{}/api/v1/stream", server.http)).unwrap();
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_mut() {
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    }
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    let grams = datagrams(&frames, 9, &facility.gateways[0].key_hex);
    send_paced(&sock, &server.udp, &grams, &facility.gateways[0].key_hex);
    // Every datagram read (this sender, unlike a gateway, does not resend what a busy server
    // had not read yet when it stopped), then stop at once: the pipeline and the writer must
    // still store every estimate.
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let gws = get(&server.url("/api/v1/gateways"), None).unwrap();
        let read =
            gws[0]["datagrams"].as_u64().unwrap_or(0) + gws[0]["duplicates"].as_u64().unwrap_or(0);
        if read >= grams.len() as u64 || Instant::now() > deadline {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(300));
    let mut lagged = 0u64;
    let mut got = 0usize;
    for _ in 0..2_000 {
        match ws.read() {
            Ok(tungstenite::Message::Text(t)) => {
                let v: serde_json::Value = serde_json::from_str(&t).unwrap();
                if v["type"] == "lagged" {
                    lagged += v["dropped"].as_u64().unwrap();
                } else {
                    got += 1;
                }
            }
            Ok(_) => {}
            Err(_) => break,
        }
        if lagged > 0 && got > 100 {
            break;
        }
    }
    assert!(
        lagged > 0,
        "the slow subscriber was told it lost messages (got {got})"
    );
    assert!(metric(&server, "belfry_ws_dropped_total", None) > 0.0);
    server.stop();
    let server = Server::start(&cfg);
    let tags = get(&server.url("/api/v1/tags"), None).unwrap();
    let mut stored = 0;
    for tag in tags.as_array().unwrap() {
        stored += wait_track(&server, tag["id"].as_str().unwrap(), 0).len();
    }
    // Every estimate of the offline replay is stored; a loaded machine may split an epoch
    // (the server closes a silent tag's epoch by its clock, the replay by the frames'
    // times), which adds an estimate or two, never takes one away.
    assert!(
        stored >= expected && stored <= expected + expected / 100,
        "every estimate stored despite the slow subscriber and the stop: {stored} of {expected}"
    );
    server.stop();
}

/// Tokens never reach the log, at any level: a server at `debug` (which logs every request's
/// URI) is asked with `?token=` and with the header, right and wrong, and its whole log is
/// searched for them afterwards.
#[test]
fn tokens_never_reach_the_log_even_at_debug_level() {
    use std::io::{BufRead, BufReader};
    use std::process::{Command, Stdio};
    let dir = temp_dir("serve-redact");
    let log = dir.join("serve.log");
    let mut child = Command::new(crate::common::bin("belfryd"))
        .args([
            "serve",
            "--config",
            css_floor_config(&dir).to_str().unwrap(),
        ])
        .current_dir(repo_root())
        .env("BELFRY_LOG", "debug")
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let http = line
        .split_whitespace()
        .find_map(|w| w.strip_prefix("http="))
        .unwrap_or_else(|| panic!("no listening line: {line:?}"))
        .to_owned();
    let wrong = "wrong-token-never-logged-42";
    let url = |path: &str| format!("http://{http}{path}");
    assert!(get(&url(&format!("/api/v1/tags?token={READ}")), None).is_ok());
    assert!(get(&url(&format!("/api/v1/tags?limit=5&token={wrong}")), None).is_err());
    assert!(get(&url("/api/v1/tags"), Some(READ)).is_ok());
    assert!(get(&url("/api/v1/tags"), Some(wrong)).is_err());
    let _ = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status();
    let _ = child.wait();
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(
        text.contains("token=REDACTED"),
        "the requests were not logged at all, so nothing was tested:\n{text}"
    );
    for secret in [READ, wrong] {
        assert!(!text.contains(secret), "{secret} is in the log:\n{text}");
    }
}

/// The stream only sends; a client's message over 4 KiB ends its connection with 1009 and a
/// reason (the library's default took up to 64 MiB per message and connection).
#[test]
fn an_oversized_client_message_on_the_stream_is_refused_with_1009() {
    let dir = temp_dir("serve-ws-limit");
    let server = Server::start(&css_floor_config(&dir));
    let (mut ws, _) =
        tungstenite::connect(format!("ws://{}/api/v1/stream?token={READ}", server.http)).unwrap();
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_mut() {
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    }
    // Small messages are read and ignored.
    ws.send(tungstenite::Message::Text("x".repeat(1_000)))
        .unwrap();
    ws.send(tungstenite::Message::Text("x".repeat(64 * 1024)))
        .unwrap();
    let frame = loop {
        match ws.read() {
            Ok(tungstenite::Message::Close(f)) => break f.expect("a close reason"),
            Ok(_) => {}
            Err(e) => panic!("no close frame before {e}"),
        }
    };
    assert_eq!(u16::from(frame.code), 1009);
    assert!(frame.reason.contains("4096 bytes"), "{}", frame.reason);
    server.stop();
}

/// The stream refuses another site's page (403) and more connections per token than
/// `server.max_ws_connections_per_token`, with the reason in the close frame (1013).
#[test]
fn the_stream_refuses_foreign_origins_and_connections_over_the_cap() {
    let dir = temp_dir("serve-ws-policy");
    let cfg = css_floor_config(&dir);
    let text = std::fs::read_to_string(&cfg).unwrap().replacen(
        "udp_listen = ",
        "max_ws_connections_per_token = 2\nudp_listen = ",
        1,
    );
    std::fs::write(&cfg, text).unwrap();
    let server = Server::start(&cfg);
    let url = format!("ws://{}/api/v1/stream?token={READ}", server.http);
    let with_origin = |origin: &str| {
        let mut req =
            tungstenite::client::IntoClientRequest::into_client_request(url.as_str()).unwrap();
        req.headers_mut().insert("Origin", origin.parse().unwrap());
        tungstenite::connect(req)
    };
    match with_origin("http://evil.example") {
        Err(tungstenite::Error::Http(r)) => assert_eq!(r.status(), 403),
        other => panic!("a foreign origin was let in: {other:?}"),
    }
    // The server's own origin (what the dashboard sends) and a client without one.
    let (own, _) = with_origin(&format!("http://{}", server.http)).unwrap();
    let (second, _) = tungstenite::connect(url.as_str()).unwrap();
    let (mut third, _) = tungstenite::connect(url.as_str()).unwrap();
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = third.get_mut() {
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    }
    match third.read() {
        Ok(tungstenite::Message::Close(Some(f))) => {
            assert_eq!(u16::from(f.code), 1013);
            assert!(
                f.reason.contains("max_ws_connections_per_token"),
                "{}",
                f.reason
            );
        }
        other => panic!("a third connection of the token was served: {other:?}"),
    }
    // A slot comes back when a connection ends.
    drop(own);
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    let mut admitted = false;
    while std::time::Instant::now() < deadline && !admitted {
        let (mut again, _) = tungstenite::connect(url.as_str()).unwrap();
        if let tungstenite::stream::MaybeTlsStream::Plain(s) = again.get_mut() {
            s.set_read_timeout(Some(Duration::from_millis(500)))
                .unwrap();
        }
        // Served connections send nothing until there is data: a timeout means admitted.
        admitted = !matches!(again.read(), Ok(tungstenite::Message::Close(_)));
        if !admitted {
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    assert!(admitted, "the closed connection's slot never came back");
    drop(second);
    server.stop();
}

/// Slowloris and connection floods: headers sent a byte at a time are cut off after
/// `server.header_read_timeout_s`, connections beyond `server.max_http_connections` are closed
/// at once (counted), and the slots come back so that `/healthz` answers again.
#[test]
fn slow_headers_are_cut_off_and_connections_beyond_the_cap_closed() {
    use std::io::{Read, Write};
    use std::net::TcpStream;
    let dir = temp_dir("serve-slowloris");
    let cfg = css_floor_config(&dir);
    let text = std::fs::read_to_string(&cfg).unwrap().replacen(
        "udp_listen = ",
        "header_read_timeout_s = 1.0\nmax_http_connections = 4\nudp_listen = ",
        1,
    );
    std::fs::write(&cfg, text).unwrap();
    let server = Server::start(&cfg);
    // Whether the server ended the connection within `within` (EOF, a reset, or a 408).
    let closed_within = |s: &mut TcpStream, within: Duration| {
        s.set_read_timeout(Some(within)).unwrap();
        let mut buf = [0u8; 512];
        match s.read(&mut buf) {
            Ok(0) => true,
            Ok(n) => String::from_utf8_lossy(&buf[..n]).starts_with("HTTP/1.1 408"),
            // A reset is closed; a read timeout means the server still holds it.
            Err(e) => !matches!(
                e.kind(),
                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
            ),
        }
    };
    let started = Instant::now();
    let mut slow: Vec<TcpStream> = (0..4)
        .map(|_| {
            let mut s = TcpStream::connect(&server.http).unwrap();
            s.write_all(b"GET /healthz HTTP/1.1\r\nHost: a\r\n")
                .unwrap();
            s
        })
        .collect();
    // Let the server take the four before the fifth comes.
    std::thread::sleep(Duration::from_millis(200));
    let mut fifth = TcpStream::connect(&server.http).unwrap();
    assert!(
        closed_within(&mut fifth, Duration::from_millis(800)),
        "a fifth connection was held although the cap is 4"
    );
    for (i, s) in slow.iter_mut().enumerate() {
        let _ = s.write_all(b"X-Slow: 1\r\n");
        assert!(
            closed_within(s, Duration::from_secs(5)),
            "slow connection {i} still open after {:?}",
            started.elapsed()
        );
    }
    assert!(
        started.elapsed() < Duration::from_secs(6),
        "cut off only after {:?}",
        started.elapsed()
    );
    // The slots are back.
    let h = get(&server.url("/healthz"), None).unwrap();
    assert_eq!(h["status"], "ok");
    assert!(metric(&server, "belfry_http_connections_refused_total", None) >= 1.0);
    server.stop();
}

/// One client address cannot take every connection slot: past
/// `server.max_http_connections_per_client` its next connection is closed at once (counted),
/// while another address (127.0.0.2) is still served, and a slot given back is usable again.
#[test]
fn one_client_address_cannot_take_every_connection_slot() {
    use std::io::{Read, Write};
    use std::net::{SocketAddr, TcpStream};
    let dir = temp_dir("serve-per-client");
    let cfg = css_floor_config(&dir);
    let text = std::fs::read_to_string(&cfg).unwrap().replacen(
        "udp_listen = ",
        "header_read_timeout_s = 30.0\nmax_http_connections = 10\nmax_http_connections_per_client = 3\nudp_listen = ",
        1,
    );
    std::fs::write(&cfg, text).unwrap();
    let server = Server::start(&cfg);
    let addr: SocketAddr = server.http.parse().unwrap();
    let connect_from = |source: &str| -> TcpStream {
        let s = socket2::Socket::new(socket2::Domain::IPV4, socket2::Type::STREAM, None).unwrap();
        let from: SocketAddr = format!("{source}:0").parse().unwrap();
        s.bind(&from.into()).unwrap();
        s.connect(&addr.into()).unwrap();
        s.into()
    };
    // A plain GET /healthz on `s`: the status line's code, or None when the server closed it.
    let healthz = |s: &mut TcpStream| -> Option<u16> {
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        s.write_all(b"GET /healthz HTTP/1.1\r\nHost: a\r\nConnection: close\r\n\r\n")
            .ok()?;
        let mut buf = Vec::new();
        let _ = s.read_to_end(&mut buf);
        let text = String::from_utf8_lossy(&buf);
        text.strip_prefix("HTTP/1.1 ")
            .and_then(|r| r.get(..3))
            .and_then(|c| c.parse().ok())
    };
    // Three connections from 127.0.0.1 that send half a request and hold on.
    let mut held: Vec<TcpStream> = (0..3)
        .map(|_| {
            let mut s = connect_from("127.0.0.1");
            s.write_all(b"GET /healthz HTTP/1.1\r\n").unwrap();
            s
        })
        .collect();
    std::thread::sleep(Duration::from_millis(300));
    // The fourth from the same address is closed without an answer.
    let mut fourth = connect_from("127.0.0.1");
    assert_eq!(
        healthz(&mut fourth),
        None,
        "a fourth connection from 127.0.0.1 was served"
    );
    // Another address is served although the first holds its three.
    let mut other = connect_from("127.0.0.2");
    assert_eq!(healthz(&mut other), Some(200), "127.0.0.2 was locked out");
    // A slot given back is usable again.
    drop(held.pop());
    std::thread::sleep(Duration::from_millis(300));
    let mut again = connect_from("127.0.0.1");
    assert_eq!(
        healthz(&mut again),
        Some(200),
        "the freed slot was not given back"
    );
    // The metric reads come from 127.0.0.1 too: give its slots back first.
    drop(held);
    std::thread::sleep(Duration::from_millis(300));
    let refused = metric(
        &server,
        "belfry_http_client_connections_refused_total",
        None,
    );
    assert!((refused - 1.0).abs() < 1e-9, "refused {refused}");
    assert!(metric(&server, "belfry_http_connections_refused_total", None).abs() < 1e-9);
    server.stop();
}

/// A WebSocket client that answers no ping (gone without closing, or reading nothing) is
/// closed with 1011 once `server.ws_pong_timeout_s` passes; one that reads (and so answers
/// the pings) stays. Short timeouts, as a facility file may set them.
#[test]
fn a_stream_client_that_answers_no_ping_is_closed_and_one_that_reads_stays() {
    let dir = temp_dir("serve-ws-pong");
    let cfg = css_floor_config(&dir);
    let text = std::fs::read_to_string(&cfg).unwrap().replacen(
        "udp_listen = ",
        "ws_ping_interval_s = 0.2\nws_pong_timeout_s = 1.0\nudp_listen = ",
        1,
    );
    std::fs::write(&cfg, text).unwrap();
    let server = Server::start(&cfg);
    let url = format!("ws://{}/api/v1/stream?token={READ}", server.http);
    // The silent client: the handshake by hand on a plain socket, then nothing read or
    // written (tungstenite would answer the pings as it reads).
    let mut silent = std::net::TcpStream::connect(&server.http).unwrap();
    write!(
        silent,
        "GET /api/v1/stream?token={READ} HTTP/1.1\r\nHost: {}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n",
        server.http
    )
    .unwrap();
    let (mut reading, _) = tungstenite::connect(url.as_str()).unwrap();
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = reading.get_mut() {
        s.set_read_timeout(Some(Duration::from_millis(100)))
            .unwrap();
    }
    // The reading client reads (and so answers each ping) for 3 s; the silent one does not.
    let t0 = std::time::Instant::now();
    let mut pings = 0;
    while t0.elapsed() < Duration::from_secs(3) {
        match reading.read() {
            Ok(tungstenite::Message::Ping(_)) => pings += 1,
            Ok(tungstenite::Message::Close(f)) => panic!("the reading client was closed: {f:?}"),
            Ok(_) => {}
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(e) => panic!("the reading client's stream ended: {e}"),
        }
    }
    assert!(pings >= 5, "{pings} pings in 3 s at 0.2 s");
    // What the server sent the silent client: the 101, pings, then a close frame, then EOF.
    silent
        .set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let mut bytes = Vec::new();
    silent.read_to_end(&mut bytes).unwrap();
    let head_end = bytes
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("a response head")
        + 4;
    assert!(
        bytes.starts_with(b"HTTP/1.1 101"),
        "{:?}",
        String::from_utf8_lossy(&bytes[..head_end])
    );
    // Server frames are unmasked; these are all short (7-bit lengths).
    let (mut at, mut close) = (head_end, None);
    while at + 2 <= bytes.len() {
        let (opcode, len) = (bytes[at] & 0x0f, usize::from(bytes[at + 1] & 0x7f));
        let payload = &bytes[at + 2..(at + 2 + len).min(bytes.len())];
        if opcode == 0x8 {
            close = Some(payload.to_vec());
        }
        at += 2 + len;
    }
    let close = close.expect("a close frame");
    assert_eq!(u16::from_be_bytes([close[0], close[1]]), 1011);
    let reason = String::from_utf8_lossy(&close[2..]);
    assert!(reason.contains("ws_pong_timeout_s"), "{reason}");
    // An agent of its own (no connection pooled to an earlier test's server on this port).
    let metrics = ureq::AgentBuilder::new()
        .build()
        .get(&server.url("/metrics"))
        .call()
        .unwrap()
        .into_string()
        .unwrap();
    assert!(
        metrics.contains("belfry_ws_timeouts_total{kind=\"pong\"} 1"),
        "{}",
        metrics
            .lines()
            .filter(|l| l.contains("timeouts"))
            .collect::<Vec<_>>()
            .join("\n")
    );
    server.stop();
}

/// A read that cannot be answered in `server.request_timeout_s` gets 503 and a JSON error:
/// here `GET /api/v1/anchors` waits behind an anchor change that waits for the database,
/// whose write lock another process holds (an operator's `sqlite3` shell). The change itself
/// is not cut: it completes once the lock is released.
#[test]
fn a_read_stuck_behind_a_locked_database_times_out_with_a_json_503() {
    let dir = temp_dir("serve-request-timeout");
    let cfg = css_floor_config(&dir);
    let text = std::fs::read_to_string(&cfg).unwrap().replacen(
        "udp_listen = ",
        "request_timeout_s = 1.0\nudp_listen = ",
        1,
    );
    std::fs::write(&cfg, text).unwrap();
    let server = Server::start(&cfg);
    // An agent of its own: ureq's shared one may hold a pooled connection to a port an
    // earlier test's server had (ports are reused), which this server resets.
    let agent = ureq::AgentBuilder::new().build();
    let (locker, held) = crate::common::hold_write_lock(
        &dir.join("belfry.db"),
        Duration::ZERO,
        Duration::from_secs(6),
    );
    held.recv_timeout(Duration::from_secs(30))
        .expect("the write lock taken");
    let url = server.url("/api/v1/anchors/A5");
    let put_agent = agent.clone();
    let change = std::thread::spawn(move || {
        let anchor = serde_json::json!({"id": "A5", "position": [4.5, 0.0, 0.0], "ranging": "css"});
        match put_agent
            .put(&url)
            .set("Authorization", &format!("Bearer {ADMIN}"))
            .timeout(Duration::from_secs(30))
            .send_json(anchor)
        {
            Ok(r) => r.status(),
            Err(ureq::Error::Status(c, _)) => c,
            Err(e) => panic!("{e}"),
        }
    });
    // The change is waiting for the database (holding the facility) well before the read.
    std::thread::sleep(Duration::from_secs(1));
    let (status, body) = match agent
        .get(&server.url("/api/v1/anchors"))
        .set("Authorization", &format!("Bearer {READ}"))
        .timeout(Duration::from_secs(30))
        .call()
    {
        Ok(r) => (r.status(), r.into_string().unwrap()),
        Err(ureq::Error::Status(c, r)) => (c, r.into_string().unwrap()),
        Err(e) => panic!("{e}"),
    };
    assert_eq!(status, 503, "{body}");
    let err: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert!(
        err["error"].as_str().unwrap().contains("request_timeout_s"),
        "{body}"
    );
    // Answered while the change still waits: the read did not wait for it.
    assert!(
        !change.is_finished(),
        "the read was answered only after the change"
    );
    // The change went through once the lock was gone (or was refused by the store's own
    // busy timeout, 503): either way it was not cut half-way.
    let put = change.join().unwrap();
    locker.join().unwrap();
    assert!(matches!(put, 201 | 503), "{put}");
    let anchors: serde_json::Value = agent
        .get(&server.url("/api/v1/anchors"))
        .set("Authorization", &format!("Bearer {READ}"))
        .call()
        .unwrap()
        .into_json()
        .unwrap();
    let has_a5 = anchors.as_array().unwrap().iter().any(|a| a["id"] == "A5");
    assert_eq!(has_a5, put == 201, "{anchors}");
    server.stop();
}

/// An oversized URI gets 414 and oversized headers 431, each with a JSON error (the API's
/// promise for every error), before any route or token check runs.
#[test]
fn oversized_uris_and_headers_get_json_414_and_431() {
    let dir = temp_dir("serve-sizes");
    let server = Server::start(&css_floor_config(&dir));
    // An agent of its own (no connection pooled to an earlier test's server on this port).
    let agent = ureq::AgentBuilder::new().build();
    let call = |req: ureq::Request| match req.timeout(Duration::from_secs(10)).call() {
        Ok(r) => (r.status(), r.into_string().unwrap()),
        Err(ureq::Error::Status(c, r)) => (c, r.into_string().unwrap()),
        Err(e) => panic!("{e}"),
    };
    let long = format!("/api/v1/tags?token={READ}&pad={}", "x".repeat(20_000));
    let (status, body) = call(agent.get(&server.url(&long)));
    assert_eq!(status, 414, "{body}");
    let err: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert!(err["error"].as_str().unwrap().contains("16384"), "{body}");
    let (status, body) = call(
        agent
            .get(&server.url("/api/v1/tags"))
            .set("Authorization", &format!("Bearer {READ}"))
            .set("X-Pad", &"y".repeat(40_000)),
    );
    assert_eq!(status, 431, "{body}");
    let err: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert!(err["error"].as_str().unwrap().contains("32768"), "{body}");
    // Below the limits the same requests are served.
    let ok = format!("/api/v1/tags?token={READ}&pad={}", "x".repeat(10_000));
    assert_eq!(call(agent.get(&server.url(&ok))).0, 200);
    server.stop();
}
