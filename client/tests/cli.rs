//! The `belfry` CLI and the client library against a real `belfryd serve`: ephemeral ports, a
//! fresh SQLite file, frames fed through authenticated UDP datagrams; every CLI output is
//! compared with what the library (or plain JSON over HTTP) reads independently.

use std::net::UdpSocket;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use belfry_client::{Client, Error};
use belfry_proto::api::PositionResponse;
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
        .env_remove("BELFRY_CA_CERT")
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

/// `watch --table`'s `T`: the time of day `HH:MM:SS.mmm` of `t` in local time (the CLI's
/// default style, in the time zone this process and its children share).
fn clock(t: f64) -> String {
    belfry_client::when::TimeStyle::local().format(t)[11..23].to_owned()
}

/// Polls `cond` every 50 ms until it holds; panics naming `what` after 30 s.
fn wait_for(what: &str, mut cond: impl FnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(30);
    while !cond() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The server's `belfry_ws_subscribers` gauge (`/metrics`, no token needed).
fn subscribers(rt: &tokio::runtime::Runtime, base: &str) -> f64 {
    let text = rt
        .block_on(async { reqwest::get(format!("{base}/metrics")).await?.text().await })
        .expect("GET /metrics");
    text.lines()
        .find_map(|l| l.strip_prefix("belfry_ws_subscribers "))
        .map_or(0.0, |v| v.trim().parse().expect("a number"))
}

/// Waits until `n` WebSocket subscribers are connected to the server at `base`.
fn wait_subscribers(rt: &tokio::runtime::Runtime, base: &str, n: usize) {
    wait_for(&format!("{n} stream subscribers"), || {
        subscribers(rt, base) >= n as f64
    });
}

/// Spawns `belfry` with `args` (URL and token in `args`), stdout and stderr piped.
fn spawn_belfry(args: &[&str]) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_belfry"))
        .args(args)
        .env_remove("BELFRY_URL")
        .env_remove("BELFRY_TOKEN")
        .env_remove("BELFRY_CA_CERT")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn belfry")
}

