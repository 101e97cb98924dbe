//! The `gateways` table: one row per gateway with its last contact, its current session and
//! all-time counts, which therefore survive server restarts.

use serde::Serialize;
use sqlx::Row;

use super::{Store, StoreError};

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

impl Store {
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
}

/// Counts are u64 in Rust and i64 in SQLite; no real count reaches 2^63.
fn count_to_sql(n: u64) -> i64 {
    i64::try_from(n).unwrap_or(i64::MAX)
}

fn count_from_sql(n: i64) -> u64 {
    u64::try_from(n).unwrap_or(0)
}
