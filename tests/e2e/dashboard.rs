//! The web dashboard (`GET /`) in a real headless Chromium, driven over WebDriver by
//! chromedriver, against a real `belfryd serve` with a fresh SQLite file fed authenticated UDP
//! datagrams; and the floor plan API over plain HTTP.
//!
//! The WebDriver client is the few W3C WebDriver commands the test needs, spoken as JSON over
//! HTTP with `ureq` (already a dev-dependency): a full client crate (fantoccini, thirtyfour)
//! would bring a second async HTTP stack to compile on two cores for the same dozen calls.
//!
//! The frames are crafted so that the server's answers are known: four UWB anchors at the
//! corners of a 10 m x 8 m room, exact ranges, `R1` walking a straight line, `N1` standing
//! still until one anchor's range turns 3 m long (a reflection), which ETOA replaces, and `H1`
//! (on the NLOS hypotheses) standing still with a 1.2 m reflection it keeps as NLOS. The
//! test compares what the page draws (marker positions read back from the rendered SVG and
//! converted to metres through the anchors' rendered positions; link fates; the ellipse)
//! with what the REST API says.

use std::io::{BufRead, BufReader};
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use base64::Engine as _;
use belfry_core::testing::{Corners, FourAnchors};
use belfry_proto::Frame;
use belfry_proto::api::Ranging;
use belfry_proto::time::now_unix_s as now;
use belfry_testkit::{ADMIN, KEY_HEX, READ, Server, datagrams, repo_root, send_paced};
use serde_json::{Value, json};

use crate::common::temp_dir;

// -------------------------------------------------------------------------------------------
// A minimal WebDriver client

/// A chromedriver process and one browser session, both ended when dropped.
struct Browser {
    driver: Child,
    /// `http://127.0.0.1:PORT/session/ID`.
    session: String,
    profile: PathBuf,
}

