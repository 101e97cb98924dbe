//! The HTTP and WebSocket API (axum).
//!
//! One router per resource file (`tags`, `registry`, `anchors`, `geometry`, `floorplan`, `stream`,
//! `system`, `openapi`, and `dashboard`, the web page at `/`), merged here with the
//! authentication layer; the state is one [`ApiContext`]. Each handler is
//! documented with `#[utoipa::path]` and added to its file's `utoipa-axum` [`OpenApiRouter`]
//! with `routes!`, which serves it where its documentation says; [`router`] builds the
//! OpenAPI document (`/api/v1/openapi.json`) from the same routers, so the two cannot
//! disagree. Bodies and query strings are `belfry_proto::api` types. Errors are
//! an [`ApiError`] that maps to a status and a JSON body `{"error": "..."}` (`ErrorBody`);
//! internal details are logged, never sent.
//! Request input is validated by the handlers (and axum's extractor rejections are turned into
//! the same JSON form), so bad input gets a clear 4xx, never a 500.

use std::collections::HashMap;
use std::sync::Arc;

use axum::Router;
use axum::extract::{FromRequestParts, Request, State};
use axum::http::{Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use belfry_core::config::{AuthConfig, Facility};
use belfry_proto::GatewayId;
use belfry_proto::api::ErrorBody;
use metrics_exporter_prometheus::PrometheusHandle;
use tokio_util::sync::CancellationToken;

use crate::ingest::GatewayCounters;
use crate::pipeline::Pipeline;
use crate::store::{Store, StoreHealth};
use utoipa_axum::router::OpenApiRouter;

/// A static asset embedded in the binary (the dashboard's, the docs page's): its content
/// type, cache policy and content security policy, and `nosniff`.
fn static_asset(
    content_type: &'static str,
    body: &'static str,
    cache: &'static str,
    csp: &'static str,
) -> Response {
    use axum::http::HeaderValue;
    let mut resp = body.into_response();
    let h = resp.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static(cache));
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(csp),
    );
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    resp
}

pub mod anchors;
pub mod dashboard;
mod docs;
pub mod floorplan;
pub mod geometry;
pub mod openapi;
pub mod registry;
pub mod reports;
pub mod serve;
pub mod stream;
pub mod system;
pub mod tags;
pub mod zones;

/// Everything a handler may need.
#[derive(Clone)]
pub struct ApiContext {
    /// The running pipeline (latest view, stream, layout).
    pub pipeline: Pipeline,
    /// The database.
    pub store: Store,
    /// Whether the store writer is keeping up.
    pub store_health: Arc<StoreHealth>,
    /// The facility as currently configured; the anchors API changes it. The mutex makes
    /// anchor changes one at a time (validate, store, publish the layout).
    pub facility: Arc<tokio::sync::Mutex<Facility>>,
    /// Tokens; `None`: the API is open.
    pub auth: Option<Arc<AuthConfig>>,
    /// Renders `/metrics`.
    pub metrics: PrometheusHandle,
    /// Per-gateway counters from ingest.
    pub gateways: Arc<HashMap<GatewayId, Arc<GatewayCounters>>>,
    /// Server shutdown, handed to each WebSocket.
    pub cancel: CancellationToken,
    /// The facility file's floor plan, read at start-up; an uploaded one wins over it.
    pub configured_floorplan: Option<Arc<crate::floorplan::Floorplan>>,
    /// The frame journal's state (its write errors, for `/healthz`).
    pub journal: Arc<crate::journal::JournalState>,
    /// The store queue (its depth, for `/healthz`).
    pub store_queue: tokio::sync::mpsc::Sender<crate::store::WriteItem>,
    /// Who may open the stream, and how many at once.
    pub ws_policy: Arc<stream::WsPolicy>,
    /// `server.request_timeout_s`.
    pub request_timeout: std::time::Duration,
}

impl std::fmt::Debug for ApiContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ApiContext").finish_non_exhaustive()
    }
}

