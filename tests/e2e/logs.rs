//! Logs as an operator's file gets them: no ANSI colour codes when stderr is not a terminal
//! (a file, a pipe, journald), from `belfryd`, `belfry-gateway` and the `belfry` CLI.

use std::fs::File;
use std::io::{BufRead, BufReader};
use std::net::UdpSocket;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use belfry_testkit::{KEY_HEX, bin, css_floor_config, repo_root, temp_dir};

/// The file's text, after checking it holds no ESC byte (the start of every ANSI sequence).
fn plain_text(path: &Path) -> String {
    let bytes = std::fs::read(path).expect("the log file");
    let text = String::from_utf8_lossy(&bytes).into_owned();
    assert!(
        !bytes.contains(&0x1b),
        "an ESC byte in {}:\n{text}",
        path.display()
    );
    text
}

#[test]
fn logs_to_a_file_have_no_colour_codes() {
    let dir = temp_dir("logs");
    // belfryd: the start-up lines, and the warning of a datagram that is no datagram.
    let log = dir.join("belfryd.log");
    let mut child = Command::new(bin("belfryd"))
        .args([
            "serve",
            "--config",
            css_floor_config(&dir).to_str().unwrap(),
        ])
        .current_dir(repo_root())
        .env("BELFRY_LOG", "debug")
        .stdout(Stdio::piped())
        .stderr(File::create(&log).unwrap())
        .spawn()
        .expect("spawn belfryd serve");
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let line = lines.next().expect("a listening line").unwrap();
    let udp = line
        .split(' ')
        .find_map(|p| p.strip_prefix("udp="))
        .expect("udp=")
        .to_owned();
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    sock.send_to(b"not a datagram", &udp).unwrap();
    // The drop is logged before the next datagram is read; wait for the line (no timing
    // is asserted: the test only needs the line to be there before it looks).
    for _ in 0..200 {
        if std::fs::read_to_string(&log).is_ok_and(|t| t.contains("datagram dropped")) {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status();
    assert!(child.wait().unwrap().success());
    let text = plain_text(&log);
    assert!(
        text.contains(" WARN ") && text.contains("datagram dropped"),
        "{text}"
    );
    // The line says how many drops it stands for (one here).
    assert!(text.contains("dropped=1"), "{text}");

    // belfry-gateway: a line that is no frame is skipped with a warning.
    let frames = dir.join("bad.jsonl");
    std::fs::write(&frames, "not json\n").unwrap();
    let log = dir.join("gateway.log");
    let status = Command::new(bin("belfry-gateway"))
        .args(["replay", "--input", frames.to_str().unwrap(), "--fast"])
        .args([
            "--server",
            "127.0.0.1:9",
            "--gateway-id",
            "G1",
            "--key-hex",
            KEY_HEX,
        ])
        .env("BELFRY_LOG", "info")
        .stdout(Stdio::null())
        .stderr(File::create(&log).unwrap())
        .status()
        .expect("run belfry-gateway");
    assert!(status.success());
    let text = plain_text(&log);
    assert!(
        text.contains(" WARN ") && text.contains("line skipped"),
        "{text}"
    );

    // belfry: a usage error (clap colours it on a terminal only).
    let log = dir.join("cli.log");
    let status = Command::new(bin("belfry"))
        .args(["plan", "--no-such-flag"])
        .stdout(Stdio::null())
        .stderr(File::create(&log).unwrap())
        .status()
        .expect("run belfry");
    assert_eq!(status.code(), Some(2));
    let text = plain_text(&log);
    assert!(text.contains("--no-such-flag"), "{text}");
}
