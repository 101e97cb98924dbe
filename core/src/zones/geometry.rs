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
    #[inline]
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
    /// Whether the polygon is its bounding box (an axis-aligned rectangle, the most common
    /// zone: a room, a bay, an aisle): its distances are then closed-form, no edge loop.
    is_rect: bool,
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
        let is_rect = n == 4
            && v.iter().all(|p| {
                (p[0] == bbox.min_x || p[0] == bbox.max_x)
                    && (p[1] == bbox.min_y || p[1] == bbox.max_y)
            })
            && bbox.min_x < bbox.max_x
            && bbox.min_y < bbox.max_y;
        Polygon {
            edges,
            bbox,
            is_rect,
        }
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

    /// The signed distance to the boundary and the outward normal there.
    #[must_use]
    pub fn boundary_distance(&self, p: [f64; 2]) -> BoundaryDistance {
        if self.is_rect {
            self.rect_distance(p)
        } else {
            self.edge_distance(p)
        }
    }

    /// [`Polygon::boundary_distance`] of a rectangle: inside, the nearest of the four sides
    /// (ties to the first of left, right, bottom, top); outside, the box's nearest point.
    fn rect_distance(&self, p: [f64; 2]) -> BoundaryDistance {
        let b = &self.bbox;
        let [x, y] = p;
        if b.contains_with_margin(p, 0.0) {
            let mut best = (x - b.min_x, [-1.0, 0.0]);
            for side in [
                (b.max_x - x, [1.0, 0.0]),
                (y - b.min_y, [0.0, -1.0]),
                (b.max_y - y, [0.0, 1.0]),
            ] {
                if side.0 < best.0 {
                    best = side;
                }
            }
            return BoundaryDistance {
                signed_m: best.0,
                normal: best.1,
            };
        }
        let (ox, oy) = (x - x.clamp(b.min_x, b.max_x), y - y.clamp(b.min_y, b.max_y));
        let d = ox.hypot(oy);
        BoundaryDistance {
            signed_m: -d,
            normal: [ox / d, oy / d],
        }
    }

    /// [`Polygon::boundary_distance`] of any polygon: one pass over the edges for both the
    /// nearest point and the crossing number (even-odd rule).
    fn edge_distance(&self, p: [f64; 2]) -> BoundaryDistance {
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

/// A uniform grid over the zones' bounding boxes: for a point, the zones whose bounding box
/// may hold it, so that a position looks at a handful of zones instead of all of them. Flat
/// (one list of zone indices per cell, in one `Vec`), built when the zones are set.
#[derive(Debug, Clone, PartialEq)]
pub struct ZoneGrid {
    min: [f64; 2],
    /// `1 / cell side`, 1/m.
    inv_cell_m: f64,
    cols: usize,
    rows: usize,
    /// Cell `c`'s zones are `items[starts[c]..starts[c + 1]]`, in ascending zone order.
    starts: Vec<u32>,
    items: Vec<u32>,
}

/// Most cells along either axis: 64 x 64 cells cost at most 16 KiB of starts, and cells of
/// 1/64 of the floor leave a zone's candidates to its neighbours.
const GRID_CELLS: usize = 64;

impl ZoneGrid {
    /// The grid over these bounding boxes (a box that is not finite is left out: such a zone
    /// cannot hold a point).
    #[must_use]
    pub fn new(boxes: &[Bbox]) -> Self {
        let finite = |b: &&Bbox| {
            [b.min_x, b.min_y, b.max_x, b.max_y]
                .iter()
                .all(|v| v.is_finite())
                && b.min_x <= b.max_x
                && b.min_y <= b.max_y
        };
        let (mut min, mut max) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for b in boxes.iter().filter(finite) {
            min = [min[0].min(b.min_x), min[1].min(b.min_y)];
            max = [max[0].max(b.max_x), max[1].max(b.max_y)];
        }
        if !(min[0] <= max[0] && min[1] <= max[1]) {
            return ZoneGrid {
                min: [0.0; 2],
                inv_cell_m: 0.0,
                cols: 0,
                rows: 0,
                starts: vec![0],
                items: Vec::new(),
            };
        }
        #[allow(clippy::cast_precision_loss)]
        let cells = GRID_CELLS as f64;
        // A hair over 1/64 of the longer side, so that the far edge falls in cell 63, not 64.
        let cell_m = ((max[0] - min[0]).max(max[1] - min[1]) / cells * (1.0 + 1e-9)).max(1e-3);
        let inv_cell_m = 1.0 / cell_m;
        let span = |lo: f64, hi: f64| {
            // Truncation is the point: the index of the cell holding a coordinate.
            #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
            let n = ((hi - lo) * inv_cell_m) as usize + 1;
            n.min(GRID_CELLS)
        };
        let (cols, rows) = (span(min[0], max[0]), span(min[1], max[1]));
        let mut grid = ZoneGrid {
            min,
            inv_cell_m,
            cols,
            rows,
            starts: Vec::new(),
            items: Vec::new(),
        };
        let mut cells_of: Vec<Vec<u32>> = vec![Vec::new(); cols * rows];
        for (i, b) in boxes.iter().enumerate() {
            if !finite(&b) {
                continue;
            }
            let (Some((c0, r0)), Some((c1, r1))) =
                (grid.cell([b.min_x, b.min_y]), grid.cell([b.max_x, b.max_y]))
            else {
                continue;
            };
            for r in r0..=r1 {
                for c in c0..=c1 {
                    cells_of[r * cols + c].push(u32::try_from(i).unwrap_or(u32::MAX));
                }
            }
        }
        grid.starts.push(0);
        for cell in cells_of {
            grid.items.extend_from_slice(&cell);
            grid.starts
                .push(u32::try_from(grid.items.len()).unwrap_or(u32::MAX));
        }
        grid
    }

    /// The cell of `p`, `(column, row)`; `None` outside the grid.
    #[inline]
    fn cell(&self, p: [f64; 2]) -> Option<(usize, usize)> {
        let fx = (p[0] - self.min[0]) * self.inv_cell_m;
        let fy = (p[1] - self.min[1]) * self.inv_cell_m;
        if !(fx >= 0.0 && fy >= 0.0) {
            return None;
        }
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let (c, r) = (fx as usize, fy as usize);
        (c < self.cols && r < self.rows).then_some((c, r))
    }

    /// The zones whose bounding box may hold `p`, in ascending order (a superset: the
    /// caller still checks the box).
    #[must_use]
    #[inline]
    pub fn candidates(&self, p: [f64; 2]) -> &[u32] {
        match self.cell(p) {
            Some((c, r)) => {
                let i = r * self.cols + c;
                &self.items[self.starts[i] as usize..self.starts[i + 1] as usize]
            }
            None => &[],
        }
    }
}

#[cfg(test)]
impl Polygon {
    /// The general path, for the test that the rectangle's closed form agrees with it.
    pub(super) fn edge_distance_for_test(&self, p: [f64; 2]) -> BoundaryDistance {
        self.edge_distance(p)
    }

    pub(super) fn is_rect(&self) -> bool {
        self.is_rect
    }
}