/// An API error: a status and a message for the client.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// 400.
    #[error("{0}")]
    BadRequest(String),
    /// 401.
    #[error("{0}")]
    Unauthorized(&'static str),
    /// 403.
    #[error("{0}")]
    Forbidden(&'static str),
    /// 404.
    #[error("{0}")]
    NotFound(String),
    /// 409: the change conflicts with the facility's state (e.g. deleting its last anchor).
    #[error("{0}")]
    Conflict(String),
    /// 413: a body over the route's size limit.
    #[error("{0}")]
    TooLarge(String),
    /// 415: a body of a media type the route does not take.
    #[error("{0}")]
    UnsupportedMediaType(String),
    /// 422: well-formed but invalid content.
    #[error("{0}")]
    Invalid(String),
    /// 500; the detail is logged, the client gets a generic message.
    #[error("internal error")]
    Internal(#[source] anyhow::Error),
    /// 503.
    #[error("{0}")]
    Unavailable(String),
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = match &self {
            ApiError::BadRequest(_) => StatusCode::BAD_REQUEST,
            ApiError::Unauthorized(_) => StatusCode::UNAUTHORIZED,
            ApiError::Forbidden(_) => StatusCode::FORBIDDEN,
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
            ApiError::Conflict(_) => StatusCode::CONFLICT,
            ApiError::TooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::Invalid(_) => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::Internal(e) => {
                tracing::error!(error = ?e, "request failed");
                StatusCode::INTERNAL_SERVER_ERROR
            }
            ApiError::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
        };
        json_error(status, &self.to_string())
    }
}

impl From<crate::store::StoreError> for ApiError {
    fn from(e: crate::store::StoreError) -> Self {
        // A database locked by another process past the busy timeout (a backup, an
        // operator's `sqlite3` shell) is temporary: 503, try again; anything else is ours.
        if let crate::store::StoreError::Sql(sqlx::Error::Database(d)) = &e
            && matches!(d.code().as_deref(), Some("5" | "6" | "517"))
        {
            return ApiError::Unavailable(
                "the database is locked by another process; try again".to_owned(),
            );
        }
        ApiError::Internal(e.into())
    }
}

/// A JSON error response: `{"error": "..."}`.
pub fn json_error(status: StatusCode, message: &str) -> Response {
    (status, axum::Json(ErrorBody::new(message))).into_response()
}

/// Every route the server serves, in two groups: `public` (no authentication: `/healthz`,
/// `/metrics`, the OpenAPI document, the dashboard page and its assets, which hold no data:
/// the page's own API calls carry the token) and `api` (behind the token check). Each group
/// carries its routes' part of the OpenAPI document.
#[must_use]
pub fn routes() -> (OpenApiRouter<ApiContext>, OpenApiRouter<ApiContext>) {
    let public = system::router()
        .merge(openapi::router())
        .merge(dashboard::router())
        .merge(docs::router());
    let api = tags::router()
        .merge(registry::router())
        .merge(anchors::router())
        .merge(zones::router())
        .merge(reports::router())
        .merge(geometry::router())
        .merge(floorplan::router())
        .merge(stream::router())
        .merge(system::api_router());
    (public, api)
}

/// The whole application router, with the OpenAPI document of exactly its routes.
pub fn router(ctx: ApiContext) -> Router {
    let (public, api) = routes();
    let (public, public_doc) = public.split_for_parts();
    let (api, api_doc) = api.split_for_parts();
    let doc = openapi::document([public_doc, api_doc]);
    let api = api.route_layer(axum::middleware::from_fn_with_state(
        ctx.clone(),
        authenticate,
    ));
    Router::new()
        .merge(public)
        .merge(api)
        .fallback(|| async { json_error(StatusCode::NOT_FOUND, "no such path") })
        .layer(axum::middleware::from_fn_with_state(
            ctx.request_timeout,
            request_timeout,
        ))
        .layer(openapi::Served::extension(doc))
        // axum answers a wrong method with an empty 405; every error here is JSON.
        .layer(axum::middleware::map_response(json_405))
        .layer(axum::middleware::from_fn(request_size))
        .layer(
            tower_http::trace::TraceLayer::new_for_http().make_span_with(
                |req: &axum::http::Request<axum::body::Body>| {
                    // tower-http's default span logs the whole URI, `?token=` included.
                    tracing::debug_span!(
                        "request",
                        method = %req.method(),
                        uri = %redacted_uri(req.uri()),
                        version = ?req.version(),
                    )
                },
            ),
        )
        .with_state(ctx)
}

/// The longest URI (path and query) a request may have, bytes: far beyond any query of the
/// API, and below hyper's own limit (64 KiB), past which hyper answers 414 without a body.
pub const MAX_URI_BYTES: usize = 16 * 1024;

/// The most header bytes (names and values) a request may carry.
pub const MAX_HEADER_BYTES: usize = 32 * 1024;

/// Refuses an oversized URI (414) or header block (431) with a JSON error before routing.
async fn request_size(req: axum::extract::Request, next: axum::middleware::Next) -> Response {
    let uri_len = req.uri().path_and_query().map_or(0, |pq| pq.as_str().len());
    if uri_len > MAX_URI_BYTES {
        return json_error(
            StatusCode::URI_TOO_LONG,
            &format!("the URI is {uri_len} bytes; at most {MAX_URI_BYTES}"),
        );
    }
    let header_len: usize = req
        .headers()
        .iter()
        .map(|(k, v)| k.as_str().len() + v.len())
        .sum();
    if header_len > MAX_HEADER_BYTES {
        return json_error(
            StatusCode::REQUEST_HEADER_FIELDS_TOO_LARGE,
            &format!("the headers are {header_len} bytes; at most {MAX_HEADER_BYTES}"),
        );
    }
    next.run(req).await
}

/// Answers a read (`GET`, `HEAD`) with 503 and a JSON error when its handler has not produced
/// the response's head within `server.request_timeout_s` (waiting behind a change that waits
/// for a locked database, a query far too large). A body streamed after the head (an
/// export, the WebSocket after its upgrade) is not cut. Changes are not cut either: dropped
/// half-way, a change could reach the database and not the running server; they are bounded
/// by the store's busy timeout instead.
async fn request_timeout(
    State(limit): State<std::time::Duration>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    if !matches!(
        *req.method(),
        axum::http::Method::GET | axum::http::Method::HEAD
    ) {
        return next.run(req).await;
    }
    match tokio::time::timeout(limit, next.run(req)).await {
        Ok(response) => response,
        Err(_) => {
            metrics::counter!(crate::metrics::HTTP_REQUEST_TIMEOUTS_TOTAL).increment(1);
            json_error(
                StatusCode::SERVICE_UNAVAILABLE,
                &format!(
                    "the request took longer than {} s (server.request_timeout_s); try again, or ask for less",
                    limit.as_secs_f64()
                ),
            )
        }
    }
}

/// The token a request carries: the `Authorization: Bearer` header, else `?token=`.
pub(crate) fn request_token(
    headers: &axum::http::HeaderMap,
    uri: &axum::http::Uri,
) -> Option<String> {
    let header_token = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .map(str::to_owned);
    header_token.or_else(|| {
        uri.query().and_then(|q| {
            q.split('&')
                .filter_map(|kv| kv.split_once('='))
                .find(|(k, _)| *k == "token")
                .map(|(_, v)| v.to_owned())
        })
    })
}

/// The URI as logged: the value of every `token` query parameter replaced by `REDACTED`, so
/// that no token reaches a log at any level (the `Authorization` header is never logged).
#[must_use]
pub fn redacted_uri(uri: &axum::http::Uri) -> String {
    let Some(query) = uri.query() else {
        return uri.path().to_owned();
    };
    let pairs: Vec<String> = query
        .split('&')
        .map(|pair| {
            let (name, _) = pair.split_once('=').unwrap_or((pair, ""));
            // Percent-decoding is not needed for the name: `token` has no escapes, and an
            // escaped spelling (`%74oken`) is not the parameter the server reads either.
            if name == "token" {
                "token=REDACTED".to_owned()
            } else {
                pair.to_owned()
            }
        })
        .collect();
    format!("{}?{}", uri.path(), pairs.join("&"))
}

/// Turns axum's empty 405 into the JSON error form, keeping its `Allow` header.
async fn json_405(resp: Response) -> Response {
    if resp.status() != StatusCode::METHOD_NOT_ALLOWED
        || resp.headers().contains_key(header::CONTENT_TYPE)
    {
        return resp;
    }
    let mut json = json_error(
        StatusCode::METHOD_NOT_ALLOWED,
        "method not allowed on this path",
    );
    if let Some(allow) = resp.headers().get(header::ALLOW).cloned() {
        json.headers_mut().insert(header::ALLOW, allow);
    }
    json
}

/// Which tokens a request carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// May read.
    Read,
    /// May read and change.
    Admin,
}

