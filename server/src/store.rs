//! The SQLite store: the one place that owns Belfry's database file and what is in it.
//!
//! [`Store`] opens (creating and migrating) the file and holds the connection pool; its
//! methods are the only SQL in the server: track rows (`positions`), raw frames (`frames`,
//! with `store_frames = true`), tag and gateway bookkeeping, the anchor layout and retention.
//! The schema and the meaning of every column are in `migrations/0001_initial.sql` and the
//! later migrations beside it (`0002_floorplan.sql`: the uploaded floor plan).
//!
//! **Writing.** The pipeline never waits for the disk: it hands estimates and frames to the
//! writer task ([`spawn_writer`]) over a bounded `tokio::sync::mpsc` channel. The channel's
//! capacity *is* the queue bound: senders use `try_send`, count what does not fit
//! (`belfry_store_queue_dropped_total`) and set `belfry_store_queue_depth`; give it room for
//! at least two batches, so that one batch can be collected while the previous one commits.
//! The writer collects items for up to `max_delay` or `max_batch` items and writes them in
//! one transaction of multi-row `INSERT`s of up to 1,000 rows, sorted by key: sqlx runs every
//! statement through a worker thread, so one statement per row tops out around 15,000
//! rows/s. Because `positions` is keyed on (tag, t), a commit rewrites about one B-tree page
//! per tag in the batch; with thousands of tags, rows per transaction is what throughput
//! scales with (see [`WriterConfig::default`]).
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

use std::borrow::Borrow;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use belfry_core::config::AnchorConfig;
use belfry_core::filter::Fate;
use belfry_core::tracker::{Estimate, RangeReport, Status};
use belfry_proto::{AnchorId, Frame, TagId};

use crate::floorplan::{Floorplan, ImageType};
use serde::ser::SerializeSeq;
use serde::{Serialize, Serializer};
use sqlx::migrate::Migrator;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteConnection, SqliteJournalMode, SqlitePoolOptions, SqliteRow,
    SqliteSynchronous,
};
use sqlx::{Row, SqlitePool};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

/// The migrations in `migrations/` at the repository root, embedded at compile time.
static MIGRATOR: Migrator = sqlx::migrate!("../migrations");

/// How long a statement waits for another connection's write lock before failing with
/// `SQLITE_BUSY`. Writes are short batches, so a wait this long means something is wrong.
const BUSY_TIMEOUT: Duration = Duration::from_secs(5);

/// Connections in the pool. SQLite has one writer at a time; in WAL mode readers do not block
/// it, so a few connections let HTTP reads run beside the writer and retention.
const POOL_CONNECTIONS: u32 = 4;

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

const POSITION_COLUMNS: &str = "tag, t, x, y, z, cov_xx, cov_xy, cov_xz, cov_yy, cov_yz, \
     cov_zz, status, scale_factor, vx, vy, vz, snapshot, ranges";
const POSITION_COLUMN_COUNT: usize = 18;
const POSITION_ROWS: usize = rows_per_statement(POSITION_COLUMN_COUNT);

const TAG_COLUMN_COUNT: usize = 7;
const TAG_ROWS: usize = rows_per_statement(TAG_COLUMN_COUNT);

const FRAME_COLUMN_COUNT: usize = 5;
const FRAME_ROWS: usize = rows_per_statement(FRAME_COLUMN_COUNT);

// Checked at compile time: no statement binds more parameters than SQLite takes.
const _: () = assert!(POSITION_ROWS * POSITION_COLUMN_COUNT <= MAX_BOUND_PARAMS);
const _: () = assert!(TAG_ROWS * TAG_COLUMN_COUNT <= MAX_BOUND_PARAMS);
const _: () = assert!(FRAME_ROWS * FRAME_COLUMN_COUNT <= MAX_BOUND_PARAMS);

/// The `meta` key recording that the anchors table was seeded from a facility file.
const META_ANCHORS_SEEDED: &str = "anchors_seeded";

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
    /// Connections to the one file; SQLite serialises the writers.
    pool: SqlitePool,
    /// The file, for messages.
    path: Arc<PathBuf>,
    /// Shared with the writer task, which reports into it, and with `/healthz`.
    health: Arc<StoreHealth>,
}

/// One stored estimate, as the track API serves it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PositionRow {
    /// The epoch's time, Unix seconds.
    pub t: f64,
    /// Position, metres.
    pub x: f64,
    /// Position, metres.
    pub y: f64,
    /// Position, metres.
    pub z: f64,
    /// Position covariance, upper triangle `[xx, xy, xz, yy, yz, zz]`, m^2.
    pub cov: [f64; 6],
    /// Velocity (constant-velocity model), m/s.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub velocity: Option<[f64; 3]>,
    /// Tracking status (`ok`, `dead_reckoning`, `degraded`, `lost`).
    pub status: String,
    /// The CSS scale factor applied this epoch.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scale_factor: Option<f64>,
    /// Whether the estimate was a (re-)acquisition from a snapshot fix.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub snapshot: bool,
    /// The epoch's ranges, in the JSON form of an estimate's ranges:
    /// `[{"anchor":..,"measured_m":..,"used_m":..,"fate":..}, ..]`.
    pub ranges: serde_json::Value,
}

/// One page of a track.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrackPage {
    /// The rows, in increasing `t`.
    pub rows: Vec<PositionRow>,
    /// When the page is full: the `after_t` that fetches the next page.
    pub next_after_t: Option<f64>,
}

/// One tag's bookkeeping.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TagRow {
    /// The tag.
    pub id: String,
    /// Time of the oldest estimate ever stored, Unix seconds.
    pub first_seen_t: f64,
    /// Time of the newest estimate stored, Unix seconds.
    pub last_seen_t: f64,
    /// Position at `last_seen_t`, metres.
    pub x: f64,
    /// Position at `last_seen_t`, metres.
    pub y: f64,
    /// Position at `last_seen_t`, metres.
    pub z: f64,
    /// Status at `last_seen_t`.
    pub status: String,
}

/// One gateway's bookkeeping.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GatewayRow {
    /// The gateway.
    pub id: String,
    /// Last contact, Unix seconds.
    pub last_seen_t: f64,
    /// Datagrams received, all time.
    pub datagrams: u64,
    /// Frames received, all time.
    pub frames: u64,
    /// Datagrams lost (sequence gaps never filled), all time.
    pub lost: u64,
    /// The gateway's current session.
    pub session: u64,
}

/// Position in the key order of `frames`: where the next page of [`Store::frames`] starts.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameCursor {
    /// The last frame's time.
    pub t: f64,
    /// Its tag.
    pub tag: String,
    /// Its JSON `type`.
    pub kind: String,
    /// Its anchor (`""` for odometry).
    pub anchor: String,
}

/// One page of stored frames.
#[derive(Debug, Clone, PartialEq)]
pub struct FramePage {
    /// The frames, in increasing `t` (then tag, type, anchor).
    pub frames: Vec<Frame>,
    /// When the page is full: the cursor that fetches the next page.
    pub next: Option<FrameCursor>,
}

impl Store {
    /// Opens the database at `path`, creating the file if it is missing, and applies the
    /// migrations. Connections use WAL (readers never block the writer), `synchronous =
    /// NORMAL` (durable across process crashes; a power cut may lose the last transactions,
    /// never corrupt the file), a busy timeout and foreign keys.
    ///
    /// # Errors
    /// [`StoreError::Open`] when the file cannot be opened or created (e.g. its directory is
    /// missing), [`StoreError::Migrate`] when the migrations fail; both name the file.
    pub async fn open(path: &Path) -> Result<Store, StoreError> {
        let options = SqliteConnectOptions::new()
            .filename(path)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .busy_timeout(BUSY_TIMEOUT)
            .foreign_keys(true);
        // `connect_with` opens a first connection, so a bad path fails here and not later.
        let pool = SqlitePoolOptions::new()
            .max_connections(POOL_CONNECTIONS)
            .connect_with(options)
            .await
            .map_err(|source| StoreError::Open {
                path: path.to_owned(),
                source,
            })?;
        MIGRATOR
            .run(&pool)
            .await
            .map_err(|source| StoreError::Migrate {
                path: path.to_owned(),
                source,
            })?;
        Ok(Store {
            pool,
            path: Arc::new(path.to_owned()),
            health: Arc::new(StoreHealth::default()),
        })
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
    }

    // ---------------------------------------------------------------------------------------
    // Positions and frames

    /// Stores estimates in one transaction and upserts each tag's bookkeeping once.
    ///
    /// A second estimate of a tag at the same `t` (in this batch or already stored) replaces
    /// the first. Estimates with a non-finite `t` cannot be keyed and are skipped (logged).
    /// A tag's last position only moves forward in time: re-processing an old period updates
    /// `first_seen_t` but not the last position.
    ///
    /// Takes `&[Estimate]` as well as `&[Arc<Estimate>]` (what the writer holds).
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the transaction fails; nothing of the batch is stored then.
    pub async fn insert_positions<E: Borrow<Estimate>>(
        &self,
        batch: &[E],
    ) -> Result<u64, StoreError> {
        Ok(self.write_batch(batch, &[]).await?.positions)
    }

    /// Stores raw frames in one transaction (their JSON form, keyed by time, tag, type and
    /// anchor; a duplicate replaces the stored frame).
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the transaction fails; nothing of the batch is stored then.
    pub async fn insert_frames(&self, batch: &[Frame]) -> Result<u64, StoreError> {
        Ok(self.write_batch::<Estimate>(&[], batch).await?.frames)
    }

    /// Positions and frames in one transaction: the writer's unit of work.
    async fn write_batch<E: Borrow<Estimate>>(
        &self,
        positions: &[E],
        frames: &[Frame],
    ) -> Result<Written, StoreError> {
        // IMMEDIATE takes the write lock up front, so the busy timeout applies to it instead
        // of a deferred transaction failing on a lock upgrade.
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let positions = insert_positions_in(&mut tx, positions).await?;
        let frames = insert_frames_in(&mut tx, frames).await?;
        tx.commit().await?;
        Ok(Written { positions, frames })
    }

