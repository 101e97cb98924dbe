//! `belfry-gateway` end to end: the real gateway process between real beacon-side inputs (a
//! pseudo-terminal pair standing in for a USB serial port, UDP datagrams, a recording, the
//! simulator) and a real `belfryd serve` with a real SQLite file. What arrives is checked in
//! the server's own store (the raw `frames` table, keyed by measurement, so a duplicate
//! cannot inflate a count) and in the positions it serves, against `belfryd replay` of the
//! same frames and against the simulator's ground truth; frames the server refuses are
//! reported by the gateway, counted from the recording.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};

use belfry_core::sim::{Scenario, SimOptions, Simulator, TruthSample};
use belfry_proto::Frame;
use belfry_proto::time::now_unix_s as now;
use belfry_testkit::{KEY_HEX, READ, Server, bin, css_floor_config, repo_root, temp_dir};
use nix::fcntl::OFlag;
use nix::pty::{PtyMaster, grantpt, posix_openpt, ptsname_r, unlockpt};

use crate::server::{get, replay_reference, wait_track};

/// A running `belfry-gateway`, killed when dropped.
pub(crate) struct Gateway {
    child: Child,
    lines: Receiver<String>,
    /// Lines printed before the status line.
    early: Vec<String>,
    status_url: String,
}

