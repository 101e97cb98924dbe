//! The OpenAPI document of the HTTP API, served at `GET /api/v1/openapi.json`, and
//! [`Routes`], the router builder that keeps that document and the served routes the same.
//!
//! Every handler carries a `#[utoipa::path(...)]` attribute (path, method, parameters, bodies,
//! responses, security). The resource files add their handlers with [`Routes::route`], which
//! takes the path and the methods from that attribute (the `__path_<handler>` type it
//! generates), so a handler cannot be served anywhere but where it is documented. [`ApiDoc`]
//! lists the documented handlers and the schemas; its tests check that the document's paths
//! and methods are exactly those that [`super::routes`] serves, that exactly the routes behind
//! the authentication layer declare a security requirement, and that the error responses are
//! documented with [`ErrorBody`].
//!
//! The body and query types are `belfry_proto::api`'s (the `openapi` feature derives their
//! schemas). Where a handler serialises a core or server type instead (an estimate, an anchor
//! of the facility, a geometry report), the document shows its `belfry_proto::api` mirror,
//! and the tests of those handlers check that the mirror reads exactly what the type writes.

use std::sync::OnceLock;

use axum::Router;
use axum::handler::Handler;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::{MethodFilter, on};
use belfry_proto::api::{
    AnchorBody, ErrorBody, Fate, GatewayStatus, GeometryGrid, GeometryPoint, HealthBody,
    HealthStatus, PositionMessage, PositionResponse, RangeReport, Ranging, Status, StoreHealthBody,
    StreamMessage, StreamNotice, TagSummary, TrackFormat, TrackPage, TrackRow, TwrFormula,
};
use bytes::Bytes;
use utoipa::OpenApi;
use utoipa::openapi::path::HttpMethod;
use utoipa::openapi::security::{ApiKey, ApiKeyValue, HttpAuthScheme, HttpBuilder, SecurityScheme};

use super::{ApiContext, ApiError, anchors, dashboard, floorplan, geometry, stream, system, tags};

/// Name of the `Authorization: Bearer <token>` security scheme in the document.
pub const BEARER: &str = "bearer";
/// Name of the `?token=` security scheme (the WebSocket) in the document.
pub const QUERY_TOKEN: &str = "token";

/// A router that records what it serves: built only from documented handlers.
pub struct Routes {
    /// The axum routes.
    router: Router<ApiContext>,
    /// `(method, path)` of every route added, methods lower-case as in the document.
    served: Vec<(&'static str, String)>,
}

impl std::fmt::Debug for Routes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Routes")
            .field("served", &self.served)
            .finish_non_exhaustive()
    }
}

impl Default for Routes {
    fn default() -> Self {
        Self::new()
    }
}

impl Routes {
    /// No routes.
    #[must_use]
    pub fn new() -> Self {
        Self {
            router: Router::new(),
            served: Vec::new(),
        }
    }

    /// Serves `handler` at the path and methods of its `#[utoipa::path]` attribute; `doc` is
    /// the `__path_<handler>` type that attribute generates.
    ///
    /// # Panics
    /// Like [`Router::route`], when the route overlaps one already added.
    #[must_use]
    pub fn route<P, H, T>(mut self, _doc: P, handler: H) -> Self
    where
        P: utoipa::Path,
        H: Handler<T, ApiContext>,
        T: 'static,
    {
        let path = P::path();
        let mut filter: Option<MethodFilter> = None;
        for method in P::methods() {
            let (f, name) = method_filter(&method);
            filter = Some(filter.map_or(f, |acc| acc.or(f)));
            self.served.push((name, path.clone()));
        }
        if let Some(filter) = filter {
            self.router = self.router.route(&path, on(filter, handler));
        }
        self
    }

    /// Both sets of routes.
    ///
    /// # Panics
    /// Like [`Router::merge`], when routes overlap.
    #[must_use]
    pub fn merge(mut self, other: Routes) -> Self {
        self.router = self.router.merge(other.router);
        self.served.extend(other.served);
        self
    }

