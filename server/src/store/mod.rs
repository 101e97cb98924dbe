//! The SQLite store: the one place that owns Belfry's database file and what is in it.
//!
//! [`Store`] opens (creating and migrating) the file and holds the connection pool; its
//! methods are the only SQL in the server: track rows (`positions`), raw frames (`frames`,
//! with `store_frames = true`), tag and gateway bookkeeping, the anchor layout and retention.
//! The schema and the meaning of every column are in `migrations/0001_initial.sql` and the
//! later migrations beside it (`0002_floorplan.sql`: the uploaded floor plan;
//! `0003_checkpoint.sql`: the checkpoint of the live state; `0004_compact_positions.sql`:
//! the compact track rows, keyed on a tag number, whose old rows `Store::open` converts;
//! `0005_tag_registry.sql`: the tag registry, what the facility says about each tag;
//! `0007_webhooks.sql`: each webhook's delivery cursor into `events`).
//!
//! **Writing.** The pipeline never waits for the disk: it hands estimates and frames to the
//! writer task ([`spawn_writer`]) over a bounded `tokio::sync::mpsc` channel. The channel's
//! capacity *is* the queue bound: senders use `try_send` and count what does not fit
//! (`belfry_store_dropped_total{reason="queue_full"}`: the pipeline's workers for estimates,
//! ingest for raw frames); give it room for at least two batches, so that one batch can be
//! collected while the previous one commits.
//! The writer collects items for up to `max_delay` or `max_batch` items and writes them in
//! one transaction of multi-row `INSERT`s of up to 1,000 rows, sorted by key: sqlx runs every
//! statement through a worker thread, so one statement per row tops out around 15,000
//! rows/s. Because `positions` is clustered by tag, a commit rewrites about one B-tree page
//! per tag in the batch; with thousands of tags, rows per transaction is what throughput
//! scales with (see [`WriterConfig::default`]). The bulk writes (the batches, retention)
//! have a connection of their own (`writer_options`): its page cache holds a batch's pages
//! and stays valid between batches, it checkpoints the WAL less often and keeps statement
//! journals in memory (the figures are in `docs/performance.md`, "Store layout").
//!
//! **Failing.** Storing never stops silently. A failed batch is kept and retried with
//! exponential backoff a bounded number of times; every failure is logged, counted in
//! `belfry_store_errors_total` and turns [`StoreHealth`] (read by `/healthz`) unhealthy until
//! a write succeeds again. A batch that still fails is dropped and counted
//! (`belfry_store_rows_dropped_total`, [`WriterStats::dropped_rows`]), so a permanently bad
//! batch cannot wedge the writer while the queue in front of it overflows.
//!
//! **Shutdown.** When the cancellation token fires the writer closes its channel, writes
//! everything that was queued and returns its [`WriterStats`].
//!
//! **Layout.** One file per concept: this file opens and migrates the database and holds the
//! helpers every table shares (multi-row statements, the write transaction, the connection
//! settings); `positions`, `tags`, `frames`, `anchors`, `gateways`, `floorplan`,
//! `checkpoint`, `registry` (the tag registry, `tag_info`) and `webhooks` (the delivery
//! cursors, `webhook_cursors`) each own one table family and
//! its SQL; `extra` is the binary format of a
//! position's ranges and rare fields; `retention` deletes old rows and gives the space back;
//! `health` is what `/healthz` reads; `writer` is the batching writer task. The modules are
//! private: everything public is re-exported here.

use std::borrow::Borrow;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use belfry_proto::Frame;
use belfry_proto::api::Estimate;
use sqlx::migrate::Migrator;
use sqlx::sqlite::{
    SqliteAutoVacuum, SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteRow,
    SqliteSynchronous,
};
use sqlx::{Row, SqlitePool};

mod anchors;
mod checkpoint;
mod extra;
#[cfg(test)]
mod fault_tests;
mod floorplan;
mod frames;
mod gateways;
mod health;
mod positions;
mod registry;
mod reports;
mod retention;
mod tags;
#[cfg(test)]
mod tests;
mod webhooks;
mod writer;
mod zones;

