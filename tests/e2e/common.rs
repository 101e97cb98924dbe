//! Shared helpers: locating and running the workspace binaries, reading their database.

use std::io::Write;
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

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

/// Runs a query on a database file, read-only (the server may be running on it), and returns
/// its rows.
pub fn db_query<T>(db: &Path, sql: &str) -> Vec<T>
where
    T: for<'r> sqlx::FromRow<'r, sqlx::sqlite::SqliteRow> + Send + Unpin,
{
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let url = format!("sqlite://{}?mode=ro", db.display());
        let pool = sqlx::SqlitePool::connect(&url).await.expect("open the db");
        let rows = sqlx::query_as(sql).fetch_all(&pool).await.expect(sql);
        pool.close().await;
        rows
    })
}

/// Takes the database's write lock (`BEGIN IMMEDIATE` on a connection of its own) `after` from
/// now and holds it for `hold`. Returns the thread (it answers how long the lock was held) and
/// a receiver that gets `()` once the lock is held.
pub fn hold_write_lock(
    db: &Path,
    after: Duration,
    hold: Duration,
) -> (
    std::thread::JoinHandle<Duration>,
    std::sync::mpsc::Receiver<()>,
) {
    let url = format!("sqlite://{}", db.display());
    let (held_tx, held_rx) = std::sync::mpsc::channel();
    let handle = std::thread::spawn(move || {
        std::thread::sleep(after);
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async {
            use sqlx::Connection;
            let mut conn = sqlx::SqliteConnection::connect(&url)
                .await
                .expect("open the db");
            // The server holds the lock for a batch commit at most: wait for it.
            sqlx::query("PRAGMA busy_timeout = 30000")
                .execute(&mut conn)
                .await
                .unwrap();
            sqlx::raw_sql("BEGIN IMMEDIATE")
                .execute(&mut conn)
                .await
                .expect("lock");
            let t0 = Instant::now();
            let _ = held_tx.send(());
            tokio::time::sleep(hold).await;
            let held = t0.elapsed();
            sqlx::raw_sql("COMMIT")
                .execute(&mut conn)
                .await
                .expect("unlock");
            conn.close().await.unwrap();
            held
        })
    });
    (handle, held_rx)
}

/// The HTTP client of the tests: no pooled connections. ureq's shared agent keeps idle
/// connections per host and port, and ports are reused across the servers the tests start:
/// a request could go out on a connection to an earlier, stopped server, and the new server
/// on that port resets it ("connection reset by peer" in CI).
pub fn agent() -> &'static ureq::Agent {
    static AGENT: std::sync::LazyLock<ureq::Agent> =
        std::sync::LazyLock::new(|| ureq::AgentBuilder::new().max_idle_connections(0).build());
    &AGENT
}