impl Browser {
    fn start(width: u32, height: u32) -> Browser {
        let mut driver = Command::new("chromedriver")
            .arg("--port=0")
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect(
                "chromedriver is needed for the dashboard test: apt-get install chromium \
                 chromium-driver (.ci/run does it)",
            );
        // "ChromeDriver was started successfully on port N."
        let out = driver.stdout.take().expect("stdout");
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                if let Some(rest) = line.split("on port ").nth(1)
                    && line.contains("started successfully")
                {
                    let port: String = rest.chars().take_while(char::is_ascii_digit).collect();
                    let _ = tx.send(port);
                }
            }
        });
        let port = rx
            .recv_timeout(Duration::from_secs(20))
            .expect("chromedriver reported its port");
        let profile = temp_dir("chromium-profile");
        let caps = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:loggingPrefs": {"browser": "ALL"},
            "goog:chromeOptions": {
                "binary": "/usr/bin/chromium",
                "args": [
                    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                    "--no-first-run", "--disable-background-networking",
                    "--disable-component-update", "--disable-sync",
                    "--disable-dev-shm-usage",
                    format!("--window-size={width},{height}"),
                    format!("--user-data-dir={}", profile.display()),
                ],
            },
        }}});
        let base = format!("http://127.0.0.1:{port}");
        let resp =
            call("POST", &format!("{base}/session"), Some(caps)).unwrap_or_else(|e| panic!("{e}"));
        let id = resp["sessionId"]
            .as_str()
            .unwrap_or_else(|| panic!("no session: {resp}"))
            .to_owned();
        Browser {
            driver,
            session: format!("{base}/session/{id}"),
            profile,
        }
    }

    fn cmd(&self, method: &str, path: &str, body: Option<Value>) -> Value {
        call(method, &format!("{}{path}", self.session), body).unwrap_or_else(|e| panic!("{e}"))
    }

    fn goto(&self, url: &str) {
        self.cmd("POST", "/url", Some(json!({ "url": url })));
    }

    /// Runs `script` (a function body; `arguments[i]` are `args`) and returns its value.
    fn js(&self, script: &str, args: Value) -> Value {
        self.cmd(
            "POST",
            "/execute/sync",
            Some(json!({"script": script, "args": args})),
        )
    }

    /// Runs `script` whose last argument is the callback to call with the result.
    fn js_async(&self, script: &str, args: Value) -> Value {
        self.cmd(
            "POST",
            "/execute/async",
            Some(json!({"script": script, "args": args})),
        )
    }

    fn element(&self, css: &str) -> String {
        let v = self.cmd(
            "POST",
            "/element",
            Some(json!({"using": "css selector", "value": css})),
        );
        v.as_object()
            .and_then(|o| o.values().next())
            .and_then(Value::as_str)
            .unwrap_or_else(|| panic!("element {css}: {v}"))
            .to_owned()
    }

    /// Clicks the element; found again if the page re-rendered it in between (the tag list
    /// is redrawn as estimates arrive).
    fn click(&self, css: &str) {
        for _ in 0..5 {
            let id = self.element(css);
            let url = format!("{}/element/{id}/click", self.session);
            match call("POST", &url, Some(json!({}))) {
                Ok(_) => return,
                Err(e) if e.contains("stale element") => continue,
                Err(e) => panic!("{e}"),
            }
        }
        panic!("{css} kept going stale");
    }

    fn type_into(&self, css: &str, text: &str) {
        let id = self.element(css);
        self.cmd(
            "POST",
            &format!("/element/{id}/value"),
            Some(json!({ "text": text })),
        );
    }

    fn screenshot(&self, path: &Path) {
        let b64 = self.cmd("GET", "/screenshot", None);
        let png = base64::engine::general_purpose::STANDARD
            .decode(b64.as_str().expect("base64 screenshot"))
            .expect("screenshot decodes");
        std::fs::create_dir_all(path.parent().expect("dir")).expect("artifact dir");
        std::fs::write(path, png).expect("write screenshot");
    }

    /// The browser's console since the last call (chromedriver's log: also network errors,
    /// CSP violations and script errors the page's own hooks cannot see).
    fn console(&self) -> Vec<Value> {
        self.cmd("POST", "/se/log", Some(json!({"type": "browser"})))
            .as_array()
            .cloned()
            .unwrap_or_default()
    }

    /// Polls `f` until it returns `Some`, or panics after `secs` naming `what`.
    fn wait<T>(&self, what: &str, secs: u64, mut f: impl FnMut(&Browser) -> Option<T>) -> T {
        let deadline = Instant::now() + Duration::from_secs(secs);
        loop {
            if let Some(v) = f(self) {
                return v;
            }
            if Instant::now() > deadline {
                let errors = self.js("return window.__belfryErrors || null;", json!([]));
                panic!("timed out waiting for {what}; page errors: {errors}");
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = crate::common::agent()
            .delete(&self.session)
            .timeout(Duration::from_secs(10))
            .call();
        let _ = self.driver.kill();
        let _ = self.driver.wait();
        let _ = std::fs::remove_dir_all(&self.profile);
    }
}

/// One WebDriver call; the answer's `value`, or the WebDriver error as text.
fn call(method: &str, url: &str, body: Option<Value>) -> Result<Value, String> {
    let req = crate::common::agent()
        .request(method, url)
        .timeout(Duration::from_secs(30));
    let resp = match body {
        Some(b) => req.send_json(b),
        None => req.call(),
    };
    match resp {
        Ok(r) => Ok(r.into_json::<Value>().expect("JSON")["value"].take()),
        Err(ureq::Error::Status(code, r)) => {
            let v: Value = r.into_json().unwrap_or(Value::Null);
            Err(format!("WebDriver {method} {url}: {code} {}", v["value"]))
        }
        Err(e) => Err(format!("WebDriver {method} {url}: {e}")),
    }
}

// -------------------------------------------------------------------------------------------
// The facility and its frames

/// A 10 m x 8 m room, UWB anchors on the floor: A1 (0,0) A2 (10,0) A3 (10,8) A4 (0,8).
const ROOM: FourAnchors = FourAnchors {
    width_m: 10.0,
    depth_m: 8.0,
    z_m: 0.0,
    ranging: Ranging::Uwb,
    corners: Corners::Around,
};

const TRACKING: &str = r#"
[tracking]
model = "position"
dims = 2
tag_height_m = 0.0
process_noise = 0.05
range_variance = 0.01
initial_position = [5.0, 4.0]
initial_variance = 1.0
init = "snapshot"
scale_correction = false

[tracking.nlos]
method = "etoa"
max_speed_mps = 0.5

# H1 keeps NLOS ranges as biased measurements: the page shows which it believes NLOS.
[[tracking.profiles]]
name = "hypotheses"
match = ["H*"]
nlos = { method = "hypotheses" }
"#;

/// The room as a server facility file in `dir` (ephemeral ports, a fresh database, gateway
/// `G1`, the testkit's tokens), with a floor plan file configured when `floorplan` is given.
fn room_config(dir: &Path) -> PathBuf {
    let text = format!(
        "{}\n{TRACKING}\n[server]\nhttp_listen = \"127.0.0.1:0\"\nudp_listen = \"127.0.0.1:0\"\n\n[storage]\npath = \"{}\"\n\n[[gateways]]\nid = \"G1\"\nkey_hex = \"{KEY_HEX}\"\n\n[auth]\nread_tokens = [\"{READ}\"]\nadmin_tokens = [\"{ADMIN}\"]\n",
        ROOM.toml(),
        dir.join("belfry.db").display()
    );
    let path = dir.join("facility.toml");
    std::fs::write(&path, text).expect("write facility");
    path
}

/// Epochs every 0.5 s over `[t_from, t_to)` (on a 0.5 s grid from `t0`): `R1` walks from
/// (2, 2) towards (8, 6) at 0.45 m/s from `t0`; `N1` stands at (6, 3), its range to A3 3 m
/// long from `nlos_from` on; `H1` stands at (3, 5), its range to A3 1.2 m long from then on.
fn frames(t0: f64, t_from: f64, t_to: f64, nlos_from: f64) -> Vec<Frame> {
    let anchors = ROOM.anchors();
    let mut out = Vec::new();
    let mut k = ((t_from - t0) / 0.5).ceil().max(0.0) as i64;
    loop {
        let t = t0 + k as f64 * 0.5;
        if t >= t_to {
            break;
        }
        let s = (0.45 * (t - t0)).min(7.2);
        let r1 = (2.0 + s * 0.8, 2.0 + s * 0.6);
        for (tag, (x, y), dt) in [
            ("R1", r1, 0.0),
            ("N1", (6.0, 3.0), 0.2),
            ("H1", (3.0, 5.0), 0.3),
        ] {
            for a in &anchors {
                let (id, [ax, ay, _]) = (a.id.as_str(), a.position);
                let mut d = ((x - ax).powi(2) + (y - ay).powi(2)).sqrt();
                if tag == "N1" && id == "A3" && t >= nlos_from {
                    d += 3.0;
                }
                // A reflected path within the excess the hypotheses expect (0.3-2 m).
                if tag == "H1" && id == "A3" && t >= nlos_from {
                    d += 1.2;
                }
                let line = format!(
                    r#"{{"type":"range","t":{},"tag":"{tag}","anchor":"{id}","distance_m":{d}}}"#,
                    t + dt
                );
                out.push(Frame::from_json(&line).expect("frame"));
            }
        }
        k += 1;
    }
    out
}

/// A floor plan: the room's outline, two inner walls and a door.
fn floorplan_svg() -> String {
    r##"<?xml version="1.0" encoding="UTF-8"?>
<svg xmlns="http://www.w3.org/2000/svg" width="1000" height="800" viewBox="0 0 1000 800">
  <rect x="0" y="0" width="1000" height="800" fill="#eef1f4"/>
  <rect x="4" y="4" width="992" height="792" fill="none" stroke="#5b6573" stroke-width="8"/>
  <line x1="400" y1="0" x2="400" y2="330" stroke="#5b6573" stroke-width="8"/>
  <line x1="400" y1="450" x2="400" y2="800" stroke="#5b6573" stroke-width="8"/>
  <line x1="400" y1="300" x2="1000" y2="300" stroke="#5b6573" stroke-width="6"/>
  <text x="150" y="420" font-size="40" fill="#9aa3ae" font-family="sans-serif">Lab</text>
  <text x="650" y="170" font-size="40" fill="#9aa3ae" font-family="sans-serif">Store</text>
  <text x="650" y="600" font-size="40" fill="#9aa3ae" font-family="sans-serif">Hall</text>
</svg>
"##
    .to_owned()
}

fn http_get(url: &str) -> Result<Value, (u16, Value)> {
    match crate::common::agent()
        .get(url)
        .set("Authorization", &format!("Bearer {READ}"))
        .timeout(Duration::from_secs(10))
        .call()
    {
        Ok(r) => Ok(r.into_json().expect("JSON")),
        Err(ureq::Error::Status(code, r)) => Err((code, r.into_json().unwrap_or(Value::Null))),
        Err(e) => panic!("{url}: {e}"),
    }
}

fn put_floorplan(
    s: &Server,
    token: &str,
    bounds: &str,
    content_type: Option<&str>,
    body: &[u8],
) -> (u16, Value) {
    let mut req = crate::common::agent()
        .put(&s.url(&format!("/api/v1/floorplan?bounds={bounds}")))
        .set("Authorization", &format!("Bearer {token}"))
        .timeout(Duration::from_secs(10));
    if let Some(ct) = content_type {
        req = req.set("Content-Type", ct);
    }
    match req.send_bytes(body) {
        Ok(r) => (r.status(), Value::Null),
        Err(ureq::Error::Status(code, r)) => (code, r.into_json().unwrap_or(Value::Null)),
        Err(e) => panic!("PUT floorplan: {e}"),
    }
}

/// Every stored row of `tag`'s track, all pages.
fn stored_track(s: &Server, tag: &str) -> Vec<Value> {
    let mut rows = Vec::new();
    let mut after: Option<f64> = None;
    loop {
        let mut url = s.url(&format!("/api/v1/tags/{tag}/track?limit=50"));
        if let Some(a) = after {
            url.push_str(&format!("&after={a}"));
        }
        let page = http_get(&url).expect("track");
        rows.extend(page["rows"].as_array().expect("rows").iter().cloned());
        match page.get("next").and_then(Value::as_f64) {
            Some(a) => after = Some(a),
            None => return rows,
        }
    }
}

fn send(s: &Server, frames: &[Frame], session: u64) {
    let sock = UdpSocket::bind("127.0.0.1:0").expect("udp");
    send_paced(&sock, &s.udp, &datagrams(frames, session, KEY_HEX), KEY_HEX);
}

// -------------------------------------------------------------------------------------------
// What the page shows, read back from the rendered SVG

/// Rendered centres (CSS pixels) of the anchors and of the tag markers, with the markers'
/// data, the links and the ellipses.
const SNAPSHOT_JS: &str = r#"
const centre = (el) => { const r = el.getBoundingClientRect(); return [r.left + r.width / 2, r.top + r.height / 2]; };
const out = { anchors: {}, tags: {}, links: [], ellipses: {} };
for (const a of document.querySelectorAll('.anchor-marker')) {
  // The marker is a triangle around the anchor: its vertices' mean is the anchor.
  const p = a.points; const r = a.ownerSVGElement.getBoundingClientRect();
  let x = 0, y = 0; for (let i = 0; i < p.numberOfItems; i++) { x += p.getItem(i).x; y += p.getItem(i).y; }
  out.anchors[a.dataset.anchor] = { c: [r.left + x / p.numberOfItems, r.top + y / p.numberOfItems], health: a.dataset.health };
}
for (const m of document.querySelectorAll('.tag-marker')) {
  const g = m.closest('g');
  if (g.getAttribute('display') === 'none') continue;
  out.tags[m.dataset.tag + (g.dataset.history ? '@history' : '')] = {
    c: centre(m), x: +m.dataset.xM, y: +m.dataset.yM, tx: +m.dataset.targetXM, ty: +m.dataset.targetYM,
    t: +m.dataset.t, rowT: m.dataset.rowT ? +m.dataset.rowT : null, status: m.dataset.status };
}
for (const l of document.querySelectorAll('line.link[data-tag]')) {
  out.links.push({ tag: l.dataset.tag, anchor: l.dataset.anchor, fate: l.dataset.fate, nlos: l.dataset.nlosProbability,
    dash: getComputedStyle(l).strokeDasharray, stroke: getComputedStyle(l).stroke });
}
for (const e of document.querySelectorAll('ellipse.tag-ellipse[data-tag]')) {
  if (e.getAttribute('display') === 'none') continue;
  out.ellipses[e.dataset.tag] = { a: +e.dataset.aM, b: +e.dataset.bM, angle: +e.dataset.angleRad, rx: +e.getAttribute('rx') };
}
return out;
"#;

/// The map's transform as rendered: pixels per metre and the pixel of the origin, from the
/// rendered anchors A1 (0, 0) and A3 (10, 8). Screen y grows downwards.
fn transform(snap: &Value) -> (f64, f64, f64, f64) {
    let a1 = &snap["anchors"]["A1"]["c"];
    let a3 = &snap["anchors"]["A3"]["c"];
    let (x1, y1) = (a1[0].as_f64().unwrap(), a1[1].as_f64().unwrap());
    let (x3, y3) = (a3[0].as_f64().unwrap(), a3[1].as_f64().unwrap());
    let kx = (x3 - x1) / 10.0;
    let ky = (y1 - y3) / 8.0;
    (kx, ky, x1, y1)
}

/// Where a rendered tag marker is, in facility metres.
fn marker_metres(snap: &Value, key: &str) -> (f64, f64) {
    let (kx, ky, ox, oy) = transform(snap);
    let c = &snap["tags"][key]["c"];
    (
        (c[0].as_f64().unwrap() - ox) / kx,
        (oy - c[1].as_f64().unwrap()) / ky,
    )
}

fn close(a: (f64, f64), b: (f64, f64), tol: f64) -> bool {
    (a.0 - b.0).hypot(a.1 - b.1) <= tol
}

/// The time of the last frame of `tag`: its last epoch's.
fn last_frame_t(frames: &[Frame], tag: &str) -> f64 {
    frames
        .iter()
        .filter(|f| f.tag.as_str() == tag)
        .map(|f| f.t)
        .fold(f64::NEG_INFINITY, f64::max)
}

/// Waits until the server has the estimate of `tag`'s epoch at `epoch_t` (its last) and the
/// page's marker has reached it (same time, settled); returns that estimate and the snapshot.
fn settled_on_latest(b: &Browser, s: &Server, tag: &str, epoch_t: f64) -> (Value, Value) {
    b.wait(&format!("{tag} settled on the latest estimate"), 20, |b| {
        let rest = http_get(&s.url(&format!("/api/v1/tags/{tag}/position"))).ok()?;
        if rest["t"].as_f64()? < epoch_t - 1e-6 {
            return None;
        }
        let snap = b.js(SNAPSHOT_JS, json!([]));
        let m = &snap["tags"][tag];
        let same_t = (m["t"].as_f64()? - rest["t"].as_f64()?).abs() < 1e-9;
        let settled = close(
            (m["x"].as_f64()?, m["y"].as_f64()?),
            (m["tx"].as_f64()?, m["ty"].as_f64()?),
            1e-9,
        );
        (same_t && settled && snap["anchors"]["A3"].is_object()).then_some((rest, snap))
    })
}

fn no_page_errors(b: &Browser) {
    let errors = b.js("return window.__belfryErrors;", json!([]));
    assert_eq!(errors, json!([]), "the page reported errors");
    let severe: Vec<Value> = b
        .console()
        .into_iter()
        .filter(|e| e["level"] == "SEVERE")
        .collect();
    assert!(severe.is_empty(), "browser console errors: {severe:?}");
}

/// The 95 % ellipse of the x-y block of an upper-triangle covariance: semi-axes, metres.
fn ellipse95(cov: &Value) -> (f64, f64) {
    let c: Vec<f64> = cov
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let (a, b, d) = (c[0], c[1], c[3]);
    let mean = f64::midpoint(a, d);
    let disc = (((a - d) / 2.0).powi(2) + b * b).sqrt();
    let chi2 = 5.991_464_547_107_979_f64;
    ((chi2 * (mean + disc)).sqrt(), (chi2 * (mean - disc)).sqrt())
}

fn skip() -> bool {
    if std::env::var_os("BELFRY_SKIP_BROWSER").is_some() {
        eprintln!("BELFRY_SKIP_BROWSER is set: the dashboard browser test is skipped");
        return true;
    }
    false
}

// -------------------------------------------------------------------------------------------
// The tests

#[test]
fn the_dashboard_shows_live_tags_link_fates_and_history_in_a_real_browser() {
    if skip() {
        return;
    }
    let dir = temp_dir("dashboard");
    let cfg = room_config(&dir);
    let server = Server::start(&cfg);
    let svg = floorplan_svg();
    assert_eq!(
        put_floorplan(
            &server,
            ADMIN,
            "0,0,10,8",
            Some("image/svg+xml"),
            svg.as_bytes()
        )
        .0,
        204
    );

    let b = Browser::start(1280, 800);

    // 1. Without a token the page asks for one; with it, it loads the facility.
    b.goto(&server.base());
    b.wait("the token prompt", 15, |b| {
        b.js(
            "return !document.getElementById('token-dialog').hidden;",
            json!([]),
        )
        .as_bool()
        .filter(|v| *v)
    });
    b.type_into("#token-input", READ);
    b.click("#token-submit");
    b.wait("the anchors after the token", 15, |b| {
        let n = b.js(
            "return document.getElementById('token-dialog').hidden && document.querySelectorAll('.anchor-marker').length;",
            json!([]),
        );
        (n == json!(4)).then_some(())
    });

    // 2. A fresh load with ?token=: from here on no console errors at all.
    let _ = b.console();
    b.goto(&format!("{}/?token={READ}", server.base()));
    b.wait("the anchors and the floor plan", 15, |b| {
        let v = b.js(
            "return document.querySelectorAll('.anchor-marker').length === 4 \
             && document.querySelector('.floorplan-image') !== null \
             && document.querySelector('.floorplan-image').getAttribute('href').startsWith('blob:');",
            json!([]),
        );
        v.as_bool().filter(|v| *v)
    });
    // The token left the address bar (it is in sessionStorage).
    let href = b.js("return location.href;", json!([]));
    assert!(!href.as_str().unwrap().contains("token"), "{href}");

    // 3. Live tags appear where the server says, and move.
    let t1 = now();
    let t0 = t1 - 16.0;
    let phase1 = frames(t0, t0, t1 - 8.0, f64::INFINITY);
    send(&server, &phase1, 1);
    let (rest1, snap1) = settled_on_latest(&b, &server, "R1", last_frame_t(&phase1, "R1"));
    let p1 = marker_metres(&snap1, "R1");
    let want1 = (rest1["x"].as_f64().unwrap(), rest1["y"].as_f64().unwrap());
    assert!(
        close(p1, want1, 0.05),
        "R1 drawn at {p1:?}, server says {want1:?}"
    );

    // N1's last 3 s: A3's range 3 m long.
    let t2 = now();
    let phase2 = frames(t0, t1 - 8.0, t2, t2 - 3.0);
    send(&server, &phase2, 2);
    let (rest2, snap2) = settled_on_latest(&b, &server, "R1", last_frame_t(&phase2, "R1"));
    let p2 = marker_metres(&snap2, "R1");
    let want2 = (rest2["x"].as_f64().unwrap(), rest2["y"].as_f64().unwrap());
    assert!(
        close(p2, want2, 0.05),
        "R1 drawn at {p2:?}, server says {want2:?}"
    );
    assert!(
        !close(p1, p2, 1.0),
        "R1 did not move on the page: {p1:?} then {p2:?}"
    );

    // 4. N1's reflected range is drawn as the server's fate says, and differently.
    let (n1, snap) = settled_on_latest(&b, &server, "N1", last_frame_t(&phase2, "N1"));
    let fates: Vec<(String, String)> = n1["ranges"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            (
                r["anchor"].as_str().unwrap().to_owned(),
                r["fate"].as_str().unwrap().to_owned(),
            )
        })
        .collect();
    assert!(
        fates.iter().any(|(a, f)| a == "A3" && f != "used"),
        "the crafted reflection was not refused by the server: {fates:?}"
    );
    let links: Vec<&Value> = snap["links"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|l| l["tag"] == "N1")
        .collect();
    assert_eq!(links.len(), fates.len(), "{links:?}");
    for (anchor, fate) in &fates {
        let l = links
            .iter()
            .find(|l| l["anchor"] == anchor.as_str())
            .unwrap_or_else(|| panic!("no link N1-{anchor}"));
        assert_eq!(l["fate"], fate.as_str(), "N1-{anchor}");
        let dashed = l["dash"] != "none";
        assert_eq!(
            dashed,
            fate != "used",
            "N1-{anchor} ({fate}) dash {}",
            l["dash"]
        );
    }
    // H1's reflected range is kept, believed NLOS, and drawn so; its clean ones are not.
    let (h1, snap) = settled_on_latest(&b, &server, "H1", last_frame_t(&phase2, "H1"));
    let h_links: Vec<&Value> = snap["links"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|l| l["tag"] == "H1")
        .collect();
    let h_ranges = h1["ranges"].as_array().unwrap();
    assert_eq!(h_links.len(), h_ranges.len(), "{h_links:?}");
    for r in h_ranges {
        let anchor = r["anchor"].as_str().unwrap();
        let p = r["nlos_probability"]
            .as_f64()
            .expect("H1 reports NLOS probabilities");
        assert_eq!(r["fate"], "used", "H1-{anchor}");
        assert_eq!(p > 0.5, anchor == "A3", "H1-{anchor}: NLOS probability {p}");
        let l = h_links.iter().find(|l| l["anchor"] == anchor).unwrap();
        assert_eq!(
            l["nlos"].as_str().map(|v| v.parse::<f64>().unwrap()),
            Some(p)
        );
        assert_eq!(
            l["dash"] != "none",
            anchor == "A3",
            "H1-{anchor} dash {}",
            l["dash"]
        );
    }

    // ... and N1's 95 % ellipse is the server's covariance.
    let (a, bb) = ellipse95(&n1["cov"]);
    let e = &snap["ellipses"]["N1"];
    assert!(
        (e["a"].as_f64().unwrap() - a).abs() < 1e-9 && (e["b"].as_f64().unwrap() - bb).abs() < 1e-9,
        "ellipse {e} against ({a}, {bb})"
    );
    let (kx, _, _, _) = transform(&snap);
    assert!(
        (e["rx"].as_f64().unwrap() - a * kx).abs() < 0.5 || a * kx < 0.5,
        "ellipse drawn {} px for {a} m at {kx} px/m",
        e["rx"]
    );

    // 5. The side panel: search, follow, gateways.
    b.type_into("#tag-search", "n");
    b.wait("the search to leave N1 only", 10, |b| {
        let v = b.js(
            "return [...document.querySelectorAll('#tag-list li')].map(l => l.dataset.tag);",
            json!([]),
        );
        (v == json!(["N1"])).then_some(())
    });
    b.js(
        "const s = document.getElementById('tag-search'); s.value = ''; s.dispatchEvent(new Event('input'));",
        json!([]),
    );
    b.click("#tag-list li[data-tag='R1']");
    b.wait("R1's details", 10, |b| {
        let v = b.js(
            "return !document.getElementById('tag-detail').hidden && document.querySelectorAll('#detail-ranges tbody tr').length;",
            json!([]),
        );
        (v == json!(4)).then_some(())
    });
    b.wait("gateway G1 healthy", 15, |b| {
        let v = b.js(
            "const g = document.querySelector('#gateway-list li[data-gateway=G1]'); return g && g.dataset.health;",
            json!([]),
        );
        (v == json!("ok")).then_some(())
    });

    // 6. The geometry overlay, then the screenshot.
    b.click("#fit-view");
    b.click("#toggle-geometry");
    b.wait("the geometry overlay", 15, |b| {
        let v = b.js(
            "return document.querySelector('.geometry-image') !== null && !document.getElementById('geometry-legend').hidden;",
            json!([]),
        );
        v.as_bool().filter(|v| *v)
    });
    b.screenshot(&repo_root().join("target/test-artifacts/dashboard.png"));

    // 7. History: load R1's stored track, scrub to a row, play, export.
    let rows = b.wait("R1's track stored", 20, |_| {
        let rows = stored_track(&server, "R1");
        let last = rows.last()?["t"].as_f64()?;
        ((last - rest2["t"].as_f64()?).abs() < 1e-9).then_some(rows)
    });
    let first_t = rows[0]["t"].as_f64().unwrap();
    let last_t = rows.last().unwrap()["t"].as_f64().unwrap();
    b.js(
        "document.getElementById('history-tag').value = 'R1';
         document.getElementById('history-from').value = belfry.toLocalInput(arguments[0]);
         document.getElementById('history-to').value = belfry.toLocalInput(arguments[1]);",
        json!([first_t - 2.0, last_t + 2.0]),
    );
    b.click("#history-load");
    b.wait("the history loaded", 15, |b| {
        let v = b.js(
            "return !document.getElementById('history-controls').hidden && belfry.history.rows.length;",
            json!([]),
        );
        (v == json!(rows.len())).then_some(())
    });
    let k = rows.len() / 3;
    let row = &rows[k];
    b.js(
        "const s = document.getElementById('history-scrubber');
         s.value = arguments[0] - belfry.history.t0; s.dispatchEvent(new Event('input'));",
        json!([row["t"]]),
    );
    let snap = b.wait("the played-back marker at the row", 10, |b| {
        let snap = b.js(SNAPSHOT_JS, json!([]));
        let rt = snap["tags"]["R1@history"]["rowT"].as_f64()?;
        ((rt - row["t"].as_f64()?).abs() < 1e-6).then_some(snap)
    });
    assert!(
        snap["tags"].get("R1").is_none(),
        "the live marker is hidden in playback"
    );
    let shown = marker_metres(&snap, "R1@history");
    let stored = (row["x"].as_f64().unwrap(), row["y"].as_f64().unwrap());
    assert!(
        close(shown, stored, 0.05),
        "played back at {shown:?}, stored {stored:?}"
    );
    b.js(
        "const s = document.getElementById('history-speed'); s.value = '60'; s.dispatchEvent(new Event('change'));",
        json!([]),
    );
    b.click("#history-play");
    b.wait("playback to advance", 15, |b| {
        let snap = b.js(SNAPSHOT_JS, json!([]));
        let rt = snap["tags"]["R1@history"]["rowT"].as_f64()?;
        (rt > row["t"].as_f64()? + 1.0).then_some(())
    });
    let csv = b.js_async(
        "const done = arguments[arguments.length - 1]; belfry.exportCsv(false).then(done, e => done('error: ' + e));",
        json!([]),
    );
    let csv = csv.as_str().expect("CSV text");
    let lines: Vec<&str> = csv.lines().collect();
    assert!(lines[0].starts_with("t,x,y,z,status"), "{}", lines[0]);
    assert_eq!(lines.len(), rows.len() + 1, "one CSV line per stored row");
    let t_csv: f64 = lines[1].split(',').next().unwrap().parse().unwrap();
    assert!((t_csv - first_t).abs() < 1e-6);
    b.click("#history-live");

    no_page_errors(&b);

    // 8. The stream reconnects by itself: the server restarts on the same port.
    let http = server.http.clone();
    drop(server);
    b.wait("the page to notice the lost stream", 15, |b| {
        let v = b.js(
            "return document.getElementById('conn-status').dataset.state;",
            json!([]),
        );
        (v == json!("reconnecting")).then_some(())
    });
    let server = Server::start_with(&cfg, &["--http-listen", &http]);
    b.wait("the stream back", 30, |b| {
        let v = b.js(
            "return document.getElementById('conn-status').dataset.state;",
            json!([]),
        );
        (v == json!("live")).then_some(())
    });
    let t3 = now();
    let phase3 = frames(t0, t3 - 2.0, t3, f64::INFINITY);
    send(&server, &phase3, 3);
    let (rest3, snap3) = settled_on_latest(&b, &server, "R1", last_frame_t(&phase3, "R1"));
    let p3 = marker_metres(&snap3, "R1");
    let want3 = (rest3["x"].as_f64().unwrap(), rest3["y"].as_f64().unwrap());
    assert!(
        close(p3, want3, 0.05),
        "after the restart: {p3:?} vs {want3:?}"
    );
    // (The browser logged the refused reconnection attempts: expected here, not checked.)
    let errors = b.js("return window.__belfryErrors;", json!([]));
    assert_eq!(errors, json!([]), "the page reported errors");

    // 9. A tablet in portrait: the panel starts collapsed and opens on demand.
    drop(b);
    let tablet = Browser::start(800, 1100);
    tablet.goto(&format!("{}/?token={READ}", server.base()));
    tablet.wait("the collapsed panel", 15, |b| {
        let v = b.js(
            "return document.body.classList.contains('panel-collapsed') && document.querySelectorAll('.anchor-marker').length === 4;",
            json!([]),
        );
        v.as_bool().filter(|v| *v)
    });
    tablet.click("#panel-toggle");
    tablet.wait("the open panel", 10, |b| {
        let v = b.js(
            "const p = document.getElementById('panel').getBoundingClientRect(); return p.width > 200 && p.right <= window.innerWidth + 1;",
            json!([]),
        );
        v.as_bool().filter(|v| *v)
    });
    tablet.screenshot(&repo_root().join("target/test-artifacts/dashboard-tablet.png"));
    no_page_errors(&tablet);
    server.stop();
}