    /// One page of a tag's track: rows with `from_t <= t <= to_t` and, when `after_t` is
    /// given, `t > after_t`, in increasing `t`, at most `limit` of them. Paging is by key
    /// (`next_after_t` is the last row's `t` when the page is full), so a page costs the same
    /// however deep into the track it is, and rows written meanwhile are neither skipped nor
    /// repeated.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the query fails, [`StoreError::Decode`] for a corrupt row.
    pub async fn track(
        &self,
        tag: &str,
        from_t: f64,
        to_t: f64,
        limit: u32,
        after_t: Option<f64>,
    ) -> Result<TrackPage, StoreError> {
        // `t > after_t AND t >= from_t` is one bound or the other; giving SQLite only the
        // tighter one keeps the plan a single range scan of the primary key.
        let (lower_op, lower) = match after_t {
            Some(a) if a >= from_t => (">", a),
            _ => (">=", from_t),
        };
        let sql = track_sql(lower_op);
        let rows = sqlx::query(&sql)
            .bind(tag)
            .bind(lower)
            .bind(to_t)
            .bind(i64::from(limit))
            .fetch_all(&self.pool)
            .await?;
        let rows = rows
            .iter()
            .map(|r| position_row(r, 0))
            .collect::<Result<Vec<_>, _>>()?;
        let full = limit > 0 && rows.len() == limit as usize;
        let next_after_t = if full { rows.last().map(|r| r.t) } else { None };
        Ok(TrackPage { rows, next_after_t })
    }

    /// Every tag ever stored, by id.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the query fails.
    pub async fn tags(&self) -> Result<Vec<TagRow>, StoreError> {
        let rows = sqlx::query(
            "SELECT id, first_seen_t, last_seen_t, x, y, z, status FROM tags ORDER BY id",
        )
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                Ok(TagRow {
                    id: r.try_get(0)?,
                    first_seen_t: r.try_get(1)?,
                    last_seen_t: r.try_get(2)?,
                    x: real(r, 3)?,
                    y: real(r, 4)?,
                    z: real(r, 5)?,
                    status: r.try_get(6)?,
                })
            })
            .collect()
    }

    /// The newest stored estimate of every tag, by tag id: what a restarted server pre-fills
    /// its latest-position view with. A tag whose newest row was removed by retention is
    /// left out.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the query fails, [`StoreError::Decode`] for a corrupt row.
    pub async fn last_positions(&self) -> Result<Vec<Estimate>, StoreError> {
        let rows = sqlx::query(&last_positions_sql())
            .fetch_all(&self.pool)
            .await?;
        rows.iter()
            .map(|r| {
                let tag: String = r.try_get(0)?;
                let tag = TagId::new(&tag).map_err(|e| StoreError::Decode {
                    what: "tag id",
                    detail: format!("{tag:?}: {e}"),
                })?;
                estimate_from_row(tag, position_row(r, 1)?)
            })
            .collect()
    }

    /// One page of stored frames with `from_t <= t <= to_t`, after `after` when given, in key
    /// order (`t`, tag, type, anchor): the input of re-processing a period.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the query fails, [`StoreError::Decode`] for a frame whose
    /// stored JSON does not parse.
    pub async fn frames(
        &self,
        from_t: f64,
        to_t: f64,
        limit: u32,
        after: Option<&FrameCursor>,
    ) -> Result<FramePage, StoreError> {
        let rows = match after {
            Some(c) => {
                sqlx::query(FRAMES_AFTER_SQL)
                    .bind(c.t)
                    .bind(&c.tag)
                    .bind(&c.kind)
                    .bind(&c.anchor)
                    .bind(from_t)
                    .bind(to_t)
                    .bind(i64::from(limit))
                    .fetch_all(&self.pool)
                    .await?
            }
            None => {
                sqlx::query(FRAMES_FROM_SQL)
                    .bind(from_t)
                    .bind(to_t)
                    .bind(i64::from(limit))
                    .fetch_all(&self.pool)
                    .await?
            }
        };
        let mut frames = Vec::with_capacity(rows.len());
        for r in &rows {
            let json: &str = r.try_get(4)?;
            let frame = Frame::from_json(json).map_err(|e| StoreError::Decode {
                what: "frame",
                detail: format!("{e} in {json}"),
            })?;
            frames.push(frame);
        }
        let full = limit > 0 && rows.len() == limit as usize;
        let next = match rows.last() {
            Some(r) if full => Some(FrameCursor {
                t: r.try_get(0)?,
                tag: r.try_get(1)?,
                kind: r.try_get(2)?,
                anchor: r.try_get(3)?,
            }),
            _ => None,
        };
        Ok(FramePage { frames, next })
    }

    // ---------------------------------------------------------------------------------------
    // Anchors
    //
    // Precedence (recommended to the server): the facility file seeds the table on the first
    // start (`seed_anchors`); after that the database wins, so changes made through the
    // anchors API survive restarts. An operator who wants the file back calls
    // `replace_anchors` (e.g. a `--reset-anchors` flag).

    /// Every stored anchor, by id.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the query fails, [`StoreError::Decode`] for a stored
    /// configuration that no longer parses.
    pub async fn load_anchors(&self) -> Result<Vec<AnchorConfig>, StoreError> {
        let rows = sqlx::query("SELECT id, config_json FROM anchors ORDER BY id")
            .fetch_all(&self.pool)
            .await?;
        rows.iter()
            .map(|r| {
                let id: &str = r.try_get(0)?;
                let json: &str = r.try_get(1)?;
                serde_json::from_str(json).map_err(|e| StoreError::Decode {
                    what: "anchor",
                    detail: format!("{id}: {e}"),
                })
            })
            .collect()
    }

    /// Creates or replaces one anchor; `t` is the change's time (Unix seconds). Returns
    /// whether the anchor is new (for `201 Created` against `200 OK`).
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the statement fails.
    pub async fn put_anchor(&self, a: &AnchorConfig, t: f64) -> Result<bool, StoreError> {
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let existed: bool =
            sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM anchors WHERE id = ?)")
                .bind(a.id.as_str())
                .fetch_one(&mut *tx)
                .await?;
        put_anchor_in(&mut tx, a, t).await?;
        tx.commit().await?;
        Ok(!existed)
    }

    /// Deletes one anchor; returns whether it existed.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the statement fails.
    pub async fn delete_anchor(&self, id: &str) -> Result<bool, StoreError> {
        let done = sqlx::query("DELETE FROM anchors WHERE id = ?")
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(done.rows_affected() > 0)
    }

    /// Replaces the whole layout with `all` in one transaction (and records the table as
    /// seeded).
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the transaction fails; the old layout stays then.
    pub async fn replace_anchors(&self, all: &[AnchorConfig], t: f64) -> Result<(), StoreError> {
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        replace_anchors_in(&mut tx, all, t).await?;
        tx.commit().await?;
        Ok(())
    }

    /// On the first start of a database, stores `all` (the facility file's anchors) and
    /// returns `true`; on every later start leaves the stored layout alone and returns
    /// `false`, so the caller then uses [`Store::load_anchors`]. "First" is recorded in the
    /// `meta` table, so deleting every anchor through the API is not mistaken for it.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the transaction fails.
    pub async fn seed_anchors(&self, all: &[AnchorConfig], t: f64) -> Result<bool, StoreError> {
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let seeded: bool = sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM meta WHERE key = ?)")
            .bind(META_ANCHORS_SEEDED)
            .fetch_one(&mut *tx)
            .await?;
        if !seeded {
            replace_anchors_in(&mut tx, all, t).await?;
        }
        tx.commit().await?;
        Ok(!seeded)
    }

    // ---------------------------------------------------------------------------------------
    // Gateways

    /// Records contact with a gateway at `t`: `datagrams`, `frames` and `lost` are increments
    /// since the previous call (added to all-time totals, which therefore survive server
    /// restarts); `session` is the gateway's current session. A call with an older `t` than
    /// stored adds its counts but does not move `last_seen_t` or the session back.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the statement fails.
    pub async fn touch_gateway(
        &self,
        id: &str,
        t: f64,
        datagrams: u64,
        frames: u64,
        lost: u64,
        session: u64,
    ) -> Result<(), StoreError> {
        sqlx::query(
            "INSERT INTO gateways (id, last_seen_t, datagrams, frames, lost, session) \
             VALUES (?1, ?2, ?3, ?4, ?5, ?6) \
             ON CONFLICT (id) DO UPDATE SET \
               datagrams = gateways.datagrams + excluded.datagrams, \
               frames = gateways.frames + excluded.frames, \
               lost = gateways.lost + excluded.lost, \
               session = CASE WHEN excluded.last_seen_t >= gateways.last_seen_t \
                         THEN excluded.session ELSE gateways.session END, \
               last_seen_t = max(gateways.last_seen_t, excluded.last_seen_t)",
        )
        .bind(id)
        .bind(t)
        .bind(count_to_sql(datagrams))
        .bind(count_to_sql(frames))
        .bind(count_to_sql(lost))
        // SQLite integers are i64: the session is stored as its bit pattern.
        .bind(i64::from_ne_bytes(session.to_ne_bytes()))
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    // ---------------------------------------------------------------------------------------
    // The floor plan

    /// The uploaded floor plan, if any.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the query fails, [`StoreError::Decode`] for a stored image
    /// whose type this server does not know.
    pub async fn floorplan(&self) -> Result<Option<Floorplan>, StoreError> {
        let row = sqlx::query(
            "SELECT content_type, image, xmin, ymin, xmax, ymax, updated_t FROM floorplan \
             WHERE id = 1",
        )
        .fetch_optional(&self.pool)
        .await?;
        let Some(r) = row else { return Ok(None) };
        let mime: String = r.try_get(0)?;
        let image_type = ImageType::from_mime(&mime).ok_or_else(|| StoreError::Decode {
            what: "floor plan",
            detail: format!("unknown content type {mime:?}"),
        })?;
        let image: Vec<u8> = r.try_get(1)?;
        Ok(Some(Floorplan {
            image_type,
            image: bytes::Bytes::from(image),
            bounds_m: [r.try_get(2)?, r.try_get(3)?, r.try_get(4)?, r.try_get(5)?],
            updated_t: r.try_get(6)?,
        }))
    }

    /// Stores `fp` as the floor plan, replacing any earlier upload.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the statement fails; the earlier floor plan stays then.
    pub async fn put_floorplan(&self, fp: &Floorplan) -> Result<(), StoreError> {
        let [xmin, ymin, xmax, ymax] = fp.bounds_m;
        sqlx::query(
            "INSERT OR REPLACE INTO floorplan \
             (id, content_type, image, xmin, ymin, xmax, ymax, updated_t) \
             VALUES (1, ?1, ?2, ?3, ?4, ?5, ?6, ?7)",
        )
        .bind(fp.image_type.mime())
        .bind(fp.image.as_ref())
        .bind(xmin)
        .bind(ymin)
        .bind(xmax)
        .bind(ymax)
        .bind(fp.updated_t)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// Deletes the uploaded floor plan; returns whether there was one.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the statement fails.
    pub async fn delete_floorplan(&self) -> Result<bool, StoreError> {
        let done = sqlx::query("DELETE FROM floorplan WHERE id = 1")
            .execute(&self.pool)
            .await?;
        Ok(done.rows_affected() > 0)
    }

    /// Every gateway ever seen, by id.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the query fails.
    pub async fn gateways(&self) -> Result<Vec<GatewayRow>, StoreError> {
        let rows = sqlx::query(
            "SELECT id, last_seen_t, datagrams, frames, lost, session FROM gateways ORDER BY id",
        )
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                let session: i64 = r.try_get(5)?;
                Ok(GatewayRow {
                    id: r.try_get(0)?,
                    last_seen_t: r.try_get(1)?,
                    datagrams: count_from_sql(r.try_get(2)?),
                    frames: count_from_sql(r.try_get(3)?),
                    lost: count_from_sql(r.try_get(4)?),
                    session: u64::from_ne_bytes(session.to_ne_bytes()),
                })
            })
            .collect()
    }

    // ---------------------------------------------------------------------------------------
    // Retention

    /// Deletes positions and frames with `t` older than `t`, at most `batch_rows` rows per
    /// statement; returns how many rows were deleted. Every batch is its own short
    /// transaction (and the task yields between them), so the writer is never held off for
    /// long however much is deleted.
    ///
    /// Positions are deleted tag by tag, each batch a range scan of the primary key from the
    /// tag's oldest row (the table has no index on `t` alone, which would cost every insert);
    /// the tags come from `tags`, which has a row for every tag with positions. Tags whose
    /// `first_seen_t` is not older than `t` are skipped.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when a statement fails; the batches before it stay deleted.
    pub async fn delete_older_than(&self, t: f64, batch_rows: u32) -> Result<u64, StoreError> {
        let batch = i64::from(batch_rows.max(1));
        let mut deleted = 0;
        let tags: Vec<String> = sqlx::query_scalar("SELECT id FROM tags WHERE first_seen_t < ?")
            .bind(t)
            .fetch_all(&self.pool)
            .await?;
        for tag in &tags {
            loop {
                let n = sqlx::query(DELETE_POSITIONS_SQL)
                    .bind(tag)
                    .bind(t)
                    .bind(batch)
                    .execute(&self.pool)
                    .await?
                    .rows_affected();
                deleted += n;
                if n < batch as u64 {
                    break;
                }
                tokio::task::yield_now().await;
            }
        }
        loop {
            let n = sqlx::query(DELETE_FRAMES_SQL)
                .bind(t)
                .bind(batch)
                .execute(&self.pool)
                .await?
                .rows_affected();
            deleted += n;
            if n < batch as u64 {
                break;
            }
            tokio::task::yield_now().await;
        }
        metrics::counter!("belfry_store_rows_deleted_total").increment(deleted);
        Ok(deleted)
    }
}

