//! Zones and events end to end: a real `belfryd serve` with `[[zones]]` on the css-floor
//! robot's path, frames over authenticated UDP, and the events it derives checked against
//! the simulator's ground truth (the true boundary crossings, computed here independently of
//! the zone engine), in `GET /api/v1/events` (filters, paging), on the WebSocket
//! (`?events=`) and on a real Mosquitto broker (`belfry/default/events/{kind}`); then the
//! zone API: admin-only writes, the refusals, a delete that ends a visit, and a restart that
//! keeps the database's zones over the facility file's.

use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use belfry_core::sim::Scenario;
use belfry_testkit::{
    ADMIN, KEY_HEX, READ, Server, css_floor_config, css_floor_frames, datagrams, repo_root,
    send_paced,
};
use serde_json::{Value, json};

use crate::common::temp_dir;
use crate::mqtt::{Broker, Subscriber, free_tcp_port};
use crate::server::get;

/// Seconds of frames: the robot (2 m, 2 m) -> (7 m, 2 m) -> (7 m, 7 m) at 0.3 m/s crosses
/// both zones below once, in and out.
const SECONDS: f64 = 40.0;

/// Axis-aligned rectangles `(id, xmin, ymin, xmax, ymax, dwell_s)`: "dock" over the first
/// leg (y = 2), "bay" over the second (x = 7); each boundary crossed at right angles.
const ZONES: [(&str, f64, f64, f64, f64, f64); 2] = [
    ("dock", 3.5, 0.5, 5.5, 3.5, 3.0),
    ("bay", 6.0, 4.0, 8.5, 5.5, 0.0),
];

fn zones_toml() -> String {
    ZONES
        .iter()
        .map(|(id, x0, y0, x1, y1, dwell)| {
            let dwell = if *dwell > 0.0 {
                format!("dwell_s = {dwell}\n")
            } else {
                String::new()
            };
            format!(
                "\n[[zones]]\nid = \"{id}\"\nname = \"Zone {id}\"\npolygon = [[{x0}, {y0}], [{x1}, {y0}], [{x1}, {y1}], [{x0}, {y1}]]\n{dwell}"
            )
        })
        .collect()
}

/// The css-floor facility of `dir` with `extra` appended.
fn facility_with(dir: &Path, extra: &str) -> PathBuf {
    let cfg = css_floor_config(dir);
    let mut text = std::fs::read_to_string(&cfg).unwrap();
    text.push_str(extra);
    std::fs::write(&cfg, text).unwrap();
    cfg
}

/// The true crossings of the zones by R1 in the first `SECONDS` of the css-floor
/// simulation (seed 7, as `css_floor_frames`), as (seconds after the first frame, zone,
/// "enter" | "exit"): from the truth positions with a plain inside test, which noise-free
/// positions allow.
fn true_crossings() -> Vec<(f64, &'static str, &'static str)> {
    let text = std::fs::read_to_string(repo_root().join("scenarios/css-floor.toml")).unwrap();
    let scenario = Scenario::from_toml(&text).unwrap();
    let (frames, truth) = belfry_core::sim::run_all(&scenario, Some(7)).unwrap();
    let t0 = frames[0].t;
    let mut inside = [false; ZONES.len()];
    let mut out = Vec::new();
    for s in truth.iter().filter(|s| s.t < t0 + SECONDS) {
        let [x, y, _] = s.position;
        for (i, (id, x0, y0, x1, y1, _)) in ZONES.iter().enumerate() {
            let now = x > *x0 && x < *x1 && y > *y0 && y < *y1;
            if now != inside[i] {
                out.push((s.t - t0, *id, if now { "enter" } else { "exit" }));
                inside[i] = now;
            }
        }
    }
    out
}

/// Every stored event matching `query` (`&`-joined, may be empty), following `next` with
/// pages of `limit`.
fn all_events(server: &Server, query: &str, limit: u32) -> Vec<Value> {
    let mut out = Vec::new();
    let mut after: Option<i64> = None;
    for _ in 0..1000 {
        let mut url = server.url(&format!("/api/v1/events?limit={limit}"));
        if !query.is_empty() {
            url.push('&');
            url.push_str(query);
        }
        if let Some(a) = after {
            url.push_str(&format!("&after={a}"));
        }
        let page = get(&url, Some(READ)).unwrap();
        let rows = page["events"].as_array().unwrap();
        assert!(rows.len() <= limit as usize, "a page over its limit");
        out.extend(rows.iter().cloned());
        match page.get("next").and_then(Value::as_i64) {
            Some(n) => after = Some(n),
            None => return out,
        }
    }
    panic!("paging never ended");
}

