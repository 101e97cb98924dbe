//! The obstacle map (`[[obstacles]]`): which links of an epoch are likely NLOS because their
//! line of sight crosses a rack or a wall.
//!
//! The estimate is uncertain, and a link near a rack's edge crosses it from some of the places
//! the tag may be and not from others; so the test runs at the unscented points of the
//! estimate's x-y covariance (the estimate itself, weight 1/3, and `+-sqrt(3)` times each
//! column of the covariance's Cholesky factor, 1/6 each), and the *share* of them for which the
//! line crosses an obstacle blends the map's prior into the link's own LOS/NLOS chain
//! (`tracking.nlos.map_nlos_probability`). Without obstacles nothing here runs.

use crate::Vector3;
use crate::config::Obstacle;
use crate::geometry::sight::segment_crosses_box;

/// One obstacle as the tracker uses it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct MapObstacle {
    pub(super) min: [f64; 3],
    pub(super) max: [f64; 3],
    /// Its excess mean and variance (m, m^2; uniform on its `excess_m`), if it has its own.
    pub(super) excess: Option<(f64, f64)>,
}

impl From<&Obstacle> for MapObstacle {
    fn from(o: &Obstacle) -> Self {
        Self {
            min: o.min,
            max: o.max,
            excess: o
                .excess_m
                .map(|[lo, hi]| ((lo + hi) / 2.0, (hi - lo).powi(2) / 12.0)),
        }
    }
}

/// What the map says of one link.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Sight {
    /// The weighted share of the estimate's unscented points from which the line of sight to
    /// the anchor crosses an obstacle, 0 to 1.
    pub(super) blocked: f64,
    /// The excess of the obstacle crossed from the estimate itself, if it has its own.
    pub(super) excess: Option<(f64, f64)>,
}

/// The unscented points of a tag at `p` (z its height) with x-y covariance
/// `[[xx, xy], [xy, yy]]`, with their weights; only the estimate itself when the covariance is
/// not positive definite.
pub(super) fn sigma_points(p: Vector3<f64>, xx: f64, xy: f64, yy: f64) -> ([[f64; 3]; 5], usize) {
    let c = [p.x, p.y, p.z];
    let mut pts = [c; 5];
    if !(xx > 0.0 && xx.is_finite()) {
        return (pts, 1);
    }
    let l11 = xx.sqrt();
    let l21 = xy / l11;
    let r = yy - l21 * l21;
    if !(r > 0.0 && r.is_finite()) {
        return (pts, 1);
    }
    let l22 = r.sqrt();
    let k = 3.0_f64.sqrt();
    for (i, (dx, dy)) in [(l11, l21), (0.0, l22)].into_iter().enumerate() {
        pts[1 + 2 * i] = [c[0] + k * dx, c[1] + k * dy, c[2]];
        pts[2 + 2 * i] = [c[0] - k * dx, c[1] - k * dy, c[2]];
    }
    (pts, 5)
}

/// The weight of unscented point `i` of `n` (1 or 5).
fn weight(i: usize, n: usize) -> f64 {
    match (n, i) {
        (1, _) => 1.0,
        (_, 0) => 1.0 / 3.0,
        _ => 1.0 / 6.0,
    }
}

