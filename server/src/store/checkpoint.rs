//! The `checkpoint` and `checkpoint_trackers` tables: the live state a restart continues
//! from (see `migrations/0003_checkpoint.sql`).
//!
//! The state is opaque text here (JSON made by ingest and the pipeline workers); this module
//! only stores and loads it, in the writer's transaction, so that a checkpoint is committed
//! together with the positions derived before it and never claims more than is stored.

use sqlx::Row;
use sqlx::sqlite::SqliteConnection;

use super::{Store, StoreError};

/// A complete checkpoint: ingest's part and every pipeline worker's.
#[derive(Debug, Clone, PartialEq)]
pub struct Checkpoint {
    /// Its number (increasing within a server run; for logs).
    pub number: u64,
    /// Every journal record with a smaller seq is reflected in it.
    pub journal_seq: u64,
    /// When it was taken, Unix seconds.
    pub t: f64,
    /// Ingest's state (JSON).
    pub ingest: String,
    /// Each worker's tracker state (JSON), by shard.
    pub trackers: Vec<String>,
    /// Each worker's zone engine state (JSON, `belfry_core::zones::EngineState`), by shard;
    /// `None` in a checkpoint stored before there were zones (or a worker without one).
    pub zones: Vec<Option<String>>,
}

/// Converts a u64 into SQLite's i64 (the values here are counts far below 2^63).
fn to_sql(v: u64) -> i64 {
    i64::try_from(v).unwrap_or(i64::MAX)
}

fn from_sql(v: i64) -> u64 {
    u64::try_from(v).unwrap_or(0)
}

/// Replaces the stored checkpoint with `c`, inside the caller's transaction.
pub(super) async fn write_checkpoint_in(
    conn: &mut SqliteConnection,
    c: &Checkpoint,
) -> Result<(), StoreError> {
    sqlx::query(
        "INSERT OR REPLACE INTO checkpoint (id, number, journal_seq, t, ingest) \
         VALUES (1, ?1, ?2, ?3, ?4)",
    )
    .bind(to_sql(c.number))
    .bind(to_sql(c.journal_seq))
    .bind(c.t)
    .bind(&c.ingest)
    .execute(&mut *conn)
    .await?;
    sqlx::query("DELETE FROM checkpoint_trackers")
        .execute(&mut *conn)
        .await?;
    for (shard, state) in c.trackers.iter().enumerate() {
        sqlx::query("INSERT INTO checkpoint_trackers (shard, state, zones) VALUES (?1, ?2, ?3)")
            .bind(to_sql(shard as u64))
            .bind(state)
            .bind(c.zones.get(shard).cloned().flatten())
            .execute(&mut *conn)
            .await?;
    }
    Ok(())
}

impl Store {
    /// The stored checkpoint, if any.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when a statement fails.
    pub async fn load_checkpoint(&self) -> Result<Option<Checkpoint>, StoreError> {
        let Some(row) =
            sqlx::query("SELECT number, journal_seq, t, ingest FROM checkpoint WHERE id = 1")
                .fetch_optional(&self.pool)
                .await?
        else {
            return Ok(None);
        };
        let rows = sqlx::query("SELECT state, zones FROM checkpoint_trackers ORDER BY shard")
            .fetch_all(&self.pool)
            .await?;
        let trackers = rows
            .iter()
            .map(|r| r.try_get::<String, _>(0))
            .collect::<Result<Vec<_>, _>>()?;
        let zones = rows
            .iter()
            .map(|r| r.try_get::<Option<String>, _>(1))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Some(Checkpoint {
            number: from_sql(row.try_get(0)?),
            journal_seq: from_sql(row.try_get(1)?),
            t: row.try_get(2)?,
            ingest: row.try_get(3)?,
            trackers,
            zones,
        }))
    }
}
