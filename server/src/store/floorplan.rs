//! The `floorplan` table: the one uploaded floor plan image of the dashboard and its bounds
//! (`migrations/0002_floorplan.sql`); what is accepted is `crate::floorplan`'s.

use sqlx::Row;

use super::{Store, StoreError};
use crate::floorplan::{Floorplan, ImageType};

impl Store {
    /// The uploaded floor plan, if any.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the query fails, [`StoreError::Decode`] for a stored image
    /// whose type this server does not know.
    pub async fn floorplan(&self) -> Result<Option<Floorplan>, StoreError> {
        let row = sqlx::query(
            "SELECT content_type, image, xmin, ymin, xmax, ymax, updated_t FROM floorplan \
             WHERE id = 1",
        )
        .fetch_optional(&self.pool)
        .await?;
        let Some(r) = row else { return Ok(None) };
        let mime: String = r.try_get(0)?;
        let image_type = ImageType::from_mime(&mime).ok_or_else(|| StoreError::Decode {
            what: "floor plan",
            detail: format!("unknown content type {mime:?}"),
        })?;
        let image: Vec<u8> = r.try_get(1)?;
        Ok(Some(Floorplan {
            image_type,
            image: bytes::Bytes::from(image),
            bounds_m: [r.try_get(2)?, r.try_get(3)?, r.try_get(4)?, r.try_get(5)?],
            updated_t: r.try_get(6)?,
        }))
    }

    /// Stores `fp` as the floor plan, replacing any earlier upload.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the statement fails; the earlier floor plan stays then.
    pub async fn put_floorplan(&self, fp: &Floorplan) -> Result<(), StoreError> {
        let [xmin, ymin, xmax, ymax] = fp.bounds_m;
        sqlx::query(
            "INSERT OR REPLACE INTO floorplan \
             (id, content_type, image, xmin, ymin, xmax, ymax, updated_t) \
             VALUES (1, ?1, ?2, ?3, ?4, ?5, ?6, ?7)",
        )
        .bind(fp.image_type.mime())
        .bind(fp.image.as_ref())
        .bind(xmin)
        .bind(ymin)
        .bind(xmax)
        .bind(ymax)
        .bind(fp.updated_t)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// Deletes the uploaded floor plan; returns whether there was one.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the statement fails.
    pub async fn delete_floorplan(&self) -> Result<bool, StoreError> {
        let done = sqlx::query("DELETE FROM floorplan WHERE id = 1")
            .execute(&self.pool)
            .await?;
        Ok(done.rows_affected() > 0)
    }
}