/// What one write batch stored.
#[derive(Debug, Clone, Copy, Default)]
struct Written {
    positions: u64,
    frames: u64,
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

fn positions_sql(rows: usize) -> String {
    values_sql(
        &format!("INSERT OR REPLACE INTO positions ({POSITION_COLUMNS}) VALUES "),
        POSITION_COLUMN_COUNT,
        rows,
        "",
    )
}

fn tags_sql(rows: usize) -> String {
    // In `DO UPDATE SET` every right-hand side sees the row as it was, so the order of the
    // assignments does not matter; the last position moves only forward in time.
    values_sql(
        "INSERT INTO tags (id, first_seen_t, last_seen_t, x, y, z, status) VALUES ",
        TAG_COLUMN_COUNT,
        rows,
        " ON CONFLICT (id) DO UPDATE SET \
           first_seen_t = min(tags.first_seen_t, excluded.first_seen_t), \
           x = CASE WHEN excluded.last_seen_t >= tags.last_seen_t THEN excluded.x ELSE tags.x END, \
           y = CASE WHEN excluded.last_seen_t >= tags.last_seen_t THEN excluded.y ELSE tags.y END, \
           z = CASE WHEN excluded.last_seen_t >= tags.last_seen_t THEN excluded.z ELSE tags.z END, \
           status = CASE WHEN excluded.last_seen_t >= tags.last_seen_t \
                    THEN excluded.status ELSE tags.status END, \
           last_seen_t = max(tags.last_seen_t, excluded.last_seen_t)",
    )
}

fn frames_sql(rows: usize) -> String {
    values_sql(
        "INSERT OR REPLACE INTO frames (t, tag, kind, anchor, frame_json) VALUES ",
        FRAME_COLUMN_COUNT,
        rows,
        "",
    )
}

/// Inserts positions and upserts their tags on `conn` (inside the caller's transaction).
async fn insert_positions_in<E: Borrow<Estimate>>(
    conn: &mut SqliteConnection,
    batch: &[E],
) -> Result<u64, StoreError> {
    static FULL: OnceLock<String> = OnceLock::new();
    let mut keyed: Vec<&Estimate> = batch
        .iter()
        .map(Borrow::borrow)
        .filter(|e| {
            let ok = e.t.is_finite();
            if !ok {
                tracing::warn!(tag = %e.tag, t = e.t, "estimate with non-finite t not stored");
                metrics::counter!("belfry_store_rows_rejected_total").increment(1);
            }
            ok
        })
        .collect();
    // A batch holds a few rows of each of many tags; in key order every leaf page of the
    // B-tree is visited once and in sequence instead of once per row in arrival order
    // (measured: 1.2-2x the rows/s with thousands of tags). The sort is stable, so of two
    // estimates with the same key the later one still replaces the earlier.
    keyed.sort_by(|a, b| a.tag.cmp(&b.tag).then(a.t.total_cmp(&b.t)));
    let mut written = 0;
    for chunk in keyed.chunks(POSITION_ROWS) {
        // The JSON must outlive the statement that borrows it.
        let ranges = chunk
            .iter()
            .map(|e| {
                serde_json::to_string(&CompactRanges(&e.ranges)).map_err(|source| {
                    StoreError::Encode {
                        what: "ranges",
                        source,
                    }
                })
            })
            .collect::<Result<Vec<String>, _>>()?;
        let sql = chunk_sql(&FULL, POSITION_ROWS, chunk.len(), positions_sql);
        let mut q = sqlx::query(&sql).persistent(chunk.len() == POSITION_ROWS);
        for (e, ranges) in chunk.iter().zip(&ranges) {
            let v = e.velocity;
            q = q
                .bind(e.tag.as_str())
                .bind(e.t)
                .bind(e.x)
                .bind(e.y)
                .bind(e.z)
                .bind(e.cov[0])
                .bind(e.cov[1])
                .bind(e.cov[2])
                .bind(e.cov[3])
                .bind(e.cov[4])
                .bind(e.cov[5])
                .bind(status_str(e.status))
                .bind(e.scale_factor)
                .bind(v.map(|v| v[0]))
                .bind(v.map(|v| v[1]))
                .bind(v.map(|v| v[2]))
                .bind(i64::from(e.snapshot))
                .bind(ranges.as_str());
        }
        q.execute(&mut *conn).await?;
        written += chunk.len() as u64;
    }
    upsert_tags_in(conn, &keyed).await?;
    Ok(written)
}

/// One bookkeeping row per tag of the batch: its earliest time and its latest estimate.
async fn upsert_tags_in(
    conn: &mut SqliteConnection,
    batch: &[&Estimate],
) -> Result<(), StoreError> {
    static FULL: OnceLock<String> = OnceLock::new();
    let mut by_tag: HashMap<&str, (f64, &Estimate)> = HashMap::new();
    let mut order: Vec<&str> = Vec::new();
    for e in batch {
        by_tag
            .entry(e.tag.as_str())
            .and_modify(|(first, last)| {
                *first = first.min(e.t);
                // `>=`: of two estimates at the same t the later one is stored, as in positions.
                if e.t >= last.t {
                    *last = e;
                }
            })
            .or_insert_with(|| {
                order.push(e.tag.as_str());
                (e.t, e)
            });
    }
    for chunk in order.chunks(TAG_ROWS) {
        let sql = chunk_sql(&FULL, TAG_ROWS, chunk.len(), tags_sql);
        let mut q = sqlx::query(&sql).persistent(chunk.len() == TAG_ROWS);
        for tag in chunk {
            let Some((first, last)) = by_tag.get(tag) else {
                continue; // unreachable: `order` holds exactly the keys of `by_tag`
            };
            q = q
                .bind(*tag)
                .bind(*first)
                .bind(last.t)
                .bind(last.x)
                .bind(last.y)
                .bind(last.z)
                .bind(status_str(last.status));
        }
        q.execute(&mut *conn).await?;
    }
    Ok(())
}

/// Inserts frames on `conn` (inside the caller's transaction).
async fn insert_frames_in(conn: &mut SqliteConnection, batch: &[Frame]) -> Result<u64, StoreError> {
    static FULL: OnceLock<String> = OnceLock::new();
    let keyed: Vec<&Frame> = batch
        .iter()
        .filter(|f| {
            let ok = f.t.is_finite();
            if !ok {
                tracing::warn!(tag = %f.tag, t = f.t, "frame with non-finite t not stored");
                metrics::counter!("belfry_store_rows_rejected_total").increment(1);
            }
            ok
        })
        .collect();
    let mut written = 0;
    for chunk in keyed.chunks(FRAME_ROWS) {
        let json: Vec<String> = chunk.iter().map(|f| f.to_json()).collect();
        let sql = chunk_sql(&FULL, FRAME_ROWS, chunk.len(), frames_sql);
        let mut q = sqlx::query(&sql).persistent(chunk.len() == FRAME_ROWS);
        for (f, json) in chunk.iter().zip(&json) {
            q = q
                .bind(f.t)
                .bind(f.tag.as_str())
                .bind(f.type_name())
                .bind(f.anchor().map_or("", AnchorId::as_str))
                .bind(json.as_str());
        }
        q.execute(&mut *conn).await?;
        written += chunk.len() as u64;
    }
    Ok(written)
}

async fn put_anchor_in(
    conn: &mut SqliteConnection,
    a: &AnchorConfig,
    t: f64,
) -> Result<(), StoreError> {
    let json = serde_json::to_string(a).map_err(|source| StoreError::Encode {
        what: "anchor",
        source,
    })?;
    let ranging = serde_json::to_value(a.ranging).map_err(|source| StoreError::Encode {
        what: "anchor ranging",
        source,
    })?;
    sqlx::query(
        "INSERT OR REPLACE INTO anchors (id, x, y, z, ranging, config_json, updated_t) \
         VALUES (?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(a.id.as_str())
    .bind(a.position[0])
    .bind(a.position[1])
    .bind(a.position[2])
    .bind(ranging.as_str().unwrap_or_default())
    .bind(json)
    .bind(t)
    .execute(&mut *conn)
    .await?;
    Ok(())
}

async fn replace_anchors_in(
    conn: &mut SqliteConnection,
    all: &[AnchorConfig],
    t: f64,
) -> Result<(), StoreError> {
    sqlx::query("DELETE FROM anchors")
        .execute(&mut *conn)
        .await?;
    for a in all {
        put_anchor_in(conn, a, t).await?;
    }
    sqlx::query("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)")
        .bind(META_ANCHORS_SEEDED)
        .bind(t.to_string())
        .execute(&mut *conn)
        .await?;
    Ok(())
}

/// The columns [`position_row`] reads, in its order.
const POSITION_READ_COLUMNS: [&str; 17] = [
    "t",
    "x",
    "y",
    "z",
    "cov_xx",
    "cov_xy",
    "cov_xz",
    "cov_yy",
    "cov_yz",
    "cov_zz",
    "status",
    "scale_factor",
    "vx",
    "vy",
    "vz",
    "snapshot",
    "ranges",
];

/// A page of frames after a cursor (a row-value comparison: one range scan of the key).
const FRAMES_AFTER_SQL: &str = "SELECT t, tag, kind, anchor, frame_json FROM frames \
     WHERE (t, tag, kind, anchor) > (?1, ?2, ?3, ?4) AND t >= ?5 AND t <= ?6 \
     ORDER BY t, tag, kind, anchor LIMIT ?7";

/// The first page of frames of a period.
const FRAMES_FROM_SQL: &str = "SELECT t, tag, kind, anchor, frame_json FROM frames \
     WHERE t >= ?1 AND t <= ?2 ORDER BY t, tag, kind, anchor LIMIT ?3";

/// One retention batch of one tag's positions: the oldest rows, found and deleted by key.
/// (`DELETE .. LIMIT` needs a compile-time option the bundled SQLite lacks.)
const DELETE_POSITIONS_SQL: &str = "DELETE FROM positions WHERE tag = ?1 AND t IN \
     (SELECT t FROM positions WHERE tag = ?1 AND t < ?2 ORDER BY t LIMIT ?3)";

/// One retention batch of frames: the oldest rows, found and deleted by key.
const DELETE_FRAMES_SQL: &str = "DELETE FROM frames WHERE (t, tag, kind, anchor) IN \
     (SELECT t, tag, kind, anchor FROM frames WHERE t < ?1 \
      ORDER BY t, tag, kind, anchor LIMIT ?2)";

/// A page of one tag's track; `lower_op` is `>` (after a cursor) or `>=` (from `from_t`).
fn track_sql(lower_op: &str) -> String {
    format!(
        "SELECT {} FROM positions \
         WHERE tag = ?1 AND t {lower_op} ?2 AND t <= ?3 ORDER BY t LIMIT ?4",
        position_read_columns("")
    )
}

/// The newest row of every tag. `CROSS JOIN` makes SQLite walk `tags` and look each tag's
/// row up by key; left to choose, it scans all of `positions`.
fn last_positions_sql() -> String {
    format!(
        "SELECT p.tag, {} FROM tags CROSS JOIN positions p \
         ON p.tag = tags.id AND p.t = tags.last_seen_t ORDER BY tags.id",
        position_read_columns("p.")
    )
}

/// [`POSITION_READ_COLUMNS`] as a select list, each name prefixed with `prefix`.
fn position_read_columns(prefix: &str) -> String {
    POSITION_READ_COLUMNS
        .iter()
        .map(|c| format!("{prefix}{c}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// A REAL that SQLite may hold as NULL (a NaN was bound): read back as NaN.
fn real(r: &SqliteRow, i: usize) -> Result<f64, sqlx::Error> {
    Ok(r.try_get::<Option<f64>, _>(i)?.unwrap_or(f64::NAN))
}

/// Reads [`POSITION_READ_COLUMNS`] starting at column `base`.
fn position_row(r: &SqliteRow, base: usize) -> Result<PositionRow, StoreError> {
    let c = |i: usize| base + i;
    let velocity = match (
        r.try_get::<Option<f64>, _>(c(12))?,
        r.try_get::<Option<f64>, _>(c(13))?,
        r.try_get::<Option<f64>, _>(c(14))?,
    ) {
        (Some(vx), Some(vy), Some(vz)) => Some([vx, vy, vz]),
        _ => None,
    };
    let t: f64 = r.try_get(c(0))?;
    let ranges: &str = r.try_get(c(16))?;
    Ok(PositionRow {
        t,
        x: real(r, c(1))?,
        y: real(r, c(2))?,
        z: real(r, c(3))?,
        cov: [
            real(r, c(4))?,
            real(r, c(5))?,
            real(r, c(6))?,
            real(r, c(7))?,
            real(r, c(8))?,
            real(r, c(9))?,
        ],
        status: r.try_get(c(10))?,
        scale_factor: r.try_get(c(11))?,
        velocity,
        snapshot: r.try_get::<i64, _>(c(15))? != 0,
        ranges: expand_ranges(ranges).map_err(|e| StoreError::Decode {
            what: "ranges",
            detail: format!("row at t = {t}: {e}"),
        })?,
    })
}

/// An estimate's ranges as compact JSON, one array per range:
/// `[["A1",3.21,3.2,"used"],..]` (half the bytes of the object form, on every row).
struct CompactRanges<'a>(&'a [RangeReport]);

impl Serialize for CompactRanges<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut seq = s.serialize_seq(Some(self.0.len()))?;
        for r in self.0 {
            seq.serialize_element(&(r.anchor.as_str(), r.measured_m, r.used_m, r.fate))?;
        }
        seq.end()
    }
}

/// One stored range; a NaN was written as `null`.
type StoredRange = (AnchorId, Option<f64>, Option<f64>, Fate);

/// The compact stored form back into the object form of an estimate's ranges.
fn expand_ranges(text: &str) -> Result<serde_json::Value, serde_json::Error> {
    let stored: Vec<StoredRange> = serde_json::from_str(text)?;
    serde_json::to_value(stored.into_iter().map(range_report).collect::<Vec<_>>())
}

fn range_report((anchor, measured_m, used_m, fate): StoredRange) -> RangeReport {
    RangeReport {
        anchor,
        measured_m: measured_m.unwrap_or(f64::NAN),
        used_m: used_m.unwrap_or(f64::NAN),
        fate,
    }
}

fn estimate_from_row(tag: TagId, row: PositionRow) -> Result<Estimate, StoreError> {
    let status = parse_status(&row.status).ok_or_else(|| StoreError::Decode {
        what: "status",
        detail: format!("{tag} at t = {}: {:?}", row.t, row.status),
    })?;
    let ranges: Vec<RangeReport> =
        serde_json::from_value(row.ranges).map_err(|e| StoreError::Decode {
            what: "ranges",
            detail: format!("{tag} at t = {}: {e}", row.t),
        })?;
    Ok(Estimate {
        tag,
        t: row.t,
        x: row.x,
        y: row.y,
        z: row.z,
        cov: row.cov,
        velocity: row.velocity,
        status,
        scale_factor: row.scale_factor,
        snapshot: row.snapshot,
        ranges,
    })
}

/// The serde (snake_case) name of a status; a test checks that the two agree.
fn status_str(s: Status) -> &'static str {
    match s {
        Status::Ok => "ok",
        Status::DeadReckoning => "dead_reckoning",
        Status::Degraded => "degraded",
        Status::Lost => "lost",
    }
}

fn parse_status(s: &str) -> Option<Status> {
    [
        Status::Ok,
        Status::DeadReckoning,
        Status::Degraded,
        Status::Lost,
    ]
    .into_iter()
    .find(|v| status_str(*v) == s)
}

/// Counts are u64 in Rust and i64 in SQLite; no real count reaches 2^63.
fn count_to_sql(n: u64) -> i64 {
    i64::try_from(n).unwrap_or(i64::MAX)
}

fn count_from_sql(n: i64) -> u64 {
    u64::try_from(n).unwrap_or(0)
}

fn unix_now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

// -------------------------------------------------------------------------------------------
// Health

/// The writer's health, shared (behind an `Arc`) between the writer task, which reports into
/// it, and `/healthz` and metrics, which read it. Unhealthy from a failed write until the
/// next successful one.
#[derive(Debug, Default)]
pub struct StoreHealth {
    /// Set by a failed write, cleared by a successful one.
    failing: AtomicBool,
    /// Failed write attempts since the last success.
    consecutive_failures: AtomicU64,
    /// Failed write attempts, all time.
    failures: AtomicU64,
    /// Rows given up after the last retry, all time.
    dropped_rows: AtomicU64,
    /// The last error and its time (Unix seconds). A std mutex: held only to clone or swap a
    /// string, never across an await.
    last_error: Mutex<Option<(f64, String)>>,
}

/// A snapshot of [`StoreHealth`], as `/healthz` reports it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HealthReport {
    /// Whether the last write succeeded (or none failed yet).
    pub healthy: bool,
    /// Failed write attempts since the last success.
    pub consecutive_failures: u64,
    /// Failed write attempts since start.
    pub failures: u64,
    /// Rows dropped after the last retry since start.
    pub dropped_rows: u64,
    /// The last error, also after recovery.
    pub last_error: Option<String>,
    /// When it happened, Unix seconds.
    pub last_error_t: Option<f64>,
}

