//! A typed async client of the Belfry HTTP and WebSocket API (`docs/api.md`).
//!
//! Every request and response body is a type of [`belfry_proto::api`], the same types the
//! server serialises, so client and server cannot drift apart. Errors ([`Error`]) carry the
//! server's `{"error": ...}` message. [`Client::stream`] follows the live WebSocket stream,
//! reconnecting with backoff and skipping estimates it has already yielded.
//!
//! `http://` and `https://` base URLs are accepted; with `https://` the stream uses `wss://`.
//! TLS is rustls (ring provider) with the system's trusted roots, plus any CA certificate
//! given to [`ClientBuilder::ca_cert_pem`] (e.g. the CA of a self-signed reverse proxy). A
//! certificate that is not trusted fails with [`Error::Tls`].
//!
//! # Examples
//!
//! List the tags:
//!
//! ```no_run
//! # async fn run() -> Result<(), belfry_client::Error> {
//! let client = belfry_client::Client::builder("http://127.0.0.1:8080")
//!     .token("read-token-123")
//!     .build()?;
//! for tag in client.tags().await? {
//!     println!("{} at ({}, {}) {}", tag.id, tag.x, tag.y, tag.status);
//! }
//! # Ok(())
//! # }
//! ```
//!
//! Follow two tags live over `wss://` behind a reverse proxy with a private CA; the stream
//! survives server restarts and never yields an estimate twice:
//!
//! ```no_run
//! # async fn run() -> Result<(), Box<dyn std::error::Error>> {
//! use futures_util::StreamExt;
//! use std::time::Duration;
//!
//! let client = belfry_client::Client::builder("https://rtls.example.invalid")
//!     .token("read-token-123")
//!     .ca_cert_pem(std::fs::read("proxy-ca.pem")?)
//!     .backoff(belfry_client::Backoff {
//!         initial: Duration::from_millis(100),
//!         max: Duration::from_secs(2),
//!     })
//!     .build()?;
//! let tags = [belfry_proto::TagId::new("R1")?, belfry_proto::TagId::new("R2")?];
//! let mut live = std::pin::pin!(client.stream(&tags));
//! while let Some(estimate) = live.next().await {
//!     let e = estimate?; // only errors retrying cannot fix: token, certificate
//!     println!("{} {:.3} ({:.2}, {:.2}) {}", e.tag, e.t, e.x, e.y, e.status);
//! }
//! # Ok(())
//! # }
//! ```
//!
//! Errors say what went wrong, with the server's message (this one runs: nothing listens on
//! the port):
//!
//! ```
//! use belfry_client::{Client, Error};
//!
//! let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
//! let client = Client::builder(format!("http://127.0.0.1:{port}")).build()?;
//! let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
//! match rt.block_on(client.position("R1")) {
//!     Err(Error::Unreachable(why)) => assert!(why.contains("127.0.0.1")),
//!     Err(Error::NotFound(message)) => println!("no such tag: {message}"),
//!     Err(Error::Unauthorized(message)) => println!("token refused: {message}"),
//!     other => panic!("unexpected {other:?}"),
//! }
//! assert!(matches!(
//!     Client::builder("ftp://example.invalid").build(),
//!     Err(Error::InvalidUrl(_))
//! ));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

mod error;
pub mod registry_csv;
mod stream;
mod tls;
pub mod when;
mod zones;

use std::sync::Arc;
use std::time::Duration;

use belfry_proto::TagId;
use belfry_proto::api::{
    Anchor, ErrorBody, GatewayStatus, GeometryGrid, GeometryPoint, GeometryQuery, GridQuery,
    HealthBody, ImportSummary, NEXT_HEADER, PositionResponse, RegistryEntry, RegistryRow, TagInfo,
    TagSummary, TrackPage, TrackQuery, TrackRow,
};
use belfry_proto::time::When;
use futures_util::Stream;
use reqwest::{Method, RequestBuilder, Response, StatusCode};
use serde::de::DeserializeOwned;

pub use error::Error;
pub use stream::Backoff;