/// Polls until `n` events are stored (or the deadline passes).
fn wait_events(server: &Server, n: usize) -> Vec<Value> {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let got = all_events(server, "", 1000);
        if got.len() >= n || Instant::now() > deadline {
            return got;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// A request with a JSON body (or none): the status and the JSON answer.
fn call(
    server: &Server,
    method: &str,
    path: &str,
    token: &str,
    body: Option<Value>,
) -> (u16, Value) {
    let req = crate::common::agent()
        .request(method, &server.url(path))
        .timeout(Duration::from_secs(10))
        .set("Authorization", &format!("Bearer {token}"));
    let res = match body {
        Some(b) => req.send_json(b),
        None => req.call(),
    };
    match res {
        Ok(r) => {
            let status = r.status();
            (status, r.into_json().unwrap_or(Value::Null))
        }
        Err(ureq::Error::Status(code, r)) => (code, r.into_json().unwrap_or(Value::Null)),
        Err(e) => panic!("{method} {path}: {e}"),
    }
}

/// The robot's true crossings of two zones come out as exactly one `enter` and one `exit`
/// each (plus the dock's `dwell`), within 3 s of the true crossing (the boundary margin is
/// about 0.4 m at 0.3 m/s), in the order they happened; the same events are stored, pages
/// and filters select them, the WebSocket sends the kinds it asked for, and the broker gets
/// every one on its kind's topic with the WebSocket's payload.
#[test]
fn true_crossings_give_exactly_their_events_stored_streamed_and_published() {
    let dir = temp_dir("zones-events");
    let port = free_tcp_port();
    let broker = Broker::start(&dir, port, None);
    let cfg = facility_with(
        &dir,
        &format!(
            "{}\n[mqtt]\nurl = \"mqtt://127.0.0.1:{port}\"\npositions = false\n",
            zones_toml()
        ),
    );
    // No `lost` while the test looks (the tracker's default is 10 s after the last frame).
    let text = std::fs::read_to_string(&cfg).unwrap().replacen(
        "[tracking]\n",
        "[tracking]\nlost_after_s = 600.0\n",
        1,
    );
    std::fs::write(&cfg, text).unwrap();
    let server = Server::start(&cfg);
    let sub = Subscriber::start(&broker, "belfry/default/events/#", None);
    let ws_url = format!(
        "ws://{}/api/v1/stream?token={READ}&events=enter,exit",
        server.http
    );
    let (mut ws, _) = tungstenite::connect(ws_url.as_str()).unwrap();
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_mut() {
        s.set_read_timeout(Some(Duration::from_secs(3))).unwrap();
    }

    let truth = true_crossings();
    let kinds: Vec<(&str, &str)> = truth.iter().map(|(_, z, k)| (*z, *k)).collect();
    assert_eq!(
        kinds,
        [
            ("dock", "enter"),
            ("dock", "exit"),
            ("bay", "enter"),
            ("bay", "exit")
        ],
        "the scripted path crosses each zone once"
    );

    let frames = css_floor_frames(SECONDS);
    let t0 = frames[0].t;
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    send_paced(&sock, &server.udp, &datagrams(&frames, 1, KEY_HEX), KEY_HEX);

    // The WebSocket: positions and the asked-for events, until it goes quiet.
    let mut ws_events = Vec::new();
    while let Ok(tungstenite::Message::Text(t)) = ws.read() {
        let v: Value = serde_json::from_str(&t).unwrap();
        if v["type"] == "event" {
            ws_events.push((t.to_string(), v));
        }
    }

    let stored = wait_events(&server, 5);
    let summary: Vec<(String, String)> = stored
        .iter()
        .map(|e| {
            assert_eq!(e["tag"], "R1", "{e}");
            (
                e["zone"].as_str().unwrap().to_owned(),
                e["kind"].as_str().unwrap().to_owned(),
            )
        })
        .collect();
    let expect: Vec<(String, String)> = [
        ("dock", "enter"),
        ("dock", "dwell"),
        ("dock", "exit"),
        ("bay", "enter"),
        ("bay", "exit"),
    ]
    .iter()
    .map(|(z, k)| ((*z).to_owned(), (*k).to_owned()))
    .collect();
    assert_eq!(summary, expect, "stored events: {stored:?}");

    // Each enter and exit within 3 s after its true crossing (never before it: the margin
    // delays, it does not anticipate, beyond the estimate's own noise of ~0.3 m).
    let transitions: Vec<&Value> = stored.iter().filter(|e| e["kind"] != "dwell").collect();
    for ((t_true, zone, kind), e) in truth.iter().zip(&transitions) {
        assert_eq!(
            (e["zone"].as_str().unwrap(), e["kind"].as_str().unwrap()),
            (*zone, *kind)
        );
        let lag = e["t"].as_f64().unwrap() - t0 - t_true;
        assert!(
            (-1.0..=3.0).contains(&lag),
            "{zone} {kind}: {lag:.2} s after the true crossing"
        );
    }
    // The dwell: the first estimate 3 s after the enter, with the time inside; the exit's
    // duration is its time since the enter.
    let (enter, dwell, exit) = (&stored[0], &stored[1], &stored[2]);
    let dt = dwell["t"].as_f64().unwrap() - enter["t"].as_f64().unwrap();
    assert!((3.0..3.6).contains(&dt), "dwell {dt:.2} s after the enter");
    assert!((dwell["duration_s"].as_f64().unwrap() - dt).abs() < 1e-6);
    let inside = exit["t"].as_f64().unwrap() - enter["t"].as_f64().unwrap();
    assert!((exit["duration_s"].as_f64().unwrap() - inside).abs() < 1e-6);
    // The position of an enter is inside its zone, an exit's outside.
    for e in &transitions {
        let (_, x0, y0, x1, y1, _) = ZONES.iter().find(|z| z.0 == e["zone"]).unwrap();
        let (x, y) = (e["x"].as_f64().unwrap(), e["y"].as_f64().unwrap());
        let inside = x > *x0 && x < *x1 && y > *y0 && y < *y1;
        assert_eq!(inside, e["kind"] == "enter", "{e}");
    }

    // Filters and paging select from the same rows.
    assert_eq!(all_events(&server, "", 1), stored, "pages of one");
    assert_eq!(all_events(&server, "", 2), stored, "pages of two");
    let of = |f: &dyn Fn(&Value) -> bool| -> Vec<Value> {
        stored.iter().filter(|e| f(e)).cloned().collect()
    };
    assert_eq!(
        all_events(&server, "zone=bay", 1),
        of(&|e| e["zone"] == "bay")
    );
    assert_eq!(
        all_events(&server, "kind=exit", 1),
        of(&|e| e["kind"] == "exit")
    );
    assert_eq!(
        all_events(&server, "tag=R1&kind=dwell", 10),
        of(&|e| e["kind"] == "dwell")
    );
    assert!(all_events(&server, "tag=R9", 10).is_empty());
    let t_mid = stored[2]["t"].as_f64().unwrap();
    assert_eq!(
        all_events(&server, &format!("from={t_mid}"), 10),
        stored[2..].to_vec()
    );
    assert_eq!(
        all_events(&server, &format!("to={t_mid}"), 10),
        stored[..3].to_vec()
    );
    for bad in [
        "kind=teleport",
        "limit=0",
        "from=5&to=4",
        "zone=a%20b",
        "after=-1",
    ] {
        let url = server.url(&format!("/api/v1/events?{bad}"));
        let (code, body) = get(&url, Some(READ)).unwrap_err();
        assert_eq!(code, 400, "{bad}: {body}");
        assert!(body["error"].is_string(), "{bad}: {body}");
    }

    // Time in zone, from the same events: each visit's exit minus its enter, the dock's
    // clipped by a period that starts halfway through it.
    let t_of = |i: usize| stored[i]["t"].as_f64().unwrap();
    let (dock_s, bay_s) = (t_of(2) - t_of(0), t_of(4) - t_of(3));
    let now = belfry_proto::time::now_unix_s();
    let report = |q: &str| {
        get(
            &server.url(&format!("/api/v1/reports/zone-time?{q}")),
            Some(READ),
        )
        .unwrap()
    };
    let r = report(&format!("from={t0}&to={now}"));
    let rows: Vec<(String, String, u64, f64)> = r["rows"]
        .as_array()
        .unwrap()
        .iter()
        .map(|row| {
            (
                row["tag"].as_str().unwrap().to_owned(),
                row["zone"].as_str().unwrap().to_owned(),
                row["visits"].as_u64().unwrap(),
                row["seconds"].as_f64().unwrap(),
            )
        })
        .collect();
    let (first, second) = if dock_s >= bay_s {
        (("dock", dock_s), ("bay", bay_s))
    } else {
        (("bay", bay_s), ("dock", dock_s))
    };
    assert_eq!(rows.len(), 2, "{r}");
    for (row, (zone, secs)) in rows.iter().zip([first, second]) {
        assert_eq!(
            (row.0.as_str(), row.1.as_str(), row.2),
            ("R1", zone, 1),
            "{r}"
        );
        assert!(
            (row.3 - secs).abs() < 1e-6,
            "{zone}: {} against {secs}",
            row.3
        );
    }
    let half = t_of(0) + dock_s / 2.0;
    let r = report(&format!("from={half}&to={now}&zone=dock&by=zone"));
    let row = &r["rows"][0];
    assert!(
        (row["seconds"].as_f64().unwrap() - dock_s / 2.0).abs() < 1e-6,
        "{r}"
    );
    assert_eq!(row["tags"], 1);
    assert!(row.get("tag").is_none());
    let csv = crate::common::agent()
        .get(&server.url(&format!(
            "/api/v1/reports/zone-time?from={t0}&to={now}&by=tag&format=csv"
        )))
        .set("Authorization", &format!("Bearer {READ}"))
        .call()
        .unwrap();
    assert!(csv.header("content-type").unwrap().starts_with("text/csv"));
    let csv = csv.into_string().unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines[0], belfry_proto::api::ZONE_TIME_CSV_HEADER);
    let cols: Vec<&str> = lines[1].split(',').collect();
    assert_eq!(
        (cols[0], cols[1], cols[2], cols[6]),
        ("R1", "", "2", "2"),
        "{csv}"
    );
    assert!(
        (cols[3].parse::<f64>().unwrap() - dock_s - bay_s).abs() < 1e-6,
        "{csv}"
    );
    let (code, _) = get(
        &server.url("/api/v1/reports/zone-time?from=5&to=4"),
        Some(READ),
    )
    .unwrap_err();
    assert_eq!(code, 400);

    // The WebSocket: the four enters and exits, not the dwell, each as stored.
    let ws_values: Vec<Value> = ws_events
        .iter()
        .map(|(_, v)| {
            let mut v = v.clone();
            v.as_object_mut().unwrap().remove("type");
            v
        })
        .collect();
    let transitions: Vec<Value> = transitions.into_iter().cloned().collect();
    assert_eq!(ws_values, transitions, "stream events against stored");

    // The broker: all five, each on its kind's topic, enters and exits with the stream's
    // payload.
    let mqtt = sub.collect(5, Duration::from_secs(5));
    assert_eq!(mqtt.len(), 5, "{mqtt:?}");
    for ((topic, payload), e) in mqtt.iter().zip(&stored) {
        assert_eq!(
            topic,
            &format!("belfry/default/events/{}", e["kind"].as_str().unwrap())
        );
        let mut v: Value = serde_json::from_str(payload).unwrap();
        assert_eq!(v["type"], "event");
        v.as_object_mut().unwrap().remove("type");
        assert_eq!(&v, e);
    }
    let mqtt_transitions: Vec<&String> = mqtt
        .iter()
        .filter(|(t, _)| !t.ends_with("/dwell"))
        .map(|(_, p)| p)
        .collect();
    let ws_texts: Vec<&String> = ws_events.iter().map(|(t, _)| t).collect();
    assert_eq!(
        mqtt_transitions, ws_texts,
        "MQTT payloads against the stream's"
    );

    // The CLI prints the same: `belfry events --json` every stored event, `belfry report
    // zone-time --csv` the server's CSV.
    let cli = |args: &[&str]| -> String {
        let o = std::process::Command::new(crate::common::bin("belfry"))
            .args(args)
            .env("BELFRY_URL", server.base())
            .env("BELFRY_TOKEN", READ)
            .env_remove("BELFRY_CA_CERT")
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "belfry {args:?}: {}",
            crate::common::stderr(&o)
        );
        crate::common::stdout(&o)
    };
    let lines: Vec<Value> = cli(&["events", "--json", "--page-size", "2"])
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines, stored, "belfry events --json");
    // Rounded to the millisecond: from just below the exit, so that the exit is in.
    let from_iso = belfry_client::when::format_when(t_mid - 0.0006);
    let lines: Vec<Value> = cli(&["events", "--json", "--from", &from_iso])
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines, stored[2..].to_vec(), "--from {from_iso}");
    let table = cli(&["events", "--zone", "bay"]);
    assert_eq!(table.lines().count(), 3, "{table}");
    assert!(table.lines().nth(1).unwrap().contains(" enter "), "{table}");
    let from_s = format!("{t0}");
    let csv = cli(&[
        "report",
        "zone-time",
        "--from",
        &from_s,
        "--by",
        "tag",
        "--csv",
    ]);
    let cols: Vec<&str> = csv.lines().nth(1).unwrap().split(',').collect();
    assert_eq!((cols[0], cols[2]), ("R1", "2"), "{csv}");
    assert!(
        (cols[3].parse::<f64>().unwrap() - dock_s - bay_s).abs() < 0.5,
        "{csv}"
    );
    drop(broker);
    server.stop();
}