    /// `(method, path)` of every route, methods lower-case (`get`, `put`, ...).
    #[must_use]
    pub fn served(&self) -> &[(&'static str, String)] {
        &self.served
    }

    /// The axum router.
    pub fn into_router(self) -> Router<ApiContext> {
        self.router
    }
}

/// The axum filter and the document's name of a method.
fn method_filter(m: &HttpMethod) -> (MethodFilter, &'static str) {
    match m {
        HttpMethod::Get => (MethodFilter::GET, "get"),
        HttpMethod::Post => (MethodFilter::POST, "post"),
        HttpMethod::Put => (MethodFilter::PUT, "put"),
        HttpMethod::Delete => (MethodFilter::DELETE, "delete"),
        HttpMethod::Options => (MethodFilter::OPTIONS, "options"),
        HttpMethod::Head => (MethodFilter::HEAD, "head"),
        HttpMethod::Patch => (MethodFilter::PATCH, "patch"),
        HttpMethod::Trace => (MethodFilter::TRACE, "trace"),
    }
}

/// The OpenAPI document: every documented handler and the API's schemas.
#[derive(Debug, OpenApi)]
#[openapi(
    info(
        title = "Belfry HTTP API",
        description = "The REST and WebSocket API of belfryd, the Belfry indoor localization \
            server. Times are Unix seconds, lengths metres. With tokens configured (`[auth]`), \
            every `/api` call needs `Authorization: Bearer <token>` (the WebSocket may pass \
            `?token=` instead); read-only tokens may only `GET`. Errors are \
            `{\"error\": \"...\"}` with a fitting status. See docs/api.md."
    ),
    paths(
        tags::list,
        tags::position,
        tags::track,
        anchors::list,
        anchors::one,
        anchors::put,
        anchors::delete,
        geometry::point,
        geometry::grid,
        floorplan::get,
        floorplan::put,
        floorplan::delete,
        stream::upgrade,
        system::gateways,
        system::healthz,
        system::metrics_text,
        openapi_json,
        dashboard::index,
        dashboard::script,
        dashboard::style,
    ),
    components(schemas(
        TagSummary,
        PositionMessage,
        PositionResponse,
        RangeReport,
        Status,
        Fate,
        TrackPage,
        TrackRow,
        TrackFormat,
        StreamMessage,
        StreamNotice,
        AnchorBody,
        Ranging,
        TwrFormula,
        GeometryPoint,
        GeometryGrid,
        GatewayStatus,
        HealthBody,
        HealthStatus,
        StoreHealthBody,
        ErrorBody,
    )),
    modifiers(&SecuritySchemes),
    tags(
        (name = "tags", description = "Tags: latest positions and stored tracks"),
        (name = "anchors", description = "The anchor layout, changed without a restart"),
        (name = "geometry", description = "Geometry quality of the anchor layout"),
        (name = "stream", description = "Live estimates over a WebSocket"),
        (name = "floorplan", description = "The floor plan image under the dashboard's map"),
        (name = "system", description = "Health, metrics, gateways and this document"),
        (name = "dashboard", description = "The web dashboard (no token: the page's own API \
            calls carry it)"),
    )
)]
pub struct ApiDoc;

/// Adds the two security schemes the authentication layer accepts.
#[derive(Debug)]
struct SecuritySchemes;

impl utoipa::Modify for SecuritySchemes {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            BEARER,
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some(
                        "A read token (GET only) or an admin token (everything) from the \
                         facility file's `[auth]` table. Without `[auth]` the API is open.",
                    ))
                    .build(),
            ),
        );
        components.add_security_scheme(
            QUERY_TOKEN,
            SecurityScheme::ApiKey(ApiKey::Query(ApiKeyValue::with_description(
                "token",
                "The same tokens as `?token=`, for clients that cannot set headers (a \
                 browser's WebSocket).",
            ))),
        );
    }
}

/// The router of the document itself (unauthenticated).
pub fn router() -> Routes {
    Routes::new().route(__path_openapi_json, openapi_json)
}

