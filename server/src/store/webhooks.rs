//! The `webhook_cursors` table (migration 0007): how far each webhook has delivered the
//! `events` table, which is its outbox, and what its last attempt gave; and the query of the
//! events a webhook still has to send.
//!
//! The cursor's writes go through the writer's own connection, not the pool: SQLite drops a
//! connection's whole page cache when another connection has written the file, and the writer
//! keeps a batch's worth of pages cached from one batch to the next (see the store's module
//! docs). A cursor moves once per delivered event, which would otherwise cost the writer that
//! cache once per event; on its connection it costs a short wait behind a batch instead.

use belfry_proto::api::{Event, EventKind};
use sqlx::Row;

use super::{Store, StoreError};

/// Which events a webhook takes; an empty list takes every value (the facility file's
/// absent key).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WebhookFilter {
    /// These kinds only.
    pub kinds: Vec<EventKind>,
    /// Events of these tags only.
    pub tags: Vec<String>,
    /// Events of these zones only.
    pub zones: Vec<String>,
}

impl WebhookFilter {
    /// ` AND kind IN (?, ..) AND tag IN (..) AND zone IN (..)` for the lists that are set.
    fn sql(&self) -> String {
        let mut sql = String::new();
        for (column, n) in [
            ("kind", self.kinds.len()),
            ("tag", self.tags.len()),
            ("zone", self.zones.len()),
        ] {
            if n > 0 {
                sql.push_str(" AND ");
                sql.push_str(column);
                sql.push_str(" IN (");
                sql.push_str(&vec!["?"; n].join(","));
                sql.push(')');
            }
        }
        sql
    }

    fn bind<'q>(
        &'q self,
        mut q: sqlx::query::Query<'q, sqlx::Sqlite, sqlx::sqlite::SqliteArguments<'q>>,
    ) -> sqlx::query::Query<'q, sqlx::Sqlite, sqlx::sqlite::SqliteArguments<'q>> {
        for k in &self.kinds {
            q = q.bind(k.as_str());
        }
        for t in &self.tags {
            q = q.bind(t.as_str());
        }
        for z in &self.zones {
            q = q.bind(z.as_str());
        }
        q
    }
}

/// One webhook's row of `webhook_cursors`.
#[derive(Debug, Clone, PartialEq)]
pub struct WebhookCursor {
    /// The webhook's id.
    pub webhook: String,
    /// The id of the last event delivered or passed over.
    pub last_event_id: i64,
    /// Events delivered, all time.
    pub delivered: i64,
    /// Failed attempts in a row at the event after the cursor.
    pub attempts: i64,
    /// HTTP status of the last answer.
    pub last_status: Option<i64>,
    /// Why the last attempt failed.
    pub last_error: Option<String>,
    /// When the last attempt was made, Unix seconds.
    pub last_attempt_t: Option<f64>,
    /// When the last delivery succeeded, Unix seconds.
    pub last_success_t: Option<f64>,
}

/// One event a webhook has to send.
#[derive(Debug)]
pub struct PendingEvent {
    /// Its `events.id`: the order of delivery and the `X-Belfry-Delivery` header.
    pub id: i64,
    /// The event, or why its stored row does not decode.
    pub event: Result<Event, StoreError>,
}

/// The events after a cursor that a webhook takes, as one consistent read.
#[derive(Debug)]
pub struct PendingEvents {
    /// Up to the page's limit, in id order.
    pub events: Vec<PendingEvent>,
    /// More events follow the page.
    pub more: bool,
    /// The largest event id stored at the time of the read (0: none). Without `more`, every
    /// event up to it that the filter takes is in `events`, so once those are delivered the
    /// cursor may pass over the rest up to here: the events a filter refuses are then not
    /// scanned again at every poll.
    pub head: i64,
}

const CURSOR_COLUMNS: &str = "webhook, last_event_id, delivered, attempts, last_status, \
     last_error, last_attempt_t, last_success_t";

