//! Webhooks (`[[webhooks]]`) of a real `belfryd` against real receivers on loopback ports:
//! a small HTTP/1.1 server here that records every request (and can answer 503 while "down"),
//! and the Python receiver of `docs/integrations.md`, run as written there. The tag of the
//! css-floor scenario walks through two zones, so the server derives enter, dwell, exit and,
//! once the frames stop, lost events.

use std::collections::{BTreeSet, HashMap};
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU16, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};

use belfry_testkit::{
    KEY_HEX, READ, Server, css_floor_config, css_floor_frames, datagrams, send_paced,
};
use hmac::{Hmac, Mac};
use sha2::Sha256;

use crate::common::{db_query, repo_root, temp_dir};

/// One request a receiver got.
#[derive(Debug, Clone)]
struct Got {
    path: String,
    /// Header names in lower case.
    headers: HashMap<String, String>,
    body: Vec<u8>,
}

impl Got {
    fn header(&self, name: &str) -> &str {
        self.headers
            .get(name)
            .unwrap_or_else(|| panic!("{name} missing in {:?}", self.headers))
    }

    fn delivery(&self) -> i64 {
        self.header("x-belfry-delivery").parse().unwrap()
    }

    fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body).unwrap()
    }
}

/// An HTTP/1.1 receiver on 127.0.0.1 that records every request and answers `status`
/// (changeable while it runs), keeping connections alive; stopped when dropped.
struct Receiver {
    port: u16,
    got: Arc<Mutex<Vec<Got>>>,
    status: Arc<AtomicU16>,
    stop: Arc<AtomicBool>,
}