/// Waits until the server has processed and stored everything: the track of `tag` ends with
/// the tag's latest estimate, and it and the tag list are the same twice in a row.
fn settle(rt: &tokio::runtime::Runtime, c: &Client, tag: &str) -> usize {
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut last = (usize::MAX, Vec::new());
    loop {
        let rows: Vec<_> = rt
            .block_on(std::pin::pin!(c.track_all(tag, None, None, 1000)).try_collect::<Vec<_>>())
            .unwrap();
        let tags = rt.block_on(c.tags()).unwrap();
        // The store has the tag's latest estimate (it writes in batches, up to 1 s late).
        let stored_latest = tags
            .iter()
            .find(|t| t.id.as_str() == tag)
            .is_some_and(|t| rows.last().is_some_and(|r| r.t == t.t));
        let now = (rows.len(), tags);
        if stored_latest && now == last {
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

    // Live watchers started (and connected) before any frame arrives: one line per
    // estimate, and the table as JSON snapshots and as text snapshots (stdout is a pipe).
    let watch = spawn_belfry(&[
        "--url", &url, "--token", READ, "--json", "watch", "R1", "--count", "3",
    ]);
    let table_json = spawn_belfry(&[
        "--url",
        &url,
        "--token",
        READ,
        "--json",
        "watch",
        "--table",
        "--count",
        "6",
        "--interval",
        "0.05",
    ]);
    let table_text = spawn_belfry(&[
        "--url",
        &url,
        "--token",
        READ,
        "watch",
        "R1",
        "--table",
        "--count",
        "6",
        "--interval",
        "0.05",
    ]);
    wait_subscribers(&rt, &url, 3);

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

    // watch --table --json: one JSON array (latest estimate per tag) per snapshot; the
    // watcher saw every estimate from the first, so after 6 the row is the 6th stored one.
    let snaps: Vec<Value> = ok_stdout(&table_json.wait_with_output().unwrap())
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON array per line"))
        .collect();
    assert!(!snaps.is_empty());
    let mut last_t = f64::NEG_INFINITY;
    for snap in &snaps {
        let rows = snap.as_array().unwrap();
        assert_eq!(rows.len(), 1, "one row per tag (only R1): {snap}");
        let t = rows[0]["t"].as_f64().unwrap();
        assert!(t > last_t, "each snapshot is newer than the previous");
        last_t = t;
    }
    let final_row = &snaps.last().unwrap()[0];
    assert_eq!(final_row["tag"], "R1");
    assert_eq!(final_row["t"].as_f64().unwrap(), all[5].t);
    assert_eq!(final_row["x"].as_f64().unwrap(), all[5].x);
    assert_eq!(final_row["y"].as_f64().unwrap(), all[5].y);
    // watch --table (text, not a terminal): snapshots of a header and one row per tag,
    // appended, no ANSI codes; the last one has the 6th estimate and N = 6.
    let text = ok_stdout(&table_text.wait_with_output().unwrap());
    assert!(
        !text.contains('\x1b'),
        "no escape codes off a terminal: {text:?}"
    );
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len() % 2, 0, "header + one row per snapshot: {text}");
    for pair in lines.chunks(2) {
        assert!(pair[0].starts_with("TAG "), "{text}");
        assert!(pair[1].starts_with("R1 "), "{text}");
    }
    let last: Vec<&str> = lines.last().unwrap().split_whitespace().collect();
    assert_eq!(
        last,
        [
            "R1",
            &clock(all[5].t),
            &format!("{:.3}", all[5].x),
            &format!("{:.3}", all[5].y),
            &format!("{:.3}", all[5].z),
            all[5].status.as_str(),
            "6"
        ]
    );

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
    // Readable times: --utc as RFC 3339 with Z, else local time with its offset (here a
    // zone given as POSIX TZ: UTC+05:30 all year); each parses back to the estimate's t
    // to the millisecond.
    let t_of = |text: &str| -> String {
        text.split(' ')
            .find_map(|w| w.strip_prefix("t="))
            .expect("t=")
            .to_owned()
    };
    let utc = t_of(&ok_stdout(&belfry(
        &url,
        Some(READ),
        &["--utc", "position", "R1"],
    )));
    assert!(utc.ends_with('Z') && utc.contains('T'), "{utc}");
    let local = {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_belfry"));
        cmd.args(["position", "R1"])
            .env("BELFRY_URL", &url)
            .env("BELFRY_TOKEN", READ)
            .env("TZ", "IST-5:30");
        t_of(&ok_stdout(&cmd.output().unwrap()))
    };
    assert!(local.ends_with("+05:30"), "{local}");
    let PositionResponse::Estimate(e) = &pos else {
        panic!("a live estimate: {pos:?}")
    };
    for text in [&utc, &local] {
        let back = belfry_client::when::parse_when(text, 0.0).unwrap();
        assert!(
            (back - e.t).abs() <= 0.000_5 + 1e-6,
            "{text} is not {}",
            e.t
        );
    }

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

/// A config of the css-floor facility in `dir` with a fixed HTTP port (just free), so that a
/// restarted server has the same URL.
fn fixed_port_config(dir: &std::path::Path) -> std::path::PathBuf {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let cfg = css_floor_config(dir);
    let text = std::fs::read_to_string(&cfg).unwrap().replace(
        "http_listen = \"127.0.0.1:0\"",
        &format!("http_listen = \"127.0.0.1:{port}\""),
    );
    std::fs::write(&cfg, text).unwrap();
    cfg
}

/// The library's stream across a server restart (same SQLite file, same ports): two tags
/// with epochs at the same times, and after the restart every frame is sent again in a new
/// gateway session, so the new server re-estimates epochs the stream already yielded. The
/// stream must yield each estimate at most once, in increasing `t` per tag (a single mark
/// over all tags would drop R2's epochs, which share R1's times), and every estimate made
/// after the restart that is newer than what was yielded before.
#[test]
fn the_stream_resumes_after_a_server_restart_without_duplicates() {
    use belfry_proto::api::Estimate;
    use std::collections::BTreeMap;

    let dir = temp_dir("restart");
    let cfg = fixed_port_config(&dir);
    let server = Server::start(&cfg);
    let url = server.base();
    let rt = rt();
    let c = Client::builder(&url).token(READ).build().unwrap();

    let (tx, rx) = std::sync::mpsc::channel::<Result<Estimate, Error>>();
    let client = Client::builder(&url)
        .token(READ)
        .backoff(belfry_client::Backoff {
            initial: Duration::from_millis(100),
            max: Duration::from_millis(500),
        })
        .build()
        .unwrap();
    std::thread::spawn(move || {
        self::rt().block_on(async move {
            use futures_util::StreamExt;
            let mut s = std::pin::pin!(client.stream(&[]));
            while let Some(e) = s.next().await {
                if tx.send(e).is_err() {
                    break;
                }
            }
        });
    });
    wait_subscribers(&rt, &url, 1);

    // R1's frames and a copy for R2 with the same times.
    let mut frames = css_floor_frames(10.0);
    let r2: Vec<_> = frames
        .iter()
        .cloned()
        .map(|mut f| {
            f.tag = belfry_proto::TagId::new("R2").unwrap();
            f
        })
        .collect();
    frames.extend(r2);
    frames.sort_by(|a, b| a.t.total_cmp(&b.t));
    let mid = frames[0].t + 5.0;
    let first: Vec<_> = frames.iter().filter(|f| f.t < mid).cloned().collect();

    let mut seen: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    // Receives until, for every tag the server lists, the stream has yielded the server's
    // latest estimate of it (and at least `want` tags).
    let caught_up = |seen: &mut BTreeMap<String, Vec<f64>>, want: usize| {
        wait_for("the stream to catch up with the server", || {
            while let Ok(e) = rx.try_recv() {
                let e = e.expect("the stream yields no error across a restart");
                seen.entry(e.tag.to_string()).or_default().push(e.t);
            }
            let tags = rt.block_on(c.tags()).unwrap();
            tags.len() >= want
                && tags
                    .iter()
                    .all(|t| seen.get(t.id.as_str()).and_then(|v| v.last()) == Some(&t.t))
        });
    };

    send_paced(
        &UdpSocket::bind("127.0.0.1:0").unwrap(),
        &server.udp,
        &datagrams(&first, 1_000_000, KEY_HEX),
        KEY_HEX,
    );
    caught_up(&mut seen, 2);
    let before: BTreeMap<String, (usize, f64)> = seen
        .iter()
        .map(|(k, v)| (k.clone(), (v.len(), *v.last().unwrap())))
        .collect();

    server.stop();
    let server = Server::start(&cfg);
    assert_eq!(server.base(), url);
    // The stream reconnects by itself (backoff up to 500 ms).
    wait_subscribers(&rt, &url, 1);
    send_paced(
        &UdpSocket::bind("127.0.0.1:0").unwrap(),
        &server.udp,
        &datagrams(&frames, 2_000_000, KEY_HEX),
        KEY_HEX,
    );
    // Caught up with the new server's latest estimates, which are later than before.
    wait_for("the new server's estimates to pass the old ones", || {
        let tags = rt.block_on(c.tags()).unwrap();
        tags.len() == 2 && tags.iter().all(|t| t.t > before[t.id.as_str()].1)
    });
    // The pipeline may still be working through the frames just sent: catching up with the
    // latest estimate *now* would leave later ones unread (seen under load: the stream had
    // yielded 16 of R1's estimates, the store then held 18). Wait until the server has
    // settled, then catch up with its final estimates.
    for tag in ["R1", "R2"] {
        settle(&rt, &c, tag);
    }
    caught_up(&mut seen, 2);

    for (tag, ts) in &seen {
        assert!(
            ts.windows(2).all(|w| w[0] < w[1]),
            "{tag}: strictly increasing, so no duplicates: {ts:?}"
        );
        let (n_before, last_before) = before[tag];
        assert!(ts.len() > n_before, "{tag}: estimates after the restart");
        // Every estimate the store holds after the last one yielded before the restart was
        // made by the new server, and each was yielded exactly once (the store writes in
        // batches: wait until it has everything).
        settle(&rt, &c, tag);
        let stored: Vec<f64> = rt
            .block_on(std::pin::pin!(c.track_all(tag, None, None, 1000)).try_collect::<Vec<_>>())
            .unwrap()
            .into_iter()
            .map(|r| r.t)
            .collect();
        let stored_after: Vec<f64> = stored
            .iter()
            .copied()
            .filter(|t| *t > last_before)
            .collect();
        assert_eq!(ts[n_before..], stored_after[..], "{tag}");
        for t in &ts[..n_before] {
            assert!(stored.contains(t), "{tag}: {t} was stored");
        }
    }
}

/// A minimal terminal: applies text, `\r`, `\n`, cursor up (`ESC [ n A`), clear line
/// (`ESC [ 2 K`) and clear below (`ESC [ J`) to a screen of lines, and returns the screen.
fn emulate_terminal(out: &str) -> Vec<String> {
    let mut screen: Vec<String> = vec![String::new()];
    let (mut row, mut col) = (0usize, 0usize);
    let mut chars = out.chars().peekable();
    while let Some(ch) = chars.next() {
        match ch {
            '\r' => col = 0,
            '\n' => {
                row += 1;
                col = 0;
                if screen.len() <= row {
                    screen.push(String::new());
                }
            }
            '\x1b' => {
                assert_eq!(chars.next(), Some('['), "CSI expected in {out:?}");
                let mut arg = String::new();
                let cmd = loop {
                    let c = chars.next().expect("a complete escape sequence");
                    if c.is_ascii_digit() {
                        arg.push(c);
                    } else {
                        break c;
                    }
                };
                match cmd {
                    'A' => row = row.saturating_sub(arg.parse().unwrap_or(1)),
                    'K' => screen[row].clear(),
                    'J' => {
                        screen[row].truncate(col);
                        screen.truncate(row + 1);
                    }
                    other => panic!("unexpected escape {other:?} in {out:?}"),
                }
            }
            c => {
                let line = &mut screen[row];
                // Overwrite at `col` (lines here are ASCII).
                if col < line.len() {
                    line.replace_range(col..=col, &c.to_string());
                } else {
                    line.push(c);
                }
                col += 1;
            }
        }
    }
    while screen.last().is_some_and(String::is_empty) {
        screen.pop();
    }
    screen
}

/// `watch --table` on a terminal (a pseudo-terminal from `script`): the table is redrawn in
/// place, so the screen ends with exactly one header and one row per tag, the latest.
#[test]
fn watch_table_redraws_in_place_on_a_terminal() {
    let dir = temp_dir("tty");
    let cfg = css_floor_config(&dir);
    let server = Server::start(&cfg);
    let url = server.base();
    let rt = rt();
    let c = Client::builder(&url).token(READ).build().unwrap();

    let cmd = format!(
        "{} --url {url} --token {READ} watch --table --interval 0.05",
        env!("CARGO_BIN_EXE_belfry")
    );
    let mut child = Command::new("script")
        .args(["-q", "-e", "-c", &cmd, "/dev/null"])
        .env_remove("BELFRY_CA_CERT")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("`script` (util-linux) runs the CLI on a pseudo-terminal");
    let shared = std::sync::Arc::new(std::sync::Mutex::new(Vec::<u8>::new()));
    let reader = {
        let shared = shared.clone();
        let mut out = child.stdout.take().unwrap();
        std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while let Ok(n) = std::io::Read::read(&mut out, &mut buf) {
                if n == 0 {
                    break;
                }
                shared.lock().unwrap().extend_from_slice(&buf[..n]);
            }
        })
    };
    let screen = || emulate_terminal(&String::from_utf8_lossy(&shared.lock().unwrap()));
    wait_subscribers(&rt, &url, 1);

    // Two bursts of frames; the second only once the first is on the screen, so that the
    // table is drawn at least twice.
    let frames = css_floor_frames(10.0);
    let mid = frames[0].t + 5.0;
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    let (first, second): (Vec<_>, Vec<_>) = frames.iter().cloned().partition(|f| f.t < mid);
    send_paced(&sock, &server.udp, &datagrams(&first, 1, KEY_HEX), KEY_HEX);
    wait_for("the first drawing", || {
        screen().iter().any(|l| l.starts_with("R1 "))
    });
    send_paced(&sock, &server.udp, &datagrams(&second, 2, KEY_HEX), KEY_HEX);
    let n = settle(&rt, &c, "R1");
    let latest = rt.block_on(c.tags()).unwrap().remove(0);
    // The T column: the time of day, in the zone the CLI (a child of this test) sees too.
    let want_row = clock(latest.t);
    wait_for("the latest estimate on the screen", || {
        screen()
            .iter()
            .any(|l| l.starts_with("R1 ") && l.contains(&want_row))
    });
    let _ = child.kill();
    let _ = child.wait();
    let _ = reader.join();

    let raw = String::from_utf8_lossy(&shared.lock().unwrap()).into_owned();
    assert!(
        raw.contains("\x1b[2A"),
        "redrawn over header + row: {raw:?}"
    );
    let screen = emulate_terminal(&raw);
    assert_eq!(screen.len(), 2, "one header and one row: {screen:#?}");
    assert!(screen[0].starts_with("TAG "), "{screen:#?}");
    let cells: Vec<&str> = screen[1].split_whitespace().collect();
    assert_eq!(cells[0], "R1");
    assert_eq!(cells[1], want_row);
    assert_eq!(cells[2], format!("{:.3}", latest.x));
    assert_eq!(cells[6], n.to_string(), "every stored estimate was counted");
}