pub use checkpoint::Checkpoint;
pub use frames::{FrameCursor, FramePage};
pub use gateways::GatewayRow;
pub use health::StoreHealth;
pub use positions::{PositionRow, TrackPage};
pub use tags::TagRow;
pub use webhooks::{PendingEvent, PendingEvents, WebhookCursor, WebhookFilter};
pub use writer::{
    CheckpointLink, CheckpointPart, WriteItem, WriterConfig, WriterStats, spawn_writer,
    spawn_writer_with,
};
pub use zones::{EventFilter, StoredEvents};

use checkpoint::write_checkpoint_in;
use frames::insert_frames_in;
use positions::insert_positions_in;

/// The migrations in `migrations/` at the repository root, embedded at compile time.
static MIGRATOR: Migrator = sqlx::migrate!("../migrations");

/// How long a statement waits for another connection's write lock before failing with
/// `SQLITE_BUSY`. Writes are short batches, so a wait this long means something is wrong.
const BUSY_TIMEOUT: Duration = Duration::from_secs(5);

/// Connections in the pool. SQLite has one writer at a time; in WAL mode readers do not block
/// it, so a few connections let HTTP reads run beside the writer and retention.
const POOL_CONNECTIONS: u32 = 4;

/// The page cache of the write connection, KiB (`cache_size`). One commit of a batch
/// dirties about one leaf of `positions` per tag in it, plus the leaves it splits; when they
/// do not fit, SQLite writes pages to the WAL in the middle of the transaction and reads
/// them back (measured: a fifth of the writer's time with 5,000 tags and the 2 MiB default).
/// 64 MiB holds the pages of a commit of 10,000 tags and the interior pages above them.
const WRITER_CACHE_KIB: u32 = 65_536;

/// WAL pages after which a commit of the write connection copies the WAL back into the
/// file (`wal_autocheckpoint`; SQLite's default is 1,000, 4 MiB). A batch of thousands of
/// tags writes more than that (40 MiB with 5,000 tags), so the default checkpointed after
/// every batch, copying the same leaves again each time; with 256 MiB of WAL between
/// checkpoints each is copied once per several batches (measured: 1.2-1.45x the rows/s of
/// 64 MiB, 5,000 tags). The WAL file grows to about that size under such a load and stays
/// so; a lighter load checkpoints every [`WAL_CHECKPOINT_INTERVAL`] instead.
const WRITER_CHECKPOINT_PAGES: u32 = 65_536;

/// The longest time between two checkpoints of the WAL: after a batch committed this long
/// after the last checkpoint, the writer runs one (`PASSIVE`), so that a light load keeps a
/// small WAL instead of growing it to [`WRITER_CHECKPOINT_PAGES`] over hours.
const WAL_CHECKPOINT_INTERVAL: Duration = Duration::from_secs(10);

/// Most bound parameters one SQLite statement takes (`SQLITE_MAX_VARIABLE_NUMBER`, 32,766
/// since SQLite 3.32; the bundled library is newer).
const MAX_BOUND_PARAMS: usize = 32_766;

/// Rows per multi-row `INSERT` we aim for: measured as the knee of the throughput curve.
const TARGET_ROWS_PER_STATEMENT: usize = 1_000;

/// Rows per statement for a table of `columns` bound columns.
const fn rows_per_statement(columns: usize) -> usize {
    let fit = MAX_BOUND_PARAMS / columns;
    if fit < TARGET_ROWS_PER_STATEMENT {
        fit
    } else {
        TARGET_ROWS_PER_STATEMENT
    }
}

