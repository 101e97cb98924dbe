//! Test support shared by the end-to-end suites (the root package's `tests/e2e` and the
//! client's `tests/cli.rs`): locating (and if needed building) the workspace binaries,
//! running a real `belfryd serve` on ephemeral ports, the css-floor facility and frames, and
//! feeding the server authenticated datagrams the way a gateway does. Test code: it panics
//! on anything unexpected, with a message.

use std::io::{BufRead, BufReader};
use std::net::UdpSocket;
use std::num::NonZeroU64;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant, SystemTime};

use belfry_core::sim::Scenario;
use belfry_proto::codec::{self, DatagramBuilder, GatewayKey};
use belfry_proto::{Frame, GatewayId};

/// The gateway key of [`css_floor_config`].
pub const KEY_HEX: &str = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff";
/// The read token of [`css_floor_config`].
pub const READ: &str = "read-token-123";
/// The admin token of [`css_floor_config`].
pub const ADMIN: &str = "admin-token-123";

/// The repository root.
#[must_use]
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace root")
        .to_path_buf()
}

/// The packages whose binaries the tests run, and the sources each is built from: a binary
/// is rebuilt when one of them is newer.
const BUILDS: [(&[&str], &[&str]); 2] = [
    (
        &["belfry-server", "belfry-gateway", "belfry-loadgen"],
        &[
            "server/src",
            "core/src",
            "proto/src",
            "migrations",
            "beacon-gateway/src",
            "uplink/src",
            "bench/src",
        ],
    ),
    // `belfry`, the CLI.
    (&["belfry-client"], &["client/src", "proto/src"]),
];

/// Path of a workspace binary in the same profile as the running test, built if absent or
/// older than its sources: `cargo test --workspace` builds it first (server/tests exists),
/// `cargo test -p <one package>` does not and would run a stale one after an edit. (A build
/// from here may resolve features differently and recompile dependencies, so only then.)
/// `belfry` (the CLI) is built from `belfry-client`, every other binary from the server's,
/// the gateway's and the load generator's packages.
#[must_use]
pub fn bin(name: &str) -> PathBuf {
    static BUILT: [OnceLock<()>; 2] = [OnceLock::new(), OnceLock::new()];
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test>-xxxx -> target/<profile>/<name>
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target dir")
        .to_path_buf();
    let path = dir.join(name);
    let which = usize::from(name == "belfry");
    let (packages, sources) = BUILDS[which];
    if !path.exists() || is_stale(&path, sources) {
        BUILT[which].get_or_init(|| {
            let mut cmd = Command::new(env!("CARGO"));
            cmd.arg("build");
            for p in packages {
                cmd.args(["-p", p]);
            }
            cmd.arg("--bins").current_dir(repo_root());
            if dir.ends_with("release") {
                cmd.arg("--release");
            }
            let status = cmd.status().expect("run cargo build");
            assert!(status.success(), "cargo build of the binaries failed");
        });
    }
    assert!(path.exists(), "binary {} not found", path.display());
    path
}

/// Whether any file under `sources` (directories of the repository) is newer than `bin`.
fn is_stale(bin: &Path, sources: &[&str]) -> bool {
    fn newest(dir: &Path) -> Option<SystemTime> {
        let mut best = None;
        for entry in std::fs::read_dir(dir).ok()?.flatten() {
            let p = entry.path();
            let t = if p.is_dir() {
                newest(&p)
            } else {
                entry.metadata().ok()?.modified().ok()
            };
            best = best.max(t);
        }
        best
    }
    let Ok(built) = std::fs::metadata(bin).and_then(|m| m.modified()) else {
        return true;
    };
    sources
        .iter()
        .filter_map(|d| newest(&repo_root().join(d)))
        .any(|t| t > built)
}