#[test]
fn floor_plan_uploads_are_checked_stored_and_survive_a_restart() {
    let dir = temp_dir("floorplan");
    let cfg = room_config(&dir);
    let server = Server::start(&cfg);
    let svg = floorplan_svg();
    let png: &[u8] = b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR\0\0\0\x01\0\0\0\x01";

    let (code, body) = http_get(&server.url("/api/v1/floorplan")).unwrap_err();
    assert_eq!(code, 404, "{body}");
    assert!(body["error"].as_str().unwrap().contains("floor plan"));
    // What the page asks: "none" without an error status the browser would log.
    let none = crate::common::agent()
        .get(&server.url("/api/v1/floorplan?optional=true"))
        .set("Authorization", &format!("Bearer {READ}"))
        .call()
        .unwrap();
    assert_eq!(none.status(), 204);
    let (code, _) = http_get(&server.url("/api/v1/floorplan?optional=maybe")).unwrap_err();
    assert_eq!(code, 400);

    // Refused, each with a JSON error naming the problem.
    // (token, bounds, Content-Type, body, status, a phrase of the error)
    type Case<'a> = (&'a str, &'a str, Option<&'a str>, Vec<u8>, u16, &'a str);
    let cases: [Case; 7] = [
        (
            READ,
            "0,0,10,8",
            Some("image/png"),
            png.to_vec(),
            403,
            "only read",
        ),
        (
            ADMIN,
            "0,0,10,8",
            Some("text/plain"),
            png.to_vec(),
            415,
            "unsupported",
        ),
        (ADMIN, "0,0,10,8", None, png.to_vec(), 415, "Content-Type"),
        (
            ADMIN,
            "0,0,10,8",
            Some("image/png"),
            svg.clone().into_bytes(),
            400,
            "declared",
        ),
        (
            ADMIN,
            "0,0,10,8",
            Some("image/png"),
            b"GIF89a....".to_vec(),
            400,
            "not a PNG",
        ),
        (
            ADMIN,
            "10,0,0,8",
            Some("image/png"),
            png.to_vec(),
            400,
            "xmin < xmax",
        ),
        (
            ADMIN,
            "0,0,10,8",
            Some("image/png"),
            // One byte over the limit (which the server states in its message).
            [png, &vec![0u8; 4 * 1024 * 1024 + 1 - png.len()]].concat(),
            413,
            "limit",
        ),
    ];
    for (token, bounds, ct, body, want, says) in cases {
        let (code, err) = put_floorplan(&server, token, bounds, ct, &body);
        assert_eq!(code, want, "{ct:?} {bounds}: {err}");
        let msg = err["error"].as_str().unwrap_or_default();
        assert!(
            msg.contains(says),
            "{ct:?} {bounds}: {msg:?} lacks {says:?}"
        );
    }
    let (code, err) = put_floorplan(&server, ADMIN, "0,0,10", Some("image/png"), png);
    assert_eq!(code, 400, "{err}");

    assert_eq!(
        put_floorplan(&server, ADMIN, "-1,-0.5,11,8.5", Some("image/png"), png).0,
        204
    );
    server.stop();

    // After a restart the same image and bounds are served.
    let server = Server::start(&cfg);
    let resp = crate::common::agent()
        .get(&server.url("/api/v1/floorplan"))
        .set("Authorization", &format!("Bearer {READ}"))
        .call()
        .expect("floor plan");
    assert_eq!(resp.content_type(), "image/png");
    assert_eq!(resp.header("x-belfry-bounds"), Some("-1,-0.5,11,8.5"));
    assert_eq!(resp.header("x-belfry-floorplan-source"), Some("api"));
    assert_eq!(resp.header("x-content-type-options"), Some("nosniff"));
    let etag = resp.header("etag").expect("an ETag").to_owned();
    let mut got = Vec::new();
    std::io::Read::read_to_end(&mut resp.into_reader(), &mut got).unwrap();
    assert_eq!(got, png);
    // The page polls with the ETag: unchanged is a bodiless 304.
    let again = crate::common::agent()
        .get(&server.url("/api/v1/floorplan?optional=true"))
        .set("Authorization", &format!("Bearer {READ}"))
        .set("If-None-Match", &etag)
        .call()
        .expect("conditional GET");
    assert_eq!(again.status(), 304);
    let stale = crate::common::agent()
        .get(&server.url("/api/v1/floorplan"))
        .set("Authorization", &format!("Bearer {READ}"))
        .set("If-None-Match", "\"api-0-0\"")
        .call()
        .expect("conditional GET");
    assert_eq!(stale.status(), 200);

    // Deleted: 404 again (no [floorplan] in this facility), then 404 for a second delete.
    let del = |token: &str| match crate::common::agent()
        .delete(&server.url("/api/v1/floorplan"))
        .set("Authorization", &format!("Bearer {token}"))
        .call()
    {
        Ok(r) => r.status(),
        Err(ureq::Error::Status(code, _)) => code,
        Err(e) => panic!("{e}"),
    };
    assert_eq!(del(READ), 403);
    assert_eq!(del(ADMIN), 204);
    assert_eq!(del(ADMIN), 404);
    assert_eq!(
        http_get(&server.url("/api/v1/floorplan")).unwrap_err().0,
        404
    );

    // The page itself needs no token.
    let page = crate::common::agent()
        .get(&server.base())
        .call()
        .expect("GET /");
    assert!(page.content_type().starts_with("text/html"));
    assert!(page.header("content-security-policy").is_some());
    assert!(page.into_string().unwrap().contains("/dashboard/app.js"));
    server.stop();
}