/// The response header of every authenticated `/api` answer that says what the request's
/// token may do: `read`, `admin`, or `open` (no `[auth]`: anyone may change anything). The
/// dashboard shows its editing controls (zones) only when it may use them, without a probing
/// write that a read token would see refused.
pub const ACCESS_HEADER: &str = "x-belfry-access";

impl Access {
    /// The value of [`ACCESS_HEADER`].
    fn header_value(self) -> axum::http::HeaderValue {
        axum::http::HeaderValue::from_static(match self {
            Access::Read => "read",
            Access::Admin => "admin",
        })
    }
}

/// Bearer-token authentication for `/api`: read-only tokens may `GET`, admin tokens may do
/// anything. The WebSocket may pass the token as `?token=` (browsers cannot set headers on a
/// WebSocket). Tokens are compared in constant time. The answer says what the token may do
/// ([`ACCESS_HEADER`]).
async fn authenticate(State(ctx): State<ApiContext>, req: Request, next: Next) -> Response {
    let Some(auth) = &ctx.auth else {
        let mut resp = next.run(req).await;
        resp.headers_mut()
            .insert(ACCESS_HEADER, axum::http::HeaderValue::from_static("open"));
        return resp;
    };
    let Some(token) = request_token(req.headers(), req.uri()) else {
        return refuse(
            req,
            ApiError::Unauthorized("missing bearer token (Authorization: Bearer <token>)"),
        )
        .await;
    };
    let presented = token_digest(&token);
    let access = if auth
        .admin_tokens
        .iter()
        .any(|t| token_matches(t, &presented))
    {
        Access::Admin
    } else if auth
        .read_tokens
        .iter()
        .any(|t| token_matches(t, &presented))
    {
        Access::Read
    } else {
        return refuse(req, ApiError::Unauthorized("invalid token")).await;
    };
    let writes = !matches!(*req.method(), Method::GET | Method::HEAD | Method::OPTIONS);
    if writes && access != Access::Admin {
        let mut resp = refuse(req, ApiError::Forbidden("this token may only read")).await;
        resp.headers_mut()
            .insert(ACCESS_HEADER, access.header_value());
        return resp;
    }
    let mut resp = next.run(req).await;
    resp.headers_mut()
        .insert(ACCESS_HEADER, access.header_value());
    resp
}

