//! The `positions` table: one row per estimate, keyed on (tag number, t); what the track API
//! reads and what a restarted server pre-fills its latest-position view from. Also what of
//! an estimate is stored ([`extra_of`]: exactly what the layout before 0004 kept, so that the
//! API serves the same JSON; the binary `extra` value itself is `extra.rs`'s), the codes of
//! the `status` column, and the one-time conversion of rows in the layout of
//! `0001_initial.sql` (`migrations/0004_compact_positions.sql` says why it is not SQL).

use std::borrow::Borrow;
use std::sync::OnceLock;

use belfry_proto::api::Fate;
use belfry_proto::api::{Estimate, RangeReport, Status};
use belfry_proto::{AnchorId, TagId};
use serde::Serialize;
use sqlx::sqlite::{SqliteConnection, SqliteRow};
use sqlx::{Row, SqlitePool};

use super::extra::{Extra, decode_extra, encode_extra};
use super::tags::upsert_tags_in;
use super::{MAX_BOUND_PARAMS, Store, StoreError, chunk_sql, real, rows_per_statement, values_sql};
use crate::metrics::STORE_ROWS_REJECTED_TOTAL;

pub(super) const POSITION_COLUMNS: &str =
    "tag_num, t, x, y, z, cov_xx, cov_xy, cov_xz, cov_yy, cov_yz, cov_zz, status, extra";
pub(super) const POSITION_COLUMN_COUNT: usize = 13;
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
        Ok(self.write_batch(batch, &[], &[], None).await?.positions)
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
        // An unknown tag has no number: the subquery is NULL and matches no row.
        let rows = sqlx::query(&sql)
            .bind(tag)
            .bind(lower)
            .bind(to_t)
            .bind(i64::from(limit))
            .fetch_all(&self.pool)
            .await?;
        let rows = rows
            .iter()
            .map(|r| stored_row(r, 0)?.into_position_row())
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
                stored_row(r, 1)?.into_estimate(tag)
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

/// One row as bound.
struct Encoded {
    tag_num: i64,
    t: f64,
    xyz: [f64; 3],
    cov: [f64; 6],
    status: StoredStatus,
    extra: Option<Vec<u8>>,
}

/// The `status` column: a code, or (only in rows converted from the old layout) a status
/// name this server does not know, kept as the text it was.
enum StoredStatus {
    Code(i64),
    Text(String),
}

impl Encoded {
    fn of(tag_num: i64, e: &Estimate) -> Self {
        Self {
            tag_num,
            t: e.t,
            xyz: [e.x, e.y, e.z],
            cov: e.cov,
            status: StoredStatus::Code(status_code(e.status)),
            extra: extra_of(e),
        }
    }
}

/// Inserts positions and upserts their tags on `conn` (inside the caller's transaction).
pub(super) async fn insert_positions_in<E: Borrow<Estimate>>(
    conn: &mut SqliteConnection,
    batch: &[E],
) -> Result<u64, StoreError> {
    let keyed: Vec<&Estimate> = batch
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
    // The tags first: their numbers are the rows' keys (a tag new in this batch gets the
    // next free one, in arrival order).
    let nums = upsert_tags_in(conn, &keyed).await?;
    let mut encoded = keyed
        .iter()
        .map(|e| {
            let num = nums.get(e.tag.as_str()).ok_or_else(|| StoreError::Decode {
                what: "tag number",
                detail: format!("none for {}", e.tag),
            })?;
            Ok(Encoded::of(*num, e))
        })
        .collect::<Result<Vec<_>, StoreError>>()?;
    // A batch holds a few rows of each of many tags; in key order every leaf page of the
    // B-tree is visited once and in sequence instead of once per row in arrival order
    // (measured: 1.2-2x the rows/s with thousands of tags). The sort is stable, so of two
    // estimates with the same key the later one still replaces the earlier.
    encoded.sort_by(|a, b| a.tag_num.cmp(&b.tag_num).then(a.t.total_cmp(&b.t)));
    for chunk in encoded.chunks(POSITION_ROWS) {
        insert_encoded(conn, "INSERT OR REPLACE", chunk).await?;
    }
    Ok(keyed.len() as u64)
}