/// Builds a [`Client`]: base URL, token and timeouts.
#[derive(Debug, Clone)]
pub struct ClientBuilder {
    /// The server's base URL, e.g. `http://127.0.0.1:8080` (no trailing path).
    base: String,
    /// The bearer token sent with every request, if any.
    token: Option<String>,
    /// Timeout of a whole request.
    timeout: Duration,
    /// Timeout of establishing a TCP connection.
    connect_timeout: Duration,
    /// Reconnect policy of [`Client::stream`].
    backoff: Backoff,
    /// Extra trusted CA certificates (PEM documents) for `https://` servers.
    ca_certs: Vec<Vec<u8>>,
    /// Whether the system's trusted roots are used too.
    system_roots: bool,
}

impl ClientBuilder {
    /// The bearer token (a read token, or an admin token to change anchors or the tag registry).
    #[must_use]
    pub fn token(mut self, token: impl Into<String>) -> Self {
        self.token = Some(token.into());
        self
    }

    /// Timeout of a whole request (default 10 s).
    #[must_use]
    pub fn timeout(mut self, timeout: Duration) -> Self {
        self.timeout = timeout;
        self
    }

    /// Timeout of establishing a connection (default 5 s).
    #[must_use]
    pub fn connect_timeout(mut self, timeout: Duration) -> Self {
        self.connect_timeout = timeout;
        self
    }

    /// Reconnect policy of [`Client::stream`].
    #[must_use]
    pub fn backoff(mut self, backoff: Backoff) -> Self {
        self.backoff = backoff;
        self
    }

    /// Also trusts the CA certificate(s) of this PEM document (one or more `BEGIN
    /// CERTIFICATE` blocks) for `https://` and `wss://`, besides the system's roots. May be
    /// called more than once. The PEM is checked by [`ClientBuilder::build`].
    ///
    /// # Examples
    ///
    /// ```no_run
    /// let pem = std::fs::read("/etc/belfry/ca.pem").expect("readable CA file");
    /// let client = belfry_client::Client::builder("https://rtls.example.invalid")
    ///     .ca_cert_pem(pem)
    ///     .build()?;
    /// # Ok::<(), belfry_client::Error>(())
    /// ```
    #[must_use]
    pub fn ca_cert_pem(mut self, pem: impl Into<Vec<u8>>) -> Self {
        self.ca_certs.push(pem.into());
        self
    }

    /// Whether the system's trusted root certificates are used (default `true`); with
    /// `false` only the CAs of [`ClientBuilder::ca_cert_pem`] are trusted (certificate
    /// pinning to a private CA).
    #[must_use]
    pub fn system_roots(mut self, use_them: bool) -> Self {
        self.system_roots = use_them;
        self
    }

    /// Builds the client.
    ///
    /// # Errors
    ///
    /// [`Error::InvalidUrl`] if the base URL is not an `http://host[:port]` or
    /// `https://host[:port]` URL, [`Error::Tls`] if a CA certificate given to
    /// [`ClientBuilder::ca_cert_pem`] is not a usable PEM certificate, or
    /// [`Error::Unreachable`] if the HTTP client cannot be set up.
    ///
    /// # Examples
    ///
    /// ```no_run
    /// use std::time::Duration;
    /// let client = belfry_client::Client::builder("http://127.0.0.1:8080")
    ///     .token("read-token-123")
    ///     .timeout(Duration::from_secs(3))
    ///     .build()
    ///     .expect("a valid URL");
    /// ```
    pub fn build(self) -> Result<Client, Error> {
        let base = self.base.trim_end_matches('/').to_owned();
        let url =
            reqwest::Url::parse(&base).map_err(|e| Error::InvalidUrl(format!("{base}: {e}")))?;
        if !matches!(url.scheme(), "http" | "https") || url.host_str().is_none() {
            return Err(Error::InvalidUrl(format!(
                "{base}: expected http://host:port or https://host:port"
            )));
        }
        // The TLS configuration is built only for https (a plain-HTTP client never reads the
        // system's certificate store); the CA PEMs are checked either way.
        let tls = if url.scheme() == "https" {
            Some(tls::client_config(&self.ca_certs, self.system_roots)?)
        } else {
            tls::client_config(&self.ca_certs, false)?;
            None
        };
        let mut http = reqwest::Client::builder()
            .timeout(self.timeout)
            .connect_timeout(self.connect_timeout);
        if let Some(cfg) = &tls {
            http = http.use_preconfigured_tls(rustls::ClientConfig::clone(cfg));
        }
        let http = http
            .build()
            .map_err(|e| Error::Unreachable(e.to_string()))?;
        Ok(Client {
            http,
            base,
            token: self.token,
            backoff: self.backoff,
            tls,
        })
    }
}

