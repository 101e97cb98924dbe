//! MQTT publishing against a real Mosquitto broker (Debian's `mosquitto`, installed by
//! `.ci/run`), started here on a free loopback port, and Mosquitto's own `mosquitto_sub` as the
//! subscriber.

use std::io::{BufRead, BufReader};
use std::net::{TcpListener, TcpStream, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use belfry_testkit::{
    KEY_HEX, READ, Server, css_floor_config, css_floor_frames, datagrams, send_paced,
};

use crate::common::temp_dir;
use crate::server::metric;

/// A Mosquitto broker on 127.0.0.1:`port`, killed when dropped.
pub(crate) struct Broker {
    child: Child,
    port: u16,
}

fn mosquitto_bin() -> PathBuf {
    // Debian puts the broker in /usr/sbin, which is not on every user's PATH.
    let sbin = Path::new("/usr/sbin/mosquitto");
    if sbin.exists() {
        sbin.to_path_buf()
    } else {
        PathBuf::from("mosquitto")
    }
}

pub(crate) fn free_tcp_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

impl Broker {
    /// Starts a broker; with `user`, password authentication only (no anonymous clients).
    pub(crate) fn start(dir: &Path, port: u16, user: Option<(&str, &str)>) -> Broker {
        let mut conf = format!("listener {port} 127.0.0.1\npersistence false\nlog_dest stderr\n");
        match user {
            Some((u, p)) => {
                let file = dir.join("passwords");
                let _ = std::fs::remove_file(&file);
                let st = Command::new("mosquitto_passwd")
                    .args(["-c", "-b", file.to_str().unwrap(), u, p])
                    .status()
                    .expect("mosquitto_passwd (Debian's mosquitto package)");
                assert!(st.success());
                conf.push_str(&format!(
                    "allow_anonymous false\npassword_file {}\n",
                    file.display()
                ));
            }
            None => conf.push_str("allow_anonymous true\n"),
        }
        let conf_path = dir.join("mosquitto.conf");
        std::fs::write(&conf_path, conf).unwrap();
        let child = Command::new(mosquitto_bin())
            .args(["-c", conf_path.to_str().unwrap()])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("mosquitto (Debian's mosquitto package; .ci/run installs it)");
        let deadline = Instant::now() + Duration::from_secs(10);
        while TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(
                Instant::now() < deadline,
                "mosquitto did not listen on {port}"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        Broker { child, port }
    }
}

impl Drop for Broker {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `mosquitto_sub -v` on `topic`: each message as (topic, payload), once it has subscribed.
pub(crate) struct Subscriber {
    child: Child,
    lines: mpsc::Receiver<(String, String)>,
}

impl Subscriber {
    pub(crate) fn start(broker: &Broker, topic: &str, user: Option<(&str, &str)>) -> Subscriber {
        // Line-buffered: its protocol log (the SUBACK this waits for) is otherwise held in
        // the pipe's buffer.
        let mut cmd = Command::new("stdbuf");
        cmd.args(["-oL", "mosquitto_sub"])
            .args(["-h", "127.0.0.1", "-p", &broker.port.to_string()])
            .args(["-t", topic, "-v", "-q", "1", "-d"]);
        if let Some((u, p)) = user {
            cmd.args(["-u", u, "-P", p]);
        }
        let mut child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("mosquitto_sub (Debian's mosquitto-clients package)");
        let out = child.stdout.take().unwrap();
        let (tx, rx) = mpsc::channel();
        let (ready_tx, ready_rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines() {
                let Ok(line) = line else { break };
                // With -d, the client's protocol log shares stdout with the messages.
                if line.contains("received SUBACK") {
                    let _ = ready_tx.send(());
                }
                if let Some((t, p)) = line.split_once(' ')
                    && t.starts_with("belfry/")
                {
                    let _ = tx.send((t.to_owned(), p.to_owned()));
                }
            }
        });
        ready_rx
            .recv_timeout(Duration::from_secs(10))
            .expect("mosquitto_sub subscribed");
        Subscriber { child, lines: rx }
    }

    /// Messages until `n` have come or `quiet` passes without one.
    pub(crate) fn collect(&self, n: usize, quiet: Duration) -> Vec<(String, String)> {
        let mut got = Vec::new();
        while got.len() < n {
            match self.lines.recv_timeout(quiet) {
                Ok(m) => got.push(m),
                Err(_) => break,
            }
        }
        got
    }
}

impl Drop for Subscriber {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The facility of `dir` with an `[mqtt]` table.
fn with_mqtt(dir: &Path, table: &str) -> PathBuf {
    let cfg = css_floor_config(dir);
    let mut text = std::fs::read_to_string(&cfg).unwrap();
    text.push_str(&format!("\n[mqtt]\n{table}\n"));
    std::fs::write(&cfg, text).unwrap();
    cfg
}

fn wait_connected(server: &Server, want: f64) {
    let deadline = Instant::now() + Duration::from_secs(20);
    while (metric(server, "belfry_mqtt_connected", None) - want).abs() > 1e-9 {
        assert!(
            Instant::now() < deadline,
            "belfry_mqtt_connected never became {want}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Every position the server streams reaches the broker on
/// `belfry/default/tags/{tag}/position` (QoS 1, password authentication), with a payload equal
/// to the WebSocket stream's message for it.
#[test]
fn positions_reach_the_broker_with_the_websocket_payloads() {
    let dir = temp_dir("mqtt-positions");
    let port = free_tcp_port();
    let user = Some(("belfry", "s3cret-pw"));
    let broker = Broker::start(&dir, port, user);
    let cfg = with_mqtt(
        &dir,
        &format!(
            "url = \"mqtt://127.0.0.1:{port}\"\nusername = \"belfry\"\npassword = \"s3cret-pw\"\nqos = 1"
        ),
    );
    let server = Server::start(&cfg);
    wait_connected(&server, 1.0);
    let sub = Subscriber::start(&broker, "belfry/default/tags/+/position", user);
    let ws_url = format!("ws://{}/api/v1/stream?token={READ}", server.http);
    let (mut ws, _) = tungstenite::connect(ws_url.as_str()).unwrap();
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_mut() {
        s.set_read_timeout(Some(Duration::from_secs(3))).unwrap();
    }

    let frames = css_floor_frames(10.0);
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    send_paced(&sock, &server.udp, &datagrams(&frames, 1, KEY_HEX), KEY_HEX);

    let mut ws_msgs = Vec::new();
    while let Ok(tungstenite::Message::Text(t)) = ws.read() {
        ws_msgs.push(t.to_string());
    }
    assert!(
        ws_msgs.len() >= 15,
        "only {} stream messages",
        ws_msgs.len()
    );
    let mqtt = sub.collect(ws_msgs.len(), Duration::from_secs(5));
    assert_eq!(
        mqtt.len(),
        ws_msgs.len(),
        "MQTT messages against stream messages"
    );
    let mut ws_sorted = ws_msgs.clone();
    ws_sorted.sort();
    let mut mqtt_payloads: Vec<String> = mqtt.iter().map(|(_, p)| p.clone()).collect();
    mqtt_payloads.sort();
    assert_eq!(
        mqtt_payloads, ws_sorted,
        "payloads differ from the stream's"
    );
    for (topic, payload) in &mqtt {
        let v: serde_json::Value = serde_json::from_str(payload).unwrap();
        let tag = v["tag"].as_str().unwrap();
        assert_eq!(topic, &format!("belfry/default/tags/{tag}/position"));
    }
    // Every estimate of the server was streamed and published.
    let estimates = metric(&server, "belfry_estimates_total", None);
    assert!(
        (estimates - ws_msgs.len() as f64).abs() < 1e-9,
        "estimates {estimates}"
    );
    let published = metric(&server, "belfry_mqtt_published_total", None);
    assert!(
        (published - ws_msgs.len() as f64).abs() < 1e-9,
        "published {published}"
    );
    drop(broker);
    server.stop();
}

/// A broker that goes away and comes back: while it is away at most `mqtt.buffer` messages
/// wait and the rest are counted as dropped (the server's memory stays bounded); it
/// reconnects by itself and publishes again; a wrong password is refused by the broker and
/// the server runs on regardless.
#[test]
fn the_publisher_reconnects_after_a_broker_restart_and_survives_a_refusal() {
    let dir = temp_dir("mqtt-reconnect");
    let port = free_tcp_port();
    let broker = Broker::start(&dir, port, None);
    let cfg = with_mqtt(
        &dir,
        &format!("url = \"mqtt://127.0.0.1:{port}\"\nbuffer = 3"),
    );
    let server = Server::start(&cfg);
    wait_connected(&server, 1.0);
    drop(broker);
    wait_connected(&server, 0.0);
    let frames = css_floor_frames(10.0);
    let t_mid = frames[0].t + 5.0;
    let (first, second): (Vec<_>, Vec<_>) = frames.into_iter().partition(|f| f.t < t_mid);
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    send_paced(&sock, &server.udp, &datagrams(&first, 1, KEY_HEX), KEY_HEX);
    std::thread::sleep(Duration::from_secs(1));
    let estimates = metric(&server, "belfry_estimates_total", None);
    let dropped = metric(&server, "belfry_mqtt_dropped_total", Some("buffer_full"));
    let published = metric(&server, "belfry_mqtt_published_total", None);
    assert!(estimates >= 5.0, "estimates {estimates}");
    assert!(
        (published + dropped - estimates).abs() < 1e-9,
        "{published} + {dropped} != {estimates}"
    );
    assert!(
        published <= 3.0,
        "{published} queued while the broker was away, buffer 3"
    );
    // Back on the same port.
    let broker = Broker::start(&dir, port, None);
    wait_connected(&server, 1.0);
    let sub = Subscriber::start(&broker, "belfry/#", None);
    // At the pace of the frames' own epochs (half a second of frames every 150 ms), not in
    // one burst: a burst of ten estimates overflows a buffer of 3 on a loaded machine before
    // the event loop has sent the first, and the test is about the reconnect, not the drops.
    let t_first = second[0].t;
    let mut slice = Vec::new();
    let mut seq: u32 = 0;
    for f in &second {
        if f.t >= t_first + 0.5 * f64::from(seq + 1) && !slice.is_empty() {
            send_paced(
                &sock,
                &server.udp,
                &datagrams(&slice, 2 + u64::from(seq), KEY_HEX),
                KEY_HEX,
            );
            slice.clear();
            seq += 1;
            std::thread::sleep(Duration::from_millis(150));
        }
        slice.push(f.clone());
    }
    send_paced(
        &sock,
        &server.udp,
        &datagrams(&slice, 2 + u64::from(seq), KEY_HEX),
        KEY_HEX,
    );
    let got = sub.collect(usize::MAX, Duration::from_secs(3));
    assert!(
        got.len() >= 5,
        "only {} messages after the reconnect",
        got.len()
    );
    server.stop();

    // A broker that wants a password the server does not have.
    let dir = temp_dir("mqtt-refused");
    let port = free_tcp_port();
    let _broker = Broker::start(&dir, port, Some(("belfry", "right")));
    let cfg = with_mqtt(
        &dir,
        &format!("url = \"mqtt://127.0.0.1:{port}\"\nusername = \"belfry\"\npassword = \"wrong\""),
    );
    let server = Server::start(&cfg);
    std::thread::sleep(Duration::from_secs(2));
    assert!(metric(&server, "belfry_mqtt_connected", None).abs() < 1e-9);
    let h = crate::server::get(&server.url("/healthz"), None).unwrap();
    assert_eq!(
        h["status"], "ok",
        "a refused broker made the server unhealthy"
    );
    server.stop();
}