/// The zone API: writes need an admin token, invalid zones are refused with the reason, a
/// zone put over the robot gives it an `enter` and deleting it an `exit`, and a restart with
/// a facility file whose `[[zones]]` differ keeps the database's.
#[test]
fn zones_are_written_by_admins_refused_with_reasons_and_kept_over_a_restart() {
    let dir = temp_dir("zones-api");
    let cfg = facility_with(&dir, &zones_toml());
    let server = Server::start(&cfg);
    let listed = get(&server.url("/api/v1/zones"), Some(READ)).unwrap();
    let ids: Vec<&str> = listed
        .as_array()
        .unwrap()
        .iter()
        .map(|z| z["id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, ["dock", "bay"], "seeded from [[zones]]");
    assert_eq!(
        get(&server.url("/api/v1/zones/dock"), Some(READ)).unwrap()["dwell_s"],
        3.0
    );

    let floor = json!({"name": "Whole floor", "polygon": [[0, 0], [9, 0], [9, 9], [0, 9]],
        "kind": "hall", "colour": "#3366cc"});
    let (code, body) = call(
        &server,
        "PUT",
        "/api/v1/zones/floor",
        READ,
        Some(floor.clone()),
    );
    assert_eq!(code, 403, "{body}");
    // The refusals, each with its status and a word of its reason.
    let bow_tie = json!({"name": "Bow tie", "polygon": [[0, 0], [4, 4], [4, 0], [0, 4]]});
    let tri = json!([[0, 0], [1, 0], [1, 1]]);
    for (id, body, status, why) in [
        ("tie", bow_tie, 422, "simple"),
        (
            "floor",
            json!({"id": "other", "name": "x", "polygon": tri}),
            400,
            "other",
        ),
        (
            "floor",
            json!({"name": "x", "polygon": tri, "height": 3}),
            400,
            "height",
        ),
        (
            "floor",
            json!({"name": "x", "polygon": tri, "z_min_m": 2, "z_max_m": 1}),
            422,
            "z_min_m",
        ),
    ] {
        let (code, answer) = call(
            &server,
            "PUT",
            &format!("/api/v1/zones/{id}"),
            ADMIN,
            Some(body),
        );
        assert_eq!(code, status, "{answer}");
        assert!(
            answer["error"].as_str().unwrap().contains(why),
            "{why}: {answer}"
        );
    }

    let (code, body) = call(
        &server,
        "PUT",
        "/api/v1/zones/floor",
        ADMIN,
        Some(floor.clone()),
    );
    assert_eq!(code, 201, "{body}");
    assert_eq!(body["id"], "floor");
    assert_eq!(body["name"], "Whole floor");
    let (code, body) = call(
        &server,
        "PUT",
        "/api/v1/zones/floor",
        ADMIN,
        Some(floor.clone()),
    );
    assert_eq!(code, 200, "the second put replaces: {body}");

    // The robot, on the floor the whole time, enters the floor zone once.
    let frames = css_floor_frames(10.0);
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    send_paced(&sock, &server.udp, &datagrams(&frames, 1, KEY_HEX), KEY_HEX);
    let deadline = Instant::now() + Duration::from_secs(20);
    while all_events(&server, "zone=floor", 100).is_empty() {
        assert!(Instant::now() < deadline, "no enter into the floor zone");
        std::thread::sleep(Duration::from_millis(100));
    }
    let (code, _) = call(&server, "DELETE", "/api/v1/zones/floor", READ, None);
    assert_eq!(code, 403);
    let before = belfry_proto::time::now_unix_s();
    let (code, _) = call(&server, "DELETE", "/api/v1/zones/floor", ADMIN, None);
    assert_eq!(code, 204);
    let (code, _) = call(&server, "DELETE", "/api/v1/zones/floor", ADMIN, None);
    assert_eq!(code, 404);
    let deadline = Instant::now() + Duration::from_secs(20);
    let floor_events = loop {
        let got = all_events(&server, "zone=floor", 100);
        if got.len() >= 2 || Instant::now() > deadline {
            break got;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    let kinds: Vec<&str> = floor_events
        .iter()
        .map(|e| e["kind"].as_str().unwrap())
        .collect();
    assert_eq!(kinds, ["enter", "exit"], "{floor_events:?}");
    let exit_t = floor_events[1]["t"].as_f64().unwrap();
    assert!(
        exit_t >= before - 1.0,
        "the exit is the deletion's: {exit_t} vs {before}"
    );

    // A replaced dock, then a restart with a facility file that has other zones.
    let dock = json!({"name": "Dock (moved)", "polygon": [[0, 0], [2, 0], [2, 1], [0, 1]]});
    assert_eq!(
        call(&server, "PUT", "/api/v1/zones/dock", ADMIN, Some(dock)).0,
        200
    );
    server.stop();
    let mut text = std::fs::read_to_string(&cfg).unwrap();
    text.push_str(
        "\n[[zones]]\nid = \"new\"\nname = \"New\"\npolygon = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]\n",
    );
    std::fs::write(&cfg, text).unwrap();
    let server = Server::start(&cfg);
    let listed = get(&server.url("/api/v1/zones"), Some(READ)).unwrap();
    let mut got: Vec<(String, String)> = listed
        .as_array()
        .unwrap()
        .iter()
        .map(|z| {
            (
                z["id"].as_str().unwrap().to_owned(),
                z["name"].as_str().unwrap().to_owned(),
            )
        })
        .collect();
    got.sort();
    assert_eq!(
        got,
        [
            ("bay".to_owned(), "Zone bay".to_owned()),
            ("dock".to_owned(), "Dock (moved)".to_owned())
        ],
        "the database's zones, not the file's"
    );
    server.stop();
}

/// The zone events of a tag whose server is killed (SIGKILL) twice mid-visit are exactly
/// those of an uninterrupted run: after the first kill the checkpoint's zone visits are
/// restored (no second `enter` into the dock the robot is in), after the second, which
/// leaves no checkpoint of its own, the journal's re-processed frames derive the same events
/// again and they are stored once; lost and found stay paired.
#[test]
fn a_crash_mid_visit_neither_enters_again_nor_stores_an_event_twice() {
    let dir = temp_dir("zones-crash");
    let cfg = facility_with(&dir, &zones_toml());
    let set_interval = |s: &str| {
        let text = std::fs::read_to_string(&cfg).unwrap();
        let text = match text.find("\ncheckpoint_interval_s") {
            Some(i) => {
                let end = text[i + 1..].find('\n').map_or(text.len(), |j| i + 1 + j);
                format!("{}{}", &text[..i], &text[end..])
            }
            None => text,
        };
        let text = text.replace(
            "store_frames = true",
            &format!("store_frames = true\ncheckpoint_interval_s = {s}"),
        );
        std::fs::write(&cfg, text).unwrap();
    };
    let frames = css_floor_frames(SECONDS);
    let t0 = frames[0].t;
    let part = |a: f64, b: f64| -> Vec<belfry_proto::Frame> {
        frames
            .iter()
            .filter(|f| f.t >= t0 + a && f.t < t0 + b)
            .cloned()
            .collect()
    };
    let zone_events = |server: &Server| -> Vec<(String, String)> {
        all_events(server, "", 1000)
            .iter()
            .filter(|e| e["zone"].is_string())
            .map(|e| {
                (
                    e["zone"].as_str().unwrap().to_owned(),
                    e["kind"].as_str().unwrap().to_owned(),
                )
            })
            .collect()
    };
    let wait_zone_events = |server: &Server, n: usize| -> Vec<(String, String)> {
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            let got = zone_events(server);
            if got.len() >= n || Instant::now() > deadline {
                return got;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    };
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();

    // Into the dock (the enter comes about 6 s in), then a checkpoint, then SIGKILL.
    set_interval("1.0");
    let server = Server::start(&cfg);
    send_paced(
        &sock,
        &server.udp,
        &datagrams(&part(0.0, 8.0), 1, KEY_HEX),
        KEY_HEX,
    );
    assert_eq!(
        wait_zone_events(&server, 1),
        [("dock".to_owned(), "enter".to_owned())]
    );
    std::thread::sleep(Duration::from_millis(2500));
    drop(server);

    // Restored from that checkpoint: the dwell and the exit, no second enter; then killed
    // with no checkpoint after them.
    set_interval("3600.0");
    let server = Server::start(&cfg);
    send_paced(
        &sock,
        &server.udp,
        &datagrams(&part(8.0, 20.0), 2, KEY_HEX),
        KEY_HEX,
    );
    let got = wait_zone_events(&server, 3);
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(got, zone_events(&server), "no more events came");
    let want = |pairs: &[(&str, &str)]| -> Vec<(String, String)> {
        pairs
            .iter()
            .map(|(z, k)| ((*z).to_owned(), (*k).to_owned()))
            .collect()
    };
    assert_eq!(
        got,
        want(&[("dock", "enter"), ("dock", "dwell"), ("dock", "exit")]),
        "after a restart from the checkpoint"
    );
    drop(server);

    // The journal after the first checkpoint is handled again: the same dwell and exit,
    // stored once; then the bay.
    let server = Server::start(&cfg);
    send_paced(
        &sock,
        &server.udp,
        &datagrams(&part(20.0, SECONDS), 3, KEY_HEX),
        KEY_HEX,
    );
    let got = wait_zone_events(&server, 5);
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(
        zone_events(&server),
        want(&[
            ("dock", "enter"),
            ("dock", "dwell"),
            ("dock", "exit"),
            ("bay", "enter"),
            ("bay", "exit")
        ]),
        "after a restart that re-processed the journal: {got:?}"
    );
    // Lost and found stay paired (there need be none: the parts' estimates are tens of
    // seconds old when they arrive, but without a gap in their own times; see
    // `old_frames_in_bursts_are_no_silence_and_the_end_is_one_lost`).
    let all = all_events(&server, "", 1000);
    let kinds: Vec<&str> = all
        .iter()
        .filter(|e| e["kind"] == "lost" || e["kind"] == "found")
        .map(|e| e["kind"].as_str().unwrap())
        .collect();
    for pair in kinds.chunks(2) {
        assert!(pair == ["lost", "found"] || pair == ["lost"], "{kinds:?}");
    }
    server.stop();
}

/// A gateway that stops sending is reported down `server.gateway_down_after_s` after its
/// last datagram (the time `GET /api/v1/gateways` shows), once, and up at its next datagram
/// with the silence as `duration_s`; both are stored and streamed.
#[test]
fn a_silent_gateway_is_reported_down_once_and_up_when_it_sends_again() {
    let dir = temp_dir("zones-gateway");
    let cfg = css_floor_config(&dir);
    let text = std::fs::read_to_string(&cfg).unwrap().replacen(
        "udp_listen = \"127.0.0.1:0\"",
        "udp_listen = \"127.0.0.1:0\"\ngateway_down_after_s = 1.0",
        1,
    );
    std::fs::write(&cfg, text).unwrap();
    let server = Server::start(&cfg);
    let ws_url = format!(
        "ws://{}/api/v1/stream?token={READ}&events=gateway_down,gateway_up",
        server.http
    );
    let (mut ws, _) = tungstenite::connect(ws_url.as_str()).unwrap();
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_mut() {
        s.set_read_timeout(Some(Duration::from_secs(4))).unwrap();
    }
    let frames = css_floor_frames(6.0);
    let half = frames[0].t + 3.0;
    let (first, second): (Vec<_>, Vec<_>) = frames.into_iter().partition(|f| f.t < half);
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    send_paced(&sock, &server.udp, &datagrams(&first, 1, KEY_HEX), KEY_HEX);
    let last_seen = |server: &Server| -> f64 {
        let gws = get(&server.url("/api/v1/gateways"), Some(READ)).unwrap();
        gws.as_array().unwrap()[0]["last_seen_t"].as_f64().unwrap()
    };
    let seen1 = last_seen(&server);
    let deadline = Instant::now() + Duration::from_secs(20);
    let down = loop {
        let got = all_events(&server, "kind=gateway_down", 10);
        if !got.is_empty() {
            break got;
        }
        assert!(Instant::now() < deadline, "no gateway_down");
        std::thread::sleep(Duration::from_millis(100));
    };
    std::thread::sleep(Duration::from_millis(1500));
    assert_eq!(
        all_events(&server, "kind=gateway_down", 10).len(),
        1,
        "down once"
    );
    assert_eq!(down[0]["gateway"], "G1");
    let t_down = down[0]["t"].as_f64().unwrap();
    assert!(
        (t_down - (seen1 + 1.0)).abs() < 1e-3,
        "{t_down} against {seen1} + 1"
    );
    assert!(down[0].get("tag").is_none());

    send_paced(&sock, &server.udp, &datagrams(&second, 2, KEY_HEX), KEY_HEX);
    let deadline = Instant::now() + Duration::from_secs(20);
    let up = loop {
        let got = all_events(&server, "kind=gateway_up", 10);
        if !got.is_empty() {
            break got;
        }
        assert!(Instant::now() < deadline, "no gateway_up");
        std::thread::sleep(Duration::from_millis(100));
    };
    let silence = up[0]["duration_s"].as_f64().unwrap();
    let t_up = up[0]["t"].as_f64().unwrap();
    assert!(t_up > t_down, "{t_up} after {t_down}");
    // The up is at a datagram after the silence (the first of the second part, or a later
    // one of it when the watch looked only after several had come).
    assert!(t_up <= last_seen(&server) + 1e-3);
    assert!((silence - (t_up - seen1)).abs() < 1e-3, "{silence}");
    assert!(silence >= 1.0, "{silence}");

    let mut streamed = Vec::new();
    while let Ok(tungstenite::Message::Text(t)) = ws.read() {
        let v: Value = serde_json::from_str(&t).unwrap();
        if v["type"] == "event" {
            streamed.push(v["kind"].as_str().unwrap().to_owned());
        }
        if streamed.len() == 2 {
            break;
        }
    }
    assert_eq!(streamed, ["gateway_down", "gateway_up"]);
    server.stop();
}

/// Frames half an hour old that arrive in bursts 3 s apart (a gateway's spool drained after
/// an outage) have no gap in their own times: no `lost` and `found` between the bursts (a
/// wall-clock `lost` would come at each pause, stamped after the next burst's `found`); once
/// they stop, the tag is lost `lost_after_s` after its last estimate, once.
#[test]
fn old_frames_in_bursts_are_no_silence_and_the_end_is_one_lost() {
    let dir = temp_dir("zones-bursts");
    let cfg = css_floor_config(&dir);
    let server = Server::start(&cfg);
    let mut frames = css_floor_frames(24.0);
    for f in &mut frames {
        f.t -= 1_800.0;
    }
    let t0 = frames[0].t;
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    for (i, k) in (0..4).enumerate() {
        let part: Vec<_> = frames
            .iter()
            .filter(|f| f.t >= t0 + 6.0 * f64::from(k) && f.t < t0 + 6.0 * f64::from(k + 1))
            .cloned()
            .collect();
        send_paced(
            &sock,
            &server.udp,
            &datagrams(&part, i as u64 + 1, KEY_HEX),
            KEY_HEX,
        );
        std::thread::sleep(Duration::from_secs(3));
    }
    let tag_events = |server: &Server| -> Vec<Value> {
        all_events(server, "tag=R1", 100)
            .into_iter()
            .filter(|e| e["kind"] == "lost" || e["kind"] == "found")
            .collect()
    };
    assert!(tag_events(&server).is_empty(), "{:?}", tag_events(&server));
    let deadline = Instant::now() + Duration::from_secs(30);
    let lost = loop {
        let got = tag_events(&server);
        if !got.is_empty() {
            break got;
        }
        assert!(Instant::now() < deadline, "never lost");
        std::thread::sleep(Duration::from_millis(200));
    };
    std::thread::sleep(Duration::from_millis(1000));
    assert_eq!(tag_events(&server).len(), 1, "{lost:?}");
    assert_eq!(lost[0]["kind"], "lost");
    let t = lost[0]["t"].as_f64().unwrap();
    // The track's newest row is the last estimate (lost_after_s is css-floor's default 10).
    let rows = crate::server::wait_track(&server, "R1", 1);
    let newest = rows.last().unwrap()["t"].as_f64().unwrap();
    assert!(
        (t - (newest + 10.0)).abs() < 1e-6,
        "lost at {t}, last estimate {newest}"
    );
    server.stop();
}

/// An anchor the robot is always near but never ranges to (A5, added to the facility, not to
/// the simulation) is reported down once `server.anchor_down_after_s` after the robot was
/// first near it without its range; the four anchors it ranges to never are; when ranges to
/// A5 come (A1's frames sent again under its name), it is up.
#[test]
fn an_anchor_near_the_tag_that_never_answers_is_down_and_up_when_it_ranges() {
    let dir = temp_dir("zones-anchor");
    let cfg = css_floor_config(&dir);
    let mut text = std::fs::read_to_string(&cfg).unwrap().replacen(
        "udp_listen = \"127.0.0.1:0\"",
        "udp_listen = \"127.0.0.1:0\"\nanchor_down_after_s = 2.0\nanchor_reach_m = 20.0",
        1,
    );
    text.push_str("\n[[anchors]]\nid = \"A5\"\nposition = [4.5, 4.5, 0.0]\nranging = \"css\"\n");
    std::fs::write(&cfg, text).unwrap();
    let server = Server::start(&cfg);
    let frames = css_floor_frames(16.0);
    let t0 = frames[0].t;
    let (first, second): (Vec<_>, Vec<_>) = frames.into_iter().partition(|f| f.t < t0 + 10.0);
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    // Paced by half seconds of frames, so that the once-a-second look sees the estimates go by.
    let send_slices = |frames: &[belfry_proto::Frame], session0: u64| {
        let start = frames[0].t;
        let mut slice = Vec::new();
        let mut k = 0u64;
        for f in frames {
            if f.t >= start + 0.5 * (k + 1) as f64 && !slice.is_empty() {
                send_paced(
                    &sock,
                    &server.udp,
                    &datagrams(&slice, session0 + k, KEY_HEX),
                    KEY_HEX,
                );
                slice.clear();
                k += 1;
                std::thread::sleep(Duration::from_millis(120));
            }
            slice.push(f.clone());
        }
        send_paced(
            &sock,
            &server.udp,
            &datagrams(&slice, session0 + k, KEY_HEX),
            KEY_HEX,
        );
        session0 + k + 1
    };
    let next = send_slices(&first, 1);
    let down = all_events(&server, "kind=anchor_down", 10);
    assert_eq!(down.len(), 1, "{down:?}");
    assert_eq!(down[0]["anchor"], "A5");
    assert_eq!(
        (down[0]["x"].as_f64(), down[0]["y"].as_f64()),
        (Some(4.5), Some(4.5))
    );
    let t = down[0]["t"].as_f64().unwrap();
    assert!(t > t0 + 2.0 && t < t0 + 10.0, "{} s in", t - t0);

    // A5 answers: A1's ranges of the next seconds also under A5's name (A1 keeps answering).
    let renamed: Vec<_> = second
        .iter()
        .flat_map(|f| {
            use belfry_proto::Body;
            let mut copy = f.clone();
            let again = match &mut copy.body {
                Body::Range { anchor, .. }
                | Body::Twr { anchor, .. }
                | Body::Toa { anchor, .. }
                    if anchor.as_str() == "A1" =>
                {
                    *anchor = belfry_proto::AnchorId::new("A5").unwrap();
                    true
                }
                _ => false,
            };
            std::iter::once(f.clone()).chain(again.then_some(copy))
        })
        .collect();
    send_slices(&renamed, next);
    let deadline = Instant::now() + Duration::from_secs(10);
    let up = loop {
        let got = all_events(&server, "kind=anchor_up", 10);
        if !got.is_empty() || Instant::now() > deadline {
            break got;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(up.len(), 1, "{up:?}");
    assert_eq!(up[0]["anchor"], "A5");
    let t_up = up[0]["t"].as_f64().unwrap();
    assert!(t_up >= t0 + 10.0 && t_up > t, "{} s in", t_up - t0);
    let downs = all_events(&server, "kind=anchor_down", 10);
    assert_eq!(downs.len(), 1, "no other anchor down: {downs:?}");
    server.stop();
}