/// The eigenvalues-based figures of a 2-D layout at `p`, computed here from the anchors
/// alone: A has the unit vectors to the anchors as rows; `(gdop, s_min)` with
/// `gdop = sqrt(trace((A^T A)^-1))` and `s_min` the smallest singular value of A.
fn hand_geometry(anchors: &[[f64; 2]], p: [f64; 2]) -> Option<(f64, f64)> {
    let (mut a, mut b, mut d) = (0.0, 0.0, 0.0); // A^T A = [[a, b], [b, d]]
    for q in anchors {
        let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
        let r = dx.hypot(dy);
        if r < 1e-6 {
            return None; // at an anchor: no line of sight
        }
        let (ux, uy) = (dx / r, dy / r);
        a += ux * ux;
        b += ux * uy;
        d += uy * uy;
    }
    let det = a * d - b * b;
    let trace_inv = (a + d) / det;
    let lambda_min = (a + d) / 2.0 - (((a - d) / 2.0).powi(2) + b * b).sqrt();
    Some((trace_inv.sqrt(), lambda_min.sqrt()))
}

/// `plan` without `--at`: the grid, as CSV and JSON, against the point endpoint at some
/// cells and against the geometry computed by hand at every cell.
#[test]
fn plan_grid_matches_the_point_geometry_and_hand_derived_values() {
    let dir = temp_dir("grid");
    let server = Server::start(&css_floor_config(&dir));
    let url = server.base();
    let rt = rt();
    let c = Client::builder(&url).token(READ).build().unwrap();
    let anchors: Vec<[f64; 2]> = rt
        .block_on(c.anchors())
        .unwrap()
        .iter()
        .map(|a| [a.position[0], a.position[1]])
        .collect();
    assert_eq!(anchors.len(), 4);

    let args = [
        "plan",
        "--step",
        "1.5",
        "--bounds",
        "0,0,9,9",
        "--range-error",
        "0.5",
    ];
    let csv = ok_stdout(&belfry(&url, Some(READ), &args));
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some("x,y,max_position_error_m,gdop"));
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 7 * 7, "0, 1.5, .., 9 in x and y");
    let mut singular = 0;
    for (i, r) in rows.iter().enumerate() {
        let (x, y): (f64, f64) = (r[0].parse().unwrap(), r[1].parse().unwrap());
        // Row-major from (xmin, ymin).
        assert_eq!((x, y), ((i % 7) as f64 * 1.5, (i / 7) as f64 * 1.5));
        match hand_geometry(&anchors, [x, y]) {
            None => {
                assert_eq!((r[2], r[3]), ("", ""), "singular at an anchor ({x}, {y})");
                singular += 1;
            }
            Some((gdop, s_min)) => {
                let err: f64 = r[2].parse().unwrap();
                let g: f64 = r[3].parse().unwrap();
                // e * sqrt(n) / s_min with e = 0.5 m and n = 4 anchors.
                let want_err = 0.5 * 2.0 / s_min;
                assert!((g - gdop).abs() < 1e-9, "gdop at ({x}, {y}): {g} vs {gdop}");
                assert!((err - want_err).abs() < 1e-9, "bound at ({x}, {y}): {err}");
            }
        }
    }
    assert_eq!(singular, 4, "the four corners are anchors");
    // The centre by hand: unit vectors on the diagonals, A^T A = 2 I, GDOP 1, s_min sqrt 2.
    let centre = &rows[3 * 7 + 3];
    assert_eq!((centre[0], centre[1]), ("4.5", "4.5"));
    assert!((centre[3].parse::<f64>().unwrap() - 1.0).abs() < 1e-12);
    assert!((centre[2].parse::<f64>().unwrap() - 2f64.sqrt() * 0.5).abs() < 1e-12);

    // --json is the server's grid; its cells equal the point endpoint's answers.
    let mut json_args = args.to_vec();
    json_args.push("--json");
    let grid: belfry_proto::api::GeometryGrid =
        serde_json::from_value(json_of(&belfry(&url, Some(READ), &json_args))).unwrap();
    assert_eq!(
        (grid.nx, grid.ny, grid.step, grid.range_error_m),
        (7, 7, 1.5, 0.5)
    );
    for i in [1usize, 8, 17, 24, 30, 47] {
        let (x, y) = ((i % 7) as f64 * 1.5, (i / 7) as f64 * 1.5);
        let q = belfry_proto::api::GeometryQuery {
            at: format!("{x},{y},0"),
            range_error: Some(0.5),
            dims: None,
        };
        let point = rt.block_on(c.geometry(&q)).unwrap();
        assert_eq!(grid.gdop[i], Some(point.gdop), "gdop at ({x}, {y})");
        assert_eq!(
            grid.max_position_error_m[i],
            Some(point.max_position_error_m),
            "bound at ({x}, {y})"
        );
        let csv_gdop: f64 = rows[i][3].parse().unwrap();
        assert_eq!(csv_gdop, point.gdop, "CSV keeps every digit");
    }
    // At an anchor the point endpoint refuses (422) what the grid leaves empty.
    assert!(matches!(
        rt.block_on(c.geometry_at(0.0, 0.0, 0.0)),
        Err(Error::Refused { status: 422, .. })
    ));
    // The CLI says which anchor (css-floor's A1 is at the origin), as the user's mistake.
    let out = belfry(&url, Some(READ), &["plan", "--at", "0,0,0"]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("position of anchor A1") && err.starts_with("belfry: refused (422): "),
        "{err}"
    );
    assert!(!err.contains("server error"), "{err}");
    // The server's defaults (bounds: the anchors' box plus 1 m, step 0.5).
    let default = json_of(&belfry(&url, Some(READ), &["plan", "--json"]));
    assert_eq!(
        (default["xmin"].as_f64(), default["nx"].as_u64()),
        (Some(-1.0), Some(23))
    );
    // --at with options: the point endpoint's answer.
    let at = json_of(&belfry(
        &url,
        Some(READ),
        &["plan", "--at", "3,4,0", "--range-error", "0.25", "--json"],
    ));
    assert_eq!(at["range_error_m"], 0.25);
    let (gdop, s_min) = hand_geometry(&anchors, [3.0, 4.0]).unwrap();
    assert!((at["gdop"].as_f64().unwrap() - gdop).abs() < 1e-9);
    assert!((at["max_position_error_m"].as_f64().unwrap() - 0.25 * 2.0 / s_min).abs() < 1e-9);
    // Usage errors: grid options with --at, bad bounds.
    for bad in [
        &["plan", "--at", "1,2,0", "--step", "1"][..],
        &["plan", "--bounds", "9,0,0,9"],
        &["plan", "--dims", "2"],
    ] {
        let o = belfry(&url, Some(READ), bad);
        assert_eq!(o.status.code(), Some(2), "{bad:?}: {}", stderr(&o));
    }
}