fn cursor_row(r: &sqlx::sqlite::SqliteRow) -> Result<WebhookCursor, sqlx::Error> {
    Ok(WebhookCursor {
        webhook: r.try_get(0)?,
        last_event_id: r.try_get(1)?,
        delivered: r.try_get(2)?,
        attempts: r.try_get(3)?,
        last_status: r.try_get(4)?,
        last_error: r.try_get(5)?,
        last_attempt_t: r.try_get(6)?,
        last_success_t: r.try_get(7)?,
    })
}

/// The `meta` key of the database's id in webhook deliveries (`X-Belfry-Database`).
const META_DATABASE_ID: &str = "webhook_database_id";

impl Store {
    /// The id this database gives its webhook deliveries, stored on first use as `fresh`
    /// (a random value from the caller). Event ids count from 1 in every database, so a
    /// receiver that de-duplicates by event id across a fresh database would drop its events
    /// as repeats; with this id beside the event id it does not.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the statements fail.
    pub async fn webhook_database_id(&self, fresh: &str) -> Result<String, StoreError> {
        self.check_file()?;
        sqlx::query("INSERT OR IGNORE INTO meta (key, value) VALUES (?, ?)")
            .bind(META_DATABASE_ID)
            .bind(fresh)
            .execute(&self.writer)
            .await?;
        Ok(sqlx::query_scalar("SELECT value FROM meta WHERE key = ?")
            .bind(META_DATABASE_ID)
            .fetch_one(&self.writer)
            .await?)
    }

    /// The cursors of `webhooks`, creating those seen for the first time at the last event
    /// stored now (a new webhook gets what happens from now on, not the history). Call it
    /// before events can be stored (before the server listens), so that the first events a
    /// new webhook is meant to get are not stored before its cursor exists.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the transaction fails.
    pub async fn init_webhook_cursors(
        &self,
        webhooks: &[&str],
        t: f64,
    ) -> Result<Vec<WebhookCursor>, StoreError> {
        self.check_file()?;
        let mut tx = self.writer.begin_with("BEGIN IMMEDIATE").await?;
        for id in webhooks {
            sqlx::query(
                "INSERT OR IGNORE INTO webhook_cursors (webhook, last_event_id, created_t) \
                 VALUES (?, (SELECT COALESCE(MAX(id), 0) FROM events), ?)",
            )
            .bind(*id)
            .bind(t)
            .execute(&mut *tx)
            .await?;
        }
        let mut out = Vec::with_capacity(webhooks.len());
        for id in webhooks {
            let row = sqlx::query(&format!(
                "SELECT {CURSOR_COLUMNS} FROM webhook_cursors WHERE webhook = ?"
            ))
            .bind(*id)
            .fetch_one(&mut *tx)
            .await?;
            out.push(cursor_row(&row)?);
        }
        tx.commit().await?;
        Ok(out)
    }

    /// One webhook's cursor, if it has one.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the query fails.
    pub async fn webhook_cursor(&self, webhook: &str) -> Result<Option<WebhookCursor>, StoreError> {
        let row = sqlx::query(&format!(
            "SELECT {CURSOR_COLUMNS} FROM webhook_cursors WHERE webhook = ?"
        ))
        .bind(webhook)
        .fetch_optional(&self.pool)
        .await?;
        Ok(row.as_ref().map(cursor_row).transpose()?)
    }

