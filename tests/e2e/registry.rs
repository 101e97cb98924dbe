//! The tag registry end to end: a real `belfryd serve` and the real `belfry` CLI. A CSV file
//! imported with `belfry tags import`, frames over authenticated UDP, the names in
//! `GET /api/v1/tags` and in `belfry tags`, the refusals (a read token, a bad colour, a bad
//! CSV line), `belfry tags rm`, and a restart that keeps the registry.

use std::net::UdpSocket;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use belfry_testkit::{
    ADMIN, KEY_HEX, READ, Server, css_floor_config, css_floor_frames, datagrams, send_paced,
};
use serde_json::{Value, json};

use crate::common::{bin, stderr, stdout, temp_dir};
use crate::server::get;

/// Runs the `belfry` CLI against `server` with `token`.
fn belfry(server: &Server, token: &str, args: &[&str]) -> Output {
    Command::new(bin("belfry"))
        .args(args)
        .env("BELFRY_URL", server.base())
        .env("BELFRY_TOKEN", token)
        .env_remove("BELFRY_CA_CERT")
        .stdin(Stdio::null())
        .output()
        .expect("run belfry")
}

/// `PUT /api/v1/tags/{id}/info` with `body`: the status and the JSON answer.
fn put_info(server: &Server, token: &str, id: &str, body: &Value) -> (u16, Value) {
    match crate::common::agent()
        .put(&server.url(&format!("/api/v1/tags/{id}/info")))
        .timeout(Duration::from_secs(10))
        .set("Authorization", &format!("Bearer {token}"))
        .send_json(body.clone())
    {
        Ok(r) => (r.status(), r.into_json().unwrap()),
        Err(ureq::Error::Status(code, r)) => (code, r.into_json().unwrap_or(Value::Null)),
        Err(e) => panic!("PUT {id}: {e}"),
    }
}

