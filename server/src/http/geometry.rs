//! `/api/v1/geometry`: the geometry quality of the current anchor layout (the `belfryd plan`
//! computation), at one point or as a floor grid for the dashboard's heat map.
//!
//! The computation is core's [`Planner`], the same as `belfryd plan`'s; the answers are
//! `belfry_proto::api` types: a [`GeometryPoint`] is what `belfryd plan --at .. --json`
//! prints, a [`GeometryGrid`] the error bound and GDOP per cell.

use axum::Json;
use axum::extract::State;
use belfry_core::geometry::Planner;
use belfry_proto::api::{
    BOUNDS_PATTERN, ErrorBody, GeometryGrid, GeometryPoint, GeometryQuery, GridQuery, POINT_PATTERN,
};
use belfry_proto::{Bounds, Point3};

use super::{ApiContext, ApiError, Query, check_form};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

/// Grid points one request may ask for.
pub const MAX_API_GRID_POINTS: usize = 40_000;

/// The router of this resource.
pub fn router() -> OpenApiRouter<ApiContext> {
    OpenApiRouter::default()
        .routes(routes!(point))
        .routes(routes!(grid))
}

/// A query parameter in its text form (`at`, `bounds`): a 400 naming it.
fn parse<T>(text: &str, what: &str) -> Result<T, ApiError>
where
    T: std::str::FromStr<Err = belfry_proto::GeomParseError>,
{
    text.parse()
        .map_err(|e| ApiError::BadRequest(format!("`{what}`: {e}")))
}

async fn setup(
    ctx: &ApiContext,
    range_error: Option<f64>,
    dims: Option<u8>,
) -> Result<Planner, ApiError> {
    if range_error.is_some_and(|e| !(e.is_finite() && e > 0.0)) {
        return Err(ApiError::BadRequest(
            "`range_error` must be a positive number".into(),
        ));
    }
    if dims.is_some_and(|d| d != 2 && d != 3) {
        return Err(ApiError::BadRequest("`dims` must be 2 or 3".into()));
    }
    let facility = ctx.facility.lock().await.clone();
    Planner::new(&facility, range_error, dims).map_err(|e| ApiError::Invalid(e.to_string()))
}

/// The geometry at one point.
///
/// The geometry quality of the current anchor layout at `at` (the `belfryd plan --at`
/// computation): singular values, the worst-case position error for the range error,
/// sensitivity, GDOP and the Cramer-Rao bound.
#[utoipa::path(
    get,
    path = "/api/v1/geometry",
    operation_id = "geometry_point",
    tag = "geometry",
    security(("bearer" = [])),
    params(GeometryQuery),
    responses(
        (status = 200, description = "The geometry at the point", body = GeometryPoint),
        (status = 400, description = "`at` not of its pattern, `range_error` not a positive \
            number, `dims` neither 2 nor 3, or a parameter of the wrong type", body = ErrorBody),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 422, description = "The layout cannot be analysed there (too few anchors, \
            singular geometry)", body = ErrorBody),
    )
)]
async fn point(
    State(ctx): State<ApiContext>,
    Query(q): Query<GeometryQuery>,
) -> Result<Json<GeometryPoint>, ApiError> {
    check_form(&q.at, POINT_PATTERN, Point3::FORM, "at")?;
    let at: Point3 = parse(&q.at, "at")?;
    let s = setup(&ctx, q.range_error, q.dims).await?;
    s.report(at.to_array())
        .map(Json)
        .map_err(|e| ApiError::Invalid(e.to_string()))
}

/// The geometry bound over a grid.
///
/// The worst-case position error and GDOP of the current layout at every point of a grid in
/// the plane at height `z`, for heat maps; at most 40,000 points.
#[utoipa::path(
    get,
    path = "/api/v1/geometry/grid",
    operation_id = "geometry_grid",
    tag = "geometry",
    security(("bearer" = [])),
    params(GridQuery),
    responses(
        (status = 200, description = "The grid, row-major from (xmin, ymin)", body = GeometryGrid),
        (status = 400, description = "`bounds` not of its pattern or not ordered, `step` or \
            `range_error` not a positive number, `z` not a finite number, a parameter of the \
            wrong type, or more than 40,000 points", body = ErrorBody),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 422, description = "The layout cannot be analysed (too few anchors)",
            body = ErrorBody),
        (status = 500, description = "The computation failed", body = ErrorBody),
    )
)]
async fn grid(
    State(ctx): State<ApiContext>,
    Query(q): Query<GridQuery>,
) -> Result<Json<GeometryGrid>, ApiError> {
    let s = setup(&ctx, q.range_error, None).await?;
    let bounds = match &q.bounds {
        Some(b) => {
            check_form(b, BOUNDS_PATTERN, Bounds::FORM, "bounds")?;
            parse::<Bounds>(b, "bounds")?
        }
        None => s.default_bounds(),
    };
    let step = q.step.unwrap_or(0.5);
    let z = match q.z {
        // `inf` and `NaN` parse as numbers, but are none in the document (nor in JSON).
        Some(z) if !z.is_finite() => {
            return Err(ApiError::BadRequest("`z` must be a finite number".into()));
        }
        Some(z) => z,
        None => ctx.facility.lock().await.tracking.tag_height_m,
    };
    let (w, h) = (bounds.width_m(), bounds.height_m());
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
        .map_err(|e| ApiError::BadRequest(e.to_string()))?;
    Ok(Json(GeometryGrid {
        xmin: g.xmin,
        ymin: g.ymin,
        step: g.step,
        nx: g.nx as u64,
        ny: g.ny as u64,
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

#[cfg(test)]
mod tests {
    use belfry_core::config::Facility;

    use super::*;

    /// The endpoint's `GeometryPoint` reads back exactly, also at the facility origin (no
    /// sensitivity: `null`).
    #[test]
    fn point_bodies_round_trip() {
        // css-floor with its first anchor moved off the origin.
        let text = include_str!("../../../scenarios/css-floor.toml").replacen(
            "[0.0, 0.0, 0.0]",
            "[-1.0, -1.0, 0.0]",
            1,
        );
        let facility = Facility::from_toml(&text).unwrap();
        let setup = Planner::new(&facility, None, None).unwrap();
        let origin = setup.report([0.0, 0.0, 0.0]).unwrap();
        assert_eq!(origin.sensitivity_min, None);
        for at in [[4.5, 4.5, 0.0], [0.0, 0.0, 0.0], [1.0, 7.5, 0.0]] {
            let printed = serde_json::to_value(setup.report(at).unwrap()).unwrap();
            assert!(
                printed["sensitivity_min"].is_f64() || at == [0.0; 3],
                "{printed}"
            );
            let back: GeometryPoint = serde_json::from_value(printed.clone()).unwrap();
            assert_eq!(serde_json::to_value(back).unwrap(), printed);
        }
    }

    #[test]
    fn numbers_are_parsed_or_refused() {
        assert_eq!(
            parse::<Point3>("1, 2.5,-3", "at").unwrap(),
            Point3::new(1.0, 2.5, -3.0)
        );
        for bad in ["1,2", "1,2,3,4", "a,b,c", "1,2,inf", ""] {
            assert!(parse::<Point3>(bad, "at").is_err(), "{bad}");
        }
    }
}