/// A fresh temporary directory, unique per call.
#[must_use]
pub fn temp_dir(label: &str) -> PathBuf {
    use std::sync::atomic::{AtomicUsize, Ordering};
    static N: AtomicUsize = AtomicUsize::new(0);
    let n = N.fetch_add(1, Ordering::Relaxed);
    let dir = std::env::temp_dir().join(format!("belfry-test-{}-{label}-{n}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create temp dir");
    dir
}

/// A running `belfryd serve`, killed when dropped.
#[derive(Debug)]
pub struct Server {
    /// The process.
    pub child: Child,
    /// Its HTTP address.
    pub http: String,
    /// Its UDP ingest address.
    pub udp: String,
}

impl Server {
    /// Starts `belfryd serve --config CONFIG` and waits for its `listening:` line.
    #[must_use]
    pub fn start(config: &Path) -> Server {
        Self::start_with(config, &[])
    }

    /// [`Server::start`] with extra flags.
    #[must_use]
    pub fn start_with(config: &Path, extra: &[&str]) -> Server {
        let mut child = Command::new(bin("belfryd"))
            .args(["serve", "--config", config.to_str().expect("utf-8 path")])
            .args(extra)
            .current_dir(repo_root())
            .env("BELFRY_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn belfryd serve");
        let out = child.stdout.take().expect("stdout");
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut lines = BufReader::new(out).lines();
            if let Some(Ok(l)) = lines.next() {
                let _ = tx.send(l);
            }
            for _ in lines {}
        });
        let line = rx
            .recv_timeout(Duration::from_secs(30))
            .expect("belfryd printed its listening line");
        let field = |k: &str| {
            line.split(' ')
                .find_map(|p| p.strip_prefix(k))
                .unwrap_or_else(|| panic!("{k} in {line:?}"))
                .to_owned()
        };
        Server {
            http: field("http="),
            udp: field("udp="),
            child,
        }
    }

    /// `http://ADDR`.
    #[must_use]
    pub fn base(&self) -> String {
        format!("http://{}", self.http)
    }

    /// `http://ADDR` + `path`.
    #[must_use]
    pub fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.http)
    }

    /// SIGTERM, then wait for a clean exit (status 0).
    pub fn stop(mut self) {
        let pid = self.child.id().to_string();
        let _ = Command::new("kill").args(["-TERM", &pid]).status();
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            if let Some(status) = self.child.try_wait().expect("wait") {
                assert!(status.success(), "belfryd exited with {status}");
                return;
            }
            assert!(Instant::now() < deadline, "belfryd did not stop on SIGTERM");
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The css-floor scenario as a server facility file in `dir`: ephemeral ports, a fresh
/// database that also keeps raw frames, gateway `G1` with [`KEY_HEX`], tokens [`READ`] and
/// [`ADMIN`].
#[must_use]
pub fn css_floor_config(dir: &Path) -> PathBuf {
    let base = std::fs::read_to_string(repo_root().join("scenarios/css-floor.toml"))
        .expect("scenarios/css-floor.toml");
    let text = format!(
        "{base}\n[server]\nhttp_listen = \"127.0.0.1:0\"\nudp_listen = \"127.0.0.1:0\"\n\n[storage]\npath = \"{}\"\nstore_frames = true\n\n[[gateways]]\nid = \"G1\"\nkey_hex = \"{KEY_HEX}\"\n\n[auth]\nread_tokens = [\"{READ}\"]\nadmin_tokens = [\"{ADMIN}\"]\n",
        dir.join("belfry.db").display()
    );
    let path = dir.join("facility.toml");
    std::fs::write(&path, text).expect("write facility");
    path
}

/// `seconds` of simulated css-floor frames (seed 7), shifted so that the last is about now.
#[must_use]
pub fn css_floor_frames(seconds: f64) -> Vec<Frame> {
    let text = std::fs::read_to_string(repo_root().join("scenarios/css-floor.toml"))
        .expect("scenarios/css-floor.toml");
    let f = Scenario::from_toml(&text).expect("scenario parses");
    let (mut frames, _) = belfry_core::sim::run_all(&f, Some(7)).expect("simulate");
    let t0 = frames[0].t;
    frames.retain(|fr| fr.t < t0 + seconds);
    let shift = belfry_proto::time::now_unix_s() - seconds - t0;
    for fr in &mut frames {
        fr.t += shift;
    }
    frames
}

/// Packs frames into authenticated datagrams of gateway `G1`, as a gateway would that keeps
/// the last 60 unacknowledged datagrams for resending (so `floor` trails `seq` by 60).
#[must_use]
pub fn datagrams(frames: &[Frame], session: u64, key_hex: &str) -> Vec<Vec<u8>> {
    let key = GatewayKey::from_hex(key_hex).expect("key");
    let gw = GatewayId::new("G1").expect("id");
    let nz = |v: u64| NonZeroU64::new(v.max(1)).expect("non-zero");
    let mut out = Vec::new();
    let mut b = DatagramBuilder::new(gw.clone(), session);
    let mut seq = 1u64;
    for f in frames {
        if b.try_push(f).is_err() {
            let full = std::mem::replace(&mut b, DatagramBuilder::new(gw.clone(), session));
            out.push(full.finish(nz(seq), nz(seq.saturating_sub(60)), &key));
            seq += 1;
            b.try_push(f).expect("a frame fits an empty datagram");
        }
    }
    out.push(b.finish(nz(seq), nz(seq.saturating_sub(60)), &key));
    out
}

/// Sends datagrams as a gateway does: at most 60 unacknowledged at a time (acks read from
/// `sock`), so a burst never overruns the server's receive buffer; returns when all are acked.
pub fn send_paced(sock: &UdpSocket, to: &str, grams: &[Vec<u8>], key_hex: &str) {
    let key = GatewayKey::from_hex(key_hex).expect("key");
    sock.set_read_timeout(Some(Duration::from_secs(5)))
        .expect("timeout");
    let mut acked = 0u64;
    let mut buf = [0u8; 2048];
    let mut read_ack = |acked: &mut u64| {
        let (n, _) = sock.recv_from(&mut buf).expect("ack");
        let ack = codec::decode_ack(&buf[..n], &key).expect("authentic ack");
        *acked = (*acked).max(ack.cumulative);
    };
    for (i, g) in grams.iter().enumerate() {
        let seq = i as u64 + 1;
        while seq > acked + 60 {
            read_ack(&mut acked);
        }
        sock.send_to(g, to).expect("send");
    }
    while acked < grams.len() as u64 {
        read_ack(&mut acked);
    }
}