/// The row of `id` in `GET /api/v1/tags`, once it is there.
fn wait_listed(server: &Server, id: &str) -> Value {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let tags = get(&server.url("/api/v1/tags"), Some(READ)).unwrap();
        if let Some(row) = tags.as_array().unwrap().iter().find(|t| t["id"] == id) {
            return row.clone();
        }
        assert!(Instant::now() < deadline, "{id} never listed: {tags}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn imported_names_show_in_the_tag_list_refusals_say_why_and_a_restart_keeps_them() {
    let dir = temp_dir("registry");
    let cfg = css_floor_config(&dir);
    let server = Server::start(&cfg);

    // A CSV file of the fleet: R1 is the robot of the css-floor frames, F3 is never seen;
    // `serial` is metadata.
    let csv = dir.join("fleet.csv");
    std::fs::write(
        &csv,
        "id,name,kind,group,colour,serial\n\
         R1,Robot One,robot,hall-a,#ff8800,RB-0001\n\
         F3,\"Forklift 3, east\",cart,hall-a,,FL-0003\n",
    )
    .unwrap();
    let o = belfry(&server, ADMIN, &["tags", "import", csv.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        stdout(&o).trim(),
        "2 entries imported (2 created, 0 replaced)"
    );

    // A file with a bad line is refused whole, naming the line; nothing of it is stored.
    let bad = dir.join("bad.csv");
    std::fs::write(
        &bad,
        "id,name,colour\nR7,Robot Seven,#00ff00\nR8,Robot Eight,orange\n",
    )
    .unwrap();
    let o = belfry(&server, ADMIN, &["tags", "import", bad.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("bad.csv:3: R8: colour: \"orange\" is not #rrggbb"),
        "{}",
        stderr(&o)
    );
    assert_eq!(
        get(&server.url("/api/v1/tags/R7/info"), Some(READ))
            .unwrap_err()
            .0,
        404
    );

    // Frames of R1: its row in the tag list carries the registry's fields after the old
    // ones; the never-seen F3 is not listed, but the registry has it.
    let frames = css_floor_frames(8.0);
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    send_paced(
        &sock,
        &server.udp,
        &datagrams(&frames, 77, KEY_HEX),
        KEY_HEX,
    );
    let row = wait_listed(&server, "R1");
    assert_eq!(row["name"], "Robot One", "{row}");
    assert_eq!(row["kind"], "robot");
    assert_eq!(row["group"], "hall-a");
    assert_eq!(row["colour"], "#ff8800");
    // The old fields first, in their order, as old clients read them (the text itself: a
    // parsed map does not keep the order).
    let text = crate::common::agent()
        .get(&server.url("/api/v1/tags"))
        .set("Authorization", &format!("Bearer {READ}"))
        .call()
        .unwrap()
        .into_string()
        .unwrap();
    let at = |key: &str| {
        text.find(&format!("\"{key}\":"))
            .unwrap_or_else(|| panic!("{key} in {text}"))
    };
    let order = [
        "id", "t", "x", "y", "z", "status", "name", "kind", "group", "colour",
    ];
    assert!(
        order.windows(2).all(|w| at(w[0]) < at(w[1])),
        "field order: {text}"
    );
    let tags = get(&server.url("/api/v1/tags"), Some(READ)).unwrap();
    assert_eq!(tags.as_array().unwrap().len(), 1, "{tags}");
    let registry = get(&server.url("/api/v1/registry"), Some(READ)).unwrap();
    assert_eq!(registry[0]["id"], "F3");
    assert_eq!(registry[0]["name"], "Forklift 3, east");
    assert_eq!(registry[0]["metadata"], json!({"serial": "FL-0003"}));
    assert!(registry[0].get("colour").is_none(), "{registry}");

    // The CLI's table shows NAME and KIND; `show` the whole entry.
    let o = belfry(&server, READ, &["tags"]);
    let table = stdout(&o);
    assert!(o.status.success(), "{}", stderr(&o));
    let mut lines = table.lines();
    let header = lines.next().unwrap();
    assert!(header.starts_with("ID") && header.contains("NAME") && header.contains("KIND"));
    let r1 = lines.next().unwrap();
    assert!(
        r1.starts_with("R1") && r1.contains("Robot One") && r1.contains("robot"),
        "{table}"
    );
    let o = belfry(&server, READ, &["tags", "show", "F3"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("name      Forklift 3, east"),
        "{}",
        stdout(&o)
    );
    assert!(stdout(&o).contains("metadata.serial FL-0003"));

    // `set` changes what it is given and keeps the rest.
    let o = belfry(
        &server,
        ADMIN,
        &[
            "tags",
            "set",
            "F3",
            "--colour",
            "00aa00",
            "--meta",
            "driver=Kim",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let f3 = get(&server.url("/api/v1/tags/F3/info"), Some(READ)).unwrap();
    assert_eq!(f3["colour"], "#00aa00");
    assert_eq!(f3["name"], "Forklift 3, east");
    assert_eq!(
        f3["metadata"],
        json!({"serial": "FL-0003", "driver": "Kim"})
    );

    // A read token may not change the registry; a bad colour is a 422 that says why; the
    // CLI says the same.
    let body = json!({"name": "Nope"});
    let (status, answer) = put_info(&server, READ, "R1", &body);
    assert_eq!(status, 403, "{answer}");
    assert!(answer["error"].as_str().unwrap().contains("only read"));
    let o = belfry(&server, READ, &["tags", "set", "R1", "--name", "Nope"]);
    assert_eq!(o.status.code(), Some(4), "{}", stderr(&o));
    let (status, answer) = put_info(&server, ADMIN, "R1", &json!({"colour": "orange"}));
    assert_eq!(status, 422, "{answer}");
    assert_eq!(
        answer["error"],
        "colour: \"orange\" is not #rrggbb (a # and six hex digits)"
    );
    let o = belfry(&server, ADMIN, &["tags", "set", "R1", "--colour", "orange"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("is not #rrggbb"), "{}", stderr(&o));
    let r1 = get(&server.url("/api/v1/tags/R1/info"), Some(READ)).unwrap();
    assert_eq!(r1["colour"], "#ff8800", "unchanged by the refusals");

    // `rm`: gone from the registry (a second time: not found, exit 5).
    let o = belfry(&server, ADMIN, &["tags", "rm", "F3"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        get(&server.url("/api/v1/tags/F3/info"), Some(READ))
            .unwrap_err()
            .0,
        404
    );
    let o = belfry(&server, ADMIN, &["tags", "rm", "F3"]);
    assert_eq!(o.status.code(), Some(5), "{}", stderr(&o));
    server.stop();

    // A restart keeps the registry, and the tag known from the database keeps its name.
    let server = Server::start(&cfg);
    let registry = get(&server.url("/api/v1/registry"), Some(READ)).unwrap();
    let ids: Vec<&str> = registry
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, ["R1"]);
    assert_eq!(registry[0]["metadata"], json!({"serial": "RB-0001"}));
    let row = wait_listed(&server, "R1");
    assert_eq!(row["name"], "Robot One");
    let o = belfry(&server, READ, &["tags", "--json"]);
    let listed: Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!(listed[0]["kind"], "robot");
    server.stop();
}

/// The latest position of `id` once one newer than `after` is there.
fn position_after(server: &Server, id: &str, after: f64) -> Value {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        if let Ok(p) = get(
            &server.url(&format!("/api/v1/tags/{id}/position")),
            Some(READ),
        ) && p["t"].as_f64().is_some_and(|t| t > after)
        {
            return p;
        }
        assert!(
            Instant::now() < deadline,
            "no position of {id} after {after}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn a_registry_kind_selects_the_tracking_profile_live_and_after_a_restart() {
    // A profile for people on the constant-velocity model, selected by kind only: R1 of the
    // css-floor frames takes the file's position model (no velocity in its estimates) until
    // the registry says it is a person, then it carries a velocity; a restart restores it
    // under the same profile.
    let dir = temp_dir("registry-kind");
    let cfg = css_floor_config(&dir);
    let mut text = std::fs::read_to_string(&cfg).unwrap();
    text.push_str(
        "\n[[tracking.profiles]]\nname = \"people\"\nkinds = [\"person\"]\n\
         model = \"constant_velocity\"\nprocess_noise = 0.05\n",
    );
    std::fs::write(&cfg, &text).unwrap();
    let server = Server::start(&cfg);
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    let frames = css_floor_frames(24.0);
    let third = frames.len() / 3;
    send_paced(
        &sock,
        &server.udp,
        &datagrams(&frames[..third], 78, KEY_HEX),
        KEY_HEX,
    );
    let before = position_after(&server, "R1", 0.0);
    assert!(before.get("velocity").is_none(), "position model: {before}");

    let (status, _) = put_info(&server, ADMIN, "R1", &json!({"kind": "person"}));
    assert_eq!(status, 201);
    // The kind reaches the workers through a watch channel: the next frames are tracked
    // under the people profile (a new filter, which the constant-velocity model needs).
    std::thread::sleep(Duration::from_millis(300));
    let t_put = frames[third - 1].t;
    send_paced(
        &sock,
        &server.udp,
        &datagrams(&frames[third..2 * third], 79, KEY_HEX),
        KEY_HEX,
    );
    let after = position_after(&server, "R1", t_put + 1.0);
    let v = after["velocity"]
        .as_array()
        .unwrap_or_else(|| panic!("{after}"));
    assert_eq!(v.len(), 3);
    server.stop();

    let server = Server::start(&cfg);
    let t_stop = frames[2 * third - 1].t;
    send_paced(
        &sock,
        &server.udp,
        &datagrams(&frames[2 * third..], 80, KEY_HEX),
        KEY_HEX,
    );
    let restarted = position_after(&server, "R1", t_stop);
    assert!(restarted["velocity"].is_array(), "{restarted}");
    server.stop();
}