/// What the map says of the link from the points `pts[..n]` to `anchor`.
///
/// One pass over the obstacles: one whose x-y extent misses the bounding box of every
/// point's segment is skipped after four comparisons, so the cost grows with the obstacles
/// near the link, not with the points times the obstacles.
pub(super) fn sight(
    obstacles: &[MapObstacle],
    pts: &[[f64; 3]],
    n: usize,
    anchor: Vector3<f64>,
) -> Sight {
    let a = [anchor.x, anchor.y, anchor.z];
    let pts = &pts[..n.min(pts.len())];
    let (mut x0, mut x1, mut y0, mut y1) = (a[0], a[0], a[1], a[1]);
    for p in pts {
        x0 = x0.min(p[0]);
        x1 = x1.max(p[0]);
        y0 = y0.min(p[1]);
        y1 = y1.max(p[1]);
    }
    // Bit i: point i's line of sight is blocked.
    let mut hits = 0u32;
    let mut excess = None;
    let all = (1u32 << pts.len()) - 1;
    for o in obstacles {
        if !(o.max[0] > x0 && o.min[0] < x1 && o.max[1] > y0 && o.min[1] < y1) {
            continue;
        }
        for (i, p) in pts.iter().enumerate() {
            if hits & (1 << i) == 0 && segment_crosses_box(*p, a, o.min, o.max) {
                hits |= 1 << i;
                if i == 0 {
                    excess = o.excess;
                }
            }
        }
        if hits == all {
            break;
        }
    }
    let blocked: f64 = (0..pts.len())
        .filter(|i| hits & (1 << i) != 0)
        .map(|i| weight(i, pts.len()))
        .sum();
    Sight {
        blocked: blocked.clamp(0.0, 1.0),
        excess,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rack() -> MapObstacle {
        // A rack row 1 m deep and 3 m high, from x = 6 to 19 at y 5.5-6.5.
        MapObstacle {
            min: [6.0, 5.5, 0.0],
            max: [19.0, 6.5, 3.0],
            excess: Some((1.0, 0.25)),
        }
    }

    #[test]
    fn a_certain_estimate_behind_a_rack_is_blocked_and_beside_it_is_not() {
        let obstacles = [rack()];
        // A tag at (10, 4.5, 1) and an anchor at (10, 9, 6): the line rises 5 m over 4.5 m
        // and is at z = 1 + 5 (1 / 4.5) = 2.11 m at y = 5.5: through the rack.
        let (pts, n) = sigma_points(Vector3::new(10.0, 4.5, 1.0), 0.0, 0.0, 0.0);
        assert_eq!(n, 1);
        let s = sight(&obstacles, &pts, n, Vector3::new(10.0, 9.0, 6.0));
        assert_eq!(s.blocked, 1.0);
        assert_eq!(s.excess, Some((1.0, 0.25)));
        // To an anchor on the same side of the rack: clear.
        let s = sight(&obstacles, &pts, n, Vector3::new(3.0, 2.5, 6.0));
        assert_eq!(s.blocked, 0.0);
        assert_eq!(s.excess, None);
        // Over the rack: from (10, 5.0, 1) to (10, 9, 12) the line is at z = 1 + 11 (0.5 / 4)
        // = 2.375 at y = 5.5 and 1 + 11 (1.5 / 4) = 5.1 at y = 6.5; it enters the rack's top
        // face... the slab test by hand: z < 3 for y < 5.5 + (3 - 2.375) 4 / 11 = 5.727, so it
        // crosses the rack between y = 5.5 and 5.727.
        let (pts, n) = sigma_points(Vector3::new(10.0, 5.0, 1.0), 0.0, 0.0, 0.0);
        assert_eq!(
            sight(&obstacles, &pts, n, Vector3::new(10.0, 9.0, 12.0)).blocked,
            1.0
        );
        // From higher up the same line clears it: at (10, 5, 2.9) to (10, 9, 12) the line is at
        // z = 2.9 + 9.1 (0.5 / 4) = 4.04 at y = 5.5, above the rack.
        let (pts, n) = sigma_points(Vector3::new(10.0, 5.0, 2.9), 0.0, 0.0, 0.0);
        assert_eq!(
            sight(&obstacles, &pts, n, Vector3::new(10.0, 9.0, 12.0)).blocked,
            0.0
        );
    }

    #[test]
    fn an_uncertain_estimate_at_the_racks_end_is_blocked_in_part() {
        // A tag at x = 19 on the rack's end line with variance 1 m^2 along x only: the points
        // are x = 19 (weight 1/3), 19 +- sqrt(3) in x (1/6 each), and the two y points at
        // x = 19, degenerate (yy tiny). The anchor straight across at (19, 9, 6): the line
        // from x = 19 runs along the rack's end face (not through its interior), from
        // 19 - 1.73 through it, from 19 + 1.73 past it: blocked share 1/6.
        let obstacles = [rack()];
        let (pts, n) = sigma_points(Vector3::new(19.0, 4.5, 1.0), 1.0, 0.0, 1e-12);
        assert_eq!(n, 5);
        let s = sight(&obstacles, &pts, n, Vector3::new(19.0, 9.0, 6.0));
        assert!((s.blocked - 1.0 / 6.0).abs() < 1e-12, "{}", s.blocked);
        assert_eq!(s.excess, None);
    }

    #[test]
    fn the_points_follow_the_covariance() {
        // [[4, 2], [2, 5]]: L = [[2, 0], [1, 2]]; the points are p +- sqrt(3) (2, 1) and
        // p +- sqrt(3) (0, 2).
        let (pts, n) = sigma_points(Vector3::new(1.0, 2.0, 0.5), 4.0, 2.0, 5.0);
        assert_eq!(n, 5);
        let k = 3.0_f64.sqrt();
        let want = [
            [1.0, 2.0],
            [1.0 + 2.0 * k, 2.0 + k],
            [1.0 - 2.0 * k, 2.0 - k],
            [1.0, 2.0 + 2.0 * k],
            [1.0, 2.0 - 2.0 * k],
        ];
        for (p, w) in pts.iter().zip(want) {
            assert!((p[0] - w[0]).abs() < 1e-12 && (p[1] - w[1]).abs() < 1e-12);
            assert_eq!(p[2], 0.5);
        }
        // Not positive definite: the estimate alone.
        assert_eq!(
            sigma_points(Vector3::new(1.0, 2.0, 0.5), 1.0, 2.0, 1.0).1,
            1
        );
    }
}