/// The OpenAPI document of this API.
///
/// This document, as JSON. It needs no token.
#[utoipa::path(
    get,
    path = "/api/v1/openapi.json",
    operation_id = "openapi",
    tag = "system",
    responses(
        (status = 200, description = "The OpenAPI 3.1 document", content_type = "application/json",
            body = Object),
        (status = 500, description = "The document could not be serialised", body = ErrorBody),
    )
)]
pub(super) async fn openapi_json() -> Result<Response, ApiError> {
    static JSON: OnceLock<Bytes> = OnceLock::new();
    let bytes = match JSON.get() {
        Some(b) => b.clone(),
        None => {
            let v =
                serde_json::to_vec(&ApiDoc::openapi()).map_err(|e| ApiError::Internal(e.into()))?;
            JSON.get_or_init(|| Bytes::from(v)).clone()
        }
    };
    Ok(([(header::CONTENT_TYPE, "application/json")], bytes).into_response())
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeSet;

    use serde_json::Value;

    use super::*;

    /// Keys of a path item that name operations (OpenAPI 3.1 and 3.2).
    const METHODS: [&str; 9] = [
        "get", "put", "post", "delete", "options", "head", "patch", "trace", "query",
    ];

    fn document() -> Value {
        serde_json::to_value(ApiDoc::openapi()).expect("the document serialises")
    }

    /// `(method, path)` -> operation, for every operation of the document.
    fn operations(doc: &Value) -> Vec<((String, String), Value)> {
        let mut out = Vec::new();
        for (path, item) in doc["paths"].as_object().expect("paths") {
            for (key, op) in item.as_object().expect("path item") {
                assert!(
                    METHODS.contains(&key.as_str())
                        || matches!(key.as_str(), "summary" | "description" | "parameters"),
                    "{path}: unexpected key {key}"
                );
                if METHODS.contains(&key.as_str()) {
                    out.push(((key.clone(), path.clone()), op.clone()));
                }
            }
            assert!(
                item.get("additionalOperations").is_none(),
                "{path}: additionalOperations"
            );
        }
        out
    }

    fn set(routes: &Routes) -> BTreeSet<(String, String)> {
        routes
            .served()
            .iter()
            .map(|(m, p)| ((*m).to_owned(), p.clone()))
            .collect()
    }

    #[test]
    fn the_document_is_openapi_3_json() {
        let text = serde_json::to_string(&ApiDoc::openapi()).unwrap();
        let doc: Value = serde_json::from_str(&text).expect("parses as JSON");
        assert!(
            doc["openapi"].as_str().is_some_and(|v| v.starts_with("3.")),
            "{}",
            doc["openapi"]
        );
        assert_eq!(doc["info"]["title"], "Belfry HTTP API");
        let schemes = &doc["components"]["securitySchemes"];
        assert_eq!(schemes[BEARER]["type"], "http");
        assert_eq!(schemes[BEARER]["scheme"], "bearer");
        assert_eq!(schemes[QUERY_TOKEN]["type"], "apiKey");
        assert_eq!(schemes[QUERY_TOKEN]["in"], "query");
        assert_eq!(schemes[QUERY_TOKEN]["name"], "token");
    }

    /// The document lists exactly what the router serves: a route added with
    /// [`Routes::route`] but left out of [`ApiDoc`]'s `paths(...)`, or a documented handler
    /// that is not routed, fails here (and a route cannot be added without a
    /// `#[utoipa::path]` attribute, which is where its documentation lives).
    #[test]
    fn the_document_lists_exactly_the_served_routes() {
        let (public, api) = super::super::routes();
        let served: BTreeSet<_> = set(&public).union(&set(&api)).cloned().collect();
        let n_served = public.served().len() + api.served().len();
        assert_eq!(served.len(), n_served, "a route is added twice");
        let doc = document();
        let documented: BTreeSet<_> = operations(&doc).into_iter().map(|(k, _)| k).collect();
        assert_eq!(
            documented.difference(&served).collect::<Vec<_>>(),
            Vec::<&(String, String)>::new(),
            "documented but not served"
        );
        assert_eq!(
            served.difference(&documented).collect::<Vec<_>>(),
            Vec::<&(String, String)>::new(),
            "served but not documented"
        );
        // The fixed paths of the design.
        for (m, p) in [
            ("get", "/"),
            ("get", "/api/v1/tags"),
            ("get", "/api/v1/tags/{id}/position"),
            ("get", "/api/v1/tags/{id}/track"),
            ("get", "/api/v1/anchors"),
            ("get", "/api/v1/anchors/{id}"),
            ("put", "/api/v1/anchors/{id}"),
            ("delete", "/api/v1/anchors/{id}"),
            ("get", "/api/v1/stream"),
            ("get", "/healthz"),
            ("get", "/metrics"),
            ("get", "/api/v1/openapi.json"),
        ] {
            assert!(
                served.contains(&(m.to_owned(), p.to_owned())),
                "{m} {p} is not served"
            );
        }
    }

    /// No route is added to an axum `Router` directly anywhere in the server's sources (which
    /// would serve it undocumented): `Routes::route` takes a `__path_<handler>` type, axum's
    /// `route` a string, so a call of `route` on a string literal (also split over lines) is
    /// the tell; `route_service`, `nest` and `nest_service` are never needed. (The patterns
    /// are assembled at run time so that this file does not match itself.)
    #[test]
    fn no_route_bypasses_the_documentation() {
        fn scan(dir: &std::path::Path, found: &mut Vec<String>) {
            let mut entries: Vec<_> = std::fs::read_dir(dir)
                .expect("server sources")
                .map(|e| e.expect("dir entry").path())
                .collect();
            entries.sort();
            for path in entries {
                if path.is_dir() {
                    scan(&path, found);
                    continue;
                }
                if path.extension().is_none_or(|e| e != "rs") {
                    continue;
                }
                let text = std::fs::read_to_string(&path).expect("source");
                let squeezed: String = text.chars().filter(|c| !c.is_whitespace()).collect();
                for tell in ["route(\"", "route_service(", "nest(", "nest_service("] {
                    let tell = format!(".{tell}");
                    if squeezed.contains(&tell) {
                        found.push(format!("{}: {tell}", path.display()));
                    }
                }
            }
        }
        let mut found = Vec::new();
        scan(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src"),
            &mut found,
        );
        assert!(
            found.is_empty(),
            "routes added with axum directly, undocumented: {found:?}; add them with \
             `openapi::Routes::route` and a `#[utoipa::path]` attribute, and list the handler \
             in `ApiDoc`"
        );
    }

    /// Exactly the routes behind the authentication layer declare a security requirement;
    /// they document 401, writes also 403; every 4xx/5xx response is an `ErrorBody` (but a
    /// degraded `/healthz`'s).
    #[test]
    fn security_and_errors_are_documented_as_served() {
        let (public, api) = super::super::routes();
        let (public, api) = (set(&public), set(&api));
        let mut ids = BTreeSet::new();
        for ((method, path), op) in operations(&document()) {
            let what = format!("{method} {path}");
            let id = op["operationId"].as_str().expect("operationId").to_owned();
            assert!(ids.insert(id.clone()), "{what}: operationId {id} twice");
            assert!(
                op["tags"].as_array().is_some_and(|t| !t.is_empty()),
                "{what}: no tag"
            );
            assert!(op["summary"].is_string(), "{what}: no summary");
            let security = op.get("security").and_then(Value::as_array);
            let key = (method.clone(), path.clone());
            let responses = op["responses"].as_object().expect("responses");
            if api.contains(&key) {
                let sec = security.unwrap_or_else(|| panic!("{what}: no security"));
                assert!(
                    sec.iter().any(|s| s.get(BEARER).is_some()),
                    "{what}: no bearer security"
                );
                assert!(responses.contains_key("401"), "{what}: no 401");
                if method != "get" {
                    assert!(responses.contains_key("403"), "{what}: no 403");
                }
            } else {
                assert!(public.contains(&key), "{what}: not served");
                assert!(
                    security.is_none_or(Vec::is_empty),
                    "{what}: public but declares security"
                );
                assert!(!responses.contains_key("401"), "{what}: public but 401");
            }
            for (status, resp) in responses {
                if !(status.starts_with('4') || status.starts_with('5')) {
                    continue;
                }
                // The one exception: a degraded `/healthz` still reports its health.
                let want = if what == "get /healthz" && status == "503" {
                    "#/components/schemas/HealthBody"
                } else {
                    "#/components/schemas/ErrorBody"
                };
                let schema = &resp["content"]["application/json"]["schema"]["$ref"];
                assert_eq!(schema, want, "{what} {status}");
            }
        }
    }

    #[test]
    fn every_referenced_schema_is_defined() {
        let doc = document();
        let text = doc.to_string();
        let schemas = doc["components"]["schemas"].as_object().expect("schemas");
        for part in text.split("\"#/components/schemas/").skip(1) {
            let name = part.split('"').next().unwrap_or_default();
            assert!(
                schemas.contains_key(name),
                "{name} is referenced, not defined"
            );
        }
        for name in ["TagId", "AnchorId", "GatewayId"] {
            assert_eq!(
                schemas[name]["pattern"],
                belfry_proto::api::ID_PATTERN,
                "{name}"
            );
        }
    }
}
