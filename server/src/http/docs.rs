//! `GET /docs`: the API's documentation for people, Swagger UI over the served OpenAPI
//! document (`/api/v1/openapi.json`), embedded in the binary so that it works on a closed
//! network: nothing is fetched from another host.
//!
//! The Swagger UI files in `docs/` are `swagger-ui-dist` 5.32.0 from the npm registry,
//! unchanged but for the style sheet's source-map comment; Apache-2.0, its `LICENSE`,
//! `NOTICE` and the bundle's third-party notices (`swagger-ui-bundle.js.LICENSE.txt`) are
//! beside them. The page and its initialiser (`index.html`, `init.js`) are ours. To update:
//! `npm pack swagger-ui-dist@VERSION` and copy the same files.

use axum::response::Response;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::ApiContext;

/// The page.
const INDEX_HTML: &str = include_str!("docs/index.html");
/// Its initialiser: the document's URL and the options.
const INIT_JS: &str = include_str!("docs/init.js");
/// Swagger UI's bundle.
const BUNDLE_JS: &str = include_str!("docs/swagger-ui-bundle.js");
/// Swagger UI's style sheet.
const CSS: &str = include_str!("docs/swagger-ui.css");

/// Same origin only. Swagger UI (React) sets `style` attributes and draws icons from `data:`
/// URLs, hence `'unsafe-inline'` for styles (not for scripts) and `data:` images.
const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self' 'unsafe-inline'; \
    img-src 'self' data:; font-src 'self' data:; connect-src 'self'; base-uri 'none'; \
    form-action 'self'; frame-ancestors 'none'";

/// The unauthenticated routes of the docs page.
pub fn router() -> OpenApiRouter<ApiContext> {
    OpenApiRouter::default()
        .routes(routes!(page))
        .routes(routes!(init))
        .routes(routes!(bundle))
        .routes(routes!(style))
}

fn asset(content_type: &'static str, body: &'static str, cache: &'static str) -> Response {
    super::static_asset(content_type, body, cache, CSP)
}

/// The API documentation.
///
/// Swagger UI over this document (`/api/v1/openapi.json`), served from the binary. Needs no
/// token; "Authorize" takes one for "Try it out".
#[utoipa::path(
    get,
    path = "/docs",
    operation_id = "docs",
    tag = "system",
    responses(
        (status = 200, description = "The page", body = String, content_type = "text/html; charset=utf-8"),
    )
)]
pub(super) async fn page() -> Response {
    asset("text/html; charset=utf-8", INDEX_HTML, "no-cache")
}

/// The docs page's initialiser.
#[utoipa::path(
    get,
    path = "/docs/init.js",
    operation_id = "docs_init",
    tag = "system",
    responses(
        (status = 200, description = "The script", body = String, content_type = "text/javascript; charset=utf-8"),
    )
)]
pub(super) async fn init() -> Response {
    asset("text/javascript; charset=utf-8", INIT_JS, "no-cache")
}

/// Swagger UI's script.
#[utoipa::path(
    get,
    path = "/docs/swagger-ui-bundle.js",
    operation_id = "docs_bundle",
    tag = "system",
    responses(
        (status = 200, description = "The script", body = String, content_type = "text/javascript; charset=utf-8"),
    )
)]
pub(super) async fn bundle() -> Response {
    // Changes only with the binary's version of Swagger UI: a day in the cache.
    asset("text/javascript; charset=utf-8", BUNDLE_JS, "max-age=86400")
}

/// Swagger UI's style sheet.
#[utoipa::path(
    get,
    path = "/docs/swagger-ui.css",
    operation_id = "docs_style",
    tag = "system",
    responses(
        (status = 200, description = "The style sheet", body = String, content_type = "text/css; charset=utf-8"),
    )
)]
pub(super) async fn style() -> Response {
    asset("text/css; charset=utf-8", CSS, "max-age=86400")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The page loads only its own assets, which point Swagger UI at the served document
    /// and at no validator; the vendored files are Swagger UI's, with their licence.
    #[test]
    fn the_page_is_self_contained() {
        for asset in [
            "/docs/swagger-ui.css",
            "/docs/swagger-ui-bundle.js",
            "/docs/init.js",
        ] {
            assert!(INDEX_HTML.contains(asset), "{asset}");
        }
        assert!(!INDEX_HTML.contains("http"), "no other host: {INDEX_HTML}");
        assert!(INIT_JS.contains(r#"url: "/api/v1/openapi.json""#));
        assert!(INIT_JS.contains("validatorUrl: null"));
        assert!(BUNDLE_JS.contains("SwaggerUIBundle"));
        assert!(!CSS.contains("sourceMappingURL"));
        assert!(include_str!("docs/LICENSE").contains("Apache License"));
    }
}
