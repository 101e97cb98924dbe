//! The `positions` table: one row per estimate, keyed on (tag, t); what the track API reads
//! and what a restarted server pre-fills its latest-position view from. Also the stored
//! (compact) form of an estimate's ranges and the status names in the `status` column.

use std::borrow::Borrow;
use std::sync::OnceLock;

use belfry_proto::api::Fate;
use belfry_proto::api::{Estimate, RangeReport, Status};
use belfry_proto::{AnchorId, TagId};
use serde::ser::SerializeSeq;
use serde::{Serialize, Serializer};
use sqlx::Row;
use sqlx::sqlite::{SqliteConnection, SqliteRow};

use super::tags::upsert_tags_in;
use super::{MAX_BOUND_PARAMS, Store, StoreError, chunk_sql, real, rows_per_statement, values_sql};
use crate::metrics::STORE_ROWS_REJECTED_TOTAL;

pub(super) const POSITION_COLUMNS: &str = "tag, t, x, y, z, cov_xx, cov_xy, cov_xz, cov_yy, cov_yz, \
     cov_zz, status, scale_factor, vx, vy, vz, snapshot, ranges";
pub(super) const POSITION_COLUMN_COUNT: usize = 18;
pub(super) const POSITION_ROWS: usize = rows_per_statement(POSITION_COLUMN_COUNT);

// Checked at compile time: no statement binds more parameters than SQLite takes.
const _: () = assert!(POSITION_ROWS * POSITION_COLUMN_COUNT <= MAX_BOUND_PARAMS);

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

impl Store {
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
        Ok(self.write_batch(batch, &[], None).await?.positions)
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
}

fn positions_sql(rows: usize) -> String {
    values_sql(
        &format!("INSERT OR REPLACE INTO positions ({POSITION_COLUMNS}) VALUES "),
        POSITION_COLUMN_COUNT,
        rows,
        "",
    )
}

/// Inserts positions and upserts their tags on `conn` (inside the caller's transaction).
pub(super) async fn insert_positions_in<E: Borrow<Estimate>>(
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
                metrics::counter!(STORE_ROWS_REJECTED_TOTAL).increment(1);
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
                .bind(e.status.as_str())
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

/// A page of one tag's track; `lower_op` is `>` (after a cursor) or `>=` (from `from_t`).
pub(super) fn track_sql(lower_op: &str) -> String {
    format!(
        "SELECT {} FROM positions \
         WHERE tag = ?1 AND t {lower_op} ?2 AND t <= ?3 ORDER BY t LIMIT ?4",
        position_read_columns("")
    )
}

/// The newest row of every tag. `CROSS JOIN` makes SQLite walk `tags` and look each tag's
/// row up by key; left to choose, it scans all of `positions`.
pub(super) fn last_positions_sql() -> String {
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
/// `[["A1",3.21,3.2,"used"],..]` (half the bytes of the object form, on every row), with the
/// link's NLOS probability as a fifth element when the tracker gave one.
struct CompactRanges<'a>(&'a [RangeReport]);

impl Serialize for CompactRanges<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut seq = s.serialize_seq(Some(self.0.len()))?;
        for r in self.0 {
            match r.nlos_probability {
                None => {
                    seq.serialize_element(&(r.anchor.as_str(), r.measured_m, r.used_m, r.fate))?;
                }
                Some(p) => {
                    seq.serialize_element(&(r.anchor.as_str(), r.measured_m, r.used_m, r.fate, p))?
                }
            }
        }
        seq.end()
    }
}

/// One stored range; a NaN was written as `null`; rows written before the NLOS probability
/// existed (or without one) have four elements.
#[derive(serde::Deserialize)]
#[serde(untagged)]
enum StoredRange {
    WithNlos(AnchorId, Option<f64>, Option<f64>, Fate, Option<f64>),
    Plain(AnchorId, Option<f64>, Option<f64>, Fate),
}

/// The compact stored form back into the object form of an estimate's ranges.
fn expand_ranges(text: &str) -> Result<serde_json::Value, serde_json::Error> {
    let stored: Vec<StoredRange> = serde_json::from_str(text)?;
    serde_json::to_value(stored.into_iter().map(range_report).collect::<Vec<_>>())
}

fn range_report(stored: StoredRange) -> RangeReport {
    let (anchor, measured_m, used_m, fate, nlos_probability) = match stored {
        StoredRange::WithNlos(a, m, u, f, p) => (a, m, u, f, p),
        StoredRange::Plain(a, m, u, f) => (a, m, u, f, None),
    };
    RangeReport {
        anchor,
        measured_m: measured_m.unwrap_or(f64::NAN),
        used_m: used_m.unwrap_or(f64::NAN),
        fate,
        nlos_probability,
    }
}

fn estimate_from_row(tag: TagId, row: PositionRow) -> Result<Estimate, StoreError> {
    let status = row
        .status
        .parse::<Status>()
        .ok()
        .ok_or_else(|| StoreError::Decode {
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
