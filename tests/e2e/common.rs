//! Shared helpers: locating and running the workspace binaries.

use std::io::Write;
use std::path::Path;
use std::process::{Command, Output, Stdio};

pub use belfry_testkit::{bin, repo_root, temp_dir};

/// Runs `belfryd` with `args`, feeding `stdin`, and returns its output.
pub fn belfryd(args: &[&str], stdin: &str) -> Output {
    run(&bin("belfryd"), args, stdin)
}

/// Runs a binary with `args` in the repository root, feeding `stdin`.
pub fn run(path: &Path, args: &[&str], stdin: &str) -> Output {
    let mut child = Command::new(path)
        .args(args)
        .current_dir(repo_root())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("spawn {}: {e}", path.display()));
    let mut input = child.stdin.take().expect("stdin");
    let text = stdin.to_owned();
    let writer = std::thread::spawn(move || {
        let _ = input.write_all(text.as_bytes());
    });
    let out = child.wait_with_output().expect("wait");
    writer.join().expect("stdin writer");
    out
}

/// Stdout as text.
pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Stderr as text.
pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}
