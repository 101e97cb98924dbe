//! `GET /`: the web dashboard, a page of hand-written HTML, CSS and JavaScript embedded in the
//! binary (no build step, no third-party code, nothing fetched from other hosts).
//!
//! This module owns serving the four files in `dashboard/`; what the page shows and how it
//! computes anchor health, link fates, uncertainty ellipses and zone counts is written in
//! `docs/dashboard.md`, in `dashboard/app.js` and in `dashboard/zones.js`. The page and its assets need no token: they
//! hold no data, and the page's own API calls carry the token (from `?token=` or a prompt).
//! A strict Content-Security-Policy keeps the page to its own origin, so it works on a
//! closed network and an injected script from elsewhere cannot run.

use axum::response::Response;

use utoipa_axum::router::OpenApiRouter;

use super::ApiContext;
use utoipa_axum::routes;

/// The page.
const INDEX_HTML: &str = include_str!("dashboard/index.html");
/// Its script.
const APP_JS: &str = include_str!("dashboard/app.js");
/// Its zones layer, zone editing and events panel (a second script, created by the first).
const ZONES_JS: &str = include_str!("dashboard/zones.js");
/// Its tag layer on a canvas (a third script, created by the first).
const MAP_JS: &str = include_str!("dashboard/map.js");
/// Its style sheet.
const APP_CSS: &str = include_str!("dashboard/app.css");

/// Same origin only; `blob:` for the floor plan (fetched with the token, shown from a blob
/// URL) and `data:` for the geometry heat map (drawn on a canvas, shown as an image).
const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self'; \
    img-src 'self' blob: data:; connect-src 'self'; base-uri 'none'; form-action 'self'; \
    frame-ancestors 'none'";

/// The unauthenticated routes of the dashboard.
pub fn router() -> OpenApiRouter<ApiContext> {
    OpenApiRouter::default()
        .routes(routes!(index))
        .routes(routes!(script))
        .routes(routes!(zones_script))
        .routes(routes!(map_script))
        .routes(routes!(style))
}

fn asset(content_type: &'static str, body: &'static str) -> Response {
    // The assets change with the binary: revalidate rather than run an old script against
    // a new API.
    super::static_asset(content_type, body, "no-cache", CSP)
}

/// The dashboard.
///
/// The web dashboard: live floor map, anchor and link quality, tag list, gateway health and
/// history playback (docs/dashboard.md). Needs no token; pass it as `/?token=<token>` or
/// enter it when the page asks.
#[utoipa::path(
    get,
    path = "/",
    operation_id = "dashboard",
    tag = "dashboard",
    responses(
        (status = 200, description = "The page", body = String, content_type = "text/html; charset=utf-8"),
    )
)]
pub(super) async fn index() -> Response {
    asset("text/html; charset=utf-8", INDEX_HTML)
}

/// The dashboard's script.
#[utoipa::path(
    get,
    path = "/dashboard/app.js",
    operation_id = "dashboard_script",
    tag = "dashboard",
    responses(
        (status = 200, description = "The script", body = String,
            content_type = "text/javascript; charset=utf-8"),
    )
)]
pub(super) async fn script() -> Response {
    asset("text/javascript; charset=utf-8", APP_JS)
}

/// The dashboard's zones and events script.
#[utoipa::path(
    get,
    path = "/dashboard/zones.js",
    operation_id = "dashboard_zones_script",
    tag = "dashboard",
    responses(
        (status = 200, description = "The script", body = String,
            content_type = "text/javascript; charset=utf-8"),
    )
)]
pub(super) async fn zones_script() -> Response {
    asset("text/javascript; charset=utf-8", ZONES_JS)
}

/// The dashboard's map script: the tag layer, drawn on a canvas.
#[utoipa::path(
    get,
    path = "/dashboard/map.js",
    operation_id = "dashboard_map_script",
    tag = "dashboard",
    responses(
        (status = 200, description = "The script", body = String,
            content_type = "text/javascript; charset=utf-8"),
    )
)]
pub(super) async fn map_script() -> Response {
    asset("text/javascript; charset=utf-8", MAP_JS)
}

/// The dashboard's style sheet.
#[utoipa::path(
    get,
    path = "/dashboard/app.css",
    operation_id = "dashboard_style",
    tag = "dashboard",
    responses(
        (status = 200, description = "The style sheet", body = String,
            content_type = "text/css; charset=utf-8"),
    )
)]
pub(super) async fn style() -> Response {
    asset("text/css; charset=utf-8", APP_CSS)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The page loads only its own four assets, from the paths served here, and nothing from
    /// another host (the dashboard must work on a closed network).
    #[test]
    fn the_page_refers_only_to_its_own_assets() {
        assert!(INDEX_HTML.contains("src=\"/dashboard/app.js\""));
        assert!(INDEX_HTML.contains("src=\"/dashboard/zones.js\""));
        assert!(INDEX_HTML.contains("src=\"/dashboard/map.js\""));
        assert!(INDEX_HTML.contains("href=\"/dashboard/app.css\""));
        for text in [INDEX_HTML, APP_JS, ZONES_JS, MAP_JS, APP_CSS] {
            for remote in ["http://", "https://", "//cdn", "@import"] {
                let hits: Vec<_> = text
                    .match_indices(remote)
                    .map(|(i, _)| &text[i..(i + 60).min(text.len())])
                    // The SVG namespace is a name, not a fetch.
                    .filter(|s| !s.starts_with("http://www.w3.org/2000/svg"))
                    .collect();
                assert!(hits.is_empty(), "remote reference: {hits:?}");
            }
        }
    }
}
