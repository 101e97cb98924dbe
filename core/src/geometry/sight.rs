//! Lines of sight through the facility's obstacles: the segment-box test shared by the
//! simulator (which links an obstacle blocks) and the tracker's obstacle map (which links are
//! likely NLOS, `[[obstacles]]`).

/// Whether the segment from `a` to `b` passes through the interior of the axis-aligned box
/// `[min, max]`.
///
/// A segment that only touches the box (grazes a face, an edge or a corner, runs along a
/// face, or ends on its surface) does not count: a ray along a shelf's face is not blocked by
/// it. A segment that ends inside the box does.
#[must_use]
pub fn segment_crosses_box(a: [f64; 3], b: [f64; 3], min: [f64; 3], max: [f64; 3]) -> bool {
    // Slab method on the open box: the parameter interval (t_in, t_out) of the segment
    // a + t (b - a), t in [0, 1], inside every open slab min < x < max must be non-empty.
    let mut t_in = 0.0_f64;
    let mut t_out = 1.0_f64;
    for axis in 0..3 {
        let d = b[axis] - a[axis];
        if d == 0.0 {
            if !(min[axis] < a[axis] && a[axis] < max[axis]) {
                return false;
            }
            continue;
        }
        let t1 = (min[axis] - a[axis]) / d;
        let t2 = (max[axis] - a[axis]) / d;
        t_in = t_in.max(t1.min(t2));
        t_out = t_out.min(t1.max(t2));
        if t_in >= t_out {
            return false;
        }
    }
    t_in < t_out
}
