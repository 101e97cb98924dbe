//! The zones, their events and the reports over them: `/api/v1/zones`, `/api/v1/events`,
//! `/api/v1/reports/zone-time`, as methods of [`Client`].

use belfry_proto::api::{EventPage, EventQuery, Zone, ZoneBody, ZoneTimeQuery, ZoneTimeReport};
use reqwest::{Method, StatusCode};

use crate::{Client, Error, path_segment};

impl Client {
    /// Every zone (`GET /api/v1/zones`).
    ///
    /// # Errors
    ///
    /// Any [`Error`].
    ///
    /// # Examples
    ///
    /// ```no_run
    /// # async fn run(client: belfry_client::Client) -> Result<(), belfry_client::Error> {
    /// for z in client.zones().await? {
    ///     println!("{} {} ({} vertices)", z.id, z.name, z.polygon.len());
    /// }
    /// # Ok(())
    /// # }
    /// ```
    pub async fn zones(&self) -> Result<Vec<Zone>, Error> {
        self.get_json("/api/v1/zones").await
    }

    /// Creates or replaces the zone `id` (`PUT /api/v1/zones/{id}`; admin token). Returns
    /// the zone as stored and whether it was created (`true`) or replaced.
    ///
    /// # Errors
    ///
    /// [`Error::Refused`] with status 422 and the reason for a polygon that is not simple or
    /// too small, [`Error::BadRequest`] for an invalid id or an `id` other than `id`,
    /// [`Error::Forbidden`] with a read token, or any other [`Error`].
    ///
    /// # Examples
    ///
    /// ```no_run
    /// # async fn run(client: belfry_client::Client) -> Result<(), belfry_client::Error> {
    /// let body: belfry_proto::api::ZoneBody = serde_json::from_value(serde_json::json!({
    ///     "name": "Loading dock", "polygon": [[0, 0], [4, 0], [4, 3], [0, 3]], "dwell_s": 60
    /// })).unwrap();
    /// let (zone, created) = client.put_zone("dock", &body).await?;
    /// println!("{} {}", zone.id, if created { "created" } else { "replaced" });
    /// # Ok(())
    /// # }
    /// ```
    pub async fn put_zone(&self, id: &str, body: &ZoneBody) -> Result<(Zone, bool), Error> {
        let req = self
            .request(Method::PUT, &format!("/api/v1/zones/{}", path_segment(id)))
            .json(body);
        let resp = self.send(req).await?;
        let created = resp.status() == StatusCode::CREATED;
        let zone = resp
            .json()
            .await
            .map_err(|e| Error::Decode(e.to_string()))?;
        Ok((zone, created))
    }

    /// Deletes the zone `id` (`DELETE /api/v1/zones/{id}`; admin token): the tags inside
    /// get an `exit`; its past events stay.
    ///
    /// # Errors
    ///
    /// [`Error::NotFound`] for an unknown zone, [`Error::Forbidden`] with a read token, or
    /// any other [`Error`].
    pub async fn delete_zone(&self, id: &str) -> Result<(), Error> {
        let req = self.request(
            Method::DELETE,
            &format!("/api/v1/zones/{}", path_segment(id)),
        );
        self.send(req).await.map(drop)
    }

    /// One page of events (`GET /api/v1/events`); pass the page's `next` as `after` in
    /// `query` for the next one.
    ///
    /// # Errors
    ///
    /// [`Error::BadRequest`] for an invalid id, kind or range, or any other [`Error`].
    ///
    /// # Examples
    ///
    /// ```no_run
    /// # async fn run(client: belfry_client::Client) -> Result<(), belfry_client::Error> {
    /// use belfry_proto::api::EventQuery;
    /// let q = EventQuery { zone: Some("dock".into()), ..EventQuery::default() };
    /// let page = client.events(&q).await?;
    /// println!("{} events, next {:?}", page.events.len(), page.next);
    /// # Ok(())
    /// # }
    /// ```
    pub async fn events(&self, query: &EventQuery) -> Result<EventPage, Error> {
        let req = self.request(Method::GET, "/api/v1/events").query(query);
        let resp = self.send(req).await?;
        resp.json().await.map_err(|e| Error::Decode(e.to_string()))
    }

    /// Time in zone over a period (`GET /api/v1/reports/zone-time`) as JSON (the query's
    /// `format` is ignored: [`Client::zone_time_csv`] has the CSV).
    ///
    /// # Errors
    ///
    /// [`Error::BadRequest`] for an invalid id or range, or any other [`Error`].
    pub async fn zone_time(&self, query: &ZoneTimeQuery) -> Result<ZoneTimeReport, Error> {
        let query = ZoneTimeQuery {
            format: None,
            ..query.clone()
        };
        let req = self
            .request(Method::GET, "/api/v1/reports/zone-time")
            .query(&query);
        let resp = self.send(req).await?;
        resp.json().await.map_err(|e| Error::Decode(e.to_string()))
    }

    /// [`Client::zone_time`] as the server's CSV text.
    ///
    /// # Errors
    ///
    /// As [`Client::zone_time`].
    pub async fn zone_time_csv(&self, query: &ZoneTimeQuery) -> Result<String, Error> {
        let query = ZoneTimeQuery {
            format: Some(belfry_proto::api::ReportFormat::Csv),
            ..query.clone()
        };
        let req = self
            .request(Method::GET, "/api/v1/reports/zone-time")
            .query(&query);
        let resp = self.send(req).await?;
        resp.text().await.map_err(|e| Error::Decode(e.to_string()))
    }
}