impl Receiver {
    /// On `port` (0: any free one).
    fn start(port: u16, status: u16) -> Receiver {
        let listener = TcpListener::bind(("127.0.0.1", port)).expect("bind the receiver");
        listener.set_nonblocking(true).unwrap();
        let r = Receiver {
            port: listener.local_addr().unwrap().port(),
            got: Arc::default(),
            status: Arc::new(AtomicU16::new(status)),
            stop: Arc::default(),
        };
        let (got, status, stop) = (
            Arc::clone(&r.got),
            Arc::clone(&r.status),
            Arc::clone(&r.stop),
        );
        std::thread::spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                match listener.accept() {
                    Ok((s, _)) => {
                        let (got, status, stop) =
                            (Arc::clone(&got), Arc::clone(&status), Arc::clone(&stop));
                        std::thread::spawn(move || serve(s, &got, &status, &stop));
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(10)),
                }
            }
        });
        r
    }

    fn url(&self, path: &str) -> String {
        format!("http://127.0.0.1:{}{path}", self.port)
    }

    fn set_status(&self, s: u16) {
        self.status.store(s, Ordering::SeqCst);
    }

    /// The requests to `path`.
    fn got(&self, path: &str) -> Vec<Got> {
        self.got
            .lock()
            .unwrap()
            .iter()
            .filter(|g| g.path == path)
            .cloned()
            .collect()
    }

    /// The requests to `path` once `n` distinct deliveries have come (panics after 30 s).
    fn wait_distinct(&self, path: &str, n: usize) -> Vec<Got> {
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let got = self.got(path);
            let distinct: BTreeSet<i64> = got.iter().map(Got::delivery).collect();
            if distinct.len() >= n {
                return got;
            }
            assert!(
                Instant::now() < deadline,
                "{path}: {} of {n} deliveries: {distinct:?}",
                distinct.len()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Receiver {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// Reads with retries on the read timeout until `stop` (the timeout is only there to notice
/// it); `false` at the end of the stream or on `stop`.
fn read_line(r: &mut BufReader<TcpStream>, line: &mut String, stop: &AtomicBool) -> bool {
    loop {
        match r.read_line(line) {
            Ok(0) => return false,
            Ok(_) => return true,
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                if stop.load(Ordering::Relaxed) {
                    return false;
                }
            }
            Err(_) => return false,
        }
    }
}

/// One connection: requests until it closes (HTTP/1.1 keep-alive), each recorded and answered.
fn serve(s: TcpStream, got: &Mutex<Vec<Got>>, status: &AtomicU16, stop: &AtomicBool) {
    s.set_nonblocking(false).unwrap();
    s.set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    let mut w = s.try_clone().unwrap();
    let mut r = BufReader::new(s);
    loop {
        let mut request_line = String::new();
        if !read_line(&mut r, &mut request_line, stop) {
            return;
        }
        let path = request_line
            .split(' ')
            .nth(1)
            .unwrap_or_default()
            .to_owned();
        let mut headers = HashMap::new();
        loop {
            let mut line = String::new();
            if !read_line(&mut r, &mut line, stop) {
                return;
            }
            let line = line.trim_end();
            if line.is_empty() {
                break;
            }
            if let Some((k, v)) = line.split_once(':') {
                headers.insert(k.trim().to_ascii_lowercase(), v.trim().to_owned());
            }
        }
        let len: usize = headers
            .get("content-length")
            .map_or(0, |v| v.parse().unwrap());
        let mut body = vec![0; len];
        let mut have = 0;
        while have < len {
            match r.read(&mut body[have..]) {
                Ok(0) => return,
                Ok(n) => have += n,
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) =>
                {
                    if stop.load(Ordering::Relaxed) {
                        return;
                    }
                }
                Err(_) => return,
            }
        }
        got.lock().unwrap().push(Got {
            path,
            headers,
            body,
        });
        let code = status.load(Ordering::SeqCst);
        let reply = format!("HTTP/1.1 {code} Whatever\r\nContent-Length: 2\r\n\r\nok");
        if w.write_all(reply.as_bytes()).is_err() {
            return;
        }
    }
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The css-floor facility with two zones on the tag's path (it walks +x along y = 2 from
/// x = 2: through `mid`, where it dwells, into `east`), tags lost after 3 s of silence, and
/// `hooks` (`[[webhooks]]` entries).
fn facility(dir: &Path, hooks: &str) -> PathBuf {
    let cfg = css_floor_config(dir);
    let text = std::fs::read_to_string(&cfg).unwrap().replacen(
        "[tracking]\n",
        "[tracking]\nlost_after_s = 3.0\n",
        1,
    );
    let zones = r#"
[[zones]]
id = "mid"
name = "Middle"
polygon = [[3.0, 0.0], [5.0, 0.0], [5.0, 4.0], [3.0, 4.0]]
dwell_s = 2.0

[[zones]]
id = "east"
name = "East"
polygon = [[6.0, 0.0], [9.5, 0.0], [9.5, 4.0], [6.0, 4.0]]
"#;
    std::fs::write(&cfg, format!("{text}\n{zones}\n{hooks}\n")).unwrap();
    cfg
}

/// Sends 20 s of the tag's frames as gateway session `session`.
fn send_frames(server: &Server, session: u64) {
    let frames = css_floor_frames(20.0);
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    send_paced(
        &sock,
        &server.udp,
        &datagrams(&frames, session, KEY_HEX),
        KEY_HEX,
    );
}

/// Every event `GET /api/v1/events` lists, in its order.
fn api_events(server: &Server) -> Vec<serde_json::Value> {
    let mut out = Vec::new();
    let mut after: Option<i64> = None;
    loop {
        let mut url = server.url("/api/v1/events?limit=1000");
        if let Some(a) = after {
            url.push_str(&format!("&after={a}"));
        }
        let page = crate::server::get(&url, Some(READ)).expect("GET /api/v1/events");
        out.extend(page["events"].as_array().unwrap().iter().cloned());
        match page["next"].as_i64() {
            Some(n) => after = Some(n),
            None => return out,
        }
    }
}

/// The listed events once `lost` ones number `losts` (the frames' last event; panics after
/// 30 s).
fn wait_lost(server: &Server, losts: usize) -> Vec<serde_json::Value> {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let events = api_events(server);
        if events.iter().filter(|e| e["kind"] == "lost").count() >= losts {
            return events;
        }
        assert!(Instant::now() < deadline, "no lost event: {events:?}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// The stored events, `(id, body)`, in id order.
fn db_events(db: &Path) -> Vec<(i64, String)> {
    db_query(db, "SELECT id, body FROM events ORDER BY id")
}

/// `event` as the stream sends it: its fields and `"type": "event"`.
fn as_message(event: &serde_json::Value) -> serde_json::Value {
    let mut m = event.clone();
    m["type"] = "event".into();
    m
}

/// The signature checked with the hmac crate here, not the server's code: `sha256=` and the
/// hex HMAC-SHA256 of `{timestamp}.{body}`, signed within the last minute.
fn verify(g: &Got, secret: &str) {
    let ts = g.header("x-belfry-timestamp");
    let mut mac = <Hmac<Sha256> as Mac>::new_from_slice(secret.as_bytes()).unwrap();
    mac.update(format!("{ts}.").as_bytes());
    mac.update(&g.body);
    let want = format!("sha256={}", hex::encode(mac.finalize().into_bytes()));
    assert_eq!(
        g.header("x-belfry-signature"),
        want,
        "delivery {}",
        g.delivery()
    );
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64();
    let age = now - ts.parse::<f64>().unwrap();
    assert!((-2.0..60.0).contains(&age), "timestamp {ts}, now {now}");
}

/// The value of `name` on the line that has every one of `labels`.
fn metric(server: &Server, name: &str, labels: &[&str]) -> f64 {
    let text = crate::common::agent()
        .get(&server.url("/metrics"))
        .call()
        .unwrap()
        .into_string()
        .unwrap();
    text.lines()
        .filter(|l| l.starts_with(&format!("{name}{{")) && labels.iter().all(|lb| l.contains(lb)))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}

/// The Python receiver of `docs/integrations.md` ("Verifying it"), run as written: each line
/// it prints is a verified, de-duplicated delivery.
struct PyReceiver {
    child: Child,
    port: u16,
    lines: mpsc::Receiver<String>,
}

impl PyReceiver {
    fn start(dir: &Path) -> PyReceiver {
        let doc = std::fs::read_to_string(repo_root().join("docs/integrations.md")).unwrap();
        let section = doc.split("### Verifying it").nth(1).expect("the section");
        let code = section
            .split("```python\n")
            .nth(1)
            .and_then(|c| c.split("\n```").next())
            .expect("a python block");
        let script = dir.join("receiver.py");
        std::fs::write(&script, code).unwrap();
        let port = free_port();
        let mut child = Command::new("python3")
            .arg(&script)
            .arg(port.to_string())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("python3");
        let out = child.stdout.take().unwrap();
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        let deadline = Instant::now() + Duration::from_secs(10);
        while TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(
                Instant::now() < deadline,
                "the Python receiver did not listen"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        PyReceiver { child, port, lines }
    }

    /// `(delivery id, body)` of each line printed, until `n` have come (or 30 s passed).
    fn collect(&self, n: usize) -> Vec<(i64, String)> {
        let mut out = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(30);
        while out.len() < n {
            let left = deadline.saturating_duration_since(Instant::now());
            let Ok(line) = self.lines.recv_timeout(left) else {
                break;
            };
            let (id, body) = line.split_once(' ').unwrap();
            out.push((id.parse().unwrap(), body.to_owned()));
        }
        out
    }
}

impl Drop for PyReceiver {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// (a) Three webhooks on one server: one without a filter gets exactly the events
/// `GET /api/v1/events` lists, in order, once each, with the WebSocket stream's bytes as
/// bodies and signatures that verify; one filtered to the enters and exits of one zone gets
/// exactly those; the Python receiver of the docs verifies and prints every event (and
/// refuses a forged one).
#[test]
fn webhooks_receivers_get_exactly_the_stored_events_in_order_signed() {
    let dir = temp_dir("webhooks-exact");
    let rx = Receiver::start(0, 200);
    let py = PyReceiver::start(&dir);
    let cfg = facility(
        &dir,
        &format!(
            r#"
[[webhooks]]
id = "all"
url = "{}"
secret = "s3cret-all"

[[webhooks]]
id = "mid-moves"
url = "{}"
secret = "s3cret-mid"
kinds = ["enter", "exit"]
zones = ["mid"]

[[webhooks]]
id = "python"
url = "http://127.0.0.1:{}/hook"
secret = "change-me"
"#,
            rx.url("/all"),
            rx.url("/mid"),
            py.port
        ),
    );
    let server = Server::start(&cfg);
    let ws_url = format!("ws://{}/api/v1/stream?events=all&token={READ}", server.http);
    let (mut ws, _) = tungstenite::connect(ws_url.as_str()).unwrap();
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_mut() {
        s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    }
    send_frames(&server, 1);
    // The stream's event messages, up to the lost tag.
    let mut ws_events: Vec<String> = Vec::new();
    loop {
        let tungstenite::Message::Text(t) = ws.read().expect("stream message") else {
            continue;
        };
        let v: serde_json::Value = serde_json::from_str(&t).unwrap();
        if v["type"] == "event" {
            ws_events.push(t.to_string());
            if v["kind"] == "lost" {
                break;
            }
        }
    }
    let listed = wait_lost(&server, 1);
    let kinds: Vec<&str> = listed.iter().map(|e| e["kind"].as_str().unwrap()).collect();
    for k in ["enter", "exit", "lost"] {
        assert!(kinds.contains(&k), "no {k} event: {kinds:?}");
    }
    let got = rx.wait_distinct("/all", listed.len());
    let mid = listed
        .iter()
        .filter(|e| (e["kind"] == "enter" || e["kind"] == "exit") && e["zone"] == "mid")
        .cloned()
        .collect::<Vec<_>>();
    assert!(mid.len() >= 2, "{mid:?}");
    let got_mid = rx.wait_distinct("/mid", mid.len());
    let printed = py.collect(listed.len());
    // Time for a repeat or an extra delivery, were there one.
    std::thread::sleep(Duration::from_millis(1_500));
    let got = {
        assert_eq!(rx.got("/all").len(), got.len(), "a late extra delivery");
        got
    };

    // Exactly the listed events, in order, once each.
    let bodies: Vec<serde_json::Value> = got.iter().map(Got::json).collect();
    let want: Vec<serde_json::Value> = listed.iter().map(as_message).collect();
    assert_eq!(bodies, want, "bodies against GET /api/v1/events");
    // The stream's very bytes (one tag: one worker, so the same order).
    let raw: Vec<String> = got
        .iter()
        .map(|g| String::from_utf8(g.body.clone()).unwrap())
        .collect();
    assert_eq!(raw, ws_events, "bodies against the WebSocket messages");
    // Delivery ids: the stored ids, increasing.
    let stored = db_events(&dir.join("belfry.db"));
    let ids: Vec<i64> = got.iter().map(Got::delivery).collect();
    assert_eq!(ids, stored.iter().map(|(id, _)| *id).collect::<Vec<_>>());
    for g in &got {
        verify(g, "s3cret-all");
        assert_eq!(g.header("content-type"), "application/json");
        assert!(
            g.header("user-agent").starts_with("belfry/"),
            "{:?}",
            g.headers
        );
        assert_eq!(g.header("x-belfry-webhook"), "all");
        assert_eq!(
            g.header("x-belfry-event"),
            g.json()["kind"].as_str().unwrap()
        );
        assert_eq!(g.header("x-belfry-attempt"), "1");
        let db_id = g.header("x-belfry-database");
        assert!(
            db_id.len() == 16 && db_id.bytes().all(|b| b.is_ascii_hexdigit()),
            "{db_id}"
        );
        assert_eq!(db_id, got[0].header("x-belfry-database"));
    }

    // The filtered webhook: the enters and exits of `mid` only, signed with its own secret.
    let mid_bodies: Vec<serde_json::Value> = got_mid.iter().map(Got::json).collect();
    assert_eq!(mid_bodies, mid.iter().map(as_message).collect::<Vec<_>>());
    for g in &got_mid {
        verify(g, "s3cret-mid");
    }

    // The docs' Python receiver verified every one (it prints only what verifies) ...
    assert_eq!(
        printed,
        stored
            .iter()
            .zip(&raw)
            .map(|((id, _), body)| (*id, body.clone()))
            .collect::<Vec<_>>(),
        "what the Python receiver of docs/integrations.md accepted"
    );
    // ... and refuses a forged body or a stale timestamp.
    let g = &got[0];
    let post = |body: &[u8], ts: &str| match crate::common::agent()
        .post(&format!("http://127.0.0.1:{}/hook", py.port))
        .set("X-Belfry-Timestamp", ts)
        .set("X-Belfry-Signature", g.header("x-belfry-signature"))
        .set("X-Belfry-Delivery", "999999")
        .send_bytes(body)
    {
        Ok(r) => r.status(),
        Err(ureq::Error::Status(code, _)) => code,
        Err(e) => panic!("{e}"),
    };
    let ts = g.header("x-belfry-timestamp");
    let mut forged = g.body.clone();
    forged[2] ^= 1;
    assert_eq!(post(&forged, ts), 401, "a forged body");
    assert_eq!(post(&g.body, "1000000000"), 401, "an old timestamp");

    let n = listed.len() as f64;
    let ok = metric(
        &server,
        "belfry_webhook_deliveries_total",
        &["webhook=\"all\"", "result=\"ok\""],
    );
    assert!((ok - n).abs() < 1e-9, "ok deliveries {ok}, events {n}");
    assert_eq!(
        metric(
            &server,
            "belfry_webhook_deliveries_total",
            &["webhook=\"all\"", "result=\"error\""]
        ),
        0.0
    );
    assert_eq!(
        metric(&server, "belfry_webhook_backlog", &["webhook=\"all\""]),
        0.0
    );
    server.stop();
}

/// `last_event_id, delivered, attempts, last_status, last_error` of `webhook_cursors`.
type CursorRow = (i64, i64, i64, Option<i64>, Option<String>);

/// (b) A receiver that is down (its port not listening) while the events happen, then
/// answering 503, then up: every event arrives, in order; the failures are counted, the
/// backlog shown, and the cursor row says what happened.
#[test]
fn webhooks_a_receiver_down_then_failing_then_up_gets_every_event() {
    let dir = temp_dir("webhooks-down");
    let port = free_port();
    let cfg = facility(
        &dir,
        &format!(
            "[[webhooks]]\nid = \"late\"\nurl = \"http://127.0.0.1:{port}/late\"\nsecret = \"k\"\nmax_backoff_s = 2\n"
        ),
    );
    let server = Server::start(&cfg);
    send_frames(&server, 1);
    let listed = wait_lost(&server, 1);
    let n = listed.len();
    let db = dir.join("belfry.db");
    // Down: attempts fail, every event waits.
    let deadline = Instant::now() + Duration::from_secs(20);
    while metric(&server, "belfry_webhook_backlog", &["webhook=\"late\""]) < n as f64 {
        assert!(Instant::now() < deadline, "the backlog never reached {n}");
        std::thread::sleep(Duration::from_millis(200));
    }
    assert!(
        metric(
            &server,
            "belfry_webhook_deliveries_total",
            &["webhook=\"late\"", "result=\"error\""]
        ) >= 1.0
    );
    let row: Vec<(i64, i64, Option<String>)> = db_query(
        &db,
        "SELECT last_event_id, attempts, last_error FROM webhook_cursors WHERE webhook = 'late'",
    );
    let (last_event_id, attempts, last_error) = row[0].clone();
    assert_eq!(last_event_id, 0, "nothing delivered");
    assert!(attempts >= 1, "{attempts}");
    assert!(last_error.is_some());

    // Up, but failing.
    let rx = Receiver::start(port, 503);
    let deadline = Instant::now() + Duration::from_secs(20);
    while rx.got("/late").len() < 2 {
        assert!(Instant::now() < deadline, "no attempts at the receiver");
        std::thread::sleep(Duration::from_millis(50));
    }
    let refused = rx.got("/late");
    let first = db_events(&db)[0].0;
    assert!(
        refused.iter().all(|g| g.delivery() == first),
        "503 moved on"
    );
    assert_eq!(
        metric(
            &server,
            "belfry_webhook_deliveries_total",
            &["webhook=\"late\"", "result=\"ok\""]
        ),
        0.0
    );
    let status: Vec<(Option<i64>,)> = db_query(
        &db,
        "SELECT last_status FROM webhook_cursors WHERE webhook = 'late'",
    );
    assert_eq!(status[0].0, Some(503));

    // Up: everything arrives; de-duplicated by delivery id it is exactly what is stored.
    rx.set_status(200);
    let got = rx.wait_distinct("/late", n);
    let stored = db_events(&db);
    assert_eq!(stored.len(), n);
    let mut seen = BTreeSet::new();
    let unique: Vec<&Got> = got.iter().filter(|g| seen.insert(g.delivery())).collect();
    let ids: Vec<i64> = unique.iter().map(|g| g.delivery()).collect();
    assert_eq!(
        ids,
        stored.iter().map(|(id, _)| *id).collect::<Vec<_>>(),
        "in order, none lost"
    );
    for (g, (_, body)) in unique.iter().zip(&stored) {
        let mut want: serde_json::Value = serde_json::from_str(body).unwrap();
        want["type"] = "event".into();
        assert_eq!(g.json(), want);
        verify(g, "k");
    }
    // Repeats are of the first event only (the refused attempts), in order.
    assert!(got.windows(2).all(|w| w[0].delivery() <= w[1].delivery()));
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let row: Vec<CursorRow> = db_query(
            &db,
            "SELECT last_event_id, delivered, attempts, last_status, last_error FROM webhook_cursors WHERE webhook = 'late'",
        );
        if row[0] == (stored[n - 1].0, n as i64, 0, Some(200), None) {
            break;
        }
        assert!(Instant::now() < deadline, "cursor row {row:?}");
        std::thread::sleep(Duration::from_millis(100));
    }
    assert_eq!(
        metric(&server, "belfry_webhook_backlog", &["webhook=\"late\""]),
        0.0
    );
    server.stop();
}

/// (c) `belfryd` killed (SIGKILL, no shutdown) after delivering, then started again on the
/// same database: the stored cursor holds, nothing delivered is sent again (at most the one
/// request that could have been in flight), and the new events all arrive.
#[test]
fn webhooks_a_restart_resumes_from_the_stored_cursor() {
    let dir = temp_dir("webhooks-restart");
    let rx = Receiver::start(0, 200);
    let cfg = facility(
        &dir,
        &format!(
            "[[webhooks]]\nid = \"keep\"\nurl = \"{}\"\nsecret = \"k\"\n",
            rx.url("/keep")
        ),
    );
    let db = dir.join("belfry.db");
    let server = Server::start(&cfg);
    send_frames(&server, 1);
    let first = wait_lost(&server, 1);
    rx.wait_distinct("/keep", first.len());
    let delivered: BTreeSet<i64> = rx.got("/keep").iter().map(Got::delivery).collect();
    let before = rx.got("/keep").len();
    drop(server); // SIGKILL

    let server = Server::start(&cfg);
    send_frames(&server, 2);
    let all = wait_lost(&server, 2);
    let stored = db_events(&db);
    assert_eq!(stored.len(), all.len());
    assert!(
        stored.len() > delivered.len(),
        "no new events after the restart"
    );
    let got = rx.wait_distinct("/keep", stored.len());
    std::thread::sleep(Duration::from_millis(1_500));
    let after: Vec<i64> = rx.got("/keep")[before..]
        .iter()
        .map(Got::delivery)
        .collect();
    let repeats = after.iter().filter(|id| delivered.contains(id)).count();
    assert!(
        repeats <= 1,
        "{repeats} delivered events sent again: {after:?}"
    );
    let distinct: Vec<i64> = got
        .iter()
        .map(Got::delivery)
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    assert_eq!(
        distinct,
        stored.iter().map(|(id, _)| *id).collect::<Vec<_>>()
    );
    // The same database, the same X-Belfry-Database.
    let databases: BTreeSet<String> = rx
        .got("/keep")
        .iter()
        .map(|g| g.header("x-belfry-database").to_owned())
        .collect();
    assert_eq!(databases.len(), 1, "{databases:?}");
    server.stop();
}