/// What can go wrong in the store.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database file could not be opened or created.
    #[error("cannot open database {}: {source}", path.display())]
    Open {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: sqlx::Error,
    },
    /// The embedded migrations could not be applied (or the file's history differs from them).
    #[error("cannot migrate database {}: {source}", path.display())]
    Migrate {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: sqlx::migrate::MigrateError,
    },
    /// A statement failed (I/O error, full disk, lock timeout, ...).
    #[error("database error: {0}")]
    Sql(#[from] sqlx::Error),
    /// A value could not be turned into JSON for storage.
    #[error("cannot encode {what} as JSON: {source}")]
    Encode {
        /// What was being encoded.
        what: &'static str,
        /// Why.
        #[source]
        source: serde_json::Error,
    },
    /// The database file was deleted or replaced while the server ran: writes would go to a
    /// file nobody will open again, so none is made (and nothing is acknowledged) until an
    /// operator restarts the server on the file they mean.
    #[error("database file {} was deleted or replaced while running; restart the server", path.display())]
    Replaced {
        /// The file.
        path: PathBuf,
    },
    /// A stored value does not decode (a corrupt row or a row written by other software).
    #[error("invalid stored {what}: {detail}")]
    Decode {
        /// What was being read.
        what: &'static str,
        /// Why, naming the row.
        detail: String,
    },
}

/// The database: a cloneable handle on the connection pool and the writer's health.
#[derive(Debug, Clone)]
pub struct Store {
    /// Connections to the one file for reads and the occasional small write (anchors,
    /// gateways, the floor plan, the tag registry); SQLite serialises the writers.
    pool: SqlitePool,
    /// The one connection of the bulk writes (the writer task's batches, retention, the
    /// conversion of old rows), with its own settings (`writer_options`). Only one
    /// connection writes the big tables, so its page cache stays valid from one batch to the
    /// next: SQLite drops a connection's cache whenever another connection wrote the file.
    writer: SqlitePool,
    /// The file, for messages.
    path: Arc<PathBuf>,
    /// Shared with the writer task, which reports into it, and with `/healthz`.
    health: Arc<StoreHealth>,
    /// The file's (device, inode) when it was opened: a deleted or replaced file is told
    /// apart by it before every write.
    identity: Option<(u64, u64)>,
    /// When the writer last checkpointed the WAL by time (see [`WAL_CHECKPOINT_INTERVAL`]).
    last_wal_checkpoint: Arc<std::sync::Mutex<std::time::Instant>>,
}

/// The (device, inode) of a file, if it exists.
fn file_identity(path: &Path) -> Option<(u64, u64)> {
    use std::os::unix::fs::MetadataExt;
    std::fs::metadata(path).ok().map(|m| (m.dev(), m.ino()))
}

impl Store {
    /// Opens the database at `path`, creating the file if it is missing, and applies the
    /// migrations. Connections use WAL (readers never block the writer), `synchronous =
    /// NORMAL` (durable across process crashes; a power cut may lose the last transactions,
    /// never corrupt the file; a transaction carrying a checkpoint is committed with `FULL`,
    /// see `write_batch`), a busy timeout, foreign keys and incremental auto-vacuum.
    ///
    /// The first start on a file from before migration 0004 also converts its positions to
    /// the compact layout and rewrites the file once for incremental auto-vacuum (logged;
    /// minutes for a file of gigabytes; see `docs/operations.md`, "Database"). A start
    /// interrupted meanwhile resumes the conversion where it stopped.
    ///
    /// # Errors
    /// [`StoreError::Open`] when the file cannot be opened or created (e.g. its directory is
    /// missing), [`StoreError::Migrate`] when the migrations fail; both name the file.
    /// [`StoreError::Sql`] when the conversion or the rewrite fails (e.g. the disk is full);
    /// what was converted stays converted.
    pub async fn open(path: &Path) -> Result<Store, StoreError> {
        let open_error = |source| StoreError::Open {
            path: path.to_owned(),
            source,
        };
        // `connect_with` opens a first connection, so a bad path fails here and not later.
        let writer = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(writer_options(path))
            .await
            .map_err(open_error)?;
        MIGRATOR
            .run(&writer)
            .await
            .map_err(|source| StoreError::Migrate {
                path: path.to_owned(),
                source,
            })?;
        // Once per file: rows of the old layout into the compact one (migration 0004), then
        // the incremental auto-vacuum that lets retention shrink the file.
        positions::convert_legacy_positions(&writer).await?;
        retention::ensure_incremental_vacuum(&writer).await?;
        let pool = SqlitePoolOptions::new()
            .max_connections(POOL_CONNECTIONS)
            .connect_with(connect_options(path))
            .await
            .map_err(open_error)?;
        Ok(Store {
            identity: file_identity(path),
            last_wal_checkpoint: Arc::new(std::sync::Mutex::new(std::time::Instant::now())),
            pool,
            writer,
            path: Arc::new(path.to_owned()),
            health: Arc::new(StoreHealth::default()),
        })
    }