/// The most of a refused request's body read before answering, bytes.
const REFUSED_BODY_DRAIN_BYTES: usize = 64 * 1024;

/// Answers a request refused before its handler with `error`, after reading a small body to
/// its end: answered with the body unread, the connection is closed under a client still
/// writing it, which sees a broken pipe instead of the 401/403 (seen with `ureq` under
/// load). A larger body, or one that takes more than a second, is not read: anyone may send
/// a refused request.
async fn refuse(req: Request, error: ApiError) -> Response {
    let drain = axum::body::to_bytes(req.into_body(), REFUSED_BODY_DRAIN_BYTES);
    let _ = tokio::time::timeout(std::time::Duration::from_secs(1), drain).await;
    error.into_response()
}

/// SHA-256 of a token.
fn token_digest(token: &str) -> [u8; 32] {
    use sha2::Digest;
    sha2::Sha256::digest(token.as_bytes()).into()
}

/// Whether a configured token (plain, or `sha256:` and the hex digest of the token, so that
/// the facility file need not hold the secret) matches the presented token's digest.
/// Digests are compared in constant time (`subtle`), and comparing digests also hides the
/// configured token's length.
fn token_matches(configured: &str, presented: &[u8; 32]) -> bool {
    use subtle::ConstantTimeEq;
    let want = match configured.strip_prefix("sha256:") {
        Some(hex_digest) => {
            let mut d = [0u8; 32];
            // Validated at load (64 hex digits); a malformed one matches nothing.
            if hex::decode_to_slice(hex_digest, &mut d).is_err() {
                return false;
            }
            d
        }
        None => token_digest(configured),
    };
    bool::from(want.ct_eq(presented))
}

/// Whether `text` has the form of `pattern` (one of `belfry_proto::api`'s `*_PATTERN`s, which
/// the OpenAPI document states for the parameter), so that what the document forbids is
/// refused and not merely what fails to parse (`1e400`, `inf`, a tab).
fn has_form(text: &str, pattern: &'static str) -> bool {
    use std::sync::LazyLock;
    static FORMS: LazyLock<[(&str, regex::Regex); 2]> = LazyLock::new(|| {
        [
            belfry_proto::api::POINT_PATTERN,
            belfry_proto::api::BOUNDS_PATTERN,
        ]
        .map(|p| (p, regex::Regex::new(p).expect("the API's patterns compile")))
    });
    FORMS
        .iter()
        .find(|(p, _)| *p == pattern)
        .is_some_and(|(_, re)| re.is_match(text))
}

