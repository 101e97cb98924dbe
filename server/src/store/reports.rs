//! Reports read from the `events` table: the zone visits that overlap a period, for
//! time-in-zone (`belfry_core::zones::zone_time` does the arithmetic).

use belfry_core::zones::VisitSpan;
use belfry_proto::{TagId, ZoneId};
use sqlx::Row;

use super::{Store, StoreError};

impl Store {
    /// Every visit (enter to exit, or still open) of `tag` / `zone` (or all) that overlaps
    /// `(from, to)`: the exits after `from` whose visit began before `to` (the exit's
    /// `duration_s` says when), and the enters before `to` that no exit followed yet. Enters
    /// and exits of a (tag, zone) alternate (the zone engine's invariant), so an enter with
    /// any exit after it is closed.
    ///
    /// # Errors
    /// [`StoreError::Sql`] when a statement fails; [`StoreError::Decode`] on a row this
    /// server did not write (an invalid id).
    pub async fn zone_visits(
        &self,
        from: f64,
        to: f64,
        tag: Option<&str>,
        zone: Option<&str>,
    ) -> Result<Vec<VisitSpan>, StoreError> {
        let filter = |sql: &mut String, alias: &str| {
            if tag.is_some() {
                sql.push_str(&format!(" AND {alias}tag = ?"));
            }
            if zone.is_some() {
                sql.push_str(&format!(" AND {alias}zone = ?"));
            }
        };
        let mut closed = String::from(
            "SELECT tag, zone, t - IFNULL(json_extract(body, '$.duration_s'), 0.0), t \
             FROM events WHERE kind = 'exit' AND t > ? \
             AND t - IFNULL(json_extract(body, '$.duration_s'), 0.0) < ?",
        );
        filter(&mut closed, "");
        let mut open = String::from(
            "SELECT e.tag, e.zone, e.t, NULL FROM events e WHERE e.kind = 'enter' AND e.t < ? \
             AND NOT EXISTS (SELECT 1 FROM events x WHERE x.kind = 'exit' \
             AND x.tag = e.tag AND x.zone = e.zone AND x.t >= e.t)",
        );
        filter(&mut open, "e.");
        let mut out = Vec::new();
        for (sql, binds) in [(closed, vec![from, to]), (open, vec![to])] {
            let mut q = sqlx::query(&sql);
            for b in binds {
                q = q.bind(b);
            }
            if let Some(t) = tag {
                q = q.bind(t);
            }
            if let Some(z) = zone {
                q = q.bind(z);
            }
            for r in q.fetch_all(&self.pool).await? {
                let (tag, zone): (Option<String>, Option<String>) = (r.try_get(0)?, r.try_get(1)?);
                let decode = |what: &str, v: Option<String>| StoreError::Decode {
                    what: "event",
                    detail: format!("{what} {v:?}"),
                };
                let tag = match tag.as_deref().map(TagId::new) {
                    Some(Ok(t)) => t,
                    _ => return Err(decode("tag", tag)),
                };
                let zone = match zone.as_deref().map(ZoneId::new) {
                    Some(Ok(z)) => z,
                    _ => return Err(decode("zone", zone)),
                };
                out.push(VisitSpan {
                    tag,
                    zone,
                    start_t: r.try_get(2)?,
                    end_t: r.try_get(3)?,
                });
            }
        }
        Ok(out)
    }
}