    /// Up to `limit` events after `after` that `filter` takes, in id order, and the head of
    /// the table, read in one transaction (one snapshot: an event committed between the two
    /// reads cannot be passed over unseen).
    ///
    /// Event ids are given out by the one writer as it inserts (`AUTOINCREMENT`: never
    /// reused), so every event a later read can see has an id above `head`.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when a query fails. A row that does not decode is returned as
    /// such, so the caller can pass over it instead of stopping at it.
    pub async fn webhook_pending(
        &self,
        filter: &WebhookFilter,
        after: i64,
        limit: u32,
    ) -> Result<PendingEvents, StoreError> {
        let limit = limit.max(1);
        let sql = format!(
            "SELECT id, body FROM events WHERE id > ?{} ORDER BY id LIMIT ?",
            filter.sql()
        );
        let mut tx = self.pool.begin().await?;
        let rows = filter
            .bind(sqlx::query(&sql).bind(after))
            .bind(i64::from(limit) + 1)
            .fetch_all(&mut *tx)
            .await?;
        let head: i64 = sqlx::query_scalar("SELECT COALESCE(MAX(id), 0) FROM events")
            .fetch_one(&mut *tx)
            .await?;
        tx.commit().await?;
        let more = rows.len() > limit as usize;
        let mut events = Vec::with_capacity(rows.len().min(limit as usize));
        for r in rows.iter().take(limit as usize) {
            let id: i64 = r.try_get(0)?;
            let body: &str = r.try_get(1)?;
            let event = serde_json::from_str(body).map_err(|e| StoreError::Decode {
                what: "event",
                detail: format!("{id}: {e}"),
            });
            events.push(PendingEvent { id, event });
        }
        Ok(PendingEvents { events, more, head })
    }

    /// How many events after `after` `filter` takes: a webhook's backlog.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the query fails.
    pub async fn webhook_backlog(
        &self,
        filter: &WebhookFilter,
        after: i64,
    ) -> Result<u64, StoreError> {
        let sql = format!("SELECT COUNT(*) FROM events WHERE id > ?{}", filter.sql());
        let n: i64 = filter
            .bind(sqlx::query(&sql).bind(after))
            .fetch_one(&self.pool)
            .await?
            .try_get(0)?;
        Ok(u64::try_from(n).unwrap_or(0))
    }

    /// Records that `event_id` was delivered (answered `status`, a 2xx) at `t`: the cursor
    /// moves to it and the failure count starts again.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when the statement fails, [`StoreError::Replaced`] when the
    /// database file is gone.
    pub async fn webhook_delivered(
        &self,
        webhook: &str,
        event_id: i64,
        status: u16,
        t: f64,
    ) -> Result<(), StoreError> {
        self.check_file()?;
        sqlx::query(
            "UPDATE webhook_cursors SET last_event_id = MAX(last_event_id, ?), \
             delivered = delivered + 1, attempts = 0, last_status = ?, last_error = NULL, \
             last_attempt_t = ?, last_success_t = ? WHERE webhook = ?",
        )
        .bind(event_id)
        .bind(i64::from(status))
        .bind(t)
        .bind(t)
        .bind(webhook)
        .execute(&self.writer)
        .await?;
        Ok(())
    }

    /// Records a failed attempt at the event after the cursor (the cursor stays): the
    /// `attempts` in a row so far, the status if the receiver answered, and why.
    ///
    /// # Errors
    /// As [`Store::webhook_delivered`].
    pub async fn webhook_failed(
        &self,
        webhook: &str,
        attempts: u32,
        status: Option<u16>,
        error: &str,
        t: f64,
    ) -> Result<(), StoreError> {
        self.check_file()?;
        sqlx::query(
            "UPDATE webhook_cursors SET attempts = ?, last_status = ?, last_error = ?, \
             last_attempt_t = ? WHERE webhook = ?",
        )
        .bind(i64::from(attempts))
        .bind(status.map(i64::from))
        .bind(error)
        .bind(t)
        .bind(webhook)
        .execute(&self.writer)
        .await?;
        Ok(())
    }

    /// Moves the cursor over events the webhook does not send (refused by its filter, or
    /// rows that do not decode), up to `event_id`; never back.
    ///
    /// # Errors
    /// As [`Store::webhook_delivered`].
    pub async fn webhook_pass(&self, webhook: &str, event_id: i64) -> Result<(), StoreError> {
        self.check_file()?;
        sqlx::query(
            "UPDATE webhook_cursors SET last_event_id = MAX(last_event_id, ?) WHERE webhook = ?",
        )
        .bind(event_id)
        .bind(webhook)
        .execute(&self.writer)
        .await?;
        Ok(())
    }
}
