//! `belfryd demo`, the README's first command: from nothing to moving tags, through the real
//! path (simulated gateway → authenticated UDP → ingest → trackers → SQLite → REST).

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use belfry_testkit::{bin, temp_dir};

use crate::server::get;

#[test]
fn demo_prints_a_dashboard_link_and_serves_moving_tags() {
    let dir = temp_dir("demo");
    let db = dir.join("demo.db");
    let mut child = Command::new(bin("belfryd"))
        .args(["demo", "--listen", "127.0.0.1:0", "--duration", "30"])
        .args(["--db", db.to_str().unwrap()])
        .current_dir(&dir)
        .env("BELFRY_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()
        .expect("spawn belfryd demo");
    let out = BufReader::new(child.stdout.take().unwrap());
    let mut lines = out.lines().map_while(Result::ok);
    let line = lines
        .find(|l| l.starts_with("dashboard: "))
        .expect("a dashboard line");
    let admin_line = lines
        .find(|l| l.starts_with("admin token"))
        .expect("an admin token line");
    let admin = admin_line.rsplit(' ').next().unwrap().to_owned();
    // Keep reading (a closed pipe must not be what the test exercises).
    std::thread::spawn(move || for _ in lines {});
    // dashboard: http://ADDR/?token=TOKEN
    let url = line.trim_start_matches("dashboard: ");
    let (base, token) = url.split_once("/?token=").expect("URL with a token");
    assert!(base.starts_with("http://127.0.0.1:"), "{line}");
    assert!(token.len() >= 24, "a random token: {token}");

    // The API needs that token (the demo is not an open door), and it works.
    assert_eq!(
        get(&format!("{base}/api/v1/tags"), None).unwrap_err().0,
        401
    );
    let tags_at = |deadline: Instant| loop {
        let tags = get(&format!("{base}/api/v1/tags"), Some(token)).unwrap();
        let tags = tags.as_array().unwrap().clone();
        if tags.len() >= 50 || Instant::now() > deadline {
            return tags;
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let first = tags_at(Instant::now() + Duration::from_secs(20));
    assert!(first.len() >= 50, "{} tags", first.len());
    std::thread::sleep(Duration::from_secs(3));
    let later = tags_at(Instant::now());
    // Tags move: most of them are somewhere else three seconds later, inside the hall.
    let moved = later
        .iter()
        .filter(|t| {
            first.iter().any(|f| {
                f["id"] == t["id"]
                    && f["t"].as_f64() < t["t"].as_f64()
                    && ((f["x"].as_f64().unwrap() - t["x"].as_f64().unwrap())
                        .hypot(f["y"].as_f64().unwrap() - t["y"].as_f64().unwrap()))
                        > 0.05
            })
        })
        .count();
    assert!(moved >= 40, "{moved} of {} tags moved", later.len());
    for t in &later {
        let (x, y) = (t["x"].as_f64().unwrap(), t["y"].as_f64().unwrap());
        assert!(
            (-1.0..41.0).contains(&x) && (-1.0..26.0).contains(&y),
            "{t}"
        );
    }
    // It came through the gateway protocol: the server counts G1's datagrams, refuses none.
    let gw = get(&format!("{base}/api/v1/gateways"), Some(token)).unwrap();
    assert_eq!(gw[0]["id"], "G1");
    assert!(gw[0]["datagrams"].as_u64() > Some(10), "{gw}");
    assert_eq!(gw[0]["refused"], 0);
    // The dashboard and its floor plan are served.
    let page = crate::common::agent()
        .get(&format!("{base}/"))
        .call()
        .unwrap()
        .into_string()
        .unwrap();
    assert!(page.contains("<html"), "{page}");
    let fp = crate::common::agent()
        .get(&format!("{base}/api/v1/floorplan"))
        .set("Authorization", &format!("Bearer {token}"))
        .call()
        .unwrap();
    assert_eq!(fp.content_type(), "image/svg+xml");
    // The dashboard URL carries a read token: it reads, it cannot change anything; the admin
    // token, printed apart, can.
    assert_ne!(admin, token);
    let anchor = serde_json::json!({"id": "AX", "position": [1.0, 1.0, 3.0], "ranging": "uwb"});
    let put = |t: &str| match crate::common::agent()
        .put(&format!("{base}/api/v1/anchors/AX"))
        .set("Authorization", &format!("Bearer {t}"))
        .send_json(anchor.clone())
    {
        Ok(r) => r.status(),
        Err(ureq::Error::Status(c, _)) => c,
        Err(e) => panic!("{e}"),
    };
    assert_eq!(put(token), 403, "the dashboard's token may only read");
    assert_eq!(put(&admin), 201);

    let _ = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status();
    let status = child.wait().unwrap();
    assert!(status.success(), "demo exits cleanly on SIGTERM: {status}");
    // The SQLite file is where it was asked to be, with the stored tracks.
    assert!(std::fs::metadata(&db).unwrap().len() > 0);
}
