//! A zone's polygon prepared for the per-position questions the engine asks: is the point
//! inside, how far from the boundary (signed), along which normal, and how big the zone is.
//!
//! Prepared once per zone (when the zones are set), so that a query is one pass over the
//! edges with no division and no allocation: the vertices are stored counter-clockwise
//! (outward normals are then the edges turned clockwise), each edge with its vector and the
//! inverse of its squared length, and the bounding box rejects most points before any edge is
//! looked at.

/// An axis-aligned box `[min_x, min_y, max_x, max_y]`, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bbox {
    /// Lower x, metres.
    pub min_x: f64,
    /// Lower y, metres.
    pub min_y: f64,
    /// Upper x, metres.
    pub max_x: f64,
    /// Upper y, metres.
    pub max_y: f64,
}

impl Bbox {
    /// Whether `p` is at least `margin_m` inside the box (0: inside or on it).
    #[must_use]
    pub fn contains_with_margin(&self, p: [f64; 2], margin_m: f64) -> bool {
        p[0] >= self.min_x + margin_m
            && p[0] <= self.max_x - margin_m
            && p[1] >= self.min_y + margin_m
            && p[1] <= self.max_y - margin_m
    }
}

/// One edge from `a` to `a + d`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Edge {
    a: [f64; 2],
    d: [f64; 2],
    /// `1 / |d|^2` (validated polygons have no zero-length edge; a degenerate one gives 0 and
    /// so its start point as the closest point, never a NaN).
    inv_len2: f64,
}

/// Where a point is relative to a polygon's boundary.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoundaryDistance {
    /// Distance to the nearest boundary point, positive inside, negative outside, zero on
    /// the boundary, metres.
    pub signed_m: f64,
    /// The outward unit normal at the nearest boundary point: the direction from the point
    /// to the nearest boundary point when inside, from that boundary point to the point when
    /// outside (at a vertex it bisects the edges' normals by construction); on the boundary,
    /// the nearest edge's outward normal.
    pub normal: [f64; 2],
}

/// A simple polygon, prepared.
#[derive(Debug, Clone, PartialEq)]
pub struct Polygon {
    edges: Vec<Edge>,
    bbox: Bbox,
}

impl Polygon {
    /// Prepares `vertices` (either orientation, the first not repeated at the end). Meant for
    /// validated polygons (`belfry_proto::api::validate_polygon`); any other input gives
    /// meaningless answers, never a panic.
    #[must_use]
    pub fn new(vertices: &[[f64; 2]]) -> Self {
        let mut v = vertices.to_vec();
        if belfry_proto::api::polygon_signed_area_m2(&v) < 0.0 {
            v.reverse();
        }
        let n = v.len();
        let edges = (0..n)
            .map(|i| {
                let a = v[i];
                let b = v[(i + 1) % n];
                let d = [b[0] - a[0], b[1] - a[1]];
                let len2 = d[0] * d[0] + d[1] * d[1];
                Edge {
                    a,
                    d,
                    inv_len2: if len2 > 0.0 { 1.0 / len2 } else { 0.0 },
                }
            })
            .collect();
        let bbox = v.iter().fold(
            Bbox {
                min_x: f64::INFINITY,
                min_y: f64::INFINITY,
                max_x: f64::NEG_INFINITY,
                max_y: f64::NEG_INFINITY,
            },
            |b, p| Bbox {
                min_x: b.min_x.min(p[0]),
                min_y: b.min_y.min(p[1]),
                max_x: b.max_x.max(p[0]),
                max_y: b.max_y.max(p[1]),
            },
        );
        Polygon { edges, bbox }
    }

    /// The bounding box.
    #[must_use]
    pub fn bbox(&self) -> Bbox {
        self.bbox
    }

    /// Half the smaller side of the bounding box, metres: an upper bound of the largest
    /// distance a point can be inside the polygon (its inradius).
    #[must_use]
    pub fn half_size_m(&self) -> f64 {
        0.5 * (self.bbox.max_x - self.bbox.min_x).min(self.bbox.max_y - self.bbox.min_y)
    }

    /// Whether `p` is inside or on the boundary (a closed polygon).
    #[must_use]
    pub fn contains(&self, p: [f64; 2]) -> bool {
        self.bbox.contains_with_margin(p, 0.0) && self.boundary_distance(p).signed_m >= 0.0
    }

    /// The signed distance to the boundary and the outward normal there: one pass over the
    /// edges for both the nearest point and the crossing number (even-odd rule).
    #[must_use]
    pub fn boundary_distance(&self, p: [f64; 2]) -> BoundaryDistance {
        let mut best_d2 = f64::INFINITY;
        let mut best_c = p;
        let mut best_edge = 0;
        let mut inside = false;
        for (i, e) in self.edges.iter().enumerate() {
            let (ax, ay) = (e.a[0], e.a[1]);
            let (dx, dy) = (e.d[0], e.d[1]);
            let (px, py) = (p[0] - ax, p[1] - ay);
            let s = ((px * dx + py * dy) * e.inv_len2).clamp(0.0, 1.0);
            let (cx, cy) = (ax + s * dx, ay + s * dy);
            let d2 = (p[0] - cx).powi(2) + (p[1] - cy).powi(2);
            if d2 < best_d2 {
                best_d2 = d2;
                best_c = [cx, cy];
                best_edge = i;
            }
            // The edge straddles the horizontal line through p (half-open, so a vertex on
            // the line counts once) and crosses it right of p.
            let by = ay + dy;
            if (ay > p[1]) != (by > p[1]) && px < dx * py / dy {
                inside = !inside;
            }
        }
        let dist = best_d2.sqrt();
        if dist == 0.0 {
            let e = &self.edges[best_edge];
            let len = e.inv_len2.sqrt();
            return BoundaryDistance {
                signed_m: 0.0,
                normal: [e.d[1] * len, -e.d[0] * len],
            };
        }
        let away = [(p[0] - best_c[0]) / dist, (p[1] - best_c[1]) / dist];
        if inside {
            BoundaryDistance {
                signed_m: dist,
                normal: [-away[0], -away[1]],
            }
        } else {
            BoundaryDistance {
                signed_m: -dist,
                normal: away,
            }
        }
    }
}