impl StoreHealth {
    /// Whether the last write succeeded (or none failed yet).
    #[must_use]
    pub fn is_healthy(&self) -> bool {
        !self.failing.load(Ordering::Relaxed)
    }

    /// The last error, if any write ever failed.
    #[must_use]
    pub fn last_error(&self) -> Option<String> {
        self.lock_last_error().as_ref().map(|(_, e)| e.clone())
    }

    /// Everything at once, for `/healthz`.
    #[must_use]
    pub fn report(&self) -> HealthReport {
        let last = self.lock_last_error().clone();
        HealthReport {
            healthy: self.is_healthy(),
            consecutive_failures: self.consecutive_failures.load(Ordering::Relaxed),
            failures: self.failures.load(Ordering::Relaxed),
            dropped_rows: self.dropped_rows.load(Ordering::Relaxed),
            last_error_t: last.as_ref().map(|(t, _)| *t),
            last_error: last.map(|(_, e)| e),
        }
    }

    fn lock_last_error(&self) -> std::sync::MutexGuard<'_, Option<(f64, String)>> {
        // A panic while holding this lock leaves a valid Option behind: keep using it.
        self.last_error
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    fn record_ok(&self) {
        self.consecutive_failures.store(0, Ordering::Relaxed);
        self.failing.store(false, Ordering::Relaxed);
        metrics::gauge!("belfry_store_healthy").set(1.0);
    }