/// A test PKI made with rcgen: a CA and a server certificate it signed for `127.0.0.1` and
/// `localhost`.
struct TestPki {
    /// The CA certificate, PEM (what `--ca-cert` is given).
    ca_pem: String,
    /// The server certificate, DER.
    cert: rustls_pki_types::CertificateDer<'static>,
    /// The server's private key, PKCS#8 DER.
    key: Vec<u8>,
    /// The server certificate and key, PEM (what `[server] tls_cert` / `tls_key` name).
    cert_pem: String,
    key_pem: String,
}

fn test_pki() -> TestPki {
    use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, DnType, IsCa, KeyPair};
    let mut ca = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.distinguished_name
        .push(DnType::CommonName, "Belfry test CA");
    let ca = CertifiedIssuer::self_signed(ca, KeyPair::generate().unwrap()).unwrap();
    let key = KeyPair::generate().unwrap();
    let cert = CertificateParams::new(vec!["127.0.0.1".to_owned(), "localhost".to_owned()])
        .unwrap()
        .signed_by(&key, &ca)
        .unwrap();
    TestPki {
        ca_pem: ca.pem(),
        cert: cert.der().clone(),
        key: key.serialize_der(),
        cert_pem: cert.pem(),
        key_pem: key.serialize_pem(),
    }
}