    /// Whether the file at the path is still the one opened.
    ///
    /// # Errors
    /// [`StoreError::Replaced`] when it was deleted or another file took its place.
    pub fn check_file(&self) -> Result<(), StoreError> {
        if self.identity.is_some() && file_identity(&self.path) != self.identity {
            return Err(StoreError::Replaced {
                path: self.path.as_ref().clone(),
            });
        }
        Ok(())
    }

    /// The database file.
    #[must_use]
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The writer's health, for `/healthz` and metrics.
    #[must_use]
    pub fn health(&self) -> Arc<StoreHealth> {
        Arc::clone(&self.health)
    }

    /// Closes every connection (checkpointing the WAL into the main file). Call it after the
    /// writer task has returned; later calls on any clone fail.
    pub async fn close(&self) {
        self.pool.close().await;
        self.writer.close().await;
    }

    /// Positions, frames and (if given) a checkpoint in one transaction: the writer's unit
    /// of work.
    ///
    /// A connection on which any statement of the transaction failed is closed rather than
    /// returned to the pool: after a failed `COMMIT` (a full disk) sqlx may still count it as
    /// inside a transaction, and every later `BEGIN` on it would fail ("attempted to call
    /// begin_with at non-zero transaction depth") long after the disk recovered. The retry
    /// gets a fresh connection instead.
    async fn write_batch<E: Borrow<Estimate>>(
        &self,
        positions: &[E],
        frames: &[Frame],
        events: &[std::sync::Arc<belfry_proto::api::Event>],
        checkpoint: Option<&Checkpoint>,
    ) -> Result<Written, StoreError> {
        self.check_file()?;
        let mut conn = self.writer.acquire().await?;
        let result = async {
            if checkpoint.is_some() {
                // A checkpoint lets the journal delete what it covers, so its commit must
                // survive a power cut, which NORMAL does not promise (the WAL is synced only
                // at WAL checkpoints). FULL syncs the WAL at this commit, and with it every
                // earlier commit in it: one fsync per checkpoint interval.
                sqlx::Executor::execute(&mut *conn, "PRAGMA synchronous = FULL").await?;
            }
            // IMMEDIATE takes the write lock up front, so the busy timeout applies to it
            // instead of a deferred transaction failing on a lock upgrade.
            let mut tx = sqlx::Connection::begin_with(&mut *conn, "BEGIN IMMEDIATE").await?;
            let positions = insert_positions_in(&mut tx, positions).await?;
            let frames = insert_frames_in(&mut tx, frames).await?;
            let events = zones::insert_events_in(&mut tx, events).await?;
            if let Some(c) = checkpoint {
                write_checkpoint_in(&mut tx, c).await?;
            }
            tx.commit().await?;
            if checkpoint.is_some() {
                // Committed already: a failure here only leaves this connection slower.
                let _ = sqlx::Executor::execute(&mut *conn, "PRAGMA synchronous = NORMAL").await;
            }
            if self.wal_checkpoint_due() {
                // Committed already: a checkpoint that fails (or cannot finish past a reader)
                // leaves the pages in the WAL for the next one.
                if let Err(e) =
                    sqlx::Executor::execute(&mut *conn, "PRAGMA wal_checkpoint(PASSIVE)").await
                {
                    tracing::warn!(error = %e, "WAL checkpoint failed");
                }
            }
            Ok::<_, StoreError>(Written {
                positions,
                frames,
                events,
            })
        }
        .await;
        if result.is_err() {
            // Best effort: the rollback may fail too on a broken disk; closing is the point.
            let _ = sqlx::Executor::execute(&mut *conn, "ROLLBACK").await;
            let _ = conn.close().await;
        }
        result
    }
}

