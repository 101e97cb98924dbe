//! The `anchors` table: the anchor layout, one row per anchor with its whole configuration
//! as JSON (and its position and ranging as columns, for reading by hand).
//!
//! Precedence (recommended to the server): the facility file seeds the table on the first
//! start (`seed_anchors`); after that the database wins, so changes made through the
//! anchors API survive restarts. An operator who wants the file back calls
//! `replace_anchors` (e.g. a `--reset-anchors` flag).

use belfry_proto::api::Anchor;
use sqlx::Row;
use sqlx::sqlite::SqliteConnection;

use super::{Store, StoreError};

/// The `meta` key recording that the anchors table was seeded from a facility file.
const META_ANCHORS_SEEDED: &str = "anchors_seeded";

impl Store {
    /// Every stored anchor, by id.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the query fails, [`StoreError::Decode`] for a stored
    /// configuration that no longer parses.
    pub async fn load_anchors(&self) -> Result<Vec<Anchor>, StoreError> {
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
    pub async fn put_anchor(&self, a: &Anchor, t: f64) -> Result<bool, StoreError> {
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
    pub async fn replace_anchors(&self, all: &[Anchor], t: f64) -> Result<(), StoreError> {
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
    pub async fn seed_anchors(&self, all: &[Anchor], t: f64) -> Result<bool, StoreError> {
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
}

async fn put_anchor_in(conn: &mut SqliteConnection, a: &Anchor, t: f64) -> Result<(), StoreError> {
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
    all: &[Anchor],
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
