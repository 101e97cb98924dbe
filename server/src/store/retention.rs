//! Retention: deleting positions and frames older than a cut-off, in short batches that never
//! hold the writer off for long.

use super::{Store, StoreError};
use crate::metrics::STORE_ROWS_DELETED_TOTAL;

impl Store {
    /// Deletes positions and frames with `t` older than `t`, at most `batch_rows` rows per
    /// statement; returns how many rows were deleted. Every batch is its own short
    /// transaction (and the task yields between them), so the writer is never held off for
    /// long however much is deleted.
    ///
    /// Positions are deleted tag by tag, each batch a range scan of the primary key from the
    /// tag's oldest row (the table has no index on `t` alone, which would cost every insert);
    /// the tags come from `tags`, which has a row for every tag with positions. Tags whose
    /// `first_seen_t` is not older than `t` are skipped.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when a statement fails; the batches before it stay deleted.
    pub async fn delete_older_than(&self, t: f64, batch_rows: u32) -> Result<u64, StoreError> {
        let batch = i64::from(batch_rows.max(1));
        let mut deleted = 0;
        let tags: Vec<String> = sqlx::query_scalar("SELECT id FROM tags WHERE first_seen_t < ?")
            .bind(t)
            .fetch_all(&self.pool)
            .await?;
        for tag in &tags {
            loop {
                let n = sqlx::query(DELETE_POSITIONS_SQL)
                    .bind(tag)
                    .bind(t)
                    .bind(batch)
                    .execute(&self.pool)
                    .await?
                    .rows_affected();
                deleted += n;
                if n < batch as u64 {
                    break;
                }
                tokio::task::yield_now().await;
            }
        }
        loop {
            let n = sqlx::query(DELETE_FRAMES_SQL)
                .bind(t)
                .bind(batch)
                .execute(&self.pool)
                .await?
                .rows_affected();
            deleted += n;
            if n < batch as u64 {
                break;
            }
            tokio::task::yield_now().await;
        }
        metrics::counter!(STORE_ROWS_DELETED_TOTAL).increment(deleted);
        Ok(deleted)
    }
}

/// One retention batch of one tag's positions: the oldest rows, found and deleted by key.
/// (`DELETE .. LIMIT` needs a compile-time option the bundled SQLite lacks.)
pub(super) const DELETE_POSITIONS_SQL: &str = "DELETE FROM positions WHERE tag = ?1 AND t IN \
     (SELECT t FROM positions WHERE tag = ?1 AND t < ?2 ORDER BY t LIMIT ?3)";

/// One retention batch of frames: the oldest rows, found and deleted by key.
pub(super) const DELETE_FRAMES_SQL: &str = "DELETE FROM frames WHERE (t, tag, kind, anchor) IN \
     (SELECT t, tag, kind, anchor FROM frames WHERE t < ?1 \
      ORDER BY t, tag, kind, anchor LIMIT ?2)";