#[test]
fn a_configured_floor_plan_is_served_relative_to_the_facility_file() {
    let dir = temp_dir("floorplan-config");
    let cfg = room_config(&dir);
    std::fs::create_dir_all(dir.join("plans")).unwrap();
    std::fs::write(dir.join("plans/room.svg"), floorplan_svg()).unwrap();
    let mut text = std::fs::read_to_string(&cfg).unwrap();
    text.push_str("\n[floorplan]\nimage = \"plans/room.svg\"\nbounds_m = [0.0, 0.0, 10.0, 8.0]\n");
    std::fs::write(&cfg, text).unwrap();
    let server = Server::start(&cfg);
    let resp = crate::common::agent()
        .get(&server.url("/api/v1/floorplan"))
        .set("Authorization", &format!("Bearer {READ}"))
        .call()
        .expect("floor plan");
    assert_eq!(resp.content_type(), "image/svg+xml");
    assert_eq!(resp.header("x-belfry-floorplan-source"), Some("config"));
    assert_eq!(resp.header("x-belfry-bounds"), Some("0,0,10,8"));
    assert!(
        resp.header("content-security-policy")
            .is_some_and(|c| c.contains("default-src 'none'"))
    );
    assert_eq!(resp.into_string().unwrap(), floorplan_svg());
    server.stop();
}
