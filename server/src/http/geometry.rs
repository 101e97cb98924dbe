//! `/api/v1/geometry`: the geometry quality of the current anchor layout (the `belfryd plan`
//! computation), at one point or as a floor grid for the dashboard's heat map.

use axum::extract::State;
use axum::routing::get;
use axum::{Json, Router};
use serde::{Deserialize, Serialize};

use super::{ApiContext, ApiError, Query};
use crate::tools::plan::{PointReport, Setup};

/// Grid points one request may ask for.
pub const MAX_API_GRID_POINTS: usize = 40_000;

/// The router of this resource.
pub fn router() -> Router<ApiContext> {
    Router::new()
        .route("/api/v1/geometry", get(point))
        .route("/api/v1/geometry/grid", get(grid))
}

fn numbers<const N: usize>(s: &str, what: &str) -> Result<[f64; N], ApiError> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| {
            ApiError::BadRequest(format!("`{what}` must be {N} comma-separated numbers"))
        })?;
    let arr: [f64; N] = v.try_into().map_err(|_| {
        ApiError::BadRequest(format!("`{what}` must be {N} comma-separated numbers"))
    })?;
    if arr.iter().any(|x| !x.is_finite()) {
        return Err(ApiError::BadRequest(format!("`{what}` must be finite")));
    }
    Ok(arr)
}

/// Query of `/geometry`.
#[derive(Debug, Deserialize)]
pub struct PointQuery {
    /// `x,y,z` in metres.
    pub at: String,
    /// Worst-case range error, metres (default: the largest of the anchors').
    pub range_error: Option<f64>,
    /// 2 or 3 (default: the facility's).
    pub dims: Option<u8>,
}

async fn setup(
    ctx: &ApiContext,
    range_error: Option<f64>,
    dims: Option<u8>,
) -> Result<Setup, ApiError> {
    if range_error.is_some_and(|e| !(e.is_finite() && e > 0.0)) {
        return Err(ApiError::BadRequest(
            "`range_error` must be a positive number".into(),
        ));
    }
    if dims.is_some_and(|d| d != 2 && d != 3) {
        return Err(ApiError::BadRequest("`dims` must be 2 or 3".into()));
    }
    let facility = ctx.facility.lock().await.clone();
    Setup::new(&facility, range_error, dims).map_err(|e| ApiError::Invalid(e.to_string()))
}

async fn point(
    State(ctx): State<ApiContext>,
    Query(q): Query<PointQuery>,
) -> Result<Json<PointReport>, ApiError> {
    let at = numbers::<3>(&q.at, "at")?;
    let s = setup(&ctx, q.range_error, q.dims).await?;
    s.report(at)
        .map(Json)
        .map_err(|e| ApiError::Invalid(format!("{e:#}")))
}

/// Query of `/geometry/grid`.
#[derive(Debug, Deserialize)]
pub struct GridQuery {
    /// Spacing, metres (default 0.5).
    pub step: Option<f64>,
    /// Height, metres (default: the tag height).
    pub z: Option<f64>,
    /// `xmin,ymin,xmax,ymax` (default: the anchors' box plus 1 m).
    pub bounds: Option<String>,
    /// Worst-case range error, metres.
    pub range_error: Option<f64>,
}

/// A grid of the error bound, row-major from (`xmin`, `ymin`).
#[derive(Debug, Serialize)]
pub struct GridResponse {
    /// First column's x.
    pub xmin: f64,
    /// First row's y.
    pub ymin: f64,
    /// Spacing.
    pub step: f64,
    /// Columns.
    pub nx: usize,
    /// Rows.
    pub ny: usize,
    /// Height.
    pub z: f64,
    /// The range error assumed.
    pub range_error_m: f64,
    /// Worst-case position error per cell (null: singular geometry).
    pub max_position_error_m: Vec<Option<f64>>,
    /// GDOP per cell.
    pub gdop: Vec<Option<f64>>,
}

async fn grid(
    State(ctx): State<ApiContext>,
    Query(q): Query<GridQuery>,
) -> Result<Json<GridResponse>, ApiError> {
    let s = setup(&ctx, q.range_error, None).await?;
    let bounds = match &q.bounds {
        Some(b) => numbers::<4>(b, "bounds")?,
        None => s.default_bounds(),
    };
    let step = q.step.unwrap_or(0.5);
    let z = match q.z {
        Some(z) => z,
        None => ctx.facility.lock().await.tracking.tag_height_m,
    };
    let (w, h) = (bounds[2] - bounds[0], bounds[3] - bounds[1]);
    if !(step.is_finite() && step > 0.0) || w < 0.0 || h < 0.0 {
        return Err(ApiError::BadRequest(
            "`step` must be positive and `bounds` ordered".into(),
        ));
    }
    if (w / step + 1.0) * (h / step + 1.0) > MAX_API_GRID_POINTS as f64 {
        return Err(ApiError::BadRequest(format!(
            "the grid would exceed {MAX_API_GRID_POINTS} points: use a larger step"
        )));
    }
    let range_error_m = s.range_error_m();
    // Up to 40,000 SVDs: off the async workers.
    let g = tokio::task::spawn_blocking(move || s.grid(bounds, step, z))
        .await
        .map_err(|e| ApiError::Internal(e.into()))?
        .map_err(|e| ApiError::BadRequest(format!("{e:#}")))?;
    Ok(Json(GridResponse {
        xmin: g.xmin,
        ymin: g.ymin,
        step: g.step,
        nx: g.nx,
        ny: g.ny,
        z: g.z,
        range_error_m,
        max_position_error_m: g
            .cells
            .iter()
            .map(|c| c.as_ref().map(|g| g.max_position_error_m))
            .collect(),
        gdop: g.cells.iter().map(|c| c.as_ref().map(|g| g.gdop)).collect(),
    }))
}
