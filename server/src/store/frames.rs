//! The `frames` table: raw frames in their JSON form (with `store_frames = true`), keyed by
//! time, tag, type and anchor, paged in key order: the input of re-processing a period.

use std::sync::OnceLock;

use belfry_proto::api::Estimate;
use belfry_proto::{AnchorId, Frame};
use sqlx::Row;
use sqlx::sqlite::SqliteConnection;

use super::{MAX_BOUND_PARAMS, Store, StoreError, chunk_sql, rows_per_statement, values_sql};
use crate::metrics::STORE_ROWS_REJECTED_TOTAL;

const FRAME_COLUMN_COUNT: usize = 5;
const FRAME_ROWS: usize = rows_per_statement(FRAME_COLUMN_COUNT);

// Checked at compile time: no statement binds more parameters than SQLite takes.
const _: () = assert!(FRAME_ROWS * FRAME_COLUMN_COUNT <= MAX_BOUND_PARAMS);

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
    /// Stores raw frames in one transaction (their JSON form, keyed by time, tag, type and
    /// anchor; a duplicate replaces the stored frame).
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the transaction fails; nothing of the batch is stored then.
    pub async fn insert_frames(&self, batch: &[Frame]) -> Result<u64, StoreError> {
        Ok(self
            .write_batch::<Estimate>(&[], batch, &[], None)
            .await?
            .frames)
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
}

fn frames_sql(rows: usize) -> String {
    values_sql(
        "INSERT OR REPLACE INTO frames (t, tag, kind, anchor, frame_json) VALUES ",
        FRAME_COLUMN_COUNT,
        rows,
        "",
    )
}

/// Inserts frames on `conn` (inside the caller's transaction).
pub(super) async fn insert_frames_in(
    conn: &mut SqliteConnection,
    batch: &[Frame],
) -> Result<u64, StoreError> {
    static FULL: OnceLock<String> = OnceLock::new();
    let keyed: Vec<&Frame> = batch
        .iter()
        .filter(|f| {
            let ok = f.t.is_finite();
            if !ok {
                tracing::warn!(tag = %f.tag, t = f.t, "frame with non-finite t not stored");
                metrics::counter!(STORE_ROWS_REJECTED_TOTAL).increment(1);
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

/// A page of frames after a cursor (a row-value comparison: one range scan of the key).
pub(super) const FRAMES_AFTER_SQL: &str = "SELECT t, tag, kind, anchor, frame_json FROM frames \
     WHERE (t, tag, kind, anchor) > (?1, ?2, ?3, ?4) AND t >= ?5 AND t <= ?6 \
     ORDER BY t, tag, kind, anchor LIMIT ?7";

/// The first page of frames of a period.
pub(super) const FRAMES_FROM_SQL: &str = "SELECT t, tag, kind, anchor, frame_json FROM frames \
     WHERE t >= ?1 AND t <= ?2 ORDER BY t, tag, kind, anchor LIMIT ?3";