/// One multi-row statement of at most [`POSITION_ROWS`] rows; `verb` is `INSERT OR REPLACE`
/// (the writer) or `INSERT OR IGNORE` (the conversion, which must not overwrite newer rows).
async fn insert_encoded(
    conn: &mut SqliteConnection,
    verb: &'static str,
    rows: &[Encoded],
) -> Result<(), StoreError> {
    static FULL: OnceLock<String> = OnceLock::new();
    static FULL_IGNORE: OnceLock<String> = OnceLock::new();
    let sql = if verb == "INSERT OR REPLACE" {
        chunk_sql(&FULL, POSITION_ROWS, rows.len(), positions_sql)
    } else {
        chunk_sql(&FULL_IGNORE, POSITION_ROWS, rows.len(), |n| {
            positions_sql(n).replacen("INSERT OR REPLACE", verb, 1)
        })
    };
    let mut q = sqlx::query(&sql).persistent(rows.len() == POSITION_ROWS);
    for r in rows {
        // A NaN bound as a REAL is stored as NULL and read back as NaN (see `real`).
        q = q
            .bind(r.tag_num)
            .bind(r.t)
            .bind(r.xyz[0])
            .bind(r.xyz[1])
            .bind(r.xyz[2])
            .bind(r.cov[0])
            .bind(r.cov[1])
            .bind(r.cov[2])
            .bind(r.cov[3])
            .bind(r.cov[4])
            .bind(r.cov[5]);
        q = match &r.status {
            StoredStatus::Code(c) => q.bind(*c),
            StoredStatus::Text(s) => q.bind(s.as_str()),
        };
        q = q.bind(r.extra.as_deref());
    }
    q.execute(&mut *conn).await?;
    Ok(())
}

/// The columns [`stored_row`] reads, in its order.
const POSITION_READ_COLUMNS: [&str; 12] = [
    "t", "x", "y", "z", "cov_xx", "cov_xy", "cov_xz", "cov_yy", "cov_yz", "cov_zz", "status",
    "extra",
];

/// A page of one tag's track; `lower_op` is `>` (after a cursor) or `>=` (from `from_t`).
pub(super) fn track_sql(lower_op: &str) -> String {
    format!(
        "SELECT {} FROM positions \
         WHERE tag_num = (SELECT num FROM tags WHERE id = ?1) \
         AND t {lower_op} ?2 AND t <= ?3 ORDER BY t LIMIT ?4",
        position_read_columns("")
    )
}

