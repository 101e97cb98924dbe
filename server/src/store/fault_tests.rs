//! Storage faults on a real filesystem: the writer survives a full disk without a restart.

use std::sync::Arc;
use std::time::Duration;

use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::{Store, WriteItem, WriterConfig, spawn_writer_with};

/// A tmpfs of `bytes` at a fresh directory, unmounted when dropped (tests run as root).
struct SmallFs(std::path::PathBuf);

impl SmallFs {
    fn mount(bytes: u64) -> Self {
        let dir = std::env::temp_dir().join(format!(
            "belfry-store-full-{}-{:?}",
            std::process::id(),
            std::thread::current().id()
        ));
        std::fs::create_dir_all(&dir).unwrap();
        let st = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={bytes}"), "tmpfs"])
            .arg(&dir)
            .status()
            .unwrap();
        assert!(st.success(), "mounting a tmpfs needs root");
        Self(dir)
    }
}

impl Drop for SmallFs {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount")
            .arg("-l")
            .arg(&self.0)
            .status();
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Fills the rest of the filesystem; returns the filler's path.
fn fill(dir: &std::path::Path) -> std::path::PathBuf {
    use std::io::Write;
    let path = dir.join("filler");
    let mut f = std::fs::File::create(&path).unwrap();
    let block = vec![0x5a_u8; 16 * 1024];
    while f.write_all(&block).and_then(|()| f.sync_data()).is_ok() {}
    path
}

/// The bug of issue 12: after "database or disk is full" on COMMIT, the pooled connection
/// stayed inside its transaction and every later write failed ("attempted to call
/// begin_with at non-zero transaction depth") until a restart. Now the failed connection is
/// closed, the batch retried on a fresh one, and once space is freed everything is written.
#[tokio::test]
async fn a_full_disk_fails_writes_until_space_returns_then_everything_is_written() {
    let fs = SmallFs::mount(4 << 20);
    let store = Store::open(&fs.0.join("belfry.db")).await.unwrap();
    let health = store.health();
    let filler = fill(&fs.0);
    let (tx, rx) = mpsc::channel(100_000);
    let cancel = CancellationToken::new();
    let writer = spawn_writer_with(
        store.clone(),
        rx,
        cancel.clone(),
        WriterConfig {
            max_batch: 2_000,
            max_delay: Duration::from_millis(20),
            retry_backoff: Duration::from_millis(10),
            max_backoff: Duration::from_millis(50),
            ..WriterConfig::default()
        },
    );
    // Small enough that the rows and their WAL fit once the filler is gone (~311 B a row).
    let n = 2_000;
    for e in super::tests::estimates(n, 5) {
        tx.send(WriteItem::Position(Arc::new(e))).await.unwrap();
    }
    let mut waited = 0;
    while health.report().consecutive_failures < 3 {
        tokio::time::sleep(Duration::from_millis(10)).await;
        waited += 1;
        assert!(waited < 1_000, "the full disk never failed a write");
    }
    let report = health.report();
    assert!(!report.healthy);
    let err = report.last_error.unwrap_or_default().to_lowercase();
    assert!(err.contains("full") || err.contains("space"), "{err}");
    // Several failed attempts later, the disk has room again.
    std::fs::remove_file(&filler).unwrap();
    let mut waited = 0;
    while !health.is_healthy() {
        tokio::time::sleep(Duration::from_millis(10)).await;
        waited += 1;
        assert!(waited < 2_000, "never recovered: {:?}", health.report());
    }
    drop(tx);
    let stats = tokio::time::timeout(Duration::from_secs(60), writer)
        .await
        .expect("the writer drains once space is back")
        .unwrap();
    assert_eq!(stats.dropped_rows, 0);
    assert!(stats.failed_attempts >= 3, "{stats:?}");
    let rows: i64 = sqlx::query_scalar("SELECT count(*) FROM positions")
        .fetch_one(&store.pool)
        .await
        .unwrap();
    assert_eq!(rows, i64::try_from(n).unwrap(), "nothing lost");
    store.close().await;
}
