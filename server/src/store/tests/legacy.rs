//! The `positions` layout before migration 0004, kept as the tests' reference: a database
//! with only migrations 0001-0003 applied ([`old_database`]), and positions written
//! ([`insert_old`]) and read ([`old_track`]) exactly as the store did then (the SQL and the
//! row decoding are copied from the last commit before 0004). The conversion tests start from
//! a file it wrote, the JSON test compares what it served with what the store serves now, and
//! `bench` measures it beside the new layout.

use belfry_proto::AnchorId;
use belfry_proto::api::{Estimate, Fate, RangeReport};
use serde::Serialize;
use serde::ser::SerializeSeq;
use sqlx::Row;
use sqlx::sqlite::SqliteRow;

use super::super::{PositionRow, StoreError, TrackPage, connect_options, real, values_sql};
use super::TempDir;

/// The migrations a database released before 0004 had applied.
const OLD_MIGRATIONS: [(&str, &str); 3] = [
    (
        "0001_initial.sql",
        include_str!("../../../../migrations/0001_initial.sql"),
    ),
    (
        "0002_floorplan.sql",
        include_str!("../../../../migrations/0002_floorplan.sql"),
    ),
    (
        "0003_checkpoint.sql",
        include_str!("../../../../migrations/0003_checkpoint.sql"),
    ),
];

/// A new database at `dir.db()` with migrations 0001-0003 applied (the same files, so the
/// store's migrator accepts the history and applies 0004 on top), on a pool of `connections`
/// with the store's connection settings.
pub(super) async fn old_database(dir: &TempDir, connections: u32) -> sqlx::SqlitePool {
    let src = dir.0.join("migrations-0003");
    std::fs::create_dir_all(&src).unwrap();
    for (name, sql) in OLD_MIGRATIONS {
        std::fs::write(src.join(name), sql).unwrap();
    }
    // The store of then created files without incremental auto-vacuum.
    let options = connect_options(&dir.db()).auto_vacuum(sqlx::sqlite::SqliteAutoVacuum::None);
    let pool = sqlx::sqlite::SqlitePoolOptions::new()
        .max_connections(connections)
        .connect_with(options)
        .await
        .unwrap();
    sqlx::migrate::Migrator::new(src.as_path())
        .await
        .unwrap()
        .run(&pool)
        .await
        .unwrap();
    pool
}

/// The old layout's compact JSON ranges: `[anchor, measured_m, used_m, fate]`, with the
/// NLOS probability as a fifth element when there was one.
struct OldRanges<'a>(&'a [RangeReport]);

impl Serialize for OldRanges<'_> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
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

const OLD_COLUMNS: usize = 18;

/// Writes `batch` as the store wrote it before 0004: sorted by (tag, t), 1,000 rows a
/// statement, then the tags' bookkeeping, on `conn` (inside the caller's transaction).
pub(super) async fn insert_old(
    conn: &mut sqlx::SqliteConnection,
    batch: &[Estimate],
) -> Result<(), StoreError> {
    let mut keyed: Vec<&Estimate> = batch.iter().collect();
    keyed.sort_by(|a, b| a.tag.cmp(&b.tag).then(a.t.total_cmp(&b.t)));
    for chunk in keyed.chunks(1_000) {
        let ranges: Vec<String> = chunk
            .iter()
            .map(|e| serde_json::to_string(&OldRanges(&e.ranges)).unwrap())
            .collect();
        let sql = values_sql(
            "INSERT OR REPLACE INTO positions (tag, t, x, y, z, cov_xx, cov_xy, cov_xz, \
             cov_yy, cov_yz, cov_zz, status, scale_factor, vx, vy, vz, snapshot, ranges) VALUES ",
            OLD_COLUMNS,
            chunk.len(),
            "",
        );
        let mut q = sqlx::query(&sql).persistent(chunk.len() == 1_000);
        for (e, r) in chunk.iter().zip(&ranges) {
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
                .bind(r.as_str());
        }
        q.execute(&mut *conn).await?;
    }
    upsert_old_tags(conn, &keyed).await
}

