//! The `belfry` CLI and the client library against a real `belfryd serve`: ephemeral ports, a
//! fresh SQLite file, frames fed through authenticated UDP datagrams; every CLI output is
//! compared with what the library (or plain JSON over HTTP) reads independently.

use std::net::UdpSocket;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use belfry_client::{Client, Error};
use belfry_testkit::{
    ADMIN, KEY_HEX, READ, Server, css_floor_config, css_floor_frames, datagrams, send_paced,
    temp_dir,
};
use futures_util::TryStreamExt;
use serde_json::Value;

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

/// Runs `belfry` with `args` against `url` and `token` (through the environment).
fn belfry(url: &str, token: Option<&str>, args: &[&str]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_belfry"));
    cmd.args(args)
        .env("BELFRY_URL", url)
        .env_remove("BELFRY_TOKEN")
        .stdin(Stdio::null());
    if let Some(t) = token {
        cmd.env("BELFRY_TOKEN", t);
    }
    cmd.output().expect("run belfry")
}

fn ok_stdout(o: &Output) -> String {
    assert!(
        o.status.success(),
        "status {:?}, stderr {}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout.clone()).unwrap()
}

fn json_of(o: &Output) -> Value {
    serde_json::from_str(ok_stdout(o).trim()).expect("JSON output")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Waits until the server has processed and stored everything: the track of `tag` stops
/// growing and the tag list is the same twice in a row.
fn settle(rt: &tokio::runtime::Runtime, c: &Client, tag: &str) -> usize {
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut last = (usize::MAX, Vec::new());
    loop {
        let rows: Vec<_> = rt
            .block_on(std::pin::pin!(c.track_all(tag, None, None, 1000)).try_collect::<Vec<_>>())
            .unwrap();
        let tags = rt.block_on(c.tags()).unwrap();
        let now = (rows.len(), tags);
        if now.0 > 0 && now == last {
            return now.0;
        }
        assert!(Instant::now() < deadline, "the server did not settle");
        last = now;
        std::thread::sleep(Duration::from_millis(500));
    }
}

#[test]
fn cli_commands_match_the_api_of_a_real_server() {
    let dir = temp_dir("cli");
    let cfg = css_floor_config(&dir);
    let server = Server::start(&cfg);
    let url = server.base();
    let rt = rt();
    let c = Client::builder(&url).token(READ).build().unwrap();

    // A live watcher started before any frame arrives.
    let watch = Command::new(env!("CARGO_BIN_EXE_belfry"))
        .args([
            "--url", &url, "--token", READ, "--json", "watch", "R1", "--count", "3",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));

    let frames = css_floor_frames(10.0);
    send_paced(
        &UdpSocket::bind("127.0.0.1:0").unwrap(),
        &server.udp,
        &datagrams(&frames, 1_000_000, KEY_HEX),
        KEY_HEX,
    );
    let n = settle(&rt, &c, "R1");
    assert!(n >= 10, "{n} rows");

    // watch: three estimates of R1, each one stored in the track.
    let w = watch.wait_with_output().unwrap();
    let lines: Vec<Value> = ok_stdout(&w)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 3);
    let all: Vec<_> = rt
        .block_on(std::pin::pin!(c.track_all("R1", None, None, 1000)).try_collect::<Vec<_>>())
        .unwrap();
    for l in &lines {
        assert_eq!(l["tag"], "R1");
        let t = l["t"].as_f64().unwrap();
        let row = all
            .iter()
            .find(|r| r.t == t)
            .expect("watched estimate is stored");
        assert_eq!(l["x"].as_f64().unwrap(), row.x);
    }

    // tags
    let tags = rt.block_on(c.tags()).unwrap();
    assert_eq!(
        json_of(&belfry(&url, Some(READ), &["tags", "--json"])),
        serde_json::to_value(&tags).unwrap()
    );
    let table = ok_stdout(&belfry(&url, Some(READ), &["tags"]));
    assert!(table.starts_with("ID"), "{table}");
    for t in &tags {
        let line = table
            .lines()
            .find(|l| l.starts_with(&format!("{} ", t.id)))
            .expect("a row per tag");
        assert!(line.contains(&format!("{:.3}", t.x)), "{line}");
        assert!(line.ends_with(t.status.as_str()), "{line}");
    }

    // position
    let pos = rt.block_on(c.position("R1")).unwrap();
    assert_eq!(
        json_of(&belfry(&url, Some(READ), &["--json", "position", "R1"])),
        serde_json::to_value(&pos).unwrap()
    );
    let human = ok_stdout(&belfry(&url, Some(READ), &["position", "R1"]));
    assert!(human.starts_with("R1 t="), "{human}");

    // track, all pages (small pages to exercise paging), three formats
    let jsonl = ok_stdout(&belfry(
        &url,
        Some(READ),
        &["track", "R1", "--format", "jsonl", "--page-size", "7"],
    ));
    let rows: Vec<Value> = jsonl
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(rows.len(), all.len());
    assert_eq!(
        rows,
        all.iter()
            .map(|r| serde_json::to_value(r).unwrap())
            .collect::<Vec<_>>()
    );
    let csv = ok_stdout(&belfry(
        &url,
        Some(READ),
        &["track", "R1", "--format", "csv"],
    ));
    let mut csv_lines = csv.lines();
    assert_eq!(
        csv_lines.next().unwrap(),
        "t,x,y,z,status,cov_xx,cov_xy,cov_xz,cov_yy,cov_yz,cov_zz,scale_factor"
    );
    let csv_rows: Vec<&str> = csv_lines.collect();
    assert_eq!(csv_rows.len(), all.len());
    let first: Vec<&str> = csv_rows[0].split(',').collect();
    assert_eq!(first[0].parse::<f64>().unwrap(), all[0].t);
    assert_eq!(first[1].parse::<f64>().unwrap(), all[0].x);
    let geo = json_of(&belfry(
        &url,
        Some(READ),
        &["track", "R1", "--format", "geojson", "--page-size", "5"],
    ));
    assert_eq!(geo["type"], "FeatureCollection");
    let features = geo["features"].as_array().unwrap();
    assert_eq!(features.len(), all.len() + 1);
    assert_eq!(
        features[0]["geometry"]["coordinates"]
            .as_array()
            .unwrap()
            .len(),
        all.len()
    );
    // A time window.
    let (from, to) = (all[2].t, all[5].t);
    let window = ok_stdout(&belfry(
        &url,
        Some(READ),
        &[
            "--json",
            "track",
            "R1",
            "--from",
            &from.to_string(),
            "--to",
            &to.to_string(),
        ],
    ));
    assert_eq!(window.lines().count(), 4);

    // anchors
    let anchors = rt.block_on(c.anchors()).unwrap();
    assert_eq!(
        json_of(&belfry(&url, Some(READ), &["anchors", "list", "--json"])),
        serde_json::to_value(&anchors).unwrap()
    );
    let add = [
        "anchors",
        "add",
        "A9",
        "--at",
        "4.5,-1,0",
        "--ranging",
        "css",
    ];
    let refused = belfry(&url, Some(READ), &add);
    assert_eq!(refused.status.code(), Some(4), "{}", stderr(&refused));
    assert!(
        stderr(&refused).contains("this token may only read"),
        "{}",
        stderr(&refused)
    );
    ok_stdout(&belfry(&url, Some(ADMIN), &add));
    let a9 = rt.block_on(c.anchor("A9")).unwrap();
    assert_eq!(a9.position, [4.5, -1.0, 0.0]);
    ok_stdout(&belfry(&url, Some(ADMIN), &["anchors", "rm", "A9"]));
    assert!(matches!(
        rt.block_on(c.anchor("A9")),
        Err(Error::NotFound(_))
    ));
    let again = belfry(&url, Some(ADMIN), &["anchors", "rm", "A9"]);
    assert_eq!(again.status.code(), Some(5), "{}", stderr(&again));

    // anchors import: a file in the form `anchors list --json` prints
    let file = dir.join("anchors.json");
    std::fs::write(
        &file,
        r#"[{"id":"B1","position":[1.0,2.0,0.0],"ranging":"css"},{"id":"B2","position":[3.0,4.0,0.5],"ranging":"uwb","range_variance":0.01}]"#,
    )
    .unwrap();
    let imported = json_of(&belfry(
        &url,
        Some(ADMIN),
        &["--json", "anchors", "import", file.to_str().unwrap()],
    ));
    assert_eq!(imported.as_array().unwrap().len(), 2);
    let b2 = rt.block_on(c.anchor("B2")).unwrap();
    assert_eq!(b2.range_variance, Some(0.01));
    assert_eq!(serde_json::to_value(&b2).unwrap(), imported[1]);
    std::fs::write(&file, "not json").unwrap();
    let bad_file = belfry(
        &url,
        Some(ADMIN),
        &["anchors", "import", file.to_str().unwrap()],
    );
    assert_eq!(bad_file.status.code(), Some(2), "{}", stderr(&bad_file));
    for id in ["B1", "B2"] {
        ok_stdout(&belfry(&url, Some(ADMIN), &["anchors", "rm", id]));
    }
    assert_eq!(rt.block_on(c.anchors()).unwrap(), anchors);

    // plan
    let g = rt.block_on(c.geometry_at(4.5, 4.5, 0.0)).unwrap();
    assert_eq!(
        json_of(&belfry(
            &url,
            Some(READ),
            &["plan", "--at", "4.5,4.5,0", "--json"]
        )),
        serde_json::to_value(&g).unwrap()
    );
    let plan = ok_stdout(&belfry(&url, Some(READ), &["plan", "--at", "4.5,4.5,0"]));
    assert!(plan.contains(&format!("{:.3}", g.gdop)), "{plan}");

    // gateways
    let gws = rt.block_on(c.gateways()).unwrap();
    let cli_gws = json_of(&belfry(&url, Some(READ), &["gateways", "--json"]));
    assert_eq!(cli_gws, serde_json::to_value(&gws).unwrap());
    assert!(gws[0].frames > 0);

    // errors: bad token, no token, unknown tag, bad usage
    let bad = belfry(&url, Some("nope"), &["tags"]);
    assert_eq!(bad.status.code(), Some(4));
    assert!(stderr(&bad).contains("invalid token"), "{}", stderr(&bad));
    assert!(matches!(
        rt.block_on(Client::builder(&url).token("nope").build().unwrap().tags()),
        Err(Error::Unauthorized(m)) if m == "invalid token"
    ));
    let none = belfry(&url, None, &["tags"]);
    assert_eq!(none.status.code(), Some(4), "{}", stderr(&none));
    let unknown = belfry(&url, Some(READ), &["position", "NOPE"]);
    assert_eq!(unknown.status.code(), Some(5));
    assert!(
        stderr(&unknown).contains("unknown tag \"NOPE\""),
        "{}",
        stderr(&unknown)
    );
    let usage = belfry(&url, Some(READ), &["plan", "--at", "1,2"]);
    assert_eq!(usage.status.code(), Some(2));
    let health = json_of(&belfry(&url, None, &["health", "--json"]));
    assert_eq!(health["status"], "ok");
}

#[test]
fn an_unreachable_server_exits_3() {
    // A port that was just free: nothing listens there.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let url = format!("http://127.0.0.1:{port}");
    let o = belfry(&url, Some(READ), &["tags"]);
    assert_eq!(o.status.code(), Some(3), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("cannot reach the server"),
        "{}",
        stderr(&o)
    );
    let c = Client::builder(&url).build().unwrap();
    assert!(matches!(
        rt().block_on(c.tags()),
        Err(Error::Unreachable(_))
    ));
}

#[test]
fn the_stream_resumes_after_a_server_restart_without_duplicates() {
    let dir = temp_dir("restart");
    // A fixed port (just free), so that the restarted server has the same URL.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let cfg = css_floor_config(&dir);
    let text = std::fs::read_to_string(&cfg).unwrap().replace(
        "http_listen = \"127.0.0.1:0\"",
        &format!("http_listen = \"127.0.0.1:{port}\""),
    );
    std::fs::write(&cfg, text).unwrap();
    let server = Server::start(&cfg);
    let url = server.base();

    let (tx, rx) = std::sync::mpsc::channel();
    let client = Client::builder(&url)
        .token(READ)
        .backoff(belfry_client::Backoff {
            initial: Duration::from_millis(100),
            max: Duration::from_millis(500),
        })
        .build()
        .unwrap();
    std::thread::spawn(move || {
        rt().block_on(async move {
            use futures_util::StreamExt;
            let tag = belfry_proto::TagId::new("R1").unwrap();
            let mut s = std::pin::pin!(client.stream(&[tag]));
            while let Some(e) = s.next().await {
                if tx.send(e).is_err() {
                    break;
                }
            }
        });
    });
    std::thread::sleep(Duration::from_millis(500));

    let frames = css_floor_frames(10.0);
    let mid = frames[0].t + 5.0;
    let (first, _) = frames.split_at(frames.iter().position(|f| f.t >= mid).unwrap());
    send_paced(
        &UdpSocket::bind("127.0.0.1:0").unwrap(),
        &server.udp,
        &datagrams(first, 1_000_000, KEY_HEX),
        KEY_HEX,
    );
    let mut seen = Vec::new();
    while let Ok(e) = rx.recv_timeout(Duration::from_secs(2)) {
        seen.push(e.unwrap().t);
    }
    assert!(!seen.is_empty(), "estimates before the restart");
    let before = seen.len();
    let last_before = *seen.last().unwrap();

    server.stop();
    let server = Server::start(&cfg);
    assert_eq!(server.base(), url);
    // Every frame again (the first half too) in a new session: the server may re-estimate
    // epochs the stream already yielded; the client must not yield them twice.
    std::thread::sleep(Duration::from_secs(1));
    send_paced(
        &UdpSocket::bind("127.0.0.1:0").unwrap(),
        &server.udp,
        &datagrams(&frames, 2_000_000, KEY_HEX),
        KEY_HEX,
    );
    while let Ok(e) = rx.recv_timeout(Duration::from_secs(3)) {
        seen.push(e.unwrap().t);
    }
    assert!(seen.len() > before, "estimates after the restart");
    assert!(seen[before] > last_before);
    assert!(
        seen.windows(2).all(|w| w[0] < w[1]),
        "strictly increasing, no duplicates: {seen:?}"
    );
}