/// A 400 naming the parameter `what` and its `form` (`X,Y,Z`) unless `text` has the form of
/// `pattern` (see [`has_form`]).
pub(crate) fn check_form(
    text: &str,
    pattern: &'static str,
    form: &str,
    what: &str,
) -> Result<(), ApiError> {
    if has_form(text, pattern) {
        Ok(())
    } else {
        Err(ApiError::BadRequest(format!(
            "`{what}`: expected {form}, decimal numbers, got {text:?}"
        )))
    }
}

/// `Query<T>` whose rejection is a JSON 400.
#[derive(Debug)]
pub struct Query<T>(pub T);

impl<T, S> FromRequestParts<S> for Query<T>
where
    T: serde::de::DeserializeOwned,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        state: &S,
    ) -> Result<Self, ApiError> {
        axum::extract::Query::<T>::from_request_parts(parts, state)
            .await
            .map(|q| Query(q.0))
            .map_err(|e| ApiError::BadRequest(e.body_text()))
    }
}

/// `Path<T>` whose rejection is a JSON 400.
#[derive(Debug)]
pub struct Path<T>(pub T);

impl<T, S> FromRequestParts<S> for Path<T>
where
    T: serde::de::DeserializeOwned + Send,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        state: &S,
    ) -> Result<Self, ApiError> {
        axum::extract::Path::<T>::from_request_parts(parts, state)
            .await
            .map(|p| Path(p.0))
            .map_err(|e| ApiError::BadRequest(e.body_text()))
    }
}

#[cfg(test)]
mod token_tests {
    use super::{token_digest, token_matches};

    #[test]
    fn plain_and_hashed_tokens_match_only_their_token() {
        let presented = token_digest("read-token-123");
        assert!(token_matches("read-token-123", &presented));
        // `printf %s read-token-123 | sha256sum`, computed independently of this code.
        let hashed = "sha256:5ab9450db49b9e40af821c3bbc1080fb4dd00454f57e8fe1da6f7ab89ad943a0";
        assert_eq!(
            hex::encode(presented),
            hashed.strip_prefix("sha256:").unwrap()
        );
        assert!(token_matches(hashed, &presented));
        assert!(token_matches(
            &hashed.to_uppercase().replace("SHA256:", "sha256:"),
            &presented
        ));
        assert!(!token_matches(hashed, &token_digest("read-token-124")));
        assert!(!token_matches("read-token-12", &presented));
        assert!(!token_matches("sha256:zz", &presented));
        // The digest itself is not a token.
        assert!(!token_matches(hashed, &token_digest(hashed)));
    }
}

#[cfg(test)]
mod redaction_tests {
    use super::redacted_uri;

    #[test]
    fn every_token_parameter_is_redacted_and_nothing_else() {
        let cases = [
            ("/api/v1/stream", "/api/v1/stream"),
            (
                "/api/v1/stream?token=s3cret",
                "/api/v1/stream?token=REDACTED",
            ),
            (
                "/api/v1/tags/R1/track?from=1&token=s3cret&limit=5&token=again",
                "/api/v1/tags/R1/track?from=1&token=REDACTED&limit=5&token=REDACTED",
            ),
            ("/x?token", "/x?token=REDACTED"),
            ("/x?tokens=kept&mytoken=kept", "/x?tokens=kept&mytoken=kept"),
        ];
        for (uri, want) in cases {
            let uri: axum::http::Uri = uri.parse().unwrap();
            assert_eq!(redacted_uri(&uri), want);
        }
    }
}

#[cfg(test)]
mod form_tests {
    use belfry_proto::api::{BOUNDS_PATTERN, POINT_PATTERN};
    use belfry_proto::time::{WHEN_PATTERN, When};
    use belfry_proto::{Bounds, Point3};
    use proptest::prelude::*;

    use super::has_form;

