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
pub(crate) struct Browser {
    driver: Child,
    /// `http://127.0.0.1:PORT/session/ID`.
    session: String,
    profile: PathBuf,
}

impl Browser {
    pub(crate) fn start(width: u32, height: u32) -> Browser {
        Browser::start_in(width, height, None)
    }

    /// A browser whose clock is in time zone `tz` (an IANA name: `TZ` of the browser
    /// process) and whose language is US English, when given.
    pub(crate) fn start_in(width: u32, height: u32, tz: Option<&str>) -> Browser {
        let mut cmd = Command::new("chromedriver");
        let mut extra = Vec::new();
        if let Some(tz) = tz {
            cmd.env("TZ", tz);
            extra.push("--lang=en-US".to_owned());
        }
        let mut driver = cmd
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
        let mut args: Vec<String> = [
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--disable-dev-shm-usage",
        ]
        .map(str::to_owned)
        .into();
        args.push(format!("--window-size={width},{height}"));
        args.push(format!("--user-data-dir={}", profile.display()));
        args.extend(extra);
        let caps = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:loggingPrefs": {"browser": "ALL"},
            "goog:chromeOptions": {
                "binary": "/usr/bin/chromium",
                "args": args,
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

    pub(crate) fn goto(&self, url: &str) {
        self.cmd("POST", "/url", Some(json!({ "url": url })));
    }

    /// Runs `script` (a function body; `arguments[i]` are `args`) and returns its value.
    pub(crate) fn js(&self, script: &str, args: Value) -> Value {
        self.cmd(
            "POST",
            "/execute/sync",
            Some(json!({"script": script, "args": args})),
        )
    }

    /// Runs `script` whose last argument is the callback to call with the result.
    pub(crate) fn js_async(&self, script: &str, args: Value) -> Value {
        self.cmd(
            "POST",
            "/execute/async",
            Some(json!({"script": script, "args": args})),
        )
    }

    pub(crate) fn element(&self, css: &str) -> String {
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
    pub(crate) fn click(&self, css: &str) {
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

    pub(crate) fn type_into(&self, css: &str, text: &str) {
        let id = self.element(css);
        self.cmd(
            "POST",
            &format!("/element/{id}/value"),
            Some(json!({ "text": text })),
        );
    }

    /// Clears a text field.
    fn clear(&self, css: &str) {
        let id = self.element(css);
        self.cmd("POST", &format!("/element/{id}/clear"), Some(json!({})));
    }

    /// Mouse clicks (`clicks` in a row, 2 for a double-click) at a point of the viewport,
    /// CSS pixels, as a user's mouse makes them (pointer, mouse and click events).
    pub(crate) fn click_at(&self, x: i64, y: i64, clicks: usize) {
        let mut actions = vec![
            json!({"type": "pointerMove", "x": x, "y": y, "origin": "viewport", "duration": 0}),
        ];
        for _ in 0..clicks {
            actions.push(json!({"type": "pointerDown", "button": 0}));
            actions.push(json!({"type": "pointerUp", "button": 0}));
        }
        self.cmd(
            "POST",
            "/actions",
            Some(json!({"actions": [{
                "type": "pointer", "id": "mouse", "parameters": {"pointerType": "mouse"},
                "actions": actions,
            }]})),
        );
        self.cmd("DELETE", "/actions", None);
    }

    /// A drag by `pointer` (`mouse` or `touch`): press at `from` (viewport CSS pixels),
    /// move by `by` in four steps, release there.
    fn drag(&self, pointer: &str, from: (i64, i64), by: (i64, i64)) {
        let mut actions = vec![
            json!({"type": "pointerMove", "x": from.0, "y": from.1, "origin": "viewport", "duration": 0}),
            json!({"type": "pointerDown", "button": 0}),
        ];
        for k in 1..=4 {
            actions.push(json!({"type": "pointerMove", "x": from.0 + by.0 * k / 4,
                "y": from.1 + by.1 * k / 4, "origin": "viewport", "duration": 0}));
        }
        actions.push(json!({"type": "pointerUp", "button": 0}));
        self.cmd(
            "POST",
            "/actions",
            Some(json!({"actions": [{
                "type": "pointer", "id": pointer, "parameters": {"pointerType": pointer},
                "actions": actions,
            }]})),
        );
        self.cmd("DELETE", "/actions", None);
    }

    /// Presses and releases one key (a WebDriver key code such as `\u{E00C}`, Escape).
    fn press_key(&self, key: &str) {
        self.cmd(
            "POST",
            "/actions",
            Some(json!({"actions": [{
                "type": "key", "id": "keyboard",
                "actions": [{"type": "keyDown", "value": key}, {"type": "keyUp", "value": key}],
            }]})),
        );
        self.cmd("DELETE", "/actions", None);
    }

    pub(crate) fn screenshot(&self, path: &Path) {
        let b64 = self.cmd("GET", "/screenshot", None);
        let png = base64::engine::general_purpose::STANDARD
            .decode(b64.as_str().expect("base64 screenshot"))
            .expect("screenshot decodes");
        std::fs::create_dir_all(path.parent().expect("dir")).expect("artifact dir");
        std::fs::write(path, png).expect("write screenshot");
    }

    /// The browser's console since the last call (chromedriver's log: also network errors,
    /// CSP violations and script errors the page's own hooks cannot see).
    pub(crate) fn console(&self) -> Vec<Value> {
        self.cmd("POST", "/se/log", Some(json!({"type": "browser"})))
            .as_array()
            .cloned()
            .unwrap_or_default()
    }

    /// Polls `f` until it returns `Some`, or panics after `secs` naming `what`.
    pub(crate) fn wait<T>(
        &self,
        what: &str,
        secs: u64,
        mut f: impl FnMut(&Browser) -> Option<T>,
    ) -> T {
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

/// `n` tags `C000`.. standing on a 4 cm grid of 20 columns from (8.6, 1.2): two epochs at
/// `t` and `t + 0.5` of exact ranges (a crowd in a corner of the room).
fn crowd_frames(t: f64, n: usize) -> Vec<Frame> {
    let anchors = ROOM.anchors();
    let mut out = Vec::new();
    for dt in [0.0, 0.5] {
        for k in 0..n {
            let (x, y) = (8.6 + (k % 20) as f64 * 0.04, 1.2 + (k / 20) as f64 * 0.04);
            for a in &anchors {
                let [ax, ay, _] = a.position;
                let d = ((x - ax).powi(2) + (y - ay).powi(2)).sqrt();
                let line = format!(
                    r#"{{"type":"range","t":{},"tag":"C{k:03}","anchor":"{}","distance_m":{d}}}"#,
                    t + dt,
                    a.id
                );
                out.push(Frame::from_json(&line).expect("frame"));
            }
        }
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

/// The layout on a tablet: the map's share of the height, the visible controls smaller
/// than a 32 px tap target, the elements that scroll on their own.
const TABLET_JS: &str = r#"
const small = [];
for (const el of document.querySelectorAll('#topbar button, #topbar .toggle, #topbar select, #panel button, #panel select, #panel input:not([type=checkbox]), #panel .toggle, #tag-list li')) {
  const r = el.getBoundingClientRect();
  if (r.width === 0 || r.height === 0 || el.closest('[hidden]')) continue;
  if (r.height < 32 || r.width < 32) small.push(`${el.id || el.className || el.tagName} ${Math.round(r.width)}x${Math.round(r.height)}`);
}
const scrollers = [];
for (const el of document.querySelectorAll('body *')) {
  const s = getComputedStyle(el);
  if ((s.overflowY === 'auto' || s.overflowY === 'scroll') && el.scrollHeight > el.clientHeight + 1) scrollers.push(el.id || el.className || el.tagName);
}
const m = document.getElementById('map-wrap').getBoundingClientRect();
return { map_share: m.height / window.innerHeight, small, scrollers };
"#;

/// Rendered centres (CSS pixels) of the anchors and of the tag markers, with the markers'
/// data, the links and the ellipses.
const SNAPSHOT_JS: &str = r#"
const out = { anchors: {}, tags: {}, links: [], ellipses: {}, labels: {}, clusters: [] };
for (const a of document.querySelectorAll('.anchor-marker')) {
  // The marker is a triangle around the anchor (apex r above it, base 0.8 r below, 2 r wide):
  // the anchor is at its vertices' mean x and half its width below its apex.
  const p = a.points; const r = a.ownerSVGElement.getBoundingClientRect();
  const xs = [], ys = []; for (let i = 0; i < p.numberOfItems; i++) { xs.push(p.getItem(i).x); ys.push(p.getItem(i).y); }
  const half = (Math.max(...xs) - Math.min(...xs)) / 2;
  out.anchors[a.dataset.anchor] = { c: [r.left + xs.reduce((s, v) => s + v, 0) / xs.length, r.top + Math.min(...ys) + half], health: a.dataset.health };
}
// The tags are drawn on the canvas: what the last frame drew (page pixels, metres), the
// canvas's colour at each marker's centre, its links and ellipses.
const d = belfry.drawn();
for (const [k, m] of Object.entries(d.markers)) {
  out.tags[k] = { c: m.c, x: m.x, y: m.y, tx: m.tx, ty: m.ty, t: m.t, rowT: m.rowT, status: m.status,
    fill: m.fill, painted: m.painted, shape: m.shape, trail: m.trail };
  if (m.ellipse && !k.endsWith('@history')) out.ellipses[k] = m.ellipse;
}
out.links = d.links.filter((l) => !l.history);
out.labels = d.labels;
out.clusters = d.clusters;
out.k = d.k;
return out;
"#;

/// The map's transform as rendered: pixels per metre and the pixel of the origin, from the
/// rendered anchors A1 (0, 0) and A3 (10, 8). Screen y grows downwards.
fn transform(snap: &Value) -> (f64, f64, f64, f64) {
    transform_via(snap, (10.0, 8.0))
}

/// The same, with A1 at (0, 0) and A3 at `a3` metres.
fn transform_via(snap: &Value, a3: (f64, f64)) -> (f64, f64, f64, f64) {
    let c1 = &snap["anchors"]["A1"]["c"];
    let c3 = &snap["anchors"]["A3"]["c"];
    let (x1, y1) = (c1[0].as_f64().unwrap(), c1[1].as_f64().unwrap());
    let (x3, y3) = (c3[0].as_f64().unwrap(), c3[1].as_f64().unwrap());
    let kx = (x3 - x1) / a3.0;
    let ky = (y1 - y3) / a3.1;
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

    // Drawn on the canvas: its centre is painted in the fill of its status (ok: #1f6feb).
    assert_eq!(snap1["tags"]["R1"]["status"], rest1["status"]);
    if rest1["status"] == "ok" {
        assert_eq!(
            snap1["tags"]["R1"]["painted"],
            json!([31, 111, 235, 255]),
            "R1's centre"
        );
    }

    // Never an older position over a newer one: messages older than the one shown (with a
    // covariance and without) are counted and change nothing.
    let older_before = b.js("return belfry.perf.raw.older;", json!([]));
    for cov in [rest1["cov"].clone(), Value::Null] {
        let mut old = rest1.clone();
        old["t"] = json!(rest1["t"].as_f64().unwrap() - 5.0);
        old["x"] = json!(rest1["x"].as_f64().unwrap() + 3.0);
        old["y"] = json!(rest1["y"].as_f64().unwrap() + 2.0);
        old["cov"] = cov;
        b.js(
            "belfry.onMessage(arguments[0]); belfry.redraw();",
            json!([old.to_string()]),
        );
    }
    let frame0 = b.js("return belfry.drawn().frame;", json!([]));
    let snap = b.wait("a frame after the older messages", 10, |b| {
        b.js("belfry.redraw();", json!([]));
        let snap = b.js(SNAPSHOT_JS, json!([]));
        let f = b.js("return belfry.drawn().frame;", json!([]));
        (f.as_u64()? > frame0.as_u64()? + 1).then_some(snap)
    });
    let m = &snap["tags"]["R1"];
    assert_eq!(
        m["t"], rest1["t"],
        "an older message replaced R1's estimate"
    );
    assert!(
        close(marker_metres(&snap, "R1"), want1, 0.05),
        "an older message moved R1: {m}"
    );
    assert_eq!(
        b.js("return belfry.perf.raw.older;", json!([])).as_u64(),
        older_before.as_u64().map(|n| n + 2)
    );

    // Labels: at this zoom the three tags are metres apart and every label is drawn; zoomed
    // out to ~2 px/m every label overlaps the others, so only the first in order (by id,
    // none selected: H1) is drawn, and no two drawn labels overlap.
    for id in ["R1", "N1", "H1"] {
        assert_eq!(
            snap["labels"][id]["shown"], true,
            "{id}'s label: {}",
            snap["labels"]
        );
    }
    assert_eq!(
        snap["tags"]["R1"]["trail"],
        json!(7),
        "short trails: 6 estimates and the marker"
    );
    let k = b.js("return belfry.view.k;", json!([])).as_f64().unwrap();
    b.js(
        "const m = document.getElementById('map'); const r = m.getBoundingClientRect();
         m.dispatchEvent(new WheelEvent('wheel', { deltaY: arguments[0], clientX: r.left + r.width / 2,
           clientY: r.top + r.height / 2, bubbles: true, cancelable: true }));",
        json!([(k / 2.0).ln() / 0.0015]),
    );
    let labels = b.wait("the zoomed-out labels", 10, |b| {
        let snap = b.js(SNAPSHOT_JS, json!([]));
        let k = snap["k"].as_f64()?;
        ((k - 2.0).abs() < 1e-6 && snap["tags"].as_object()?.len() == 3)
            .then_some(snap["labels"].clone())
    });
    let shown: Vec<&str> = ["H1", "N1", "R1"]
        .into_iter()
        .filter(|id| labels[*id]["shown"] == true)
        .collect();
    assert_eq!(shown, ["H1"], "zoomed out: {labels}");
    let rect = |id: &str| -> [f64; 4] {
        let r = labels[id]["rect"].as_array().unwrap();
        [0, 1, 2, 3].map(|i| r[i].as_f64().unwrap())
    };
    let overlap = |a: [f64; 4], b: [f64; 4]| {
        a[0] < b[0] + b[2] && b[0] < a[0] + a[2] && a[1] < b[1] + b[3] && b[1] < a[1] + a[3]
    };
    for id in ["N1", "R1"] {
        assert!(
            overlap(rect(id), rect("H1")),
            "{id}'s label would not overlap H1's: {labels}"
        );
    }
    // Long trails: every estimate kept (R1 has had more than 6).
    b.click("#toggle-trails");
    b.click("#fit-view");
    b.wait("long trails", 10, |b| {
        let snap = b.js(SNAPSHOT_JS, json!([]));
        (snap["tags"]["R1"]["trail"].as_u64()? > 7).then_some(())
    });
    b.click("#toggle-trails");

    // The header's summary counts what GET /api/v1/tags says.
    b.wait("the status summary", 15, |b| {
        let tags = http_get(&server.url("/api/v1/tags")).ok()?;
        let tags = tags.as_array()?;
        let sum = b.js(
            "const s = document.getElementById('summary'); const out = { total: +s.dataset.total };
             for (const b of s.querySelectorAll('[data-status]')) out[b.dataset.status] = +b.dataset.count;
             return out;",
            json!([]),
        );
        let mut want = json!({"total": tags.len(), "ok": 0, "dead_reckoning": 0, "degraded": 0, "lost": 0});
        for t in tags {
            let s = t["status"].as_str()?;
            want[s] = json!(want[s].as_u64()? + 1);
        }
        (sum == want).then_some(())
    });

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

    // A click on a marker of the canvas selects its tag (the detail shows it).
    let snap = b.js(SNAPSHOT_JS, json!([]));
    let c = &snap["tags"]["N1"]["c"];
    let clicks_before = b.js("return belfry.perf.raw.clicks.length;", json!([]));
    b.click_at(
        c[0].as_f64().unwrap().round() as i64,
        c[1].as_f64().unwrap().round() as i64,
        1,
    );
    b.wait("N1 selected by a click on the map", 10, |b| {
        let v = b.js(
            "return belfry.state.selected === 'N1' && !document.getElementById('tag-detail').hidden
               && document.getElementById('detail-id').textContent;",
            json!([]),
        );
        (v == json!("N1")).then_some(())
    });
    b.wait("the click timed", 10, |b| {
        let n = b.js("return belfry.perf.raw.clicks.length;", json!([]));
        (n.as_u64()? > clicks_before.as_u64()?).then_some(())
    });
    // The status filter: the map and the list show exactly the tags of that status.
    let tags = http_get(&server.url("/api/v1/tags")).unwrap();
    let status = tags[0]["status"].as_str().unwrap().to_owned();
    let mut want: Vec<String> = tags
        .as_array()
        .unwrap()
        .iter()
        .filter(|t| t["status"] == status.as_str())
        .map(|t| t["id"].as_str().unwrap().to_owned())
        .collect();
    want.sort();
    b.js(
        "const s = document.getElementById('filter-status'); s.value = arguments[0]; s.dispatchEvent(new Event('change'));",
        json!([status]),
    );
    b.wait("the filtered map and list", 10, |b| {
        let v = b.js(
            "const d = belfry.drawn(); return { map: Object.keys(d.markers).sort(),
               list: [...document.querySelectorAll('#tag-list li')].map(l => l.dataset.tag) };",
            json!([]),
        );
        (v["map"] == json!(want) && v["list"] == json!(want)).then_some(())
    });
    b.js(
        "const s = document.getElementById('filter-status'); s.value = 'lost'; s.dispatchEvent(new Event('change'));",
        json!([]),
    );
    if status != "lost" {
        b.wait("no lost tag shown", 10, |b| {
            let v = b.js(
                "return Object.keys(belfry.drawn().markers).length;",
                json!([]),
            );
            (v == json!(0)).then_some(())
        });
    }
    b.js(
        "const s = document.getElementById('filter-status'); s.value = ''; s.dispatchEvent(new Event('change'));",
        json!([]),
    );
    b.click("#tag-list li[data-tag='R1']");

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
    // The badge, the detail, the list, the summary and the clock say what is shown: the
    // playback (R1 is selected), the stored row's values, not the live ones.
    let sync = b.js(
        "const d = document.getElementById('tag-detail'); const f = (k) => d.querySelector(`dd[data-field='${k}']`);
         const c = document.getElementById('clock');
         return { badge: document.getElementById('conn-status').dataset.state,
           text: document.getElementById('conn-status').textContent, source: d.dataset.source, t: +d.dataset.t,
           position: f('position') && f('position').textContent, status: f('status') && f('status').textContent,
           list: [...document.querySelectorAll('#tag-list li')].map(l => l.dataset.tag),
           total: +document.getElementById('summary').dataset.total, clockMode: c.dataset.mode, clockT: +c.dataset.t };",
        json!([]),
    );
    assert_eq!(sync["badge"], "playback", "{sync}");
    assert_eq!(sync["text"], "playback", "{sync}");
    assert_eq!(sync["source"], "playback", "{sync}");
    assert!(
        (sync["t"].as_f64().unwrap() - row["t"].as_f64().unwrap()).abs() < 1e-6,
        "{sync}"
    );
    assert_eq!(
        sync["position"],
        format!(
            "{:.2}, {:.2}, {:.2} m",
            row["x"].as_f64().unwrap(),
            row["y"].as_f64().unwrap(),
            row["z"].as_f64().unwrap()
        ),
        "{sync}"
    );
    assert_eq!(sync["status"], row["status"], "{sync}");
    // (The list is virtualised: its rows are in the page when the panel shows them.)
    b.js("document.getElementById('panel').scrollTop = 0;", json!([]));
    b.wait("the list of the playback", 10, |b| {
        let v = b.js(
            "return [...document.querySelectorAll('#tag-list li')].map(l => l.dataset.tag);",
            json!([]),
        );
        (v == json!(["R1"])).then_some(())
    });
    assert_eq!(sync["total"], 1, "{sync}");
    assert_eq!(sync["clockMode"], "history", "{sync}");
    assert_eq!(
        sync["clockT"].as_f64().unwrap(),
        row["t"].as_f64().unwrap().floor(),
        "{sync}"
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
    b.wait("the live badge back", 10, |b| {
        let v = b.js(
            "return document.getElementById('conn-status').dataset.state;",
            json!([]),
        );
        (v == json!("live")).then_some(())
    });

    // All tags played back together, exported in one file.
    let n1_rows = stored_track(&server, "N1");
    let h1_rows = stored_track(&server, "H1");
    b.js(
        "document.getElementById('history-tag').value = '*';",
        json!([]),
    );
    b.click("#history-load");
    b.wait("every tag played back", 15, |b| {
        let v = b.js(
            "belfry.redraw(); return belfry.history.recs.map(r => r.id + ':' + r.rows.length).sort();",
            json!([]),
        );
        let want = json!([
            format!("H1:{}", h1_rows.len()),
            format!("N1:{}", n1_rows.len()),
            format!("R1:{}", rows.len())
        ]);
        (v == want).then_some(())
    });
    b.js(
        "const s = document.getElementById('history-scrubber');
         s.value = s.max; s.dispatchEvent(new Event('input'));",
        json!([]),
    );
    let snap = b.wait("the played-back markers", 10, |b| {
        let snap = b.js(SNAPSHOT_JS, json!([]));
        let all = ["R1", "N1", "H1"]
            .iter()
            .all(|id| snap["tags"][format!("{id}@history")].is_object());
        all.then_some(snap)
    });
    let n1_last = n1_rows.last().unwrap();
    assert!(close(
        marker_metres(&snap, "N1@history"),
        (
            n1_last["x"].as_f64().unwrap(),
            n1_last["y"].as_f64().unwrap()
        ),
        0.05
    ));
    let csv = b.js_async(
        "const done = arguments[arguments.length - 1]; belfry.exportCsv(false).then(done, e => done('error: ' + e));",
        json!([]),
    );
    let csv = csv.as_str().expect("CSV text");
    let lines: Vec<&str> = csv.lines().collect();
    assert!(lines[0].starts_with("tag,t,x,y,z,status"), "{}", lines[0]);
    assert_eq!(
        lines.len(),
        rows.len() + n1_rows.len() + h1_rows.len() + 1,
        "one line per stored row of each"
    );
    assert_eq!(
        lines.iter().filter(|l| l.starts_with("N1,")).count(),
        n1_rows.len()
    );
    // The presence heat map of the period: each stored row counts the time to the tag's
    // next row (at most 5 s) in its cell; N1 stood still, so its cell holds most of its time.
    let capped = |rows: &[Value]| -> f64 {
        rows.windows(2)
            .map(|w| (w[1]["t"].as_f64().unwrap() - w[0]["t"].as_f64().unwrap()).min(5.0))
            .sum()
    };
    let want_total = capped(&rows) + capped(&n1_rows) + capped(&h1_rows);
    b.click("#toggle-presence");
    let p = b.wait("the presence heat map", 10, |b| {
        let p = b.js(
            "return document.querySelector('.presence-image') && belfry.presenceAt(arguments[0], arguments[1]);",
            json!([n1_rows[0]["x"], n1_rows[0]["y"]]),
        );
        p.is_object().then_some(p)
    });
    assert!(
        (p["total"].as_f64().unwrap() - want_total).abs() < 1e-6,
        "{p} against {want_total} s"
    );
    assert!(p["s"].as_f64().unwrap() >= 0.5 * capped(&n1_rows), "{p}");
    assert!(p["s"].as_f64().unwrap() <= capped(&n1_rows) + 1e-6, "{p}");
    b.click("#toggle-presence");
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

    // The server telling the page it dropped messages for it: the badge says so.
    b.js(
        "belfry.onMessage(JSON.stringify({ type: 'lagged', dropped: 5 }));",
        json!([]),
    );
    let badge = b.js(
        "const e = document.getElementById('conn-status'); return [e.dataset.state, e.textContent];",
        json!([]),
    );
    assert_eq!(badge, json!(["dropping", "dropping (5 dropped)"]));

    // 8b. A crowd of 200 more tags: clustered when zoomed out, a cluster tapped zooms in; the
    // tag list is virtualised (only the rows near the panel's visible part are in the page).
    let crowd = 200;
    send(&server, &crowd_frames(now() - 1.0, crowd), 4);
    let total = crowd + 3;
    let snap = b.wait("the crowd clustered", 30, |b| {
        b.js("belfry.redraw();", json!([]));
        let snap = b.js(SNAPSHOT_JS, json!([]));
        let n = b.js("return belfry.state.tags.size;", json!([]));
        let clusters = snap["clusters"].as_array()?;
        let in_clusters: u64 = clusters.iter().map(|c| c["n"].as_u64().unwrap()).sum();
        let singles = snap["tags"].as_object()?.len() as u64;
        (n == json!(total) && !clusters.is_empty() && in_clusters + singles == total as u64)
            .then_some(snap)
    });
    for c in snap["clusters"].as_array().unwrap() {
        assert!(
            c["n"].as_u64().unwrap() >= 6,
            "a cluster of fewer than 6: {c}"
        );
        for id in c["ids"].as_array().unwrap() {
            assert!(id.as_str().unwrap().starts_with('C'), "{id} clustered: {c}");
        }
    }
    // No label is drawn over a cluster's disc (labels' rects and the discs: canvas pixels).
    for (id, l) in snap["labels"].as_object().unwrap() {
        if l["shown"] != true {
            continue;
        }
        let r: Vec<f64> = l["rect"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        for c in snap["clusters"].as_array().unwrap() {
            let (cx, cy, cr) = (
                c["px"].as_f64().unwrap(),
                c["py"].as_f64().unwrap(),
                c["r"].as_f64().unwrap(),
            );
            let apart = r[0] >= cx + cr
                || cx - cr >= r[0] + r[2]
                || r[1] >= cy + cr
                || cy - cr >= r[1] + r[3];
            assert!(apart, "{id}'s label {r:?} over the cluster {c}");
        }
    }
    let c = snap["clusters"][0]["c"].clone();
    let k0 = b.js("return belfry.view.k;", json!([])).as_f64().unwrap();
    b.click_at(
        c[0].as_f64().unwrap().round() as i64,
        c[1].as_f64().unwrap().round() as i64,
        1,
    );
    b.wait("a tapped cluster zooms in", 10, |b| {
        let k = b.js("return belfry.view.k;", json!([])).as_f64()?;
        ((k / k0 - 2.0).abs() < 1e-9).then_some(())
    });
    b.click("#fit-view");
    b.js("document.getElementById('panel').scrollTop = 0;", json!([]));
    let list = b.wait("the virtualised list", 10, |b| {
        let v = b.js(
            "const ul = document.getElementById('tag-list');
             return { rows: ul.querySelectorAll('li').length, height: ul.getBoundingClientRect().height,
               count: document.getElementById('tag-count').textContent,
               first: ul.querySelector('li') && ul.querySelector('li').dataset.tag };",
            json!([]),
        );
        (v["count"] == json!(total.to_string()) && v["first"] == "C000").then_some(v)
    });
    assert!(list["rows"].as_u64().unwrap() < total as u64 / 2, "{list}");
    assert!(
        (list["height"].as_f64().unwrap() - (total * 34) as f64).abs() < 1.0,
        "{list}"
    );
    assert_eq!(list["first"], "C000", "{list}");
    // Scrolled to the list's end, the last tags by id are in the page, the first not.
    b.js(
        "const p = document.getElementById('panel'); const ul = document.getElementById('tag-list');
         p.scrollTop += ul.getBoundingClientRect().bottom - p.getBoundingClientRect().bottom;",
        json!([]),
    );
    b.wait("the list's end after scrolling", 10, |b| {
        let v = b.js(
            "return [...document.querySelectorAll('#tag-list li')].map(l => l.dataset.tag);",
            json!([]),
        );
        let ids = v.as_array()?;
        (ids.iter().any(|i| i == "R1") && !ids.iter().any(|i| i == "C000")).then_some(())
    });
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
    // The map takes at least 70 % of the height; every control is a 32 px tap target; the
    // panel is the one scroll area.
    let layout = tablet.js(TABLET_JS, json!([]));
    assert!(layout["map_share"].as_f64().unwrap() >= 0.7, "{layout}");
    assert_eq!(layout["small"], json!([]), "controls under 32 px: {layout}");
    assert_eq!(layout["scrollers"], json!(["panel"]), "{layout}");
    tablet.screenshot(&repo_root().join("target/test-artifacts/dashboard-tablet.png"));
    no_page_errors(&tablet);
    drop(tablet);

    // 10. A tablet in landscape (1180 x 820): the panel beside the map, the same checks.
    let tablet = Browser::start(1180, 820);
    tablet.goto(&format!("{}/?token={READ}", server.base()));
    tablet.wait("the open panel beside the map", 15, |b| {
        let v = b.js(
            "return !document.body.classList.contains('panel-collapsed') && document.querySelectorAll('.anchor-marker').length === 4
               && document.querySelectorAll('#tag-list li').length > 0;",
            json!([]),
        );
        v.as_bool().filter(|v| *v)
    });
    let layout = tablet.js(TABLET_JS, json!([]));
    assert!(layout["map_share"].as_f64().unwrap() >= 0.7, "{layout}");
    assert_eq!(layout["small"], json!([]), "controls under 32 px: {layout}");
    assert_eq!(layout["scrollers"], json!(["panel"]), "{layout}");
    tablet.screenshot(&repo_root().join("target/test-artifacts/dashboard-tablet-landscape.png"));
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

// -------------------------------------------------------------------------------------------
// Zones and events

/// The zones as drawn (their vertices in CSS pixels of the viewport, fill, count, label),
/// the zone list, the events panel's rows and whether the editing controls can be seen.
const ZONES_JS: &str = r#"
const svg = document.getElementById('map').getBoundingClientRect();
const seen = (el) => Boolean(el) && el.getClientRects().length > 0;
const out = { zones: {}, list: {}, events: [], editable: false, access: belfry.state.access,
  ready: belfry.zones.state.ready, fetches: belfry.zones.state.fetches, draft: [] };
for (const g of document.querySelectorAll('#layer-zones g.zone')) {
  const p = g.querySelector('polygon').points;
  const pts = [];
  for (let i = 0; i < p.numberOfItems; i++) pts.push([svg.left + p.getItem(i).x, svg.top + p.getItem(i).y]);
  out.zones[g.dataset.zone] = { pts, count: +g.dataset.count, fill: g.querySelector('polygon').getAttribute('fill'),
    label: g.querySelector('.zone-label').textContent, countText: g.querySelector('.zone-count').textContent,
    selected: g.classList.contains('selected') };
}
for (const li of document.querySelectorAll('#zone-list li')) {
  out.list[li.dataset.zone] = { name: li.querySelector('.name').textContent, count: +li.querySelector('.info').dataset.count };
}
for (const li of document.querySelectorAll('#event-list li')) {
  out.events.push({ t: +li.dataset.t, kind: li.dataset.kind, tag: li.dataset.tag || null, zone: li.dataset.zone || null,
    via: li.dataset.via, time: li.querySelector('.ev-time').textContent, who: li.querySelector('.ev-tag').textContent,
    where: li.querySelector('.ev-zone').textContent });
}
out.editable = [...document.querySelectorAll('#zone-new, #zone-editor, #zone-editor button, #zone-editor input')].some(seen);
out.newZoneButton = seen(document.getElementById('zone-new'));
out.editor = seen(document.getElementById('zone-editor'));
out.error = seen(document.getElementById('zone-error')) ? document.getElementById('zone-error').textContent : null;
for (const c of document.querySelectorAll('#layer-draft .zone-vertex')) out.draft.push([+c.dataset.xM, +c.dataset.yM]);
// The zones are a layer of the SVG; the tags are on the canvas that follows it (over it).
out.zonesUnderTags = document.getElementById('layer-zones').closest('svg').id === 'map'
  && Boolean(document.getElementById('map').compareDocumentPosition(
    document.getElementById('map-canvas')) & Node.DOCUMENT_POSITION_FOLLOWING)
  && getComputedStyle(document.getElementById('map-canvas')).position === 'absolute';
return out;
"#;

/// The shape editor's handles: each corner's (`i`, its centre in viewport pixels, its place
/// in metres) and each edge middle's, the element at a corner's pixel, and how many zone
/// editing controls (fields, **edit shape**, handles) can be seen.
const HANDLES_JS: &str = r#"
const centre = (el) => { const r = el.getBoundingClientRect(); return [r.left + r.width / 2, r.top + r.height / 2]; };
const seen = (el) => el.getClientRects().length > 0;
const out = {
  corners: [...document.querySelectorAll('#layer-draft .zone-handle')].map((el) => ({ i: +el.dataset.i, c: centre(el), m: [+el.dataset.xM, +el.dataset.yM] })),
  mids: [...document.querySelectorAll('#layer-draft .zone-mid')].map((el) => ({ edge: +el.dataset.edge, c: centre(el) })),
  controls: [...document.querySelectorAll('#zone-props, #zone-props input, #zone-shape, .zone-handle, .zone-mid')].filter(seen).length,
};
out.corners.sort((a, b) => a.i - b.i);
out.mids.sort((a, b) => a.edge - b.edge);
return out;
"#;

/// The element at a viewport pixel: its class and `data-i`.
const AT_JS: &str = r#"
const e = document.elementFromPoint(arguments[0], arguments[1]);
return e ? { class: e.getAttribute('class'), i: e.dataset ? e.dataset.i : null } : null;
"#;

/// A viewport pixel (whole pixels, as a mouse has them) of a handle's centre.
fn px_of(c: &Value) -> (i64, i64) {
    (
        c[0].as_f64().unwrap().round() as i64,
        c[1].as_f64().unwrap().round() as i64,
    )
}

/// A zone's polygon as pairs.
fn polygon_of(z: &Value) -> Vec<(f64, f64)> {
    z["polygon"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p[0].as_f64().unwrap(), p[1].as_f64().unwrap()))
        .collect()
}

/// A request with a JSON body (or none) and a token: the status, the JSON answer (null when
/// there is none) and the `X-Belfry-Access` header.
fn http(method: &str, url: &str, token: &str, body: Option<Value>) -> (u16, Value, Option<String>) {
    let req = crate::common::agent()
        .request(method, url)
        .set("Authorization", &format!("Bearer {token}"))
        .timeout(Duration::from_secs(10));
    let resp = match body {
        Some(b) => req.send_json(b),
        None => req.call(),
    };
    match resp {
        Ok(r) | Err(ureq::Error::Status(_, r)) => {
            let access = r.header("x-belfry-access").map(str::to_owned);
            (r.status(), r.into_json().unwrap_or(Value::Null), access)
        }
        Err(e) => panic!("{method} {url}: {e}"),
    }
}

/// Every stored event (all pages, oldest first).
fn stored_events(s: &Server) -> Vec<Value> {
    let mut out = Vec::new();
    let mut after: Option<i64> = None;
    loop {
        let mut url = s.url("/api/v1/events?limit=1000");
        if let Some(a) = after {
            url.push_str(&format!("&after={a}"));
        }
        let page = http_get(&url).expect("events");
        out.extend(page["events"].as_array().expect("events").iter().cloned());
        match page.get("next").and_then(Value::as_i64) {
            Some(n) => after = Some(n),
            None => return out,
        }
    }
}

/// An event as the panel lists it: time, kind, tag, zone.
type Row = (f64, String, Option<String>, Option<String>);

fn row_of(e: &Value) -> Row {
    let s = |k: &str| e[k].as_str().filter(|v| !v.is_empty()).map(str::to_owned);
    (
        e["t"].as_f64().unwrap(),
        s("kind").unwrap(),
        s("tag"),
        s("zone"),
    )
}

/// The stored events of `kinds` (all when empty) as the panel should list them: newest
/// first (ties in stored order, reversed, as the panel cannot tell them apart: both sides are
/// sorted by kind and zone within a time).
fn expected_rows(stored: &[Value], kinds: &[&str]) -> Vec<Row> {
    let mut rows: Vec<Row> = stored
        .iter()
        .filter(|e| kinds.is_empty() || kinds.contains(&e["kind"].as_str().unwrap()))
        .map(row_of)
        .collect();
    sort_rows(&mut rows);
    rows
}

fn sort_rows(rows: &mut [Row]) {
    rows.sort_by(|a, b| {
        b.0.total_cmp(&a.0)
            .then_with(|| a.1.cmp(&b.1))
            .then_with(|| a.3.cmp(&b.3))
    });
}

fn panel_rows(snap: &Value) -> Vec<Row> {
    let mut rows: Vec<Row> = snap["events"]
        .as_array()
        .unwrap()
        .iter()
        .map(row_of)
        .collect();
    let times: Vec<f64> = rows.iter().map(|r| r.0).collect();
    assert!(
        times.windows(2).all(|w| w[0] >= w[1]),
        "the panel is newest first: {times:?}"
    );
    sort_rows(&mut rows);
    rows
}

/// Tags inside each zone by the stored events: per (tag, zone) the latest of `enter`,
/// `dwell` (inside) and `exit` (outside); enters and exits alternate per pair
/// (docs/zones.md), so the events alone say who is inside.
fn occupancy(stored: &[Value]) -> std::collections::BTreeMap<String, usize> {
    let mut inside = std::collections::BTreeMap::<(String, String), bool>::new();
    for e in stored {
        let (Some(tag), Some(zone)) = (e["tag"].as_str(), e["zone"].as_str()) else {
            continue;
        };
        match e["kind"].as_str().unwrap() {
            "enter" | "dwell" => inside.insert((zone.to_owned(), tag.to_owned()), true),
            "exit" => inside.insert((zone.to_owned(), tag.to_owned()), false),
            _ => None,
        };
    }
    let mut out = std::collections::BTreeMap::new();
    for ((zone, _), v) in inside {
        *out.entry(zone).or_insert(0) += usize::from(v);
    }
    out
}

/// `HH:MM:SS` of Unix time `t` in a zone `offset_s` east of UTC.
fn clock(t: f64, offset_s: i64) -> String {
    let s = (t.floor() as i64 + offset_s).rem_euclid(86_400);
    format!("{:02}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

/// Every authenticated API answer says what its token may do (`X-Belfry-Access`, which the
/// page reads to show its editing controls or not), refusals of a read token's writes too;
/// without `[auth]` it says `open`; a refused token gets no such header.
#[test]
fn api_answers_say_what_the_token_may_do() {
    let dir = temp_dir("access-header");
    let cfg = room_config(&dir);
    let server = Server::start(&cfg);
    let zones = server.url("/api/v1/zones");
    let dock = server.url("/api/v1/zones/dock");
    let body = json!({"name": "Dock", "polygon": [[0, 0], [1, 0], [1, 1]]});
    for (method, url, token, body, want) in [
        ("GET", &zones, READ, None, (200, Some("read"))),
        ("GET", &zones, ADMIN, None, (200, Some("admin"))),
        ("PUT", &dock, READ, Some(body.clone()), (403, Some("read"))),
        (
            "PUT",
            &dock,
            ADMIN,
            Some(body.clone()),
            (201, Some("admin")),
        ),
        ("GET", &zones, "not-a-token", None, (401, None)),
    ] {
        let (code, answer, access) = http(method, url, token, body);
        assert_eq!((code, access.as_deref()), want, "{method} {url}: {answer}");
    }
    server.stop();

    // No [auth]: anyone may change anything.
    let text = std::fs::read_to_string(&cfg).unwrap();
    let open = &text[..text.find("\n[auth]").expect("an [auth] table")];
    std::fs::write(&cfg, open).unwrap();
    let server = Server::start(&cfg);
    let (code, _, access) = http("GET", &server.url("/api/v1/zones"), "", None);
    assert_eq!((code, access.as_deref()), (200, Some("open")));
    server.stop();
}

/// The dock of tests/e2e/zones.rs, which the css-floor robot crosses (with a dwell).
const DOCK_TOML: &str = "\n[[zones]]\nid = \"dock\"\nname = \"Loading dock\"\npolygon = [[3.5, 0.5], [5.5, 0.5], [5.5, 3.5], [3.5, 3.5]]\ndwell_s = 3.0\n";

/// The css-floor anchors: A1 (0, 0) ... A3 (9, 9).
const FLOOR_A3: (f64, f64) = (9.0, 9.0);

/// Zones in a real browser: drawn where the API says (in their colour, or the palette's),
/// under the tags, with the number of tags inside by the server's events; the events panel
/// lists exactly the stored events, live from the stream and after a reload from the API,
/// with the registry's tag names, the zones' names and local times with the time zone; an
/// admin draws a zone by clicking the map (stored with the clicked points in metres),
/// sees the server's 422 for a bow tie word for word, renames and deletes a zone; a read
/// token sees no editing control.
#[test]
fn zones_are_drawn_edited_and_their_events_listed_live_in_a_real_browser() {
    if skip() {
        return;
    }
    let dir = temp_dir("dashboard-zones");
    let cfg = belfry_testkit::css_floor_config(&dir);
    let mut text = std::fs::read_to_string(&cfg).unwrap();
    text.push_str(DOCK_TOML);
    std::fs::write(&cfg, text).unwrap();
    let server = Server::start(&cfg);

    // A second zone by the API, with its own colour, over the whole floor (the robot is in it
    // from its first estimate on); and the robot's name in the registry.
    let floor = json!({"name": "Floor", "polygon": [[0.5, 0.5], [8.5, 0.5], [8.5, 8.5], [0.5, 8.5]],
        "colour": "#3366cc"});
    let (code, body, _) = http(
        "PUT",
        &server.url("/api/v1/zones/floor"),
        ADMIN,
        Some(floor),
    );
    assert_eq!(code, 201, "{body}");
    let (code, body, _) = http(
        "PUT",
        &server.url("/api/v1/tags/R1/info"),
        ADMIN,
        Some(json!({"name": "Forklift 3", "kind": "forklift"})),
    );
    assert_eq!(code, 201, "{body}");
    let api_zones = http_get(&server.url("/api/v1/zones")).unwrap();
    let zone_name = |id: &str| -> String {
        api_zones
            .as_array()
            .unwrap()
            .iter()
            .find(|z| z["id"] == id)
            .map(|z| z["name"].as_str().unwrap().to_owned())
            .unwrap_or_else(|| panic!("zone {id}"))
    };

    // India: +05:30 all year, no daylight saving time, far from UTC.
    let b = Browser::start_in(1280, 800, Some("Asia/Kolkata"));
    b.goto(&format!("{}/?token={READ}", server.base()));
    let snap = b.wait(
        "both zones drawn, the events loaded and caught up",
        20,
        |b| {
            let z = b.js(ZONES_JS, json!([]));
            let a = b.js(SNAPSHOT_JS, json!([]));
            (z["zones"].as_object()?.len() == 2
                && z["ready"] == true
                && z["fetches"].as_u64()? >= 2
                && a["anchors"]["A3"].is_object())
            .then_some((z, a))
        },
    );
    let (zsnap, asnap) = snap;

    // 1. Drawn where the API says, under the tags, filled with the zone's colour or the
    // palette's.
    assert!(zsnap["zonesUnderTags"].as_bool().unwrap());
    let (kx, ky, ox, oy) = transform_via(&asnap, FLOOR_A3);
    for z in api_zones.as_array().unwrap() {
        let id = z["id"].as_str().unwrap();
        let drawn = &zsnap["zones"][id];
        let pts = drawn["pts"].as_array().unwrap();
        let want = z["polygon"].as_array().unwrap();
        assert_eq!(pts.len(), want.len(), "{id}");
        for (p, w) in pts.iter().zip(want) {
            let m = (
                (p[0].as_f64().unwrap() - ox) / kx,
                (oy - p[1].as_f64().unwrap()) / ky,
            );
            let w = (w[0].as_f64().unwrap(), w[1].as_f64().unwrap());
            assert!(
                close(m, w, 1e-3),
                "{id}: vertex drawn at {m:?}, stored {w:?}"
            );
        }
        assert_eq!(drawn["label"], z["name"], "{id}");
        assert_eq!(zsnap["list"][id]["name"], z["name"], "{id}");
    }
    assert_eq!(zsnap["zones"]["floor"]["fill"], "#3366cc");
    let dock_fill = zsnap["zones"]["dock"]["fill"].as_str().unwrap();
    assert!(
        dock_fill.starts_with('#') && dock_fill != "#3366cc",
        "the dock has no colour of its own: a palette colour, {dock_fill}"
    );

    // 2. A read token sees no editing control, also with a zone selected.
    assert_eq!(zsnap["access"], "read");
    assert_eq!(zsnap["editable"], false, "{zsnap}");
    b.click("#zone-list li[data-zone='dock']");
    let z = b.wait("the dock selected", 10, |b| {
        let z = b.js(ZONES_JS, json!([]));
        (z["zones"]["dock"]["selected"] == true).then_some(z)
    });
    assert_eq!(z["editable"], false, "a selected zone, read token: {z}");
    b.click("#zone-list li[data-zone='dock']");

    // 3. Live: the robot crosses the dock (enter, dwell, exit) inside the floor zone, then
    // falls silent (lost). The panel lists what is stored, as it came over the stream.
    let frames = belfry_testkit::css_floor_frames(40.0);
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    send_paced(&sock, &server.udp, &datagrams(&frames, 1, KEY_HEX), KEY_HEX);
    let stored = b.wait("the robot lost, its events stored", 40, |_| {
        let stored = stored_events(&server);
        stored.iter().any(|e| e["kind"] == "lost").then_some(stored)
    });
    let kinds: Vec<(&str, &str)> = stored
        .iter()
        .map(|e| {
            (
                e["kind"].as_str().unwrap(),
                e["zone"].as_str().unwrap_or("-"),
            )
        })
        .collect();
    for want in [("enter", "floor"), ("enter", "dock"), ("exit", "dock")] {
        assert!(kinds.contains(&want), "{want:?} not among {kinds:?}");
    }
    let tags = http_get(&server.url("/api/v1/tags")).unwrap();
    let r1_name = tags
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["id"] == "R1")
        .and_then(|t| t["name"].as_str())
        .expect("R1's name in the tag list")
        .to_owned();
    let want_rows = expected_rows(&stored, &[]);
    // (The name comes with the tag list, which the page reads again within a second of
    // hearing of a new tag.)
    let z = b.wait(
        "the panel listing every stored event, with names",
        20,
        |b| {
            let z = b.js(ZONES_JS, json!([]));
            let named = z["events"]
                .as_array()?
                .iter()
                .all(|r| r["who"] == r1_name.as_str());
            (panel_rows(&z) == want_rows && named).then_some(z)
        },
    );
    for r in z["events"].as_array().unwrap() {
        assert_eq!(r["via"], "stream", "{r}");
    }
    // The map's label and the tag list carry the registry's name, as the tag list of the
    // API gives it.
    let shown = b.wait("R1 labelled with its registry name", 20, |b| {
        let v = b.js(
            "const l = belfry.drawn().labels.R1;\
             const li = document.querySelector('#tag-list li[data-tag=\"R1\"] .name');\
             return l && l.shown && li ? { label: l.text, item: li.textContent } : null;",
            json!([]),
        );
        (v["label"] == r1_name.as_str()).then_some(v)
    });
    assert_eq!(shown["item"], format!("{r1_name} (R1)"), "{shown}");
    // Its registry kind gives its marker's shape (a forklift: a square), named in the legend.
    let shape = b.wait("R1 drawn as a forklift", 10, |b| {
        let v = b.js(
            "const m = belfry.drawn().markers.R1; const k = document.querySelector('#kinds-legend svg[data-kind=forklift]');
             return m && k ? [m.shape, k.dataset.shape] : null;",
            json!([]),
        );
        v.is_array().then_some(v)
    });
    assert_eq!(shape, json!(["square", "square"]));
    for r in z["events"].as_array().unwrap() {
        let t = r["t"].as_f64().unwrap();
        if let Some(zone) = r["zone"].as_str() {
            assert_eq!(r["where"], zone_name(zone).as_str(), "{r}");
        }
        let time = r["time"].as_str().unwrap();
        assert!(
            time.contains(&clock(t, 19_800)) && time.contains("GMT+5:30"),
            "{time:?}: not {} GMT+5:30",
            clock(t, 19_800)
        );
    }
    // The header's clock: now, on India's clock, its zone named.
    let c = b.js(
        "const c = document.getElementById('clock'); return { text: c.textContent, t: +c.dataset.t, tz: c.dataset.tz, mode: c.dataset.mode };",
        json!([]),
    );
    // (ICU's canonical name of the zone is still the old one.)
    assert!(
        c["tz"] == "Asia/Kolkata" || c["tz"] == "Asia/Calcutta",
        "{c}"
    );
    assert_eq!(c["mode"], "live", "{c}");
    let ct = c["t"].as_f64().unwrap();
    assert!((ct - now()).abs() < 5.0, "{c}");
    let text = c["text"].as_str().unwrap();
    assert!(
        text.contains(&clock(ct, 19_800)) && text.contains("GMT+5:30"),
        "{c}: not {} GMT+5:30",
        clock(ct, 19_800)
    );
    // Filtered by kind: exactly the stored enters, then the stored exits.
    for kind in ["enter", "exit"] {
        b.js(
            "const s = document.getElementById('event-kind'); s.value = arguments[0]; s.dispatchEvent(new Event('change'));",
            json!([kind]),
        );
        let want = expected_rows(&stored, &[kind]);
        b.wait(&format!("the panel's {kind} events"), 10, |b| {
            (panel_rows(&b.js(ZONES_JS, json!([]))) == want).then_some(())
        });
    }
    b.js(
        "const s = document.getElementById('event-kind'); s.value = ''; s.dispatchEvent(new Event('change'));",
        json!([]),
    );
    // The number of tags inside each zone, by the stored events.
    let inside = occupancy(&stored);
    assert_eq!(
        inside.values().sum::<usize>(),
        1,
        "R1 ends inside one zone: {inside:?}"
    );
    let counted = |z: &Value| -> bool {
        ["dock", "floor"].iter().all(|id| {
            let n = inside.get(*id).copied().unwrap_or(0);
            z["zones"][id]["count"] == n
                && z["list"][id]["count"] == n
                && z["zones"][id]["countText"] == format!("{n} inside").as_str()
        })
    };
    b.wait("the counts of the stored events", 10, |b| {
        counted(&b.js(ZONES_JS, json!([]))).then_some(())
    });
    // The layer toggles.
    b.click("#toggle-zones");
    b.wait("the zones hidden", 5, |b| {
        (b.js(ZONES_JS, json!([]))["zones"] == json!({})).then_some(())
    });
    b.click("#toggle-zones");
    no_page_errors(&b);

    // 4. A reload, as an admin: the panel filled from the API alone is the same, and so are
    // the counts.
    b.goto(&format!("{}/?token={ADMIN}", server.base()));
    let z = b.wait("the events from the API after a reload", 20, |b| {
        let z = b.js(ZONES_JS, json!([]));
        (z["ready"] == true
            && z["newZoneButton"] == true
            && panel_rows(&z) == want_rows
            && counted(&z))
        .then_some(z)
    });
    assert_eq!(z["access"], "admin");
    for r in z["events"].as_array().unwrap() {
        assert_eq!(r["via"], "api", "{r}");
    }
    b.screenshot(&repo_root().join("target/test-artifacts/dashboard-zones.png"));

    // 5. Drawing a zone: four clicks on the map, the last a double-click, a name, save.
    let asnap = b.js(SNAPSHOT_JS, json!([]));
    let (kx, ky, ox, oy) = transform_via(&asnap, FLOOR_A3);
    // Where a point of the floor is on the screen, to the pixel (a mouse clicks pixels), and
    // the point of the floor that pixel is.
    let pixel = |x: f64, y: f64| -> ((i64, i64), (f64, f64)) {
        let (px, py) = ((ox + x * kx).round(), (oy - y * ky).round());
        ((px as i64, py as i64), ((px - ox) / kx, (oy - py) / ky))
    };
    // Half a pixel (the pointer's position is whole pixels) plus the page's rounding to the
    // millimetre.
    let tol = 0.5 / kx.min(ky) + 0.0005;
    let draw = |corners: &[(f64, f64)]| -> Vec<(f64, f64)> {
        b.click("#zone-new");
        b.wait("the drawing mode", 5, |b| {
            (b.js(ZONES_JS, json!([]))["editor"] == true).then_some(())
        });
        let mut want = Vec::new();
        for (i, (x, y)) in corners.iter().enumerate() {
            let ((px, py), m) = pixel(*x, *y);
            let on_map = b.js(
                "const e = document.elementFromPoint(arguments[0], arguments[1]); return Boolean(e && e.closest('#map'));",
                json!([px, py]),
            );
            assert_eq!(
                on_map, true,
                "({x}, {y}) m is not on the map at ({px}, {py}) px"
            );
            b.click_at(px, py, if i + 1 == corners.len() { 2 } else { 1 });
            want.push(m);
        }
        want
    };
    let want = draw(&[(6.0, 5.5), (8.0, 5.5), (8.0, 7.5), (6.2, 7.8)]);
    let z = b.js(ZONES_JS, json!([]));
    assert_eq!(
        z["draft"].as_array().unwrap().len(),
        4,
        "double-click adds one corner: {z}"
    );
    b.type_into("#zone-name", "Charging");
    b.click("#zone-save");
    let stored_zone = b.wait("the drawn zone stored", 10, |_| {
        http_get(&server.url("/api/v1/zones"))
            .ok()?
            .as_array()?
            .iter()
            .find(|z| z["name"] == "Charging")
            .cloned()
    });
    let id = stored_zone["id"].as_str().unwrap().to_owned();
    let got: Vec<(f64, f64)> = stored_zone["polygon"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p[0].as_f64().unwrap(), p[1].as_f64().unwrap()))
        .collect();
    assert_eq!(got.len(), want.len(), "{stored_zone}");
    for (g, w) in got.iter().zip(&want) {
        assert!(
            close(*g, *w, tol),
            "stored {g:?}, clicked {w:?} (tolerance {tol} m)"
        );
    }
    b.wait("the drawn zone on the map, the editor closed", 10, |b| {
        let z = b.js(ZONES_JS, json!([]));
        (z["zones"][id.as_str()].is_object() && z["editor"] == false).then_some(())
    });

    // 6. A bow tie: the server's 422, word for word; Escape leaves it unsaved.
    let _ = b.console();
    draw(&[(6.0, 1.0), (7.5, 2.5), (7.5, 1.0), (6.0, 2.5)]);
    b.type_into("#zone-name", "Tie");
    b.click("#zone-save");
    let shown = b.wait("the refusal shown", 10, |b| {
        b.js(ZONES_JS, json!([]))["error"]
            .as_str()
            .map(str::to_owned)
    });
    let sent = b.js("return belfry.zones.state.draft.vertices;", json!([]));
    let (code, body, _) = http(
        "PUT",
        &server.url("/api/v1/zones/tie-check"),
        ADMIN,
        Some(json!({"name": "Tie", "polygon": sent})),
    );
    assert_eq!(code, 422, "{body}");
    assert_eq!(shown, body["error"].as_str().unwrap(), "the page's words");
    b.screenshot(&repo_root().join("target/test-artifacts/dashboard-zone-refused.png"));
    // (The browser logged the refused PUT: expected here, not checked.)
    let _ = b.console();
    b.press_key("\u{E00C}");
    b.wait("the drawing cancelled", 5, |b| {
        let z = b.js(ZONES_JS, json!([]));
        (z["editor"] == false && z["draft"] == json!([])).then_some(())
    });
    let names: Vec<String> = http_get(&server.url("/api/v1/zones"))
        .unwrap()
        .as_array()
        .unwrap()
        .iter()
        .map(|z| z["name"].as_str().unwrap().to_owned())
        .collect();
    assert!(!names.contains(&"Tie".to_owned()), "{names:?}");

    // 7. Rename, then delete, the drawn zone.
    b.click(&format!("#zone-list li[data-zone='{id}']"));
    b.wait("the zone's editor", 5, |b| {
        (b.js(ZONES_JS, json!([]))["editor"] == true).then_some(())
    });
    b.clear("#zone-name");
    b.type_into("#zone-name", "Charging bay");
    b.click("#zone-save");
    let renamed = b.wait("the zone renamed", 10, |_| {
        let (code, z, _) = http(
            "GET",
            &server.url(&format!("/api/v1/zones/{id}")),
            READ,
            None,
        );
        (code == 200 && z["name"] == "Charging bay").then_some(z)
    });
    assert_eq!(
        renamed["polygon"], stored_zone["polygon"],
        "a rename keeps the outline"
    );
    b.wait("the new name on the map", 10, |b| {
        (b.js(ZONES_JS, json!([]))["zones"][id.as_str()]["label"] == "Charging bay").then_some(())
    });

    // 8. Colour, kind and dwell in the editor: the server stores exactly those, the rest as
    // it was; the map fills the zone with the new colour.
    let zone_url = server.url(&format!("/api/v1/zones/{id}"));
    let get_zone = || {
        let (code, z, _) = http("GET", &zone_url, READ, None);
        assert_eq!(code, 200, "{z}");
        z
    };
    let open_editor = |what: &str| {
        b.click(&format!("#zone-list li[data-zone='{id}']"));
        b.wait(what, 5, |b| {
            (b.js(ZONES_JS, json!([]))["editor"] == true).then_some(())
        });
    };
    open_editor("the zone's editor, for its fields");
    let fields = b.js(
        "return ['zone-colour', 'zone-kind', 'zone-dwell', 'zone-zmin', 'zone-zmax'].map((i) => document.getElementById(i).value);",
        json!([]),
    );
    assert_eq!(fields, json!(["", "", "", "", ""]), "a drawn zone has none");
    b.type_into("#zone-colour", "#12ab34");
    b.type_into("#zone-kind", "charger");
    b.type_into("#zone-dwell", "12.5");
    assert_eq!(
        b.js(
            "return document.getElementById('zone-colour-pick').value;",
            json!([])
        ),
        "#12ab34",
        "the picker follows the text"
    );
    b.click("#zone-save");
    let coloured = b.wait("the fields stored", 10, |_| {
        let z = get_zone();
        (z["kind"] == "charger").then_some(z)
    });
    let mut want_zone = renamed.clone();
    want_zone["colour"] = json!("#12ab34");
    want_zone["kind"] = json!("charger");
    want_zone["dwell_s"] = json!(12.5);
    assert_eq!(coloured, want_zone, "exactly the fields changed");
    b.wait("the new colour on the map, the editor closed", 10, |b| {
        let z = b.js(ZONES_JS, json!([]));
        (z["zones"][id.as_str()]["fill"] == "#12ab34" && z["editor"] == false).then_some(())
    });

    // 9. Dragging a corner by a pixel offset moves it by that offset over the map's pixels
    // per metre (from the rendered anchors, as in 5). The page adds the pointer's offset
    // since the press (whole pixels at both ends) to the corner and rounds to the
    // millimetre: 0.5 mm, plus float slack, is the tolerance, a small part of a pixel (so a
    // drag that lost a pixel, or moved the map instead, fails).
    let asnap = b.js(SNAPSHOT_JS, json!([]));
    let (kx, ky, _, _) = transform_via(&asnap, FLOOR_A3);
    let drag_tol = 0.0005 + 1e-6;
    assert!(drag_tol < 0.1 / kx.min(ky), "{kx} {ky} px/m");
    let before = polygon_of(&coloured);
    open_editor("the zone's editor, for its shape");
    b.click("#zone-shape");
    let h = b.wait("a handle per corner and per edge", 5, |b| {
        let h = b.js(HANDLES_JS, json!([]));
        (h["corners"].as_array()?.len() == before.len()).then_some(h)
    });
    assert_eq!(h["mids"].as_array().unwrap().len(), before.len(), "{h}");
    for (c, v) in h["corners"].as_array().unwrap().iter().zip(&before) {
        let m = (c["m"][0].as_f64().unwrap(), c["m"][1].as_f64().unwrap());
        assert_eq!(m, *v, "the handles are the stored corners: {h}");
    }
    let from = px_of(&h["corners"][0]["c"]);
    assert_eq!(
        b.js(AT_JS, json!([from.0, from.1])),
        json!({"class": "zone-handle", "i": "0"}),
        "corner 0's handle is under the pointer at {from:?}"
    );
    let by = (24_i64, -18_i64);
    b.drag("mouse", from, by);
    let want0 = (
        before[0].0 + by.0 as f64 / kx,
        before[0].1 - by.1 as f64 / ky,
    );
    b.wait("the corner moved in the page", 5, |b| {
        let h = b.js(HANDLES_JS, json!([]));
        let c = &h["corners"][0]["m"];
        close((c[0].as_f64()?, c[1].as_f64()?), want0, drag_tol).then_some(())
    });
    b.click("#zone-save");
    let dragged = b.wait("the moved corner stored", 10, |_| {
        let z = get_zone();
        (polygon_of(&z)[0] != before[0]).then_some(z)
    });
    let got = polygon_of(&dragged);
    assert!(
        close(got[0], want0, drag_tol),
        "stored {:?}, want {want0:?} (tolerance {drag_tol} m, {kx} px/m)",
        got[0]
    );
    assert_eq!(got[1..], before[1..], "the other corners stay");
    let mut want_zone = coloured.clone();
    want_zone["polygon"] = dragged["polygon"].clone();
    assert_eq!(dragged, want_zone, "the fields stay");
    b.wait("the shape editor closed", 10, |b| {
        let h = b.js(HANDLES_JS, json!([]));
        (h["corners"] == json!([]) && b.js(ZONES_JS, json!([]))["editor"] == false).then_some(())
    });

    // 10. A click on the middle of edge 0 adds a corner there (stored between corners 0 and
    // 1, rounded to the millimetre); the dwell field emptied removes `dwell_s`.
    open_editor("the zone's editor, to add a corner");
    b.click("#zone-shape");
    let h = b.wait("the handles again", 5, |b| {
        let h = b.js(HANDLES_JS, json!([]));
        (h["corners"].as_array()?.len() == got.len()).then_some(h)
    });
    let mid = px_of(&h["mids"][0]["c"]);
    assert_eq!(
        b.js(AT_JS, json!([mid.0, mid.1]))["class"],
        "zone-mid",
        "edge 0's middle is under the pointer at {mid:?}"
    );
    b.click_at(mid.0, mid.1, 1);
    b.wait("a fifth corner in the page", 5, |b| {
        (b.js(HANDLES_JS, json!([]))["corners"].as_array()?.len() == got.len() + 1).then_some(())
    });
    b.clear("#zone-dwell");
    b.click("#zone-save");
    let inserted = b.wait("the added corner stored", 10, |_| {
        let z = get_zone();
        (polygon_of(&z).len() == got.len() + 1).then_some(z)
    });
    let with_mid = polygon_of(&inserted);
    let want_mid = ((got[0].0 + got[1].0) / 2.0, (got[0].1 + got[1].1) / 2.0);
    assert!(
        close(with_mid[1], want_mid, 0.0005 * 2f64.sqrt() + 1e-9),
        "{with_mid:?}, the middle of {:?} and {:?}",
        got[0],
        got[1]
    );
    assert_eq!(with_mid[0], got[0]);
    assert_eq!(with_mid[2..], got[1..]);
    let mut want_zone = dragged.clone();
    want_zone["polygon"] = inserted["polygon"].clone();
    want_zone.as_object_mut().unwrap().remove("dwell_s");
    assert_eq!(inserted, want_zone, "the dwell gone, the rest as it was");
    b.wait("the editor closed again", 10, |b| {
        (b.js(ZONES_JS, json!([]))["editor"] == false).then_some(())
    });

    // 11. A drag, by touch, that makes the outline cross itself (corner 3 to below the middle
    // of the edges 0 and 1): the server's 422, word for word, in the page, and the zone as stored
    // before; then a double-click on a corner removes it in the page, and cancel keeps the
    // stored zone.
    let _ = b.console();
    open_editor("the zone's editor, for a bow tie");
    b.click("#zone-shape");
    let h = b.wait("five corner handles", 5, |b| {
        let h = b.js(HANDLES_JS, json!([]));
        (h["corners"].as_array()?.len() == with_mid.len()).then_some(h)
    });
    let from = px_of(&h["corners"][3]["c"]);
    assert_eq!(
        b.js(AT_JS, json!([from.0, from.1]))["i"],
        "3",
        "corner 3 under the pointer at {from:?}"
    );
    let target = (with_mid[1].0, with_mid[1].1 - 1.5);
    let by = (
        ((target.0 - with_mid[3].0) * kx).round() as i64,
        (-(target.1 - with_mid[3].1) * ky).round() as i64,
    );
    // By touch: the handles take pointer events of any kind.
    b.drag("touch", from, by);
    b.wait("corner 3 moved in the page", 5, |b| {
        let c = &b.js(HANDLES_JS, json!([]))["corners"][3]["m"];
        (c[1].as_f64()? < with_mid[1].1).then_some(())
    });
    b.click("#zone-save");
    let shown = b.wait("the refusal shown", 10, |b| {
        b.js(ZONES_JS, json!([]))["error"]
            .as_str()
            .map(str::to_owned)
    });
    let sent = b.js("return belfry.zones.state.draft.shape;", json!([]));
    let mut tie = inserted.clone();
    tie["polygon"] = sent;
    let (code, body, _) = http("PUT", &zone_url, ADMIN, Some(tie));
    assert_eq!(code, 422, "{body}");
    assert_eq!(shown, body["error"].as_str().unwrap(), "the page's words");
    assert_eq!(get_zone(), inserted, "a refused shape leaves the zone");
    b.screenshot(&repo_root().join("target/test-artifacts/dashboard-zone-shape-refused.png"));
    let _ = b.console();
    let c0 = px_of(&b.js(HANDLES_JS, json!([]))["corners"][0]["c"]);
    b.click_at(c0.0, c0.1, 2);
    b.wait("a double-click removes a corner", 5, |b| {
        (b.js(HANDLES_JS, json!([]))["corners"].as_array()?.len() == with_mid.len() - 1)
            .then_some(())
    });
    b.click("#zone-cancel");
    b.wait("the shape cancelled, the editor open", 5, |b| {
        let h = b.js(HANDLES_JS, json!([]));
        (h["corners"] == json!([]) && b.js(ZONES_JS, json!([]))["editor"] == true).then_some(())
    });
    b.click("#zone-cancel");
    assert_eq!(get_zone(), inserted, "cancel leaves the zone");
    b.click(&format!("#zone-list li[data-zone='{id}']"));
    b.click("#zone-delete");
    b.click("#zone-confirm-yes");
    b.wait("the zone deleted", 10, |_| {
        let (code, _, _) = http(
            "GET",
            &server.url(&format!("/api/v1/zones/{id}")),
            READ,
            None,
        );
        (code == 404).then_some(())
    });
    b.wait("the zone gone from the map", 10, |b| {
        let z = b.js(ZONES_JS, json!([]));
        (z["zones"].get(id.as_str()).is_none() && z["list"].get(id.as_str()).is_none())
            .then_some(())
    });
    no_page_errors(&b);

    // 12. A read token, a zone selected: no fields, no edit shape, no handles.
    b.goto(&format!("{}/?token={READ}", server.base()));
    b.wait("the zones for a read token", 20, |b| {
        let z = b.js(ZONES_JS, json!([]));
        (z["ready"] == true && z["access"] == "read" && z["list"]["dock"].is_object()).then_some(())
    });
    b.click("#zone-list li[data-zone='dock']");
    let z = b.wait("the dock selected", 5, |b| {
        let z = b.js(ZONES_JS, json!([]));
        (z["zones"]["dock"]["selected"] == true).then_some(z)
    });
    assert_eq!(z["editable"], false, "{z}");
    assert_eq!(b.js(HANDLES_JS, json!([]))["controls"], 0);
    no_page_errors(&b);
    server.stop();
}