/// A TLS-terminating proxy on an ephemeral loopback port in front of `backend` (a plain
/// `host:port`), as a reverse proxy in front of belfryd would be. Runs on its own thread
/// until the test process exits. Returns its address.
fn tls_proxy(backend: String, pki: &TestPki) -> std::net::SocketAddr {
    use std::sync::Arc;
    #[allow(deprecated)] // ring, as the client (see client/src/tls.rs)
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let config = rustls::ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_no_client_auth()
        .with_single_cert(
            vec![pki.cert.clone()],
            rustls_pki_types::PrivateKeyDer::Pkcs8(pki.key.clone().into()),
        )
        .unwrap();
    let acceptor = tokio_rustls::TlsAcceptor::from(Arc::new(config));
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    listener.set_nonblocking(true).unwrap();
    let addr = listener.local_addr().unwrap();
    std::thread::spawn(move || {
        rt().block_on(async move {
            let listener = tokio::net::TcpListener::from_std(listener).unwrap();
            loop {
                let Ok((tcp, _)) = listener.accept().await else {
                    continue;
                };
                let (acceptor, backend) = (acceptor.clone(), backend.clone());
                tokio::spawn(async move {
                    // A client that refuses the certificate aborts the handshake: nothing to do.
                    let Ok(mut tls) = acceptor.accept(tcp).await else {
                        return;
                    };
                    let Ok(mut up) = tokio::net::TcpStream::connect(&backend).await else {
                        return;
                    };
                    let _ = tokio::io::copy_bidirectional(&mut tls, &mut up).await;
                });
            }
        });
    });
    addr
}

