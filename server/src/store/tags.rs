//! The `tags` table: one bookkeeping row per tag (first and last time seen, last position and
//! status), upserted with every batch of positions, and the tag's number (`num`), the key
//! that `positions` is clustered on instead of the id (migration 0004).

use std::collections::HashMap;
use std::sync::OnceLock;

use belfry_proto::api::Estimate;
use serde::Serialize;
use sqlx::Row;
use sqlx::sqlite::SqliteConnection;

use super::{MAX_BOUND_PARAMS, Store, StoreError, chunk_sql, real, rows_per_statement, values_sql};

const TAG_COLUMN_COUNT: usize = 7;
const TAG_ROWS: usize = rows_per_statement(TAG_COLUMN_COUNT);

// Checked at compile time: no statement binds more parameters than SQLite takes.
const _: () = assert!(TAG_ROWS * TAG_COLUMN_COUNT <= MAX_BOUND_PARAMS);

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

impl Store {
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
           last_seen_t = max(tags.last_seen_t, excluded.last_seen_t) \
         RETURNING id, num",
    )
}

/// One bookkeeping row per tag of the batch: its earliest time and its latest estimate.
/// Returns every tag's number (a new tag gets the next free one), read back from the same
/// statement (`RETURNING`), so a batch costs no extra query for its tags' numbers.
pub(super) async fn upsert_tags_in<'a>(
    conn: &mut SqliteConnection,
    batch: &[&'a Estimate],
) -> Result<HashMap<&'a str, i64>, StoreError> {
    static FULL: OnceLock<String> = OnceLock::new();
    let mut by_tag: HashMap<&'a str, (f64, &'a Estimate)> = HashMap::new();
    let mut order: Vec<&'a str> = Vec::new();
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
    let mut nums = HashMap::with_capacity(order.len());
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
                .bind(last.status.as_str());
        }
        // RETURNING gives the rows in no particular order: matched by id.
        for r in q.fetch_all(&mut *conn).await? {
            let id: &str = r.try_get(0)?;
            let Some((&tag, _)) = by_tag.get_key_value(id) else {
                return Err(StoreError::Decode {
                    what: "tag number",
                    detail: format!("upsert returned tag {id:?}, not of the batch"),
                });
            };
            nums.insert(tag, r.try_get::<i64, _>(1)?);
        }
    }
    if nums.len() != order.len() {
        return Err(StoreError::Decode {
            what: "tag number",
            detail: format!("{} of {} tags numbered", nums.len(), order.len()),
        });
    }
    Ok(nums)
}