    fn record_failure(&self, e: &StoreError) {
        *self.lock_last_error() = Some((unix_now(), e.to_string()));
        self.failures.fetch_add(1, Ordering::Relaxed);
        self.consecutive_failures.fetch_add(1, Ordering::Relaxed);
        self.failing.store(true, Ordering::Relaxed);
        metrics::gauge!("belfry_store_healthy").set(0.0);
    }

    fn record_dropped(&self, rows: u64) {
        self.dropped_rows.fetch_add(rows, Ordering::Relaxed);
    }
}

// -------------------------------------------------------------------------------------------
// Writer

/// What the pipeline hands to the writer.
///
/// An estimate travels as an `Arc` because the same estimate also goes to the latest-position
/// view and the WebSocket broadcast: one allocation shared by all three instead of a clone of
/// its ranges per consumer. A frame is owned (ingest decodes it fresh).
#[derive(Debug, Clone)]
pub enum WriteItem {
    /// A position estimate, for `positions` (and `tags`).
    Position(Arc<Estimate>),
    /// A raw frame, for `frames` (only with `store_frames = true`).
    Frame(Frame),
}

/// The writer task's settings.
#[derive(Debug, Clone)]
pub struct WriterConfig {
    /// Most items per transaction.
    pub max_batch: usize,
    /// Longest an item waits for its batch to fill.
    pub max_delay: Duration,
    /// Attempts per batch (first try included) before it is dropped and counted.
    pub max_attempts: u32,
    /// Wait after the first failed attempt; doubled after each further one.
    pub retry_backoff: Duration,
    /// Longest wait between attempts.
    pub max_backoff: Duration,
}

impl Default for WriterConfig {
    /// 50,000 items or 1 s per batch. With thousands of tags every commit rewrites about one
    /// B-tree page per tag, so throughput scales with rows per commit (measured on 2 cores,
    /// 5,000 tags interleaved, database growing to 1 M rows: ~25,000 rows/s with 5,000-row
    /// batches, ~50,000 with 20,000, ~90,000 with 50,000). 6 attempts over about 3 s (0.1,
    /// 0.2, .. 1.6 s apart): long enough to ride out a lock held by a backup, short enough
    /// that the queue behind a dead disk keeps moving.
    fn default() -> Self {
        Self {
            max_batch: 50_000,
            max_delay: Duration::from_secs(1),
            max_attempts: 6,
            retry_backoff: Duration::from_millis(100),
            max_backoff: Duration::from_secs(5),
        }
    }
}

/// What the writer did, returned when it stops.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct WriterStats {
    /// Transactions committed.
    pub batches: u64,
    /// Position rows written.
    pub positions: u64,
    /// Frame rows written.
    pub frames: u64,
    /// Write attempts that failed (each retried or, the last one, dropped).
    pub failed_attempts: u64,
    /// Rows dropped after the last attempt failed.
    pub dropped_rows: u64,
}

/// Spawns the writer task with [`WriterConfig::default`]'s retry policy. See
/// [`spawn_writer_with`].
#[must_use]
pub fn spawn_writer(
    store: Store,
    rx: mpsc::Receiver<WriteItem>,
    cancel: CancellationToken,
    max_batch: usize,
    max_delay: Duration,
) -> tokio::task::JoinHandle<WriterStats> {
    spawn_writer_with(
        store,
        rx,
        cancel,
        WriterConfig {
            max_batch,
            max_delay,
            ..WriterConfig::default()
        },
    )
}

/// Spawns the writer task: it collects items from `rx` until `max_batch` items or
/// `max_delay` after the first, writes them in one transaction and reports into
/// [`Store::health`] and metrics (`belfry_store_rows_written_total{table}`,
/// `belfry_store_batch_rows`, `belfry_store_batch_seconds`, `belfry_store_errors_total`,
/// `belfry_store_rows_dropped_total`, `belfry_store_healthy`).
///
/// It returns its stats when `cancel` fires, after closing `rx` (later `try_send`s fail and
/// are the sender's drops) and writing everything that was queued, or when every sender is
/// gone. While shutting down, once a batch has been given up the rest get one attempt each,
/// so a dead disk cannot hold shutdown for the whole retry schedule of every batch.
#[must_use]
pub fn spawn_writer_with(
    store: Store,
    rx: mpsc::Receiver<WriteItem>,
    cancel: CancellationToken,
    config: WriterConfig,
) -> tokio::task::JoinHandle<WriterStats> {
    tokio::spawn(Writer::new(store, config).run(rx, cancel))
}

/// The writer task's state.
struct Writer {
    store: Store,
    config: WriterConfig,
    stats: WriterStats,
    /// Items of the batch being collected.
    items: Vec<WriteItem>,
    /// Shutting down: the channel is closed and what is left in it is being written.
    draining: bool,
    /// Shutting down and a batch was already given up: no more retries.
    fail_fast: bool,
}

impl Writer {
    fn new(store: Store, mut config: WriterConfig) -> Self {
        // `recv_many` with a limit of 0 returns at once; a batch holds at least one item.
        config.max_batch = config.max_batch.max(1);
        config.max_attempts = config.max_attempts.max(1);
        Self {
            store,
            items: Vec::with_capacity(config.max_batch),
            config,
            stats: WriterStats::default(),
            draining: false,
            fail_fast: false,
        }
    }

