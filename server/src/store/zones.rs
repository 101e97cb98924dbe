//! The `zones` and `events` tables: the zones (seeded from the facility file's `[[zones]]`
//! on the first start, the database winning afterwards, as with the anchors) and the events
//! the pipeline's zone engines derive from the estimates (written by the store writer with
//! the positions of the same batch; read here, a page at a time).

use belfry_proto::api::{Event, EventKind, Zone};
use sqlx::Row;
use sqlx::sqlite::SqliteConnection;

use super::{Store, StoreError};

/// The `meta` key recording that the zones table was seeded from a facility file.
const META_ZONES_SEEDED: &str = "zones_seeded";

/// Which events a query wants.
#[derive(Debug, Clone, Default)]
pub struct EventFilter {
    /// From this time (inclusive), Unix seconds.
    pub from: f64,
    /// To this time (inclusive).
    pub to: f64,
    /// One tag only.
    pub tag: Option<String>,
    /// One zone only.
    pub zone: Option<String>,
    /// These kinds only (empty: all).
    pub kinds: Vec<EventKind>,
    /// Rows after this cursor (the previous page's `next`).
    pub after: Option<i64>,
    /// At most this many rows.
    pub limit: u32,
}

/// One page of events, in time order (then in the order they were derived).
#[derive(Debug, Clone)]
pub struct StoredEvents {
    /// The events.
    pub events: Vec<Event>,
    /// The cursor of the next page, when more rows follow.
    pub next: Option<i64>,
}

impl Store {
    /// Every stored zone, by id.
    ///
    /// # Errors
    /// [`StoreError::Sql`], or [`StoreError::Decode`] for a row this server did not write.
    pub async fn load_zones(&self) -> Result<Vec<Zone>, StoreError> {
        let rows = sqlx::query("SELECT id, body FROM zones ORDER BY id")
            .fetch_all(&self.pool)
            .await?;
        rows.iter()
            .map(|r| {
                let id: &str = r.try_get(0)?;
                let body: &str = r.try_get(1)?;
                serde_json::from_str(body).map_err(|e| StoreError::Decode {
                    what: "zone",
                    detail: format!("{id}: {e}"),
                })
            })
            .collect()
    }

    /// On the first start of a database stores `all` (the facility file's zones) and
    /// returns `true`; later leaves the stored zones alone and returns `false`.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the transaction fails.
    pub async fn seed_zones(&self, all: &[Zone], t: f64) -> Result<bool, StoreError> {
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let seeded: bool = sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM meta WHERE key = ?)")
            .bind(META_ZONES_SEEDED)
            .fetch_one(&mut *tx)
            .await?;
        if !seeded {
            sqlx::query("DELETE FROM zones").execute(&mut *tx).await?;
            for z in all {
                put_zone_in(&mut tx, z, t).await?;
            }
            sqlx::query("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)")
                .bind(META_ZONES_SEEDED)
                .bind(t.to_string())
                .execute(&mut *tx)
                .await?;
        }
        tx.commit().await?;
        Ok(!seeded)
    }

    /// Creates or replaces one zone; returns whether it is new.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the statement fails.
    pub async fn put_zone(&self, z: &Zone, t: f64) -> Result<bool, StoreError> {
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let existed: bool = sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM zones WHERE id = ?)")
            .bind(z.id.as_str())
            .fetch_one(&mut *tx)
            .await?;
        put_zone_in(&mut tx, z, t).await?;
        tx.commit().await?;
        Ok(!existed)
    }

    /// Deletes one zone; returns whether it existed.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the statement fails.
    pub async fn delete_zone(&self, id: &str) -> Result<bool, StoreError> {
        let done = sqlx::query("DELETE FROM zones WHERE id = ?")
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(done.rows_affected() > 0)
    }

    /// One page of events.
    ///
    /// # Errors
    /// [`StoreError::Sql`], or [`StoreError::Decode`] for a row this server did not write.
    pub async fn events(&self, q: &EventFilter) -> Result<StoredEvents, StoreError> {
        let mut sql = String::from("SELECT id, body FROM events WHERE t >= ? AND t <= ?");
        if q.tag.is_some() {
            sql.push_str(" AND tag = ?");
        }
        if q.zone.is_some() {
            sql.push_str(" AND zone = ?");
        }
        if !q.kinds.is_empty() {
            sql.push_str(" AND kind IN (");
            sql.push_str(&vec!["?"; q.kinds.len()].join(","));
            sql.push(')');
        }
        if q.after.is_some() {
            sql.push_str(" AND id > ?");
        }
        // Ids grow with the derivation order, which is time order per tag: a cursor on the id
        // never skips or repeats a row, even among events of the same `t`.
        sql.push_str(" ORDER BY id LIMIT ?");
        let mut query = sqlx::query(&sql).bind(q.from).bind(q.to);
        if let Some(tag) = &q.tag {
            query = query.bind(tag.as_str());
        }
        if let Some(zone) = &q.zone {
            query = query.bind(zone.as_str());
        }
        for k in &q.kinds {
            query = query.bind(k.as_str());
        }
        if let Some(a) = q.after {
            query = query.bind(a);
        }
        let limit = i64::from(q.limit.max(1));
        let rows = query.bind(limit + 1).fetch_all(&self.pool).await?;
        let more = rows.len() > q.limit.max(1) as usize;
        let mut events = Vec::with_capacity(rows.len());
        let mut last = None;
        for r in rows.iter().take(q.limit.max(1) as usize) {
            let id: i64 = r.try_get(0)?;
            let body: &str = r.try_get(1)?;
            events.push(serde_json::from_str(body).map_err(|e| StoreError::Decode {
                what: "event",
                detail: format!("{id}: {e}"),
            })?);
            last = Some(id);
        }
        Ok(StoredEvents {
            events,
            next: if more { last } else { None },
        })
    }
}

async fn put_zone_in(conn: &mut SqliteConnection, z: &Zone, t: f64) -> Result<(), StoreError> {
    let body = serde_json::to_string(z).map_err(|source| StoreError::Encode {
        what: "zone",
        source,
    })?;
    sqlx::query("INSERT OR REPLACE INTO zones (id, body, updated_t) VALUES (?, ?, ?)")
        .bind(z.id.as_str())
        .bind(body)
        .bind(t)
        .execute(&mut *conn)
        .await?;
    Ok(())
}

/// Inserts events (the writer's batch); returns how many were new. An event already stored
/// (same `t`, kind, tag, zone, gateway and anchor: derived again from the journal after a crash, see
/// `migrations/0008_zone_checkpoint.sql`) is kept as it was.
pub(super) async fn insert_events_in<E: std::borrow::Borrow<Event>>(
    conn: &mut SqliteConnection,
    events: &[E],
) -> Result<u64, StoreError> {
    let mut new = 0;
    for e in events {
        let e = e.borrow();
        let body = serde_json::to_string(e).map_err(|source| StoreError::Encode {
            what: "event",
            source,
        })?;
        new += sqlx::query(
            "INSERT OR IGNORE INTO events (t, kind, tag, zone, body) VALUES (?, ?, ?, ?, ?)",
        )
        .bind(e.t)
        .bind(e.kind.as_str())
        .bind(e.tag.as_ref().map(|t| t.as_str().to_owned()))
        .bind(e.zone.as_ref().map(|z| z.as_str().to_owned()))
        .bind(body)
        .execute(&mut *conn)
        .await?
        .rows_affected();
    }
    Ok(new)
}
