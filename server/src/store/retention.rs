//! Retention: deleting positions and frames older than a cut-off, in short batches that never
//! hold the writer off for long, and giving the freed space back to the file system
//! (`auto_vacuum = INCREMENTAL`, which this module also switches on for an existing file).

use sqlx::SqlitePool;

use super::{Store, StoreError};
use crate::metrics::STORE_ROWS_DELETED_TOTAL;

/// `PRAGMA auto_vacuum` of a file that can give pages back on request.
const AUTO_VACUUM_INCREMENTAL: i64 = 2;

/// Free pages released per `incremental_vacuum` step (16 MiB of 4 KiB pages): each step is
/// one write transaction that moves pages from the end of the file into free slots, so its
/// length is bounded like a delete batch's.
const VACUUM_STEP_PAGES: i64 = 4_096;

impl Store {
    /// Deletes positions and frames with `t` older than `t`, at most `batch_rows` rows per
    /// statement, then gives the pages that freed back to the file system; returns how many
    /// rows were deleted. Every batch is its own short transaction (and the task yields
    /// between them), so the writer is never held off for long however much is deleted.
    ///
    /// Positions are deleted tag by tag, each batch a range scan of the primary key from the
    /// tag's oldest row (the table has no index on `t` alone, which would cost every insert);
    /// the tags come from `tags`, which has a row for every tag with positions. Tags whose
    /// `first_seen_t` is not older than `t` are skipped.
    ///
    /// Deleted rows leave free pages inside the file, which later inserts would reuse; with
    /// `auto_vacuum = INCREMENTAL` (see `ensure_incremental_vacuum`) they are moved to the
    /// end and cut off instead, `VACUUM_STEP_PAGES` (4,096) at a time, so a database under a
    /// retention limit shrinks when the load drops instead of staying at its peak size. (In
    /// WAL mode the file itself shrinks at the next checkpoint.)
    ///
    /// # Errors
    /// [`StoreError::Sql`] when a statement fails; the batches before it stay deleted.
    pub async fn delete_older_than(&self, t: f64, batch_rows: u32) -> Result<u64, StoreError> {
        let batch = i64::from(batch_rows.max(1));
        let mut deleted = 0;
        let tags: Vec<i64> = sqlx::query_scalar("SELECT num FROM tags WHERE first_seen_t < ?")
            .bind(t)
            .fetch_all(&self.pool)
            .await?;
        for tag in &tags {
            loop {
                let n = sqlx::query(DELETE_POSITIONS_SQL)
                    .bind(*tag)
                    .bind(t)
                    .bind(batch)
                    .execute(&self.writer)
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
                .execute(&self.writer)
                .await?
                .rows_affected();
            deleted += n;
            if n < batch as u64 {
                break;
            }
            tokio::task::yield_now().await;
        }
        metrics::counter!(STORE_ROWS_DELETED_TOTAL).increment(deleted);
        if deleted > 0 {
            release_free_pages(&self.writer).await?;
        }
        Ok(deleted)
    }
}

/// Hands free pages back to the file system in steps of [`VACUUM_STEP_PAGES`]; returns how
/// many it released. A file without incremental auto-vacuum has nothing to release this way
/// (its free pages are reused by later inserts).
pub(super) async fn release_free_pages(pool: &SqlitePool) -> Result<u64, StoreError> {
    let mut released = 0;
    loop {
        let free: i64 = sqlx::query_scalar("PRAGMA freelist_count")
            .fetch_one(pool)
            .await?;
        if free == 0 {
            break;
        }
        sqlx::query(&format!("PRAGMA incremental_vacuum({VACUUM_STEP_PAGES})"))
            .execute(pool)
            .await?;
        let left: i64 = sqlx::query_scalar("PRAGMA freelist_count")
            .fetch_one(pool)
            .await?;
        // Not incremental (or nothing moved): the pages stay for reuse.
        if left >= free {
            break;
        }
        released += (free - left) as u64;
        tokio::task::yield_now().await;
    }
    Ok(released)
}

/// Switches the file to `auto_vacuum = INCREMENTAL` if it is not yet. The mode can only be
/// chosen before the first table exists (every connection asks for it, so a new file is
/// created that way, see `connect_options`) or by rewriting the file with `VACUUM`, which
/// migrations cannot run (sqlx 0.8 runs every SQLite migration in a transaction; its
/// `-- no-transaction` marker is honoured for PostgreSQL only; VACUUM cannot run inside a
/// transaction). So `Store::open` calls this after the migrations: a file created before
/// migration 0004 is rewritten once (it needs as much free disk again as the file, and about
/// as long as copying it); for any other file it is one query.
///
/// Both statements run on one connection: the requested mode is a setting of the connection
/// that the VACUUM then applies.
///
/// # Errors
/// [`StoreError::Sql`] when the VACUUM fails (e.g. the disk is full); the file is unchanged.
pub(super) async fn ensure_incremental_vacuum(pool: &SqlitePool) -> Result<bool, StoreError> {
    let mut conn = pool.acquire().await?;
    let mode: i64 = sqlx::query_scalar("PRAGMA auto_vacuum")
        .fetch_one(&mut *conn)
        .await?;
    if mode == AUTO_VACUUM_INCREMENTAL {
        return Ok(false);
    }
    let started = std::time::Instant::now();
    sqlx::query("PRAGMA auto_vacuum = INCREMENTAL")
        .execute(&mut *conn)
        .await?;
    // The VACUUM builds a copy of the whole file as a temporary database: on disk, not in
    // memory (the write connection keeps its temporary files in memory).
    sqlx::query("PRAGMA temp_store = FILE")
        .execute(&mut *conn)
        .await?;
    let vacuumed = sqlx::query("VACUUM").execute(&mut *conn).await;
    let restored = sqlx::query("PRAGMA temp_store = MEMORY")
        .execute(&mut *conn)
        .await;
    vacuumed?;
    restored?;
    tracing::info!(
        seconds = started.elapsed().as_secs_f64(),
        "database rewritten once with auto_vacuum = INCREMENTAL"
    );
    Ok(true)
}

/// One retention batch of one tag's positions: the oldest rows, found and deleted by key.
/// (`DELETE .. LIMIT` needs a compile-time option the bundled SQLite lacks.)
pub(super) const DELETE_POSITIONS_SQL: &str = "DELETE FROM positions WHERE tag_num = ?1 \
     AND t IN (SELECT t FROM positions WHERE tag_num = ?1 AND t < ?2 ORDER BY t LIMIT ?3)";

/// One retention batch of frames: the oldest rows, found and deleted by key.
pub(super) const DELETE_FRAMES_SQL: &str = "DELETE FROM frames WHERE (t, tag, kind, anchor) IN \
     (SELECT t, tag, kind, anchor FROM frames WHERE t < ?1 \
      ORDER BY t, tag, kind, anchor LIMIT ?2)";