/// The newest row of every tag. `CROSS JOIN` makes SQLite walk `tags` and look each tag's
/// row up by key; left to choose, it scans all of `positions`.
pub(super) fn last_positions_sql() -> String {
    format!(
        "SELECT tags.id, {} FROM tags CROSS JOIN positions p \
         ON p.tag_num = tags.num AND p.t = tags.last_seen_t ORDER BY tags.id",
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

/// A row as read, before it becomes a row of the API or an estimate.
struct StoredRow {
    t: f64,
    xyz: [f64; 3],
    cov: [f64; 6],
    status: String,
    extra: Extra,
}

/// Reads [`POSITION_READ_COLUMNS`] starting at column `base`.
fn stored_row(r: &SqliteRow, base: usize) -> Result<StoredRow, StoreError> {
    let c = |i: usize| base + i;
    let t: f64 = r.try_get(c(0))?;
    // Codes are what this server writes; a status another program wrote as text is served
    // as the text it is (and refused where it must be parsed, as before).
    let status = match r.try_get::<i64, _>(c(10)) {
        Ok(code) => status_name(code)
            .ok_or_else(|| StoreError::Decode {
                what: "status",
                detail: format!("row at t = {t}: code {code}"),
            })?
            .to_owned(),
        Err(_) => r.try_get::<String, _>(c(10))?,
    };
    let extra = match r.try_get::<Option<&[u8]>, _>(c(11))? {
        None => Extra::default(),
        Some(bytes) => decode_extra(bytes).map_err(|e| StoreError::Decode {
            what: "extra",
            detail: format!("row at t = {t}: {e}"),
        })?,
    };
    Ok(StoredRow {
        t,
        xyz: [real(r, c(1))?, real(r, c(2))?, real(r, c(3))?],
        cov: [
            real(r, c(4))?,
            real(r, c(5))?,
            real(r, c(6))?,
            real(r, c(7))?,
            real(r, c(8))?,
            real(r, c(9))?,
        ],
        status,
        extra,
    })
}

impl StoredRow {
    /// The row as the track API serves it.
    fn into_position_row(self) -> Result<PositionRow, StoreError> {
        Ok(PositionRow {
            t: self.t,
            x: self.xyz[0],
            y: self.xyz[1],
            z: self.xyz[2],
            cov: self.cov,
            status: self.status,
            scale_factor: self.extra.scale_factor,
            velocity: self.extra.velocity,
            snapshot: self.extra.snapshot,
            ranges: serde_json::to_value(&self.extra.ranges).map_err(|e| StoreError::Decode {
                what: "ranges",
                detail: format!("row at t = {}: {e}", self.t),
            })?,
        })
    }

    /// The row as an estimate of `tag` (a NaN range stays NaN: no JSON in between).
    fn into_estimate(self, tag: TagId) -> Result<Estimate, StoreError> {
        let status = self
            .status
            .parse::<Status>()
            .ok()
            .ok_or_else(|| StoreError::Decode {
                what: "status",
                detail: format!("{tag} at t = {}: {:?}", self.t, self.status),
            })?;
        Ok(Estimate {
            tag,
            t: self.t,
            x: self.xyz[0],
            y: self.xyz[1],
            z: self.xyz[2],
            cov: self.cov,
            velocity: self.extra.velocity,
            status,
            scale_factor: self.extra.scale_factor,
            snapshot: self.extra.snapshot,
            ranges: self.extra.ranges,
        })
    }
}

/// The `status` column's codes: the order of [`Status::ALL`], so that the commonest status
/// (`ok`, 0) is the one SQLite stores in no bytes at all.
fn status_code(s: Status) -> i64 {
    match s {
        Status::Ok => 0,
        Status::DeadReckoning => 1,
        Status::Degraded => 2,
        Status::Lost => 3,
    }
}

/// The JSON name of a `status` code; `None` for a code this server does not write.
fn status_name(code: i64) -> Option<&'static str> {
    let i = usize::try_from(code).ok()?;
    Status::ALL.get(i).map(|s| s.as_str())
}

/// An estimate's `extra` value (see [`encode_extra`]), holding exactly what the layout
/// before 0004 kept of these fields, so that the API serves the same JSON as it did (a NaN
/// is `null` in JSON, but a field that is absent is left out). That layout's REAL columns
/// stored a NaN as NULL, read back as "none" (a velocity with a NaN component, a NaN scale
/// factor), and -0.0 as the integer 0, read back as 0.0; its JSON ranges wrote every
/// non-finite number as `null`, read back as NaN (`measured_m`, `used_m`) or as none
/// (`nlos_probability`). Everything else is kept bit for bit.
pub(super) fn extra_of(e: &Estimate) -> Option<Vec<u8>> {
    // `v == 0.0` holds for -0.0 too.
    let unsigned_zero = |v: f64| if v == 0.0 { 0.0 } else { v };
    let velocity = e
        .velocity
        .filter(|v| !v.iter().any(|c| c.is_nan()))
        .map(|v| v.map(unsigned_zero));
    let scale_factor = e.scale_factor.filter(|v| !v.is_nan()).map(unsigned_zero);
    let as_json = |r: &RangeReport| {
        let finite = |v: f64| if v.is_finite() { v } else { f64::NAN };
        RangeReport {
            anchor: r.anchor.clone(),
            measured_m: finite(r.measured_m),
            used_m: finite(r.used_m),
            fate: r.fate,
            nlos_probability: r.nlos_probability.filter(|p| p.is_finite()),
        }
    };
    let kept_as_is = |r: &RangeReport| {
        r.measured_m.is_finite()
            && r.used_m.is_finite()
            && r.nlos_probability.is_none_or(f64::is_finite)
    };
    if e.ranges.iter().all(kept_as_is) {
        encode_extra(velocity, scale_factor, e.snapshot, &e.ranges)
    } else {
        let ranges: Vec<RangeReport> = e.ranges.iter().map(as_json).collect();
        encode_extra(velocity, scale_factor, e.snapshot, &ranges)
    }
}

// ---- The one-time conversion of rows in the layout of `0001_initial.sql` ----

/// Where migration 0004 keeps rows in the old layout until [`convert_legacy_positions`] has
/// moved them.
pub(super) const LEGACY_TABLE: &str = "positions_0001";

/// Rows per conversion transaction: large enough that the per-transaction cost vanishes,
/// small enough that a crash loses little work and memory stays bounded (~10 MB of rows).
const CONVERT_BATCH_ROWS: i64 = 20_000;

/// The oldest rows of the old layout, in key order, with their tag's number (migration 0004
/// gave every tag with rows one). `CROSS JOIN` keeps the old table the outer loop: a scan of
/// its key from where the last batch stopped.
const LEGACY_SELECT_SQL: &str = "SELECT tags.num, p.tag, p.t, p.x, p.y, p.z, p.cov_xx, \
     p.cov_xy, p.cov_xz, p.cov_yy, p.cov_yz, p.cov_zz, p.status, p.scale_factor, p.vx, p.vy, \
     p.vz, p.snapshot, p.ranges \
     FROM positions_0001 p CROSS JOIN tags ON tags.id = p.tag ORDER BY p.tag, p.t LIMIT ?1";

/// Everything up to and including the last converted key (a range scan of the old key).
const LEGACY_DELETE_SQL: &str = "DELETE FROM positions_0001 WHERE (tag, t) <= (?1, ?2)";

/// Moves every row of the old layout (`positions_0001`, left by migration 0004) into
/// `positions`, re-encoded, then drops the old table; returns how many rows it moved. A
/// database without the old table (new, or already converted) costs one query.
///
/// This runs in Rust, at the first start on the new schema, rather than in the migration:
/// the binary floats of `extra` are beyond SQL. Each batch is one transaction that inserts
/// the converted rows and deletes them from the old table, so a crash resumes where it
/// stopped and every row is in exactly one of the two tables. A row converted after a newer
/// estimate of the same key was written (never, as long as nothing writes before this
/// returns) keeps the newer one. A legacy row whose ranges do not decode keeps its position
/// and loses its ranges (logged), rather than keeping the server from starting.
///
/// # Errors
/// [`StoreError::Sql`] when a statement fails; the batches before it stay converted.
pub(super) async fn convert_legacy_positions(pool: &SqlitePool) -> Result<u64, StoreError> {
    convert_legacy_positions_in_batches(pool, CONVERT_BATCH_ROWS, u64::MAX).await
}

/// [`convert_legacy_positions`] with its batch size and a limit on the batches (the tests
/// stop it part-way, as a crash would); `Ok` also when it stopped at the limit.
pub(super) async fn convert_legacy_positions_in_batches(
    pool: &SqlitePool,
    batch_rows: i64,
    max_batches: u64,
) -> Result<u64, StoreError> {
    let exists: i64 =
        sqlx::query_scalar("SELECT count(*) FROM sqlite_master WHERE type = 'table' AND name = ?1")
            .bind(LEGACY_TABLE)
            .fetch_one(pool)
            .await?;
    if exists == 0 {
        return Ok(0);
    }
    let started = std::time::Instant::now();
    let mut moved = 0u64;
    for _ in 0..max_batches {
        let mut tx = pool.begin_with("BEGIN IMMEDIATE").await?;
        let rows = sqlx::query(LEGACY_SELECT_SQL)
            .bind(batch_rows)
            .fetch_all(&mut *tx)
            .await?;
        let Some(last) = rows.last() else {
            sqlx::query(&format!("DROP TABLE {LEGACY_TABLE}"))
                .execute(&mut *tx)
                .await?;
            tx.commit().await?;
            tracing::info!(
                rows = moved,
                seconds = started.elapsed().as_secs_f64(),
                "stored positions converted to the compact layout"
            );
            break;
        };
        let (last_tag, last_t): (String, f64) = (last.try_get(1)?, last.try_get(2)?);
        // In the old key's order, which is by id; the new key is by number.
        let mut encoded = rows.iter().map(legacy_row).collect::<Result<Vec<_>, _>>()?;
        encoded.sort_by(|a, b| a.tag_num.cmp(&b.tag_num).then(a.t.total_cmp(&b.t)));
        for chunk in encoded.chunks(POSITION_ROWS) {
            insert_encoded(&mut tx, "INSERT OR IGNORE", chunk).await?;
        }
        sqlx::query(LEGACY_DELETE_SQL)
            .bind(&last_tag)
            .bind(last_t)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        moved += rows.len() as u64;
        tracing::info!(
            rows = moved,
            "converting stored positions to the compact layout"
        );
    }
    Ok(moved)
}

/// One row of [`LEGACY_SELECT_SQL`], re-encoded.
fn legacy_row(r: &SqliteRow) -> Result<Encoded, StoreError> {
    let tag: &str = r.try_get(1)?;
    let t: f64 = r.try_get(2)?;
    let opt = |i: usize| r.try_get::<Option<f64>, _>(i);
    let velocity = match (opt(14)?, opt(15)?, opt(16)?) {
        (Some(vx), Some(vy), Some(vz)) => Some([vx, vy, vz]),
        _ => None,
    };
    let ranges_json: &str = r.try_get(18)?;
    let ranges = legacy_ranges(ranges_json).unwrap_or_else(|e| {
        tracing::warn!(tag, t, error = %e, "stored ranges do not decode; row kept without them");
        Vec::new()
    });
    let status: String = r.try_get(12)?;
    Ok(Encoded {
        tag_num: r.try_get(0)?,
        t,
        xyz: [real(r, 3)?, real(r, 4)?, real(r, 5)?],
        cov: [
            real(r, 6)?,
            real(r, 7)?,
            real(r, 8)?,
            real(r, 9)?,
            real(r, 10)?,
            real(r, 11)?,
        ],
        // A status the server did not write has no code: it stays text, served as it was.
        status: match status.parse::<Status>() {
            Ok(s) => StoredStatus::Code(status_code(s)),
            Err(_) => StoredStatus::Text(status),
        },
        // The old columns and JSON hold what `extra_of` keeps already: encoded as they are.
        extra: encode_extra(velocity, opt(13)?, r.try_get::<i64, _>(17)? != 0, &ranges),
    })
}

/// One stored range of the old layout's compact JSON (`[anchor, measured_m, used_m, fate]`,
/// with the NLOS probability as a fifth element when there was one); a NaN was written as
/// `null`.
#[derive(serde::Deserialize)]
#[serde(untagged)]
enum LegacyRange {
    WithNlos(AnchorId, Option<f64>, Option<f64>, Fate, Option<f64>),
    Plain(AnchorId, Option<f64>, Option<f64>, Fate),
}

/// The old layout's `ranges` text back into ranges.
fn legacy_ranges(text: &str) -> Result<Vec<RangeReport>, serde_json::Error> {
    let stored: Vec<LegacyRange> = serde_json::from_str(text)?;
    Ok(stored
        .into_iter()
        .map(|stored| {
            let (anchor, measured_m, used_m, fate, nlos_probability) = match stored {
                LegacyRange::WithNlos(a, m, u, f, p) => (a, m, u, f, p),
                LegacyRange::Plain(a, m, u, f) => (a, m, u, f, None),
            };
            RangeReport {
                anchor,
                measured_m: measured_m.unwrap_or(f64::NAN),
                used_m: used_m.unwrap_or(f64::NAN),
                fate,
                nlos_probability,
            }
        })
        .collect())
}