impl Gateway {
    /// Starts `belfry-gateway ARGS --server UDP --gateway-id G1 --key-hex ...` with a status
    /// endpoint on an ephemeral port, and waits for its `status:` line. The hardware sources
    /// spool by default: unless ARGS name a `--spool`, each gets a fresh one (concurrent
    /// tests would otherwise share the default directory of `G1`).
    pub(crate) fn start(args: &[&str], server_udp: &str) -> Gateway {
        let mut cmd = Command::new(bin("belfry-gateway"));
        cmd.args(args);
        if matches!(args.first(), Some(&"serial" | &"udp"))
            && !args.iter().any(|a| *a == "--spool" || *a == "--no-spool")
        {
            cmd.arg("--spool")
                .arg(temp_dir("gw-spool-dir").join("spool"));
        }
        let mut child = cmd
            .args(["--server", server_udp, "--gateway-id", "G1"])
            .args(["--status-listen", "127.0.0.1:0", "--status-interval-s", "0"])
            // The key through the environment, as the docs recommend.
            .env("BELFRY_GATEWAY_KEY_HEX", KEY_HEX)
            .env("BELFRY_LOG", "warn")
            .current_dir(repo_root())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn belfry-gateway");
        let out = child.stdout.take().expect("stdout");
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for l in BufReader::new(out).lines().map_while(Result::ok) {
                let _ = tx.send(l);
            }
        });
        let mut status_url = None;
        let mut early = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(30);
        while status_url.is_none() {
            let l = rx
                .recv_timeout(deadline.saturating_duration_since(Instant::now()))
                .expect("gateway printed its status line");
            status_url = l.strip_prefix("status: ").map(str::to_owned);
            early.push(l);
        }
        Gateway {
            child,
            lines: rx,
            early,
            status_url: status_url.unwrap_or_default(),
        }
    }

    pub(crate) fn status(&self) -> serde_json::Value {
        get(&self.status_url, None).expect("gateway status")
    }

    /// Polls the status until `pred` holds.
    pub(crate) fn wait_status(
        &self,
        what: &str,
        pred: impl Fn(&serde_json::Value) -> bool,
    ) -> serde_json::Value {
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let s = self.status();
            if pred(&s) {
                return s;
            }
            assert!(
                Instant::now() < deadline,
                "timed out waiting for {what}: {s}"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Waits for the process to exit by itself; its exit code and `summary:` JSON.
    pub(crate) fn wait_exit(mut self, timeout: Duration) -> (Option<i32>, serde_json::Value) {
        let deadline = Instant::now() + timeout;
        let code = loop {
            if let Some(s) = self.child.try_wait().expect("wait") {
                break s.code();
            }
            assert!(Instant::now() < deadline, "gateway did not exit");
            std::thread::sleep(Duration::from_millis(50));
        };
        let summary = std::iter::from_fn(|| self.lines.recv_timeout(Duration::from_secs(5)).ok())
            .find_map(|l| l.strip_prefix("summary: ").map(str::to_owned))
            .expect("summary line");
        (code, serde_json::from_str(&summary).unwrap())
    }

    /// The address the `udp` source listens on (its `listening:` line).
    pub(crate) fn udp_listen(&self) -> String {
        self.early
            .iter()
            .find_map(|l| l.strip_prefix("listening: udp=").map(str::to_owned))
            .expect("listening line")
    }

    /// SIGKILL (a crash: no drain, no clean stop), and wait for it to be gone.
    pub(crate) fn kill(mut self) {
        // `Child::kill` sends SIGKILL.
        self.child.kill().expect("SIGKILL the gateway");
        let status = self.child.wait().expect("wait");
        assert_eq!(
            std::os::unix::process::ExitStatusExt::signal(&status),
            Some(9),
            "{status}"
        );
    }

    /// SIGTERM (stop reading, drain), then its summary.
    pub(crate) fn stop(self) -> (Option<i32>, serde_json::Value) {
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        self.wait_exit(Duration::from_secs(30))
    }
}

impl Drop for Gateway {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Every frame the server stored: `(t, tag, kind, anchor)` keys, sorted.
pub(crate) fn stored_frames(db: &Path) -> Vec<(f64, String, String, String)> {
    crate::common::db_query(
        db,
        "SELECT t, tag, kind, anchor FROM frames ORDER BY t, tag, kind, anchor",
    )
}

/// Polls the store until it holds at least `n` frames (the writer batches for up to 1 s).
pub(crate) fn wait_stored(db: &Path, n: usize) -> Vec<(f64, String, String, String)> {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let rows = stored_frames(db);
        if rows.len() >= n || Instant::now() > deadline {
            return rows;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn key(f: &Frame) -> (f64, String, String, String) {
    (
        f.t,
        f.tag.to_string(),
        f.type_name().to_string(),
        f.anchor().map_or(String::new(), ToString::to_string),
    )
}

pub(crate) fn sorted_keys(frames: &[Frame]) -> Vec<(f64, String, String, String)> {
    let mut k: Vec<_> = frames.iter().map(key).collect();
    k.sort_by(|a, b| {
        a.0.total_cmp(&b.0)
            .then_with(|| (&a.1, &a.2, &a.3).cmp(&(&b.1, &b.2, &b.3)))
    });
    k
}

/// `seconds` of the css-floor scenario (seed 11) ending about now, with its truth.
pub(crate) fn css_floor(seconds: f64) -> (Vec<Frame>, Vec<TruthSample>) {
    let text = std::fs::read_to_string(repo_root().join("scenarios/css-floor.toml")).unwrap();
    let f = Scenario::from_toml(&text).unwrap();
    let sim = Simulator::with_options(
        &f,
        &SimOptions {
            seed: Some(11),
            duration_s: Some(seconds),
            start_t: Some((now() - seconds - 1.0).floor()),
        },
    )
    .unwrap();
    let (mut frames, mut truth) = (Vec::new(), Vec::new());
    for e in sim {
        match e {
            belfry_core::sim::Event::Frame(f) => frames.push(f),
            belfry_core::sim::Event::Truth(t) => truth.push(t),
        }
    }
    (frames, truth)
}

/// RMS horizontal error of served rows against the truth sample of the same epoch, and how
/// many rows had one.
fn rms_against_truth(rows: &[serde_json::Value], truth: &[TruthSample]) -> (f64, usize) {
    let (mut sum, mut n) = (0.0, 0);
    for r in rows {
        let t = r["t"].as_f64().unwrap();
        let Some(s) = truth
            .iter()
            .find(|s| s.tag.as_str() == "R1" && (s.t - t).abs() < 1e-6)
        else {
            continue;
        };
        let dx = r["x"].as_f64().unwrap() - s.position[0];
        let dy = r["y"].as_f64().unwrap() - s.position[1];
        sum += dx * dx + dy * dy;
        n += 1;
    }
    ((sum / n.max(1) as f64).sqrt(), n)
}

/// A pseudo-terminal: the test holds the master (the beacon side); the gateway opens the
/// slave as its serial port. Close-on-exec, so that dropping the master really hangs up.
fn pty() -> (PtyMaster, PathBuf) {
    let m = posix_openpt(OFlag::O_RDWR | OFlag::O_NOCTTY | OFlag::O_CLOEXEC).expect("openpt");
    grantpt(&m).expect("grantpt");
    unlockpt(&m).expect("unlockpt");
    let name = ptsname_r(&m).expect("ptsname");
    (m, PathBuf::from(name))
}

/// Writes lines to the pty master in chunks of odd sizes (a serial driver delivers whatever
/// it has), so lines arrive split across reads.
fn write_chunked(master: &mut PtyMaster, text: &[u8]) {
    for chunk in text.chunks(77) {
        master.write_all(chunk).expect("write to the pty");
    }
    master.flush().unwrap();
}

/// A stable name for the port, re-pointed at a new pty on "re-plug", as udev does with
/// /dev/serial/by-id links.
fn link_port(link: &Path, target: &Path) {
    let tmp = link.with_extension("new");
    let _ = std::fs::remove_file(&tmp);
    std::os::unix::fs::symlink(target, &tmp).unwrap();
    std::fs::rename(&tmp, link).unwrap();
}

#[test]
fn serial_frames_reach_the_server_intact_and_bad_lines_are_counted_and_skipped() {
    let dir = temp_dir("gw-serial");
    let cfg = css_floor_config(&dir);
    let server = Server::start(&cfg);
    let (frames, truth) = css_floor(40.0);

    let (mut master, slave) = pty();
    let link = dir.join("ttyBEACON");
    link_port(&link, &slave);
    let gw = Gateway::start(
        &[
            "serial",
            "--port",
            link.to_str().unwrap(),
            "--baud",
            "115200",
        ],
        &server.udp,
    );
    gw.wait_status("the port open", |s| s["opens"] == 1);

    // The frames as the hardware's debug format, with garbage mixed in: a half line, not
    // JSON, not UTF-8, a frame with a missing field, an overlong line, CRLF endings, a blank
    // line and a console comment (the last two are not errors).
    let mut text = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        text.extend_from_slice(f.to_json().as_bytes());
        text.extend_from_slice(if i % 2 == 0 { b"\n" } else { b"\r\n" });
        if i == 100 {
            text.extend_from_slice(b"{\"type\":\"range\",\"t\":\n");
            text.extend_from_slice(b"boot: radio ok\n");
            text.extend_from_slice(b"\xff\xfe\xfd\n");
            text.extend_from_slice(
                b"{\"type\":\"range\",\"t\":1700000000,\"tag\":\"R1\",\"anchor\":\"A1\"}\n",
            );
            text.extend_from_slice(&vec![b'x'; 10_000]);
            text.extend_from_slice(b"\n\n# comment\n");
        }
    }
    // A frame without `t`: the gateway stamps it with its clock, and says so.
    let before = now();
    text.extend_from_slice(b"{\"type\":\"odom\",\"tag\":\"S1\",\"dx_m\":0.1,\"dy_m\":0.0}\n");
    write_chunked(&mut master, &text);

    let s = gw.wait_status("every frame acked", |s| {
        s["uplink"]["frames_acked"].as_u64() == Some(frames.len() as u64 + 1)
    });
    let after = now();
    assert_eq!(s["malformed"], 5, "{s}");
    assert_eq!(s["too_long"], 1, "{s}");
    assert_eq!(s["frames_read"].as_u64(), Some(frames.len() as u64 + 1));
    assert_eq!(s["frames_stamped"], 1);
    assert_eq!(s["uplink"]["frames_dropped"], 0);

    // The server stored exactly these frames, bit for bit in t.
    let db = dir.join("belfry.db");
    let stored = wait_stored(&db, frames.len() + 1);
    let (stamped, rest): (Vec<_>, Vec<_>) = stored.into_iter().partition(|k| k.1 == "S1");
    assert_eq!(rest, sorted_keys(&frames));
    assert_eq!(stamped.len(), 1);
    assert!(
        (before..=after).contains(&stamped[0].0),
        "stamped t {} outside the write window [{before}, {after}]",
        stamped[0].0
    );

    // Served positions: exactly what `belfryd replay` computes from the same frames, and
    // within the scenario's accuracy of the truth (replay of this floor: 0.2-0.3 m RMS).
    let reference = replay_reference(&dir, &cfg, &frames);
    let reference: Vec<_> = reference.into_iter().filter(|v| v["tag"] == "R1").collect();
    let rows = wait_track(&server, "R1", reference.len());
    assert_eq!(rows.len(), reference.len());
    for (row, want) in rows.iter().zip(&reference) {
        for k in ["t", "x", "y"] {
            assert_eq!(row[k].as_f64(), want[k].as_f64(), "{k}: {row} vs {want}");
        }
    }
    let (rms, n) = rms_against_truth(&rows, &truth);
    eprintln!("serial path, css floor: RMS error {rms:.3} m over {n} epochs");
    assert!(
        n + 2 >= rows.len() && n >= 70,
        "{n} of {} rows matched a truth epoch",
        rows.len()
    );
    assert!(rms < 0.5, "RMS error {rms} m");
    gw.stop();
    server.stop();
}

#[test]
fn a_replugged_serial_port_is_reopened_and_the_gap_is_counted() {
    let dir = temp_dir("gw-replug");
    let cfg = css_floor_config(&dir);
    let server = Server::start(&cfg);
    let (frames, _) = css_floor(20.0);
    let (first, second) = frames.split_at(frames.len() / 2);
    let link = dir.join("ttyBEACON");

    let (mut master, slave) = pty();
    link_port(&link, &slave);
    let gw = Gateway::start(
        &["serial", "--port", link.to_str().unwrap(), "--baud", "9600"],
        &server.udp,
    );
    gw.wait_status("the port open", |s| s["opens"] == 1);
    let text: String = first.iter().map(|f| f.to_json() + "\n").collect();
    write_chunked(&mut master, text.as_bytes());
    gw.wait_status("the first half acked", |s| {
        s["uplink"]["frames_acked"].as_u64() == Some(first.len() as u64)
    });

    // Unplug: the device node goes away, and for a while nothing is there.
    drop(master);
    let _ = std::fs::remove_file(&link);
    std::thread::sleep(Duration::from_millis(600));
    // Plug back in: a new device node behind the same stable name.
    let (mut master, slave) = pty();
    link_port(&link, &slave);
    gw.wait_status("the port reopened", |s| s["opens"] == 2);
    let text: String = second.iter().map(|f| f.to_json() + "\n").collect();
    write_chunked(&mut master, text.as_bytes());
    let s = gw.wait_status("everything acked", |s| {
        s["uplink"]["frames_acked"].as_u64() == Some(frames.len() as u64)
    });
    assert_eq!(s["reconnects"], 1, "{s}");
    assert!(s["gap_ms"].as_u64().unwrap() >= 500, "{s}");
    assert_eq!(s["malformed"], 0, "{s}");
    let stored = wait_stored(&dir.join("belfry.db"), frames.len());
    assert_eq!(stored, sorted_keys(&frames));
    gw.stop();
    server.stop();
}

#[test]
fn udp_source_forwards_datagrams_and_counts_bad_lines() {
    let dir = temp_dir("gw-udp");
    let cfg = css_floor_config(&dir);
    let server = Server::start(&cfg);
    let (frames, _) = css_floor(15.0);

    let gw = Gateway::start(
        &[
            "udp",
            "--listen",
            "127.0.0.1:0",
            "--allow-from",
            "127.0.0.1",
        ],
        &server.udp,
    );
    let listen = gw
        .early
        .iter()
        .find_map(|l| l.strip_prefix("listening: udp=").map(str::to_owned))
        .expect("listening line");
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    // Up to five frames a datagram, the last line without a newline.
    for chunk in frames.chunks(5) {
        let text: Vec<String> = chunk.iter().map(Frame::to_json).collect();
        sock.send_to(text.join("\n").as_bytes(), &listen).unwrap();
        // A little pacing, so the test does not depend on the receive buffer's size.
        std::thread::sleep(Duration::from_micros(200));
    }
    sock.send_to(b"\x00\x01 not a frame", &listen).unwrap();
    sock.send_to(
        b"{\"type\":\"toa\",\"t\":1,\"tag\":\"M1\",\"anchor\":\"U1\",\"tof_s\":-1}",
        &listen,
    )
    .unwrap();
    // Another host (127.0.0.2 is loopback too, but not on the allow list) cannot inject.
    let stranger = std::net::UdpSocket::bind("127.0.0.2:0").unwrap();
    let forged = Frame {
        tag: "INTRUDER".parse().unwrap(),
        ..frames[0].clone()
    };
    stranger
        .send_to(forged.to_json().as_bytes(), &listen)
        .unwrap();
    gw.wait_status("the stranger refused", |s| s["refused_peers"] == 1);
    let s = gw.wait_status("everything acked and the bad lines seen", |s| {
        s["uplink"]["frames_acked"].as_u64() == Some(frames.len() as u64)
            && s["malformed"].as_u64() == Some(2)
    });
    assert_eq!(
        s["datagrams_in"].as_u64(),
        Some(frames.len().div_ceil(5) as u64 + 2)
    );
    let stored = wait_stored(&dir.join("belfry.db"), frames.len());
    assert_eq!(stored, sorted_keys(&frames));
    let (code, summary) = gw.stop();
    assert_eq!(code, Some(0));
    assert_eq!(summary["uplink"]["frames_buffered"], 0);
    server.stop();
}

/// A free UDP port on loopback (bound, read, released).
pub(crate) fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The css-floor facility in `dir` with its UDP ingest on `port` (a gateway started before
/// the server, or a restarted server, must be where the gateway sends).
pub(crate) fn css_floor_config_on_port(dir: &Path, port: u16) -> PathBuf {
    let cfg = css_floor_config(dir);
    let text = std::fs::read_to_string(&cfg).unwrap().replace(
        "udp_listen = \"127.0.0.1:0\"",
        &format!("udp_listen = \"127.0.0.1:{port}\""),
    );
    std::fs::write(&cfg, text).unwrap();
    cfg
}

#[test]
fn a_server_restart_mid_stream_loses_no_frame() {
    let dir = temp_dir("gw-restart");
    // The gateway needs the server at the same address after the restart.
    let port = free_udp_port();
    let cfg = css_floor_config_on_port(&dir, port);
    let server = Server::start(&cfg);
    let udp = server.udp.clone();

    // 60 simulated seconds at 10x: six seconds of streaming, frames at their simulated times.
    let truth_path = dir.join("truth.csv");
    let gw = Gateway::start(
        &[
            "simulate",
            "--scenario",
            "scenarios/css-floor.toml",
            "--speed",
            "10",
            "--duration",
            "60",
            "--seed",
            "3",
            "--truth",
            truth_path.to_str().unwrap(),
        ],
        &udp,
    );
    gw.wait_status("some frames acked", |s| {
        s["uplink"]["frames_acked"].as_u64() > Some(200)
    });
    // Down for two seconds (a fifth of the run), frames keep coming from the simulator.
    server.stop();
    let during = gw.status();
    std::thread::sleep(Duration::from_secs(2));
    let down = gw.status();
    assert!(
        down["frames_read"].as_u64() > during["frames_read"].as_u64(),
        "the source kept reading while the server was down"
    );
    let server = Server::start(&cfg);
    assert_eq!(server.udp, udp);

    let (code, summary) = gw.wait_exit(Duration::from_secs(60));
    assert_eq!(code, Some(0), "the gateway drained: {summary}");
    let read = summary["frames_read"].as_u64().unwrap();
    assert_eq!(summary["uplink"]["frames_acked"].as_u64(), Some(read));
    assert_eq!(summary["uplink"]["frames_dropped"], 0);
    assert!(summary["uplink"]["datagrams_resent"].as_u64() > Some(0));

    // Every frame the simulator made is in the store, across both server lifetimes, once.
    let stored = wait_stored(&dir.join("belfry.db"), read as usize);
    assert_eq!(stored.len() as u64, read);
    // 60 s at 2 Hz x 4 anchors for R1, plus its 10 Hz odometry.
    assert!(read >= 1000, "{read}");

    // The track has no hole where the server was down: the buffered frames were tracked
    // after the restart, in order.
    let rows = wait_track(&server, "R1", 110);
    let ts: Vec<f64> = rows.iter().map(|r| r["t"].as_f64().unwrap()).collect();
    let widest = ts.windows(2).map(|w| w[1] - w[0]).fold(0.0, f64::max);
    let at = ts
        .windows(2)
        .position(|w| w[1] - w[0] == widest)
        .unwrap_or(0);
    assert!(
        widest < 1.01,
        "a {widest} s hole in the stored track after {} of {} rows (t {} of {}..{})",
        at,
        ts.len(),
        ts[at],
        ts[0],
        ts[ts.len() - 1]
    );
    assert!(ts.last().unwrap() - ts[0] > 58.0);
    // And it is as accurate as any: the truth file was written by the gateway as it sent.
    let truth: Vec<TruthSample> = std::fs::read_to_string(&truth_path)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| {
            let c: Vec<&str> = l.split(',').collect();
            TruthSample {
                tag: c[4].parse().unwrap(),
                t: c[0].parse().unwrap(),
                position: [
                    c[1].parse().unwrap(),
                    c[2].parse().unwrap(),
                    c[3].parse().unwrap(),
                ],
            }
        })
        .collect();
    let (rms, n) = rms_against_truth(&rows, &truth);
    eprintln!(
        "across a server restart, css floor: RMS error {rms:.3} m over {n} epochs, widest gap {widest:.3} s"
    );
    assert!(n >= 110, "{n}");
    assert!(rms < 0.5, "RMS {rms} m");
    let _ = get(&server.url("/api/v1/tags"), Some(READ)).unwrap();
    server.stop();
}

#[test]
fn replay_streams_a_recording_and_exits_when_everything_is_acknowledged() {
    let dir = temp_dir("gw-replay");
    let cfg = css_floor_config(&dir);
    let server = Server::start(&cfg);
    // The first 30 s of the shipped recording: replayed as fast as possible with the first
    // frame shifted to now, its last frame is 30 s in the server's future, within the 60 s
    // the server accepts.
    let all =
        std::fs::read_to_string(repo_root().join("scenarios/recordings/css-floor.jsonl")).unwrap();
    let t0 = Frame::from_json(all.lines().next().unwrap()).unwrap().t;
    let frames: Vec<Frame> = all
        .lines()
        .map(|l| Frame::from_json(l).unwrap())
        .filter(|f| f.t < t0 + 30.0)
        .collect();
    let input = dir.join("recording.jsonl");
    let text: String = frames.iter().map(|f| f.to_json() + "\n").collect();
    // A bad line in the middle is counted and skipped.
    let text = text.replacen("\n", "\n{\"type\":\"twr\"}\n", 1);
    std::fs::write(&input, text).unwrap();
    let gw = Gateway::start(
        &["replay", "--input", input.to_str().unwrap(), "--fast"],
        &server.udp,
    );
    let (code, summary) = gw.wait_exit(Duration::from_secs(60));
    assert_eq!(code, Some(0), "{summary}");
    assert_eq!(summary["malformed"], 1, "{summary}");
    assert_eq!(summary["uplink"]["frames_refused"], 0, "{summary}");
    assert_eq!(
        summary["uplink"]["frames_acked"].as_u64(),
        Some(frames.len() as u64)
    );
    // Shifted so the first frame is "now": the same spacing, a constant offset.
    let stored = wait_stored(&dir.join("belfry.db"), frames.len());
    assert_eq!(stored.len(), frames.len());
    let want = sorted_keys(&frames);
    let offset = stored[0].0 - want[0].0;
    assert!(
        (offset - (now() - want[0].0)).abs() < 120.0,
        "first frame near now"
    );
    for (got, w) in stored.iter().zip(&want) {
        assert!((got.0 - w.0 - offset).abs() < 1e-5, "{got:?} vs {w:?}");
        assert_eq!((&got.1, &got.2, &got.3), (&w.1, &w.2, &w.3));
    }
    server.stop();
}

#[test]
fn replay_end_now_backfills_a_long_recording_without_running_into_the_future() {
    let dir = temp_dir("gw-replay-end");
    let cfg = css_floor_config(&dir);
    let server = Server::start(&cfg);
    // All 300 s of the shipped recording, as fast as possible: shifted to start now, four
    // minutes of it would be beyond the server's 60 s future limit and dropped.
    let input = repo_root().join("scenarios/recordings/css-floor.jsonl");
    let frames: Vec<Frame> = std::fs::read_to_string(&input)
        .unwrap()
        .lines()
        .map(|l| Frame::from_json(l).unwrap())
        .collect();
    let before = now();
    let gw = Gateway::start(
        &[
            "replay",
            "--input",
            input.to_str().unwrap(),
            "--fast",
            "--end-now",
        ],
        &server.udp,
    );
    let (code, summary) = gw.wait_exit(Duration::from_secs(60));
    assert_eq!(code, Some(0), "{summary}");
    assert_eq!(summary["uplink"]["frames_refused"], 0, "{summary}");
    let stored = wait_stored(&dir.join("belfry.db"), frames.len());
    assert_eq!(
        stored.len(),
        frames.len(),
        "every frame stored, none in the future"
    );
    let want = sorted_keys(&frames);
    let shift = stored.last().unwrap().0 - want.last().unwrap().0;
    assert!(
        (before - 1.0..=now()).contains(&(want.last().unwrap().0 + shift)),
        "the last frame is now"
    );
    for (got, w) in stored.iter().zip(&want) {
        assert!((got.0 - w.0 - shift).abs() < 1e-5, "{got:?} vs {w:?}");
    }
    server.stop();
}

/// Runs `belfry-gateway replay ARGS` to its end against `server_udp`; its exit code, its
/// `summary:` JSON and its stderr.
fn replay_run(args: &[&str], server_udp: &str) -> (Option<i32>, serde_json::Value, String) {
    let mut all = vec!["replay"];
    all.extend_from_slice(args);
    all.extend_from_slice(&["--server", server_udp, "--gateway-id", "G1"]);
    all.extend_from_slice(&["--key-hex", KEY_HEX, "--status-interval-s", "0"]);
    let o = crate::common::run(&bin("belfry-gateway"), &all, "");
    let out = crate::common::stdout(&o);
    let summary = out
        .lines()
        .find_map(|l| l.strip_prefix("summary: "))
        .unwrap_or_else(|| panic!("summary line in {out}"));
    (
        o.status.code(),
        serde_json::from_str(summary).unwrap(),
        crate::common::stderr(&o),
    )
}

/// `replay --fast` never loses frames silently. A recording that goes on for three hours
/// after its first 20 s, replayed as fast as possible with its first frame shifted to now:
/// its late part is hours in the server's future, far beyond the 60 s the server takes
/// whatever the timing, so the server refuses exactly those frames (counted here from the
/// file), acknowledges them, and reports them in its acks; the gateway reports the count and
/// the reason in its summary and exits 4 with a message saying so. The first 20 s alone, the
/// same way: exit 0, nothing refused.
#[test]
fn replay_fast_reports_the_frames_the_server_refused_and_fails() {
    let dir = temp_dir("gw-replay-refused");
    let cfg = css_floor_config(&dir);
    let server = Server::start(&cfg);
    let all =
        std::fs::read_to_string(repo_root().join("scenarios/recordings/css-floor.jsonl")).unwrap();
    let t0 = Frame::from_json(all.lines().next().unwrap()).unwrap().t;
    let early: Vec<Frame> = all
        .lines()
        .map(|l| Frame::from_json(l).unwrap())
        .filter(|f| f.t < t0 + 20.0)
        .collect();
    // The same 20 s again, three hours later.
    let late: Vec<Frame> = early
        .iter()
        .map(|f| Frame {
            t: f.t + 3.0 * 3600.0,
            ..f.clone()
        })
        .collect();
    let lines =
        |frames: &[Frame]| -> String { frames.iter().map(|f| f.to_json() + "\n").collect() };
    let short = dir.join("short.jsonl");
    std::fs::write(&short, lines(&early)).unwrap();
    let long = dir.join("long.jsonl");
    std::fs::write(&long, lines(&early) + &lines(&late)).unwrap();
    // Counted from the recording: every frame more than 60 s after the first is refused.
    let want_refused = early
        .iter()
        .chain(&late)
        .filter(|f| f.t - t0 > 60.0)
        .count() as u64;
    assert_eq!(want_refused, late.len() as u64);
    assert!(want_refused > 100, "{want_refused}");

    let (code, summary, err) =
        replay_run(&["--input", short.to_str().unwrap(), "--fast"], &server.udp);
    assert_eq!(code, Some(0), "{summary}\n{err}");
    assert_eq!(summary["uplink"]["frames_refused"], 0, "{summary}");
    assert_eq!(summary["uplink"]["refused_reason"], serde_json::Value::Null);
    assert_eq!(
        summary["uplink"]["frames_acked"].as_u64(),
        Some(early.len() as u64)
    );
    assert!(!err.contains("refused by the server"), "{err}");

    let (code, summary, err) =
        replay_run(&["--input", long.to_str().unwrap(), "--fast"], &server.udp);
    assert_eq!(code, Some(4), "{summary}\n{err}");
    let total = (early.len() + late.len()) as u64;
    assert_eq!(
        summary["uplink"]["frames_acked"].as_u64(),
        Some(total),
        "{summary}"
    );
    assert_eq!(
        summary["uplink"]["frames_refused"].as_u64(),
        Some(want_refused),
        "{summary}"
    );
    assert_eq!(summary["uplink"]["refused_reason"], "time_future");
    assert_eq!(summary["uplink"]["frames_dropped"], 0);
    let message = format!(
        "error: {want_refused} of {total} frames refused by the server: timestamps more than 60 s \
         ahead of its clock; use --end-now or pace the replay"
    );
    assert!(err.contains(&message), "{message:?} not in:\n{err}");
    // And warned while it ran, from the first refusal on.
    assert!(err.contains("frames refused by the server so far"), "{err}");
    // The server agrees: it refused exactly those, and stored the rest of both runs.
    let stored = wait_stored(&dir.join("belfry.db"), 2 * early.len());
    assert_eq!(stored.len(), 2 * early.len());
    let future = crate::server::metric(
        &server,
        "belfry_frames_dropped_total",
        Some("reason=\"time_future\""),
    );
    assert_eq!(future, want_refused as f64);
    // And says so per gateway in the API.
    let gateways = crate::server::get(&server.url("/api/v1/gateways"), Some(READ)).unwrap();
    assert_eq!(
        gateways[0]["frames_refused"].as_u64(),
        Some(want_refused),
        "{gateways}"
    );
    server.stop();
}