impl Store {
    /// Whether [`WAL_CHECKPOINT_INTERVAL`] has passed since the last time this returned
    /// `true` (or since the store opened).
    fn wal_checkpoint_due(&self) -> bool {
        let now = std::time::Instant::now();
        let mut last = self
            .last_wal_checkpoint
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if now.duration_since(*last) < WAL_CHECKPOINT_INTERVAL {
            return false;
        }
        *last = now;
        true
    }
}

/// The settings of the write connection: those of every connection, a page cache that holds
/// a batch ([`WRITER_CACHE_KIB`]), checkpoints of the WAL less often
/// ([`WRITER_CHECKPOINT_PAGES`]) and statement journals in memory (`temp_store`: every
/// multi-row `INSERT OR REPLACE` inside a transaction keeps a copy of each page it changes
/// until it ends, so that it alone can be undone; in a file, that was another fifth of the
/// writer's time). `ensure_incremental_vacuum` sets `temp_store` back to a file for its
/// VACUUM, whose copy of the whole database must not be in memory.
fn writer_options(path: &Path) -> SqliteConnectOptions {
    connect_options(path)
        .pragma("cache_size", format!("-{WRITER_CACHE_KIB}"))
        .pragma("wal_autocheckpoint", WRITER_CHECKPOINT_PAGES.to_string())
        .pragma("temp_store", "MEMORY")
}

/// The settings of every connection (see [`Store::open`]).
fn connect_options(path: &Path) -> SqliteConnectOptions {
    SqliteConnectOptions::new()
        .filename(path)
        .create_if_missing(true)
        // Before `journal_mode` (sqlx orders it so): a new file is created with it.
        .auto_vacuum(SqliteAutoVacuum::Incremental)
        .journal_mode(SqliteJournalMode::Wal)
        .synchronous(SqliteSynchronous::Normal)
        .busy_timeout(BUSY_TIMEOUT)
        .foreign_keys(true)
}

/// What one write batch stored.
#[derive(Debug, Clone, Copy, Default)]
struct Written {
    positions: u64,
    frames: u64,
    events: u64,
}

/// `INSERT OR REPLACE ... VALUES (..), (..), ..` for `rows` rows of `columns` placeholders.
fn values_sql(head: &str, columns: usize, rows: usize, tail: &str) -> String {
    let mut tuple = String::with_capacity(columns * 2 + 1);
    tuple.push('(');
    for c in 0..columns {
        tuple.push_str(if c == 0 { "?" } else { ",?" });
    }
    tuple.push(')');
    let mut sql = String::with_capacity(head.len() + rows * (tuple.len() + 1) + tail.len());
    sql.push_str(head);
    for r in 0..rows {
        if r > 0 {
            sql.push(',');
        }
        sql.push_str(&tuple);
    }
    sql.push_str(tail);
    sql
}

/// The SQL of a statement of `rows` rows; full-size statements are built once and kept,
/// because sqlx caches prepared statements by their text and reuses them.
fn chunk_sql(
    full: &'static OnceLock<String>,
    full_rows: usize,
    rows: usize,
    build: impl Fn(usize) -> String,
) -> std::borrow::Cow<'static, str> {
    if rows == full_rows {
        std::borrow::Cow::Borrowed(full.get_or_init(|| build(full_rows)).as_str())
    } else {
        std::borrow::Cow::Owned(build(rows))
    }
}

/// A REAL that SQLite may hold as NULL (a NaN was bound): read back as NaN.
fn real(r: &SqliteRow, i: usize) -> Result<f64, sqlx::Error> {
    Ok(r.try_get::<Option<f64>, _>(i)?.unwrap_or(f64::NAN))
}