    async fn run(
        mut self,
        mut rx: mpsc::Receiver<WriteItem>,
        cancel: CancellationToken,
    ) -> WriterStats {
        let max = self.config.max_batch;
        'run: loop {
            // `recv_many` is cancel-safe: in a select that loses, it has taken nothing.
            let n = tokio::select! {
                biased;
                () = cancel.cancelled() => break 'run,
                n = rx.recv_many(&mut self.items, max) => n,
            };
            if n == 0 {
                break 'run; // every sender is gone and the channel is empty
            }
            let deadline = tokio::time::Instant::now() + self.config.max_delay;
            let mut stop = false;
            while self.items.len() < max {
                let room = max - self.items.len();
                tokio::select! {
                    biased;
                    () = cancel.cancelled() => { stop = true; break; }
                    () = tokio::time::sleep_until(deadline) => break,
                    n = rx.recv_many(&mut self.items, room) => if n == 0 { stop = true; break; },
                }
            }
            self.flush().await;
            if stop {
                break 'run;
            }
        }
        // Shutdown: no new items; write what is queued.
        rx.close();
        self.draining = true;
        while rx.recv_many(&mut self.items, max).await > 0 {
            if self.items.len() >= max || rx.is_empty() {
                self.flush().await;
            }
        }
        self.flush().await;
        if cancel.is_cancelled() {
            tracing::info!(stats = ?self.stats, "store writer drained and stopped");
        }
        self.stats
    }

    /// Writes the collected items in one transaction, retrying; on return they are gone
    /// (written or counted as dropped).
    async fn flush(&mut self) {
        if self.items.is_empty() {
            return;
        }
        let mut positions = Vec::new();
        let mut frames = Vec::new();
        for item in self.items.drain(..) {
            match item {
                WriteItem::Position(e) => positions.push(e),
                WriteItem::Frame(f) => frames.push(f),
            }
        }
        let rows = (positions.len() + frames.len()) as u64;
        let health = &self.store.health;
        let attempts = if self.fail_fast {
            1
        } else {
            self.config.max_attempts
        };
        let mut backoff = self.config.retry_backoff;
        for attempt in 1..=attempts {
            let started = Instant::now();
            match self.store.write_batch(&positions, &frames).await {
                Ok(w) => {
                    metrics::counter!("belfry_store_rows_written_total", "table" => "positions")
                        .increment(w.positions);
                    metrics::counter!("belfry_store_rows_written_total", "table" => "frames")
                        .increment(w.frames);
                    metrics::histogram!("belfry_store_batch_rows").record(rows as f64);
                    metrics::histogram!("belfry_store_batch_seconds")
                        .record(started.elapsed().as_secs_f64());
                    if !health.is_healthy() {
                        tracing::info!(rows, attempt, "store writes succeed again");
                    }
                    health.record_ok();
                    self.stats.batches += 1;
                    self.stats.positions += w.positions;
                    self.stats.frames += w.frames;
                    return;
                }
                Err(e) => {
                    metrics::counter!("belfry_store_errors_total").increment(1);
                    self.stats.failed_attempts += 1;
                    let first = health.is_healthy();
                    health.record_failure(&e);
                    if attempt == attempts {
                        break;
                    }
                    if first {
                        tracing::error!(error = %e, rows, db = %self.store.path.display(),
                            "store write failed; retrying");
                    } else {
                        tracing::warn!(error = %e, rows, attempt, "store write failed again");
                    }
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(self.config.max_backoff);
                }
            }
        }
        // While draining for shutdown the disk has shown it is not coming back in time.
        self.fail_fast = self.draining;
        tracing::error!(rows, attempts, db = %self.store.path.display(),
            last_error = ?health.last_error(), "store write given up; rows dropped");
        metrics::counter!("belfry_store_rows_dropped_total").increment(rows);
        health.record_dropped(rows);
        self.stats.dropped_rows += rows;
    }
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::AtomicUsize;

    use belfry_core::config::Ranging;
    use belfry_proto::Body;

    use super::*;

    /// A fresh directory under the system temp dir, removed (with the database, its WAL and
    /// shared-memory files) when dropped.
    struct TempDir(PathBuf);

    impl TempDir {
        fn new(name: &str) -> Self {
            static NEXT: AtomicUsize = AtomicUsize::new(0);
            let n = NEXT.fetch_add(1, Ordering::Relaxed);
            let nanos = SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .unwrap()
                .subsec_nanos();
            let dir = std::env::temp_dir().join(format!(
                "belfry-store-{name}-{}-{n}-{nanos}",
                std::process::id()
            ));
            std::fs::create_dir_all(&dir).unwrap();
            Self(dir)
        }

        fn db(&self) -> PathBuf {
            self.0.join("belfry.db")
        }
    }

    impl Drop for TempDir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    const T0: f64 = 1_700_000_000.0;
    const FATES: [Fate; 3] = [Fate::Used, Fate::ReplacedNlos, Fate::Gated];
    const STATUSES: [Status; 4] = [
        Status::Ok,
        Status::DeadReckoning,
        Status::Degraded,
        Status::Lost,
    ];

    /// Deterministic pseudo-random numbers in [0, 1) (a 64-bit LCG; no dependency needed).
    struct Lcg(u64);

    impl Lcg {
        fn next(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    fn estimate(rng: &mut Lcg, tag: &str, t: f64, i: usize) -> Estimate {
        let n_ranges = i % 5;
        Estimate {
            tag: TagId::new(tag).unwrap(),
            t,
            x: rng.next() * 40.0 - 20.0,
            y: rng.next() * 40.0,
            z: rng.next(),
            cov: [
                rng.next(),
                rng.next() * 0.1,
                rng.next() * 0.01,
                rng.next(),
                rng.next() * 0.01,
                rng.next(),
            ],
            velocity: i.is_multiple_of(3).then(|| [rng.next(), -rng.next(), 0.0]),
            status: STATUSES[i % 4],
            scale_factor: i.is_multiple_of(2).then(|| 1.0 + rng.next() * 0.01),
            snapshot: i.is_multiple_of(7),
            ranges: (0..n_ranges)
                .map(|k| RangeReport {
                    anchor: AnchorId::new(&format!("A{k}")).unwrap(),
                    measured_m: rng.next() * 30.0,
                    used_m: rng.next() * 30.0,
                    fate: FATES[(i + k) % 3],
                })
                .collect(),
        }
    }

    /// `n` estimates of tags T0, T1, T2 in turn, 0.1 s apart per tag, in a scrambled order.
    fn estimates(n: usize, seed: u64) -> Vec<Estimate> {
        let mut rng = Lcg(seed);
        let mut all: Vec<Estimate> = (0..n)
            .map(|i| {
                let tag = format!("T{}", i % 3);
                let t = T0 + (i / 3) as f64 * 0.1 + (i % 3) as f64 * 0.01;
                estimate(&mut rng, &tag, t, i)
            })
            .collect();
        // Scramble so that `ORDER BY t` is what orders the results, not the insert order.
        for i in (1..all.len()).rev() {
            let j = (rng.next() * (i + 1) as f64) as usize;
            all.swap(i, j);
        }
        all
    }

    fn assert_row_is(row: &PositionRow, e: &Estimate) {
        assert_eq!(row.t, e.t);
        assert_eq!([row.x, row.y, row.z], [e.x, e.y, e.z]);
        assert_eq!(row.cov, e.cov);
        assert_eq!(row.velocity, e.velocity);
        assert_eq!(row.status, serde_json::to_value(e.status).unwrap());
        assert_eq!(row.scale_factor, e.scale_factor);
        assert_eq!(row.snapshot, e.snapshot);
        assert_eq!(row.ranges, serde_json::to_value(&e.ranges).unwrap());
    }

    fn expected_track<'a>(all: &'a [Estimate], tag: &str, from: f64, to: f64) -> Vec<&'a Estimate> {
        let mut want: Vec<&Estimate> = all
            .iter()
            .filter(|e| e.tag.as_str() == tag && e.t >= from && e.t <= to)
            .collect();
        want.sort_by(|a, b| a.t.total_cmp(&b.t));
        want
    }

    async fn count(store: &Store, table: &str) -> i64 {
        sqlx::query_scalar(&format!("SELECT count(*) FROM {table}"))
            .fetch_one(&store.pool)
            .await
            .unwrap()
    }

    fn anchor(id: &str, x: f64, ranging: Ranging) -> AnchorConfig {
        AnchorConfig {
            id: AnchorId::new(id).unwrap(),
            position: [x, 2.0, 3.0],
            ranging,
            range_variance: Some(0.25),
            range_error_m: None,
            temperature_c: Some(21.5),
            frequency_hz: None,
            twr_formula: None,
            scale_correction: Some(false),
        }
    }

    fn range_frame(t: f64, tag: &str, anchor: &str) -> Frame {
        Frame {
            t,
            tag: TagId::new(tag).unwrap(),
            gateway: None,
            body: Body::Range {
                anchor: AnchorId::new(anchor).unwrap(),
                distance_m: 3.25,
            },
        }
    }

    #[test]
    fn status_names_are_the_serde_names() {
        for s in STATUSES {
            assert_eq!(serde_json::to_value(s).unwrap(), status_str(s));
            assert_eq!(parse_status(status_str(s)), Some(s));
        }
        assert_eq!(parse_status("fine"), None);
    }

    #[test]
    fn statements_stay_under_the_parameter_limit() {
        assert_eq!(POSITION_ROWS, 1_000);
        assert_eq!(POSITION_COLUMNS.split(',').count(), POSITION_COLUMN_COUNT);
        assert_eq!(rows_per_statement(100), 327);
    }

    #[tokio::test]
    async fn migrations_create_the_tables_and_a_restart_reopens_the_file() {
        let dir = TempDir::new("migrate");
        let store = Store::open(&dir.db()).await.unwrap();
        let tables: Vec<String> = sqlx::query_scalar(
            "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE '\\_%' \
             ESCAPE '\\' ORDER BY name",
        )
        .fetch_all(&store.pool)
        .await
        .unwrap();
        assert_eq!(
            tables,
            [
                "anchors",
                "floorplan",
                "frames",
                "gateways",
                "meta",
                "positions",
                "tags"
            ]
        );
        let mode: String = sqlx::query_scalar("PRAGMA journal_mode")
            .fetch_one(&store.pool)
            .await
            .unwrap();
        assert_eq!(mode, "wal");
        store.insert_positions(&estimates(10, 1)).await.unwrap();
        store.close().await;

        // Restart: the migration is recorded as applied, the data is still there.
        let store = Store::open(&dir.db()).await.unwrap();
        assert_eq!(count(&store, "positions").await, 10);
        assert_eq!(count(&store, "_sqlx_migrations").await, 2);
        store.close().await;
    }

    #[tokio::test]
    async fn the_floor_plan_is_replaced_deleted_and_survives_a_restart() {
        let dir = TempDir::new("floorplan");
        let store = Store::open(&dir.db()).await.unwrap();
        assert_eq!(store.floorplan().await.unwrap(), None);
        let svg = bytes::Bytes::from_static(b"<svg xmlns='http://www.w3.org/2000/svg'/>");
        let png = bytes::Bytes::from_static(b"\x89PNG\r\n\x1a\n\0\x01\x02\xff");
        let first = Floorplan::check(svg, None, [0.0, 0.0, 9.0, 9.0], 10.0).unwrap();
        store.put_floorplan(&first).await.unwrap();
        let second =
            Floorplan::check(png, Some("image/png"), [-1.0, -2.0, 10.0, 8.5], 20.0).unwrap();
        store.put_floorplan(&second).await.unwrap();
        assert_eq!(count(&store, "floorplan").await, 1);
        store.close().await;

        let store = Store::open(&dir.db()).await.unwrap();
        assert_eq!(store.floorplan().await.unwrap(), Some(second));
        assert!(store.delete_floorplan().await.unwrap());
        assert!(!store.delete_floorplan().await.unwrap());
        assert_eq!(store.floorplan().await.unwrap(), None);
        store.close().await;
    }

    #[tokio::test]
    async fn open_names_the_file_it_cannot_open() {
        let dir = TempDir::new("open-error");
        let path = dir.0.join("missing-dir").join("belfry.db");
        let err = Store::open(&path).await.unwrap_err();
        assert!(matches!(err, StoreError::Open { .. }), "{err:?}");
        assert!(
            err.to_string().contains(&path.display().to_string()),
            "{err}"
        );
    }

    #[tokio::test]
    async fn track_returns_one_tag_in_range_in_t_order() {
        let dir = TempDir::new("track");
        let store = Store::open(&dir.db()).await.unwrap();
        let all = estimates(5_000, 7);
        assert_eq!(store.insert_positions(&all).await.unwrap(), 5_000);
        assert_eq!(count(&store, "positions").await, 5_000);

        // Bounds that are exactly the times of T1's 200th and 1,000th estimates: both
        // bounds are inclusive.
        let t1 = expected_track(&all, "T1", f64::NEG_INFINITY, f64::INFINITY);
        let (from, to) = (t1[200].t, t1[1_000].t);
        let want = expected_track(&all, "T1", from, to);
        assert_eq!(want.len(), 801);
        let page = store.track("T1", from, to, 10_000, None).await.unwrap();
        assert_eq!(page.rows.len(), want.len());
        assert_eq!(page.next_after_t, None);
        for (row, e) in page.rows.iter().zip(&want) {
            assert_row_is(row, e);
        }
        assert_eq!(page.rows[0].t, from);
        assert_eq!(page.rows.last().unwrap().t, to);

        let none = store.track("nobody", from, to, 100, None).await.unwrap();
        assert!(none.rows.is_empty());
        store.close().await;
    }

    #[tokio::test]
    async fn paging_covers_every_row_exactly_once() {
        let dir = TempDir::new("paging");
        let store = Store::open(&dir.db()).await.unwrap();
        let all = estimates(5_000, 11);
        store.insert_positions(&all).await.unwrap();
        let want = expected_track(&all, "T2", f64::NEG_INFINITY, f64::INFINITY);
        assert_eq!(want.len(), 1_666);

        let mut got: Vec<PositionRow> = Vec::new();
        let mut after = None;
        let mut pages = 0;
        loop {
            let page = store
                .track("T2", f64::NEG_INFINITY, f64::INFINITY, 700, after)
                .await
                .unwrap();
            pages += 1;
            assert!(page.rows.len() <= 700);
            got.extend(page.rows);
            match page.next_after_t {
                Some(t) => after = Some(t),
                None => break,
            }
        }
        assert_eq!(pages, 3);
        assert_eq!(got.len(), want.len());
        assert!(
            got.windows(2).all(|w| w[0].t < w[1].t),
            "no duplicates, in order"
        );
        for (row, e) in got.iter().zip(&want) {
            assert_row_is(row, e);
        }

        // A cursor below `from` does not widen the range.
        let page = store
            .track("T2", T0 + 50.0, T0 + 51.0, 100, Some(T0))
            .await
            .unwrap();
        assert_eq!(page.rows.len(), 10);
        assert!(page.rows[0].t >= T0 + 50.0);
        store.close().await;
    }

    #[tokio::test]
    async fn duplicate_tag_and_t_replaces_and_tags_keep_the_latest() {
        let dir = TempDir::new("replace");
        let store = Store::open(&dir.db()).await.unwrap();
        let mut rng = Lcg(3);
        let first = estimate(&mut rng, "R1", T0 + 10.0, 1);
        let mut replay = estimate(&mut rng, "R1", T0 + 10.0, 2);
        replay.x = 99.0;
        store.insert_positions(&[first]).await.unwrap();
        store.insert_positions(&[replay.clone()]).await.unwrap();
        assert_eq!(count(&store, "positions").await, 1);
        let page = store.track("R1", T0, T0 + 20.0, 10, None).await.unwrap();
        assert_row_is(&page.rows[0], &replay);

        // Within one batch the later of two equal keys wins.
        let a = estimate(&mut rng, "R1", T0 + 11.0, 3);
        let b = estimate(&mut rng, "R1", T0 + 11.0, 4);
        store.insert_positions(&[a, b.clone()]).await.unwrap();
        let page = store
            .track("R1", T0 + 11.0, T0 + 11.0, 10, None)
            .await
            .unwrap();
        assert_eq!(page.rows.len(), 1);
        assert_row_is(&page.rows[0], &b);

        // Replaying an older period moves first_seen back but not the last position.
        let old = estimate(&mut rng, "R1", T0 + 1.0, 5);
        store.insert_positions(&[old]).await.unwrap();
        let tags = store.tags().await.unwrap();
        assert_eq!(tags.len(), 1);
        assert_eq!(tags[0].id, "R1");
        assert_eq!(tags[0].first_seen_t, T0 + 1.0);
        assert_eq!(tags[0].last_seen_t, T0 + 11.0);
        assert_eq!([tags[0].x, tags[0].y, tags[0].z], [b.x, b.y, b.z]);
        assert_eq!(tags[0].status, status_str(b.status));

        let last = store.last_positions().await.unwrap();
        assert_eq!(last, vec![b]);
        store.close().await;
    }

    #[tokio::test]
    async fn last_positions_gives_each_tags_newest_estimate() {
        let dir = TempDir::new("last");
        let store = Store::open(&dir.db()).await.unwrap();
        let all = estimates(3_000, 5);
        // Two batches: the tags upsert merges them.
        store.insert_positions(&all[..1_234]).await.unwrap();
        store.insert_positions(&all[1_234..]).await.unwrap();
        let last = store.last_positions().await.unwrap();
        let mut want: Vec<Estimate> = ["T0", "T1", "T2"]
            .iter()
            .map(|tag| {
                (*expected_track(&all, tag, f64::NEG_INFINITY, f64::INFINITY)
                    .last()
                    .unwrap())
                .clone()
            })
            .collect();
        want.sort_by(|a, b| a.tag.cmp(&b.tag));
        assert_eq!(last, want);
        let tags = store.tags().await.unwrap();
        assert_eq!(tags.len(), 3);
        assert_eq!(tags[0].first_seen_t, T0);
        store.close().await;
    }

    #[tokio::test]
    async fn frames_round_trip_in_key_order_with_paging() {
        let dir = TempDir::new("frames");
        let store = Store::open(&dir.db()).await.unwrap();
        let mut frames = Vec::new();
        for i in 0..2_500 {
            let t = T0 + (i / 4) as f64 * 0.1;
            frames.push(range_frame(
                t,
                &format!("M{}", i % 2),
                &format!("U{}", i % 4),
            ));
        }
        frames.push(Frame {
            t: T0 + 0.05,
            tag: TagId::new("M0").unwrap(),
            gateway: Some(belfry_proto::GatewayId::new("G1").unwrap()),
            body: Body::Odom(belfry_proto::Odometry::Velocity {
                speed_mps: 0.25,
                heading_rad: 1.5,
            }),
        });
        assert_eq!(store.insert_frames(&frames).await.unwrap(), 2_501);
        // A duplicate frame replaces the stored one.
        assert_eq!(store.insert_frames(&frames[..10]).await.unwrap(), 10);
        assert_eq!(count(&store, "frames").await, 2_501);

        let mut got = Vec::new();
        let mut after: Option<FrameCursor> = None;
        loop {
            let page = store
                .frames(T0, T0 + 1_000.0, 1_000, after.as_ref())
                .await
                .unwrap();
            got.extend(page.frames);
            match page.next {
                Some(c) => after = Some(c),
                None => break,
            }
        }
        let key = |f: &Frame| {
            (
                f.t,
                f.tag.to_string(),
                f.type_name(),
                f.anchor().map(ToString::to_string).unwrap_or_default(),
            )
        };
        let mut want = frames.clone();
        want.sort_by(|a, b| key(a).partial_cmp(&key(b)).unwrap());
        assert_eq!(got, want);
        store.close().await;
    }

    #[tokio::test]
    async fn retention_deletes_exactly_the_old_rows() {
        let dir = TempDir::new("retention");
        let store = Store::open(&dir.db()).await.unwrap();
        let all = estimates(3_000, 13);
        store.insert_positions(&all).await.unwrap();
        let frames: Vec<Frame> = (0..500)
            .map(|i| range_frame(T0 + f64::from(i) * 0.2, "M1", "U1"))
            .collect();
        store.insert_frames(&frames).await.unwrap();

        let cut = T0 + 33.3;
        let old_positions = all.iter().filter(|e| e.t < cut).count();
        let old_frames = frames.iter().filter(|f| f.t < cut).count();
        assert!(old_positions > 0 && old_frames > 0);
        // A small batch size, so the batching loops run many times.
        let deleted = store.delete_older_than(cut, 37).await.unwrap();
        assert_eq!(deleted as usize, old_positions + old_frames);
        assert_eq!(
            count(&store, "positions").await as usize,
            all.len() - old_positions
        );
        assert_eq!(
            count(&store, "frames").await as usize,
            frames.len() - old_frames
        );
        let min_t: f64 = sqlx::query_scalar("SELECT min(t) FROM positions")
            .fetch_one(&store.pool)
            .await
            .unwrap();
        assert!(min_t >= cut);
        // Nothing more is older; the bookkeeping stays.
        assert_eq!(store.delete_older_than(cut, 37).await.unwrap(), 0);
        assert_eq!(store.tags().await.unwrap().len(), 3);
        store.close().await;
    }

    /// Every query that runs against a large table is a search of a primary key, never a
    /// scan: with millions of rows a scan is what turns 9 ms into seconds.
    #[tokio::test]
    async fn large_table_queries_search_the_primary_keys() {
        let dir = TempDir::new("plan");
        let store = Store::open(&dir.db()).await.unwrap();
        let queries = [
            track_sql(">"),
            track_sql(">="),
            last_positions_sql(),
            FRAMES_AFTER_SQL.to_owned(),
            FRAMES_FROM_SQL.to_owned(),
            DELETE_POSITIONS_SQL.to_owned(),
            DELETE_FRAMES_SQL.to_owned(),
        ];
        for sql in queries {
            let plan: Vec<String> = sqlx::query(&format!("EXPLAIN QUERY PLAN {sql}"))
                .fetch_all(&store.pool)
                .await
                .unwrap()
                .iter()
                .map(|r| r.get::<String, _>(3))
                .collect();
            // `tags` is small (one row per tag) and walking it is the point.
            assert!(
                plan.iter()
                    .all(|step| !step.starts_with("SCAN") || step.starts_with("SCAN tags")),
                "{sql}: {plan:?}"
            );
        }
        store.close().await;
    }

    #[tokio::test]
    async fn anchors_round_trip_through_put_load_delete() {
        let dir = TempDir::new("anchors");
        let store = Store::open(&dir.db()).await.unwrap();
        let a1 = anchor("A1", 1.0, Ranging::Css);
        let mut a2 = anchor("A2", 5.0, Ranging::Ultrasonic);
        assert!(store.put_anchor(&a2, T0).await.unwrap(), "created");
        assert!(store.put_anchor(&a1, T0).await.unwrap(), "created");
        a2.position = [6.0, 7.0, 8.0];
        assert!(!store.put_anchor(&a2, T0 + 1.0).await.unwrap(), "replaced");
        assert_eq!(
            store.load_anchors().await.unwrap(),
            vec![a1.clone(), a2.clone()]
        );
        let (x, ranging): (f64, String) =
            sqlx::query_as("SELECT x, ranging FROM anchors WHERE id = 'A2'")
                .fetch_one(&store.pool)
                .await
                .unwrap();
        assert_eq!((x, ranging.as_str()), (6.0, "ultrasonic"));

        assert!(store.delete_anchor("A1").await.unwrap());
        assert!(!store.delete_anchor("A1").await.unwrap());
        assert_eq!(store.load_anchors().await.unwrap(), vec![a2.clone()]);

        let a3 = anchor("A3", 9.0, Ranging::Uwb);
        store
            .replace_anchors(&[a1.clone(), a3.clone()], T0 + 2.0)
            .await
            .unwrap();
        assert_eq!(store.load_anchors().await.unwrap(), vec![a1, a3]);
        store.close().await;
    }

    #[tokio::test]
    async fn anchors_are_seeded_once_then_the_database_wins() {
        let dir = TempDir::new("seed");
        let file = vec![anchor("A1", 1.0, Ranging::Css)];
        let store = Store::open(&dir.db()).await.unwrap();
        assert!(store.seed_anchors(&file, T0).await.unwrap());
        assert!(store.delete_anchor("A1").await.unwrap());
        store.close().await;

        // Restart: an API deletion of every anchor is not undone by the facility file.
        let store = Store::open(&dir.db()).await.unwrap();
        assert!(!store.seed_anchors(&file, T0 + 1.0).await.unwrap());
        assert!(store.load_anchors().await.unwrap().is_empty());
        store.close().await;
    }

    #[tokio::test]
    async fn gateways_accumulate_counts() {
        let dir = TempDir::new("gateways");
        let store = Store::open(&dir.db()).await.unwrap();
        store.touch_gateway("G1", T0, 10, 40, 1, 7).await.unwrap();
        store
            .touch_gateway("G1", T0 + 5.0, 5, 20, 0, u64::MAX)
            .await
            .unwrap();
        // A late report adds counts but moves neither the time nor the session back.
        store
            .touch_gateway("G1", T0 + 1.0, 1, 1, 1, 3)
            .await
            .unwrap();
        store.touch_gateway("G0", T0, 0, 0, 0, 0).await.unwrap();
        let g = store.gateways().await.unwrap();
        assert_eq!(g.len(), 2);
        assert_eq!(g[0].id, "G0");
        assert_eq!(
            g[1],
            GatewayRow {
                id: "G1".into(),
                last_seen_t: T0 + 5.0,
                datagrams: 16,
                frames: 61,
                lost: 2,
                session: u64::MAX,
            }
        );
        store.close().await;
    }

    fn items(all: &[Estimate], frames: &[Frame]) -> Vec<WriteItem> {
        let mut items: Vec<WriteItem> = all
            .iter()
            .map(|e| WriteItem::Position(Arc::new(e.clone())))
            .collect();
        items.extend(frames.iter().cloned().map(WriteItem::Frame));
        items
    }

    fn fast_retries(max_attempts: u32) -> WriterConfig {
        WriterConfig {
            max_batch: 1_000,
            max_delay: Duration::from_millis(20),
            max_attempts,
            retry_backoff: Duration::from_millis(5),
            max_backoff: Duration::from_millis(20),
        }
    }

    async fn wait_for(what: &str, cond: impl Fn() -> bool) {
        for _ in 0..2_000 {
            if cond() {
                return;
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        panic!("timed out waiting for {what}");
    }

    #[tokio::test]
    async fn writer_writes_everything_queued_on_shutdown() {
        let dir = TempDir::new("writer");
        let store = Store::open(&dir.db()).await.unwrap();
        let all = estimates(4_321, 17);
        let frames: Vec<Frame> = (0..777)
            .map(|i| range_frame(T0 + f64::from(i) * 0.01, "M1", "U1"))
            .collect();
        let (tx, rx) = mpsc::channel(10_000);
        for item in items(&all, &frames) {
            tx.try_send(item).unwrap();
        }
        let cancel = CancellationToken::new();
        // A long delay: without the shutdown drain nothing would be written yet.
        let writer = spawn_writer(
            store.clone(),
            rx,
            cancel.clone(),
            1_500,
            Duration::from_secs(60),
        );
        cancel.cancel();
        let stats = writer.await.unwrap();
        assert_eq!(stats.positions, 4_321);
        assert_eq!(stats.frames, 777);
        assert_eq!(stats.dropped_rows, 0);
        assert!(stats.batches >= 4, "{stats:?}");
        assert_eq!(count(&store, "positions").await, 4_321);
        assert_eq!(count(&store, "frames").await, 777);
        assert!(store.health().is_healthy());
        // The channel is closed: late items are the sender's to count.
        assert!(tx.try_send(WriteItem::Frame(frames[0].clone())).is_err());
        store.close().await;
    }

    #[tokio::test]
    async fn writer_batches_by_delay_while_running() {
        let dir = TempDir::new("writer-delay");
        let store = Store::open(&dir.db()).await.unwrap();
        let (tx, rx) = mpsc::channel(100);
        let cancel = CancellationToken::new();
        let writer = spawn_writer_with(store.clone(), rx, cancel.clone(), fast_retries(3));
        for item in items(&estimates(30, 2), &[]) {
            tx.send(item).await.unwrap();
        }
        let mut seen = 0;
        for _ in 0..2_000 {
            seen = count(&store, "positions").await;
            if seen == 30 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        assert_eq!(seen, 30, "written before shutdown");
        // Dropping every sender also stops the writer.
        drop(tx);
        let stats = writer.await.unwrap();
        assert_eq!(stats.positions, 30);
        store.close().await;
    }

    /// Failure is simulated by dropping the `positions` table: tests run as root, for whom a
    /// read-only file or directory does not stop writes, and an `EXCLUSIVE` lock held by a
    /// second connection only fails a write after the 5 s busy timeout per attempt. A missing
    /// table fails every attempt at once with a real SQLite error, and recreating it lets the
    /// retry succeed.
    async fn break_positions(store: &Store) -> String {
        let schema: String =
            sqlx::query_scalar("SELECT sql FROM sqlite_master WHERE name = 'positions'")
                .fetch_one(&store.pool)
                .await
                .unwrap();
        sqlx::query("DROP TABLE positions")
            .execute(&store.pool)
            .await
            .unwrap();
        schema
    }

    #[tokio::test]
    async fn writer_retries_reports_unhealthy_and_recovers() {
        let dir = TempDir::new("writer-retry");
        let store = Store::open(&dir.db()).await.unwrap();
        let schema = break_positions(&store).await;
        let health = store.health();
        let (tx, rx) = mpsc::channel(10_000);
        let cancel = CancellationToken::new();
        let writer = spawn_writer_with(store.clone(), rx, cancel.clone(), fast_retries(10_000));
        let all = estimates(2_500, 23);
        for item in items(&all, &[]) {
            tx.try_send(item).unwrap();
        }
        wait_for("unhealthy", || health.report().consecutive_failures >= 3).await;
        assert!(!health.is_healthy());
        let report = health.report();
        assert!(
            report
                .last_error
                .as_deref()
                .unwrap()
                .contains("no such table"),
            "{report:?}"
        );

        sqlx::query(&schema).execute(&store.pool).await.unwrap();
        wait_for("healthy again", || health.is_healthy()).await;
        cancel.cancel();
        let stats = writer.await.unwrap();
        assert!(stats.failed_attempts >= 3, "{stats:?}");
        assert_eq!(stats.dropped_rows, 0);
        assert_eq!(stats.positions, 2_500);
        assert_eq!(count(&store, "positions").await, 2_500);
        assert!(
            store.health().report().last_error.is_some(),
            "kept after recovery"
        );
        store.close().await;
    }

    #[tokio::test]
    async fn writer_gives_up_after_bounded_attempts_and_counts_the_rows() {
        let dir = TempDir::new("writer-give-up");
        let store = Store::open(&dir.db()).await.unwrap();
        break_positions(&store).await;
        let (tx, rx) = mpsc::channel(10_000);
        let cancel = CancellationToken::new();
        let writer = spawn_writer_with(store.clone(), rx, cancel.clone(), fast_retries(3));
        let frames: Vec<Frame> = (0..10)
            .map(|i| range_frame(T0 + f64::from(i), "M1", "U1"))
            .collect();
        for item in items(&estimates(2_500, 29), &frames) {
            tx.try_send(item).unwrap();
        }
        cancel.cancel();
        let stats = writer.await.unwrap();
        assert_eq!(stats.positions, 0);
        assert_eq!(stats.dropped_rows, 2_510);
        // The first batch got all 3 attempts; once one was given up while draining, each
        // later batch got one.
        assert_eq!(stats.failed_attempts, 3 + 2, "{stats:?}");
        let report = store.health().report();
        assert!(!report.healthy);
        assert_eq!(report.dropped_rows, 2_510);
        assert_eq!(
            count(&store, "frames").await,
            0,
            "one transaction per batch"
        );
        store.close().await;
    }
}
