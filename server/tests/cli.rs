//! `belfryd`'s command line, run as a process. (Having an integration test here also makes
//! `cargo test --workspace` build the `belfryd` binary that the root package's end-to-end
//! suite runs.)

use std::process::Command;

fn belfryd(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_belfryd"))
        .args(args)
        .output()
        .expect("run belfryd")
}

#[test]
fn serve_refuses_a_missing_config_naming_the_file() {
    let o = belfryd(&["serve", "--config", "/nonexistent/facility.toml"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("/nonexistent/facility.toml"), "{err}");
}

#[test]
fn serve_refuses_an_unparsable_listen_address_before_binding() {
    let dir = std::env::temp_dir().join(format!("belfry-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("f.toml");
    std::fs::write(&cfg, "[server]\nhttp_listen = \"not-an-address\"\n").unwrap();
    let o = belfryd(&[
        "serve",
        "--config",
        cfg.to_str().unwrap(),
        "--db",
        dir.join("x.db").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("server.http_listen"), "{err}");
    // Nothing was created: validation comes before the database is opened.
    assert!(!dir.join("x.db").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn flags_override_the_environment_which_overrides_the_file() {
    // The flag's bad address must be the one reported, not the environment's or the file's.
    let dir = std::env::temp_dir().join(format!("belfry-cli-env-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("f.toml");
    std::fs::write(&cfg, "[server]\nudp_listen = \"file-value\"\n").unwrap();
    let run = |env: Option<&str>, flag: Option<&str>| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_belfryd"));
        c.args([
            "serve",
            "--config",
            cfg.to_str().unwrap(),
            "--http-listen",
            "127.0.0.1:0",
        ]);
        if let Some(e) = env {
            c.env("BELFRY_UDP_LISTEN", e);
        }
        if let Some(f) = flag {
            c.args(["--udp-listen", f]);
        }
        let o = c.output().unwrap();
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    assert!(run(None, None).contains("file-value"));
    assert!(run(Some("env-value"), None).contains("env-value"));
    assert!(run(Some("env-value"), Some("flag-value")).contains("flag-value"));
    let _ = std::fs::remove_dir_all(&dir);
}
