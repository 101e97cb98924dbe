//! The `tag_info` table: the tag registry (`migrations/0005_tag_registry.sql`), one entry per
//! registered tag with its name, kind, group, colour and metadata.
//!
//! Small, rare writes (a person or a script changing entries), so they go through the
//! shared pool like the anchors' and never through the batching writer; each is one
//! `BEGIN IMMEDIATE` transaction, which takes the write lock up front so that the busy
//! timeout applies to it (a database locked past it is a [`StoreError::Sql`] that the HTTP
//! layer answers with 503). What is valid is `belfry_proto::api::TagInfo::validate`'s; the
//! callers validate, and the table's CHECKs refuse what slips past them.

use belfry_proto::TagId;
use belfry_proto::api::{RegistryEntry, TagInfo};
use sqlx::Row;
use sqlx::sqlite::{SqliteConnection, SqliteRow};

use super::{Store, StoreError};

/// The columns of an entry, in the order [`entry`] reads them.
const COLUMNS: &str = "id, name, kind, group_name, colour, metadata, updated_t";

impl Store {
    /// The registry entry of `id`, if it has one.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the query fails, [`StoreError::Decode`] for a row this
    /// server did not write (an invalid id, metadata that is not a JSON object).
    pub async fn tag_info(&self, id: &str) -> Result<Option<RegistryEntry>, StoreError> {
        let row = sqlx::query(&format!("SELECT {COLUMNS} FROM tag_info WHERE id = ?"))
            .bind(id)
            .fetch_optional(&self.pool)
            .await?;
        row.as_ref().map(entry).transpose()
    }

    /// Every registry entry, by id.
    ///
    /// # Errors
    /// As [`Store::tag_info`].
    pub async fn registry(&self) -> Result<Vec<RegistryEntry>, StoreError> {
        let rows = sqlx::query(&format!("SELECT {COLUMNS} FROM tag_info ORDER BY id"))
            .fetch_all(&self.pool)
            .await?;
        rows.iter().map(entry).collect()
    }

    /// Creates or replaces the entry of `id` with `info` (validated by the caller); `t` is
    /// the change's time, Unix seconds. Returns whether the entry is new (`201 Created`
    /// against `200 OK`).
    ///
    /// # Errors
    /// [`StoreError::Replaced`] when the database file was replaced, [`StoreError::Sql`]
    /// when the transaction fails (the database locked past the busy timeout, an entry
    /// the table's CHECKs refuse); the old entry stays then.
    pub async fn put_tag_info(
        &self,
        id: &TagId,
        info: &TagInfo,
        t: f64,
    ) -> Result<bool, StoreError> {
        self.check_file()?;
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let created = put_in(&mut tx, id, info, t).await?;
        tx.commit().await?;
        Ok(created)
    }

    /// Creates or replaces every entry of `rows` in one transaction: all of them or, when
    /// any fails, none. A later row of the same id replaces an earlier one. Returns how many
    /// entries were created and how many replaced.
    ///
    /// # Errors
    /// As [`Store::put_tag_info`]; nothing of the import is stored then.
    pub async fn import_tag_info(
        &self,
        rows: &[(TagId, TagInfo)],
        t: f64,
    ) -> Result<(u64, u64), StoreError> {
        self.check_file()?;
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        let (mut created, mut replaced) = (0, 0);
        for (id, info) in rows {
            if put_in(&mut tx, id, info, t).await? {
                created += 1;
            } else {
                replaced += 1;
            }
        }
        tx.commit().await?;
        Ok((created, replaced))
    }

    /// Deletes the entry of `id`; returns whether it existed.
    ///
    /// # Errors
    /// [`StoreError::Replaced`] when the database file was replaced, [`StoreError::Sql`]
    /// when the statement fails.
    pub async fn delete_tag_info(&self, id: &str) -> Result<bool, StoreError> {
        self.check_file()?;
        let done = sqlx::query("DELETE FROM tag_info WHERE id = ?")
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(done.rows_affected() > 0)
    }
}

/// Upserts one entry inside the caller's transaction; returns whether it is new.
async fn put_in(
    conn: &mut SqliteConnection,
    id: &TagId,
    info: &TagInfo,
    t: f64,
) -> Result<bool, StoreError> {
    let existed: bool = sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM tag_info WHERE id = ?)")
        .bind(id.as_str())
        .fetch_one(&mut *conn)
        .await?;
    sqlx::query(&format!(
        "INSERT OR REPLACE INTO tag_info ({COLUMNS}) VALUES (?, ?, ?, ?, ?, ?, ?)"
    ))
    .bind(id.as_str())
    .bind(info.name.as_deref())
    .bind(info.kind.as_deref())
    .bind(info.group.as_deref())
    .bind(info.colour.as_deref())
    .bind(info.metadata_json())
    .bind(t)
    .execute(&mut *conn)
    .await?;
    Ok(!existed)
}

/// A row of [`COLUMNS`] as an entry.
fn entry(r: &SqliteRow) -> Result<RegistryEntry, StoreError> {
    let id: &str = r.try_get(0)?;
    let decode = |detail: String| StoreError::Decode {
        what: "tag registry entry",
        detail: format!("{id}: {detail}"),
    };
    let tag = TagId::new(id).map_err(|e| decode(e.to_string()))?;
    let metadata: &str = r.try_get(5)?;
    let metadata = match serde_json::from_str(metadata) {
        Ok(serde_json::Value::Object(m)) => m,
        Ok(other) => return Err(decode(format!("metadata is not an object: {other}"))),
        Err(e) => return Err(decode(format!("metadata: {e}"))),
    };
    let info = TagInfo {
        name: r.try_get(1)?,
        kind: r.try_get(2)?,
        group: r.try_get(3)?,
        colour: r.try_get(4)?,
        metadata,
    };
    Ok(RegistryEntry::new(tag, info, r.try_get(6)?))
}