/// The old tags upsert (no tag numbers then).
async fn upsert_old_tags(
    conn: &mut sqlx::SqliteConnection,
    batch: &[&Estimate],
) -> Result<(), StoreError> {
    let mut by_tag: std::collections::HashMap<&str, (f64, &Estimate)> = Default::default();
    let mut order: Vec<&str> = Vec::new();
    for e in batch {
        by_tag
            .entry(e.tag.as_str())
            .and_modify(|(first, last)| {
                *first = first.min(e.t);
                if e.t >= last.t {
                    *last = e;
                }
            })
            .or_insert_with(|| {
                order.push(e.tag.as_str());
                (e.t, e)
            });
    }
    for chunk in order.chunks(1_000) {
        let sql = values_sql(
            "INSERT INTO tags (id, first_seen_t, last_seen_t, x, y, z, status) VALUES ",
            7,
            chunk.len(),
            " ON CONFLICT (id) DO UPDATE SET \
               first_seen_t = min(tags.first_seen_t, excluded.first_seen_t), \
               x = CASE WHEN excluded.last_seen_t >= tags.last_seen_t THEN excluded.x ELSE tags.x END, \
               y = CASE WHEN excluded.last_seen_t >= tags.last_seen_t THEN excluded.y ELSE tags.y END, \
               z = CASE WHEN excluded.last_seen_t >= tags.last_seen_t THEN excluded.z ELSE tags.z END, \
               status = CASE WHEN excluded.last_seen_t >= tags.last_seen_t \
                        THEN excluded.status ELSE tags.status END, \
               last_seen_t = max(tags.last_seen_t, excluded.last_seen_t)",
        );
        let mut q = sqlx::query(&sql).persistent(chunk.len() == 1_000);
        for tag in chunk {
            let (first, last) = by_tag[tag];
            q = q
                .bind(*tag)
                .bind(first)
                .bind(last.t)
                .bind(last.x)
                .bind(last.y)
                .bind(last.z)
                .bind(last.status.as_str());
        }
        q.execute(&mut *conn).await?;
    }
    Ok(())
}

/// One page of a track as the store served it before 0004 (`Store::track` then).
pub(super) async fn old_track(
    pool: &sqlx::SqlitePool,
    tag: &str,
    from_t: f64,
    to_t: f64,
    limit: u32,
    after_t: Option<f64>,
) -> Result<TrackPage, StoreError> {
    let (lower_op, lower) = match after_t {
        Some(a) if a >= from_t => (">", a),
        _ => (">=", from_t),
    };
    let sql = format!(
        "SELECT t, x, y, z, cov_xx, cov_xy, cov_xz, cov_yy, cov_yz, cov_zz, status, \
         scale_factor, vx, vy, vz, snapshot, ranges FROM positions \
         WHERE tag = ?1 AND t {lower_op} ?2 AND t <= ?3 ORDER BY t LIMIT ?4"
    );
    let rows = sqlx::query(&sql)
        .bind(tag)
        .bind(lower)
        .bind(to_t)
        .bind(i64::from(limit))
        .fetch_all(pool)
        .await?;
    let rows = rows
        .iter()
        .map(old_position_row)
        .collect::<Result<Vec<_>, _>>()?;
    let full = limit > 0 && rows.len() == limit as usize;
    let next_after_t = if full { rows.last().map(|r| r.t) } else { None };
    Ok(TrackPage { rows, next_after_t })
}

fn old_position_row(r: &SqliteRow) -> Result<PositionRow, StoreError> {
    let velocity = match (
        r.try_get::<Option<f64>, _>(12)?,
        r.try_get::<Option<f64>, _>(13)?,
        r.try_get::<Option<f64>, _>(14)?,
    ) {
        (Some(vx), Some(vy), Some(vz)) => Some([vx, vy, vz]),
        _ => None,
    };
    let t: f64 = r.try_get(0)?;
    let ranges: &str = r.try_get(16)?;
    Ok(PositionRow {
        t,
        x: real(r, 1)?,
        y: real(r, 2)?,
        z: real(r, 3)?,
        cov: [
            real(r, 4)?,
            real(r, 5)?,
            real(r, 6)?,
            real(r, 7)?,
            real(r, 8)?,
            real(r, 9)?,
        ],
        status: r.try_get(10)?,
        scale_factor: r.try_get(11)?,
        velocity,
        snapshot: r.try_get::<i64, _>(15)? != 0,
        ranges: expand_ranges(ranges).map_err(|e| StoreError::Decode {
            what: "ranges",
            detail: format!("row at t = {t}: {e}"),
        })?,
    })
}

#[derive(serde::Deserialize)]
#[serde(untagged)]
enum StoredRange {
    WithNlos(AnchorId, Option<f64>, Option<f64>, Fate, Option<f64>),
    Plain(AnchorId, Option<f64>, Option<f64>, Fate),
}

fn expand_ranges(text: &str) -> Result<serde_json::Value, serde_json::Error> {
    let stored: Vec<StoredRange> = serde_json::from_str(text)?;
    serde_json::to_value(
        stored
            .into_iter()
            .map(|stored| {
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
            })
            .collect::<Vec<_>>(),
    )
}