    #[test]
    fn the_forms_take_decimals_and_nothing_else() {
        for ok in [
            "1,2,3",
            " 1, 2.5,-3",
            "+1.,.5,-0",
            "1e5,-2.5E-07,3e+99",
            "4.5,4.5,0",
        ] {
            assert!(has_form(ok, POINT_PATTERN), "{ok}");
        }
        for bad in [
            "",
            "1,2",
            "1,2,3,4",
            "1,2,inf",
            "NaN,1,2",
            "1e400,0,0",
            "1,\t2,3",
            "1,2,3\n",
            "0x1,2,3",
            "1,,3",
            "1 2,3,4",
        ] {
            assert!(!has_form(bad, POINT_PATTERN), "{bad:?}");
        }
        assert!(has_form("0,0,9,9", BOUNDS_PATTERN));
        assert!(!has_form("0,0,9", BOUNDS_PATTERN));
    }

    // Generated from the patterns themselves (without their anchors): every text the
    // document allows is one the server's parsers take, so a valid request is never refused
    // for its spelling (`1e400` would be: the digit counts are what keep it out).
    proptest! {
        #[test]
        fn what_has_the_form_parses(
            point in proptest::string::string_regex(&POINT_PATTERN[1..POINT_PATTERN.len() - 1]).unwrap(),
            bounds in proptest::string::string_regex(&BOUNDS_PATTERN[1..BOUNDS_PATTERN.len() - 1]).unwrap(),
        ) {
            prop_assert!(has_form(&point, POINT_PATTERN));
            prop_assert!(point.parse::<Point3>().is_ok(), "{point:?}");
            prop_assert!(has_form(&bounds, BOUNDS_PATTERN));
            prop_assert!(Bounds::parse_unordered(&bounds).is_ok(), "{bounds:?}");
        }

        /// A time parameter's pattern and `When::parse` are the same language: every text
        /// of the pattern parses (to a finite time), and a text near the forms (made of
        /// their characters) parses exactly when the pattern matches it.
        #[test]
        fn the_time_pattern_is_what_parses(
            good in proptest::string::string_regex(&WHEN_PATTERN[1..WHEN_PATTERN.len() - 1]).unwrap(),
            near in proptest::string::string_regex("[-+ .0-9eEsmhdwTZ:now]{0,30}").unwrap(),
            date in proptest::string::string_regex("(19|20|21|22)[0-9]{2}-[0-1][0-9]-[0-3][0-9](T[0-2][0-9]:[0-6][0-9]:[0-6][0-9](\\.[0-9]{0,10})?(Z|[+-][0-2][0-9]:[0-6][0-9]))?").unwrap(),
        ) {
            let re = regex::Regex::new(WHEN_PATTERN).unwrap();
            let parsed = When::parse(&good);
            prop_assert!(parsed.is_ok(), "{good:?}");
            prop_assert!(parsed.unwrap().resolve(1.8e9).is_finite(), "{good:?}");
            for text in [&near, &date] {
                prop_assert_eq!(re.is_match(text), When::parse(text).is_ok(), "{:?}", text);
            }
        }
    }

    /// The edges of the time forms, each on the same side for the pattern and the parser.
    #[test]
    fn the_time_pattern_and_parser_agree_on_the_edges() {
        let re = regex::Regex::new(WHEN_PATTERN).unwrap();
        for text in [
            "now",
            " now ",
            "Now",
            "today",
            "yesterday",
            "-15m",
            "-1.5h",
            "-.5d",
            "-1.d",
            "-m",
            "-1e3m",
            "1e400",
            "1e99",
            "-0",
            "+.5",
            "1.",
            ".",
            "2026-12-15",
            "2026-02-29",
            "2028-02-29",
            "2000-02-29",
            "2100-02-29",
            "1969-12-31",
            "1970-01-01",
            "2199-12-31",
            "2200-01-01",
            "2026-12-15T20:00:00Z",
            "2026-12-15T20:00:00.123456789+01:00",
            "2026-12-15T20:00:00.1234567890Z",
            "2026-12-15T23:59:60Z",
            "2026-12-15T20:00:00",
            "2026-12-15T20:00:00+23:59",
            "2026-12-15T20:00:00+24:00",
            "2026-04-31",
            "2026-06-30",
            "2026-12-15T20:00:00z",
            "2026-12-15 20:00:00Z",
            "",
        ] {
            assert_eq!(re.is_match(text), When::parse(text).is_ok(), "{text:?}");
        }
    }
}