/// https and wss through a TLS proxy with a private CA: with `--ca-cert` (or BELFRY_CA_CERT,
/// or `ClientBuilder::ca_cert_pem`) every command and the stream work and answer what plain
/// HTTP answers; without it the certificate is refused: exit code 6 and a message that says
/// so; a plain-HTTP port behind an https URL is a TLS failure too.
#[test]
fn https_and_wss_through_a_tls_proxy_with_a_private_ca() {
    use futures_util::StreamExt;

    let dir = temp_dir("tls");
    let server = Server::start(&css_floor_config(&dir));
    let plain = server.base();
    let pki = test_pki();
    let proxy = tls_proxy(server.http.clone(), &pki);
    let https = format!("https://{proxy}");
    let ca = dir.join("ca.pem");
    std::fs::write(&ca, &pki.ca_pem).unwrap();
    let ca = ca.to_str().unwrap();
    let rt = rt();
    let c = Client::builder(&plain).token(READ).build().unwrap();
    let tc = Client::builder(&https)
        .token(READ)
        .ca_cert_pem(pki.ca_pem.clone())
        .build()
        .unwrap();

    // Watchers over wss, connected before the frames: the CLI (flag), the library, and a
    // CLI without the CA that must fail.
    let watch = spawn_belfry(&[
        "--url",
        &https,
        "--token",
        READ,
        "--ca-cert",
        ca,
        "--json",
        "watch",
        "R1",
        "--count",
        "4",
    ]);
    let (tx, rx) = std::sync::mpsc::channel();
    let stream_client = tc.clone();
    std::thread::spawn(move || {
        self::rt().block_on(async move {
            let tag = belfry_proto::TagId::new("R1").unwrap();
            let mut s = std::pin::pin!(stream_client.stream(&[tag]).take(4));
            while let Some(e) = s.next().await {
                let _ = tx.send(e);
            }
        });
    });
    wait_subscribers(&rt, &plain, 2);
    let untrusted_watch = belfry(&https, Some(READ), &["watch", "R1", "--count", "1"]);
    assert_eq!(
        untrusted_watch.status.code(),
        Some(6),
        "{}",
        stderr(&untrusted_watch)
    );
    assert!(
        stderr(&untrusted_watch).contains("certificate"),
        "{}",
        stderr(&untrusted_watch)
    );

    let frames = css_floor_frames(6.0);
    send_paced(
        &UdpSocket::bind("127.0.0.1:0").unwrap(),
        &server.udp,
        &datagrams(&frames, 1, KEY_HEX),
        KEY_HEX,
    );
    settle(&rt, &c, "R1");
    let all: Vec<_> = rt
        .block_on(std::pin::pin!(c.track_all("R1", None, None, 1000)).try_collect::<Vec<_>>())
        .unwrap();

    // The stream over wss: the first four estimates, as stored.
    let lines: Vec<Value> = ok_stdout(&watch.wait_with_output().unwrap())
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let lib: Vec<_> = (0..4)
        .map(|_| {
            rx.recv_timeout(Duration::from_secs(30))
                .expect("an estimate over wss")
                .expect("no stream error")
        })
        .collect();
    assert_eq!(lines.len(), 4);
    for (i, (l, e)) in lines.iter().zip(&lib).enumerate() {
        assert_eq!(l["t"].as_f64().unwrap(), all[i].t);
        assert_eq!(l["x"].as_f64().unwrap(), all[i].x);
        assert_eq!((e.t, e.x), (all[i].t, all[i].x));
    }

    // REST over https, through BELFRY_CA_CERT this time: the same answers as plain HTTP.
    let over_tls = |args: &[&str]| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_belfry"));
        cmd.args(args)
            .env("BELFRY_URL", &https)
            .env("BELFRY_TOKEN", READ)
            .env("BELFRY_CA_CERT", ca)
            .stdin(Stdio::null());
        cmd.output().unwrap()
    };
    let tags = rt.block_on(c.tags()).unwrap();
    assert_eq!(
        json_of(&over_tls(&["tags", "--json"])),
        serde_json::to_value(&tags).unwrap()
    );
    assert_eq!(
        json_of(&over_tls(&["position", "R1", "--json"])),
        serde_json::to_value(rt.block_on(c.position("R1")).unwrap()).unwrap()
    );
    let jsonl = ok_stdout(&over_tls(&["track", "R1", "--json", "--page-size", "3"]));
    assert_eq!(jsonl.lines().count(), all.len());
    assert_eq!(
        json_of(&over_tls(&["anchors", "list", "--json"])),
        serde_json::to_value(rt.block_on(c.anchors()).unwrap()).unwrap()
    );
    assert_eq!(
        json_of(&over_tls(&["plan", "--at", "4.5,4.5,0", "--json"])),
        serde_json::to_value(rt.block_on(c.geometry_at(4.5, 4.5, 0.0)).unwrap()).unwrap()
    );
    assert_eq!(
        rt.block_on(tc.gateways()).unwrap(),
        rt.block_on(c.gateways()).unwrap()
    );
    // Token errors still come through: the proxy is transparent.
    let bad_token = belfry(&https, Some("nope"), &["--ca-cert", ca, "tags"]);
    assert_eq!(bad_token.status.code(), Some(4), "{}", stderr(&bad_token));
    // Only the private CA (no system roots) is enough.
    let pinned = Client::builder(&https)
        .token(READ)
        .ca_cert_pem(pki.ca_pem.clone())
        .system_roots(false)
        .build()
        .unwrap();
    assert_eq!(rt.block_on(pinned.tags()).unwrap(), tags);

    // Without the CA: refused, exit 6, a message naming the problem and the fix.
    let untrusted = belfry(&https, Some(READ), &["tags"]);
    assert_eq!(untrusted.status.code(), Some(6), "{}", stderr(&untrusted));
    let msg = stderr(&untrusted);
    assert!(msg.contains("TLS failure"), "{msg}");
    assert!(msg.contains("certificate"), "{msg}");
    assert!(msg.contains("--ca-cert"), "{msg}");
    let lib_err = rt
        .block_on(Client::builder(&https).token(READ).build().unwrap().tags())
        .unwrap_err();
    assert!(
        matches!(&lib_err, Error::Tls(m) if m.contains("UnknownIssuer")),
        "{lib_err:?}"
    );
    // The stream ends with the same error instead of retrying for ever.
    let stream_err = rt.block_on(async {
        let c = Client::builder(&https).token(READ).build().unwrap();
        let mut s = std::pin::pin!(c.stream(&[]));
        let first = s.next().await;
        (first, s.next().await.is_none())
    });
    assert!(
        matches!(&stream_err, (Some(Err(Error::Tls(_))), true)),
        "{stream_err:?}"
    );
    // An https URL on the plain-HTTP port: not TLS.
    let not_tls = belfry(
        &format!("https://{}", server.http),
        Some(READ),
        &["--ca-cert", ca, "tags"],
    );
    assert_eq!(not_tls.status.code(), Some(6), "{}", stderr(&not_tls));
    // A CA file that is missing or not PEM: a usage error.
    let missing = belfry(
        &https,
        Some(READ),
        &["--ca-cert", "/nonexistent.pem", "tags"],
    );
    assert_eq!(missing.status.code(), Some(2), "{}", stderr(&missing));
    let not_pem = dir.join("not.pem");
    std::fs::write(&not_pem, "hello").unwrap();
    let bad_pem = belfry(
        &https,
        Some(READ),
        &["--ca-cert", not_pem.to_str().unwrap(), "tags"],
    );
    assert_eq!(bad_pem.status.code(), Some(2), "{}", stderr(&bad_pem));
}