/// A client of one Belfry server. Cheap to clone (the connection pool is shared).
#[derive(Debug, Clone)]
pub struct Client {
    /// The HTTP client and its connection pool.
    http: reqwest::Client,
    /// Base URL without a trailing slash.
    base: String,
    /// Bearer token, if any.
    token: Option<String>,
    /// Reconnect policy of the stream.
    backoff: Backoff,
    /// The TLS configuration of `https://` (REST) and `wss://` (stream); `None` for `http://`.
    tls: Option<Arc<rustls::ClientConfig>>,
}

impl Client {
    /// Starts building a client of the server at `base_url` (e.g. `http://127.0.0.1:8080`).
    ///
    /// # Examples
    ///
    /// ```no_run
    /// let client = belfry_client::Client::builder("http://127.0.0.1:8080").build()?;
    /// # Ok::<(), belfry_client::Error>(())
    /// ```
    pub fn builder(base_url: impl Into<String>) -> ClientBuilder {
        ClientBuilder {
            base: base_url.into(),
            token: None,
            timeout: Duration::from_secs(10),
            connect_timeout: Duration::from_secs(5),
            backoff: Backoff::default(),
            ca_certs: Vec::new(),
            system_roots: true,
        }
    }

    /// The base URL, without a trailing slash.
    #[must_use]
    pub fn base_url(&self) -> &str {
        &self.base
    }

    fn request(&self, method: Method, path: &str) -> RequestBuilder {
        let mut req = self.http.request(method, format!("{}{path}", self.base));
        if let Some(t) = &self.token {
            req = req.bearer_auth(t);
        }
        req
    }

    /// Sends `req` and maps a non-success status to an [`Error`] with the server's message.
    async fn send(&self, req: RequestBuilder) -> Result<Response, Error> {
        let resp = req.send().await.map_err(|e| self.transport(e))?;
        if resp.status().is_success() {
            return Ok(resp);
        }
        let status = resp.status();
        let text = resp.text().await.unwrap_or_default();
        let message = serde_json::from_str::<ErrorBody>(&text)
            .map(|b| b.error)
            .unwrap_or_else(|_| {
                if text.is_empty() {
                    status.canonical_reason().unwrap_or("").to_owned()
                } else {
                    text
                }
            });
        Err(Error::from_status(status.as_u16(), message))
    }

    fn transport(&self, e: reqwest::Error) -> Error {
        if let Some(r) = tls::find_rustls_error(&e) {
            tls::handshake_error(&self.base, r)
        } else if e.is_decode() {
            Error::Decode(e.to_string())
        } else {
            Error::Unreachable(format!("{}: {}", self.base, error::chain(&e)))
        }
    }

    async fn get_json<T: DeserializeOwned>(&self, path: &str) -> Result<T, Error> {
        let resp = self.send(self.request(Method::GET, path)).await?;
        resp.json().await.map_err(|e| Error::Decode(e.to_string()))
    }

    /// Every tag with its latest position, sorted by id (`GET /api/v1/tags`).
    ///
    /// # Errors
    ///
    /// Any [`Error`]; [`Error::Unauthorized`] for a missing or unknown token.
    ///
    /// # Examples
    ///
    /// ```no_run
    /// # async fn run(client: belfry_client::Client) -> Result<(), belfry_client::Error> {
    /// let tags = client.tags().await?;
    /// println!("{} tags", tags.len());
    /// # Ok(())
    /// # }
    /// ```
    pub async fn tags(&self) -> Result<Vec<TagSummary>, Error> {
        self.get_json("/api/v1/tags").await
    }