/// `belfryd serve` itself on HTTPS (`[server] tls_cert`, `tls_key`, relative to the facility
/// file): the CLI with `--ca-cert` reads the API and the stream (wss) as over plain HTTP;
/// without the CA the certificate is refused (exit 6); plain HTTP to the TLS port gets
/// nothing.
#[test]
fn belfryd_serves_https_and_wss_with_its_own_certificate() {
    let dir = temp_dir("serve-tls");
    let pki = test_pki();
    std::fs::write(dir.join("server.pem"), &pki.cert_pem).unwrap();
    std::fs::write(dir.join("server.key"), &pki.key_pem).unwrap();
    let ca = dir.join("ca.pem");
    std::fs::write(&ca, &pki.ca_pem).unwrap();
    let ca = ca.to_str().unwrap();
    let cfg = css_floor_config(&dir);
    let text = std::fs::read_to_string(&cfg).unwrap().replacen(
        "udp_listen = ",
        "tls_cert = \"server.pem\"\ntls_key = \"server.key\"\nudp_listen = ",
        1,
    );
    std::fs::write(&cfg, text).unwrap();
    let server = Server::start(&cfg);
    let https = format!("https://{}", server.http);

    let watch = spawn_belfry(&[
        "--url",
        &https,
        "--token",
        READ,
        "--ca-cert",
        ca,
        "--json",
        "watch",
        "R1",
        "--count",
        "2",
    ]);
    std::thread::sleep(std::time::Duration::from_millis(500));
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let grams = datagrams(&css_floor_frames(20.0), 1, KEY_HEX);
    send_paced(&sock, &server.udp, &grams, KEY_HEX);

    let tags = belfry(&https, Some(READ), &["--ca-cert", ca, "--json", "tags"]);
    assert_eq!(tags.status.code(), Some(0), "{}", stderr(&tags));
    let list: serde_json::Value = serde_json::from_slice(&tags.stdout).unwrap();
    assert!(
        list.as_array().unwrap().iter().any(|t| t["id"] == "R1"),
        "{list}"
    );
    let out = watch.wait_with_output().unwrap();
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines = String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter(|l| l.contains("\"R1\""))
        .count();
    assert_eq!(lines, 2, "two estimates over wss");

    let untrusted = belfry(&https, Some(READ), &["tags"]);
    assert_eq!(untrusted.status.code(), Some(6), "{}", stderr(&untrusted));
    let plain = belfry(&format!("http://{}", server.http), Some(READ), &["tags"]);
    assert_ne!(plain.status.code(), Some(0), "plain HTTP on the TLS port");
    server.stop();
}