    /// A tag's latest estimate, or its last stored summary (`GET /api/v1/tags/{id}/position`).
    ///
    /// # Errors
    ///
    /// [`Error::NotFound`] for an unknown tag, [`Error::BadRequest`] for an invalid id, or any
    /// other [`Error`].
    ///
    /// # Examples
    ///
    /// ```no_run
    /// # async fn run(client: belfry_client::Client) -> Result<(), belfry_client::Error> {
    /// use belfry_proto::api::PositionResponse;
    /// match client.position("R1").await? {
    ///     PositionResponse::Estimate(e) => println!("{} {} {}", e.t, e.x, e.y),
    ///     PositionResponse::Stored(s) => println!("stored {} {} {}", s.t, s.x, s.y),
    /// }
    /// # Ok(())
    /// # }
    /// ```
    pub async fn position(&self, tag: &str) -> Result<PositionResponse, Error> {
        self.get_json(&format!("/api/v1/tags/{}/position", path_segment(tag)))
            .await
    }

    /// One page of a tag's stored track (`GET /api/v1/tags/{id}/track`, JSON). `after` is the
    /// `next` of the previous page. An unknown tag has an empty track.
    ///
    /// # Errors
    ///
    /// [`Error::BadRequest`] for an invalid id or range, or any other [`Error`].
    ///
    /// # Examples
    ///
    /// ```no_run
    /// # async fn run(client: belfry_client::Client) -> Result<(), belfry_client::Error> {
    /// let page = client.track("R1", None, None, Some(100), None).await?;
    /// println!("{} rows, next {:?}", page.rows.len(), page.next);
    /// # Ok(())
    /// # }
    /// ```
    pub async fn track(
        &self,
        tag: &str,
        from: Option<f64>,
        to: Option<f64>,
        limit: Option<u32>,
        after: Option<f64>,
    ) -> Result<TrackPage, Error> {
        let query = TrackQuery {
            from: from.map(When::At),
            to: to.map(When::At),
            limit,
            after,
            format: None,
        };
        let req = self
            .request(
                Method::GET,
                &format!("/api/v1/tags/{}/track", path_segment(tag)),
            )
            .query(&query);
        let resp = self.send(req).await?;
        let header_next = resp
            .headers()
            .get(NEXT_HEADER)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.parse::<f64>().ok());
        let mut page: TrackPage = resp
            .json()
            .await
            .map_err(|e| Error::Decode(e.to_string()))?;
        if page.next.is_none() {
            page.next = header_next;
        }
        Ok(page)
    }

    /// Every row of a tag's track between `from` and `to`, following the pages (`limit` rows
    /// each) until the last.
    ///
    /// # Examples
    ///
    /// ```no_run
    /// # async fn run(client: belfry_client::Client) -> Result<(), belfry_client::Error> {
    /// use futures_util::TryStreamExt;
    /// let rows = std::pin::pin!(client.track_all("R1", None, None, 1000));
    /// let rows: Vec<_> = rows.try_collect().await?;
    /// println!("{} rows", rows.len());
    /// # Ok(())
    /// # }
    /// ```
    pub fn track_all(
        &self,
        tag: &str,
        from: Option<f64>,
        to: Option<f64>,
        limit: u32,
    ) -> impl Stream<Item = Result<TrackRow, Error>> + Send + 'static {
        use futures_util::StreamExt;
        let client = self.clone();
        let tag = tag.to_owned();
        // State: the cursor of the next page; `None` once the last page was fetched.
        let pages = futures_util::stream::try_unfold(Some(None), move |cursor| {
            let client = client.clone();
            let tag = tag.clone();
            async move {
                let Some(after) = cursor else {
                    return Ok(None);
                };
                let page = client.track(&tag, from, to, Some(limit), after).await?;
                let next = page.next.map(Some);
                Ok::<_, Error>(Some((page.rows, next)))
            }
        });
        pages
            .map(|page| match page {
                Ok(rows) => {
                    futures_util::stream::iter(rows.into_iter().map(Ok).collect::<Vec<_>>())
                }
                Err(e) => futures_util::stream::iter(vec![Err(e)]),
            })
            .flatten()
    }

    /// A tag's registry entry (`GET /api/v1/tags/{id}/info`): its name, kind, group, colour
    /// and metadata.
    ///
    /// # Errors
    ///
    /// [`Error::NotFound`] when the tag has no entry, [`Error::BadRequest`] for an invalid
    /// id, or any other [`Error`].
    ///
    /// # Examples
    ///
    /// ```no_run
    /// # async fn run(client: belfry_client::Client) -> Result<(), belfry_client::Error> {
    /// let e = client.tag_info("F3").await?;
    /// println!("{} is {:?} ({:?})", e.id, e.name, e.kind);
    /// # Ok(())
    /// # }
    /// ```
    pub async fn tag_info(&self, tag: &str) -> Result<RegistryEntry, Error> {
        self.get_json(&format!("/api/v1/tags/{}/info", path_segment(tag)))
            .await
    }

    /// Creates or replaces a tag's registry entry with `info`, all of it: a field left unset
    /// is removed (`PUT /api/v1/tags/{id}/info`; admin token). Returns the entry as stored
    /// and whether it was created (`true`) or replaced.
    ///
    /// # Errors
    ///
    /// [`Error::Refused`] with status 422 and the reason when a field breaks its rule (e.g. a
    /// colour that is not `#rrggbb`; [`TagInfo::validate`] checks the same before sending),
    /// [`Error::Forbidden`] with a read token, [`Error::BadRequest`] for an invalid id, or
    /// any other [`Error`].
    ///
    /// # Examples
    ///
    /// ```no_run
    /// # async fn run(client: belfry_client::Client) -> Result<(), belfry_client::Error> {
    /// use belfry_proto::api::TagInfo;
    /// let info = TagInfo {
    ///     name: Some("Forklift 3".into()),
    ///     kind: Some("robot".into()),
    ///     colour: Some("#ff8800".into()),
    ///     ..TagInfo::default()
    /// };
    /// let (entry, created) = client.put_tag_info("F3", &info).await?;
    /// println!("{} {}", entry.id, if created { "created" } else { "replaced" });
    /// # Ok(())
    /// # }
    /// ```
    pub async fn put_tag_info(
        &self,
        tag: &str,
        info: &TagInfo,
    ) -> Result<(RegistryEntry, bool), Error> {
        let req = self
            .request(
                Method::PUT,
                &format!("/api/v1/tags/{}/info", path_segment(tag)),
            )
            .json(info);
        let resp = self.send(req).await?;
        let created = resp.status() == StatusCode::CREATED;
        let entry = resp
            .json()
            .await
            .map_err(|e| Error::Decode(e.to_string()))?;
        Ok((entry, created))
    }

    /// Deletes a tag's registry entry (`DELETE /api/v1/tags/{id}/info`; admin token). The
    /// tag's track and position stay.
    ///
    /// # Errors
    ///
    /// [`Error::NotFound`] when the tag has no entry, [`Error::Forbidden`] with a read
    /// token, or any other [`Error`].
    ///
    /// # Examples
    ///
    /// ```no_run
    /// # async fn run(client: belfry_client::Client) -> Result<(), belfry_client::Error> {
    /// client.delete_tag_info("F3").await?;
    /// # Ok(())
    /// # }
    /// ```
    pub async fn delete_tag_info(&self, tag: &str) -> Result<(), Error> {
        let req = self.request(
            Method::DELETE,
            &format!("/api/v1/tags/{}/info", path_segment(tag)),
        );
        self.send(req).await.map(drop)
    }

    /// Every registry entry, sorted by tag id, also of tags never seen (`GET
    /// /api/v1/registry`).
    ///
    /// # Errors
    ///
    /// Any [`Error`].
    ///
    /// # Examples
    ///
    /// ```no_run
    /// # async fn run(client: belfry_client::Client) -> Result<(), belfry_client::Error> {
    /// for e in client.registry().await? {
    ///     println!("{} {:?}", e.id, e.name);
    /// }
    /// # Ok(())
    /// # }
    /// ```
    pub async fn registry(&self) -> Result<Vec<RegistryEntry>, Error> {
        self.get_json("/api/v1/registry").await
    }

    /// Creates or replaces the registry entry of every row, all or nothing (`POST
    /// /api/v1/registry`; admin token): at most
    /// [`MAX_IMPORT_ROWS`](belfry_proto::api::MAX_IMPORT_ROWS) rows, each tag once.
    /// Entries of other tags stay.
    ///
    /// # Errors
    ///
    /// [`Error::Refused`] with status 422 naming every refused row (by index from 0, and
    /// tag) when any row breaks a rule; nothing is stored then. [`Error::Forbidden`] with a
    /// read token, or any other [`Error`].
    ///
    /// # Examples
    ///
    /// ```no_run
    /// # async fn run(client: belfry_client::Client) -> Result<(), belfry_client::Error> {
    /// use belfry_proto::TagId;
    /// use belfry_proto::api::{RegistryRow, TagInfo};
    /// let rows = vec![RegistryRow::new(
    ///     TagId::new("F3").unwrap(),
    ///     TagInfo { name: Some("Forklift 3".into()), ..TagInfo::default() },
    /// )];
    /// let s = client.import_registry(&rows).await?;
    /// println!("{} created, {} replaced", s.created, s.replaced);
    /// # Ok(())
    /// # }
    /// ```
    pub async fn import_registry(&self, rows: &[RegistryRow]) -> Result<ImportSummary, Error> {
        let req = self.request(Method::POST, "/api/v1/registry").json(rows);
        let resp = self.send(req).await?;
        resp.json().await.map_err(|e| Error::Decode(e.to_string()))
    }

    /// The anchor layout (`GET /api/v1/anchors`).
    ///
    /// # Errors
    ///
    /// Any [`Error`].
    ///
    /// # Examples
    ///
    /// ```no_run
    /// # async fn run(client: belfry_client::Client) -> Result<(), belfry_client::Error> {
    /// for a in client.anchors().await? {
    ///     println!("{} {:?}", a.id, a.position);
    /// }
    /// # Ok(())
    /// # }
    /// ```
    pub async fn anchors(&self) -> Result<Vec<Anchor>, Error> {
        self.get_json("/api/v1/anchors").await
    }

    /// One anchor (`GET /api/v1/anchors/{id}`).
    ///
    /// # Errors
    ///
    /// [`Error::NotFound`] for an unknown anchor, or any other [`Error`].
    pub async fn anchor(&self, id: &str) -> Result<Anchor, Error> {
        self.get_json(&format!("/api/v1/anchors/{}", path_segment(id)))
            .await
    }

    /// Creates or replaces an anchor, applied at once (`PUT /api/v1/anchors/{id}`; admin
    /// token). Returns the anchor as the server stored it.
    ///
    /// # Errors
    ///
    /// [`Error::Forbidden`] with a read token, [`Error::BadRequest`] for an invalid body, or
    /// any other [`Error`].
    ///
    /// # Examples
    ///
    /// ```no_run
    /// # async fn run(client: belfry_client::Client) -> Result<(), belfry_client::Error> {
    /// use belfry_proto::api::{Anchor, Ranging};
    /// let a: Anchor = serde_json::from_value(serde_json::json!(
    ///     {"id": "A5", "position": [4.5, 9.0, 0.0], "ranging": "css"}
    /// )).unwrap();
    /// client.put_anchor(&a).await?;
    /// # Ok(())
    /// # }
    /// ```
    pub async fn put_anchor(&self, anchor: &Anchor) -> Result<Anchor, Error> {
        let req = self
            .request(
                Method::PUT,
                &format!("/api/v1/anchors/{}", path_segment(anchor.id.as_str())),
            )
            .json(anchor);
        let resp = self.send(req).await?;
        resp.json().await.map_err(|e| Error::Decode(e.to_string()))
    }

    /// Deletes an anchor, applied at once (`DELETE /api/v1/anchors/{id}`; admin token).
    ///
    /// # Errors
    ///
    /// [`Error::NotFound`] for an unknown anchor, [`Error::Forbidden`] with a read token, or
    /// any other [`Error`].
    ///
    /// # Examples
    ///
    /// ```no_run
    /// # async fn run(client: belfry_client::Client) -> Result<(), belfry_client::Error> {
    /// client.delete_anchor("A5").await?;
    /// # Ok(())
    /// # }
    /// ```
    pub async fn delete_anchor(&self, id: &str) -> Result<(), Error> {
        let req = self.request(
            Method::DELETE,
            &format!("/api/v1/anchors/{}", path_segment(id)),
        );
        self.send(req).await.map(drop)
    }

    /// Geometry quality of the layout at a point (`GET /api/v1/geometry?at=x,y,z`).
    ///
    /// # Errors
    ///
    /// Any [`Error`].
    ///
    /// # Examples
    ///
    /// ```no_run
    /// # async fn run(client: belfry_client::Client) -> Result<(), belfry_client::Error> {
    /// let g = client.geometry_at(4.5, 4.5, 0.0).await?;
    /// println!("gdop {} bound {} m", g.gdop, g.max_position_error_m);
    /// # Ok(())
    /// # }
    /// ```
    pub async fn geometry_at(&self, x: f64, y: f64, z: f64) -> Result<GeometryPoint, Error> {
        self.geometry(&GeometryQuery {
            at: format!("{x},{y},{z}"),
            range_error: None,
            dims: None,
        })
        .await
    }

    /// Geometry quality at a point with every option of the endpoint (`GET
    /// /api/v1/geometry?at=x,y,z&range_error=&dims=`).
    ///
    /// # Errors
    ///
    /// [`Error::BadRequest`] for an invalid point, range error or dims;
    /// [`Error::Refused`] with status 422 where the layout cannot be analysed (e.g. the point
    /// is at an anchor); or any other [`Error`].
    ///
    /// # Examples
    ///
    /// ```no_run
    /// # async fn run(client: belfry_client::Client) -> Result<(), belfry_client::Error> {
    /// use belfry_proto::api::GeometryQuery;
    /// let q = GeometryQuery { at: "4.5,4.5,0".into(), range_error: Some(0.3), dims: Some(2) };
    /// let g = client.geometry(&q).await?;
    /// assert_eq!(g.range_error_m, 0.3);
    /// # Ok(())
    /// # }
    /// ```
    pub async fn geometry(&self, query: &GeometryQuery) -> Result<GeometryPoint, Error> {
        let req = self.request(Method::GET, "/api/v1/geometry").query(query);
        let resp = self.send(req).await?;
        resp.json().await.map_err(|e| Error::Decode(e.to_string()))
    }

    /// The geometry bound of the current layout over a grid in a plane (`GET
    /// /api/v1/geometry/grid`): the worst-case position error and GDOP per cell, row-major
    /// from (`xmin`, `ymin`), `None` where the geometry is singular (e.g. at an anchor).
    /// Every field of the query is optional (server defaults: step 0.5 m, the anchors'
    /// bounding box plus 1 m, the tag height); at most 40,000 cells.
    ///
    /// # Errors
    ///
    /// [`Error::BadRequest`] for an invalid step or bounds or too many cells, or any other
    /// [`Error`].
    ///
    /// # Examples
    ///
    /// ```no_run
    /// # async fn run(client: belfry_client::Client) -> Result<(), belfry_client::Error> {
    /// use belfry_proto::api::GridQuery;
    /// let q = GridQuery { step: Some(1.0), bounds: Some("0,0,9,9".into()), ..GridQuery::default() };
    /// let g = client.geometry_grid(&q).await?;
    /// for (i, gdop) in g.gdop.iter().enumerate() {
    ///     let x = g.xmin + (i as u64 % g.nx) as f64 * g.step;
    ///     let y = g.ymin + (i as u64 / g.nx) as f64 * g.step;
    ///     println!("{x},{y},{gdop:?}");
    /// }
    /// # Ok(())
    /// # }
    /// ```
    pub async fn geometry_grid(&self, query: &GridQuery) -> Result<GeometryGrid, Error> {
        let req = self
            .request(Method::GET, "/api/v1/geometry/grid")
            .query(query);
        let resp = self.send(req).await?;
        resp.json().await.map_err(|e| Error::Decode(e.to_string()))
    }

    /// Every configured gateway with its counters (`GET /api/v1/gateways`).
    ///
    /// # Errors
    ///
    /// Any [`Error`].
    ///
    /// # Examples
    ///
    /// ```no_run
    /// # async fn run(client: belfry_client::Client) -> Result<(), belfry_client::Error> {
    /// for g in client.gateways().await? {
    ///     println!("{} {} frames", g.id, g.frames);
    /// }
    /// # Ok(())
    /// # }
    /// ```
    pub async fn gateways(&self) -> Result<Vec<GatewayStatus>, Error> {
        self.get_json("/api/v1/gateways").await
    }

    /// The server's health (`GET /healthz`, no token needed). A degraded server answers 503
    /// with a body; that is returned as `Ok` with `status: degraded`.
    ///
    /// # Errors
    ///
    /// Any [`Error`].
    ///
    /// # Examples
    ///
    /// ```no_run
    /// # async fn run(client: belfry_client::Client) -> Result<(), belfry_client::Error> {
    /// let h = client.health().await?;
    /// println!("{:?}, {} tags", h.status, h.tags);
    /// # Ok(())
    /// # }
    /// ```
    pub async fn health(&self) -> Result<HealthBody, Error> {
        let resp = self
            .request(Method::GET, "/healthz")
            .send()
            .await
            .map_err(|e| self.transport(e))?;
        let status = resp.status();
        if status.is_success() || status == StatusCode::SERVICE_UNAVAILABLE {
            return resp.json().await.map_err(|e| Error::Decode(e.to_string()));
        }
        Err(Error::from_status(status.as_u16(), status.to_string()))
    }

    /// Live estimates of `tags` (all tags when empty) from the WebSocket stream. The stream
    /// reconnects with backoff when the connection drops and, after a reconnect, skips any
    /// estimate of a tag not newer than the last one it yielded for that tag. It ends only
    /// after yielding an error that retrying cannot fix (bad token, bad tag id).
    ///
    /// # Examples
    ///
    /// ```no_run
    /// # async fn run(client: belfry_client::Client) -> Result<(), belfry_client::Error> {
    /// use futures_util::StreamExt;
    /// let tag = belfry_proto::TagId::new("R1").unwrap();
    /// let mut s = std::pin::pin!(client.stream(&[tag]));
    /// while let Some(est) = s.next().await {
    ///     let est = est?;
    ///     println!("{} {} {} {}", est.tag, est.t, est.x, est.y);
    /// }
    /// # Ok(())
    /// # }
    /// ```
    pub fn stream(
        &self,
        tags: &[TagId],
    ) -> impl Stream<Item = Result<belfry_proto::api::Estimate, Error>> + Send + 'static {
        stream::follow(self.clone(), tags.to_vec())
    }

    pub(crate) fn ws_url(&self, tags: &[TagId]) -> String {
        let base = self
            .base
            .replacen("https://", "wss://", 1)
            .replacen("http://", "ws://", 1);
        let mut url = format!("{base}/api/v1/stream");
        if !tags.is_empty() {
            let list: Vec<&str> = tags.iter().map(TagId::as_str).collect();
            url.push_str("?tags=");
            url.push_str(&list.join(","));
        }
        url
    }

    pub(crate) fn token_str(&self) -> Option<&str> {
        self.token.as_deref()
    }

    pub(crate) fn backoff_policy(&self) -> Backoff {
        self.backoff
    }

    pub(crate) fn tls_config(&self) -> Option<Arc<rustls::ClientConfig>> {
        self.tls.clone()
    }
}

/// Percent-encodes what is not an id character, so that an invalid id reaches the server
/// (which answers 400 with a message) instead of changing the path.
fn path_segment(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for b in s.bytes() {
        if b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b':' | b'-') {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn path_segments_escape_non_id_characters() {
        assert_eq!(path_segment("R1.a_b:c-d"), "R1.a_b:c-d");
        assert_eq!(path_segment("bad id/x"), "bad%20id%2Fx");
    }

    #[test]
    fn ws_urls_follow_the_base() {
        let c = Client::builder("http://127.0.0.1:8080/").build().unwrap();
        let tags = [TagId::new("R1").unwrap(), TagId::new("R2").unwrap()];
        assert_eq!(
            c.ws_url(&tags),
            "ws://127.0.0.1:8080/api/v1/stream?tags=R1,R2"
        );
        assert_eq!(c.ws_url(&[]), "ws://127.0.0.1:8080/api/v1/stream");
        let https = Client::builder("https://example.invalid:8443")
            .build()
            .unwrap();
        assert_eq!(
            https.ws_url(&[]),
            "wss://example.invalid:8443/api/v1/stream"
        );
        assert!(matches!(
            Client::builder("ftp://example.invalid").build(),
            Err(Error::InvalidUrl(_))
        ));
        assert!(matches!(
            Client::builder("127.0.0.1:8080").build(),
            Err(Error::InvalidUrl(_))
        ));
    }
}
