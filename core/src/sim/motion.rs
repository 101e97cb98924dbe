//! A tag's true motion: the paths of `[[simulation.tags]]` (stationary, waypoint loops,
//! back-and-forth lines, random walks, and loops and lines with dwells) as positions and
//! walking directions over time, and the geometry the simulator needs (polylines walked at
//! constant speed, angle wrapping; the segment-box test of NLOS obstacles is
//! [`crate::geometry::sight`]).

use std::f64::consts::PI;

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::spec::{PathSpec, StopSpec, TagSpec};
use crate::Vector3;

pub(super) fn to_point(p: &[f64], z: f64) -> Vector3<f64> {
    Vector3::new(
        p.first().copied().unwrap_or(0.0),
        p.get(1).copied().unwrap_or(0.0),
        p.get(2).copied().unwrap_or(z),
    )
}

/// Wraps an angle into `[-pi, pi]`.
pub(super) fn wrap_rad(a: f64) -> f64 {
    a - 2.0 * PI * (a / (2.0 * PI)).round()
}

/// A polyline with its cumulative lengths, walked at constant speed.
#[derive(Debug, Clone)]
pub(super) struct Polyline {
    pub(super) points: Vec<Vector3<f64>>,
    /// `cum_m[i]`: distance from the first point to point `i`; one more entry than segments.
    cum_m: Vec<f64>,
    pub(super) length_m: f64,
}

impl Polyline {
    pub(super) fn new(mut points: Vec<Vector3<f64>>, closed: bool) -> Self {
        if closed && let Some(&first) = points.first() {
            points.push(first);
        }
        let mut cum_m = Vec::with_capacity(points.len());
        let mut total = 0.0;
        cum_m.push(0.0);
        for w in points.windows(2) {
            total += (w[1] - w[0]).norm();
            cum_m.push(total);
        }
        Self {
            points,
            cum_m,
            length_m: total,
        }
    }

    /// The direction of travel (horizontal, radians) at distance `s_m`; `None` on a
    /// vertical or zero-length segment.
    fn heading_at(&self, s_m: f64) -> Option<f64> {
        let last = self.points.len() - 1;
        if last == 0 {
            return None;
        }
        let end = self
            .cum_m
            .partition_point(|&c| c <= s_m.clamp(0.0, self.length_m))
            .clamp(1, last);
        heading_of(self.points[end] - self.points[end - 1])
    }

    /// The point at distance `s_m` along the polyline, clamped to its ends.
    fn at(&self, s_m: f64) -> Vector3<f64> {
        let last = self.points.len() - 1;
        if s_m <= 0.0 || last == 0 {
            return self.points[0];
        }
        if s_m >= self.length_m {
            return self.points[last];
        }
        // First point strictly beyond s: the segment ends there.
        let end = self.cum_m.partition_point(|&c| c <= s_m).clamp(1, last);
        let (s0, s1) = (self.cum_m[end - 1], self.cum_m[end]);
        let f = if s1 > s0 { (s_m - s0) / (s1 - s0) } else { 0.0 };
        self.points[end - 1] + (self.points[end] - self.points[end - 1]) * f
    }
}

/// The horizontal direction of a displacement, radians; `None` when it has no horizontal
/// part.
fn heading_of(d: Vector3<f64>) -> Option<f64> {
    (d.x.hypot(d.y) > 1e-12).then(|| d.y.atan2(d.x))
}

/// One leg of a [`Schedule`]: a move from `from` to `to` at constant speed, or a dwell
/// (`from == to`).
#[derive(Debug, Clone, Copy)]
struct Leg {
    t0_s: f64,
    t1_s: f64,
    from: Vector3<f64>,
    to: Vector3<f64>,
    /// Distance along the path at the leg's start, metres (moves only advance it).
    s0_m: f64,
    /// Walking direction; a dwell keeps the direction of the move before it.
    heading_rad: Option<f64>,
}

/// A periodic path of moves and dwells (loops with `dwell_s`, lines with `stops`): the
/// legs of one cycle, repeated.
#[derive(Debug, Clone)]
pub(super) struct Schedule {
    legs: Vec<Leg>,
    cycle_s: f64,
    /// Time into the cycle at the start.
    offset_s: f64,
}

impl Schedule {
    /// The cycle through `points` (each with the dwell before leaving it) at `speed_mps`,
    /// starting `start_m` metres along the moves (modulo their total length).
    fn new(points: &[(Vector3<f64>, f64)], speed_mps: f64, start_m: f64) -> Self {
        let mut legs: Vec<Leg> = Vec::with_capacity(2 * points.len());
        let (mut t, mut s) = (0.0, 0.0);
        let mut heading = None;
        for (i, &(p, dwell_s)) in points.iter().enumerate() {
            if dwell_s > 0.0 {
                legs.push(Leg {
                    t0_s: t,
                    t1_s: t + dwell_s,
                    from: p,
                    to: p,
                    s0_m: s,
                    heading_rad: heading,
                });
                t += dwell_s;
            }
            if let Some(&(q, _)) = points.get(i + 1) {
                let len = (q - p).norm();
                if len > 0.0 {
                    heading = heading_of(q - p).or(heading);
                    legs.push(Leg {
                        t0_s: t,
                        t1_s: t + len / speed_mps,
                        from: p,
                        to: q,
                        s0_m: s,
                        heading_rad: heading,
                    });
                    t += len / speed_mps;
                    s += len;
                }
            }
        }
        // A path that never moves (all points equal, no dwell) still has a place to be.
        if legs.is_empty()
            && let Some(&(p, _)) = points.first()
        {
            legs.push(Leg {
                t0_s: 0.0,
                t1_s: 0.0,
                from: p,
                to: p,
                s0_m: 0.0,
                heading_rad: None,
            });
        }
        // A dwell at the very start faces the way the cycle's last move came in.
        for leg in &mut legs {
            if leg.heading_rad.is_some() {
                break;
            }
            leg.heading_rad = heading;
        }
        let cycle_s = t;
        let total_m = s;
        let offset_s = if total_m > 0.0 {
            let s_m = start_m.rem_euclid(total_m);
            legs.iter()
                .find(|l| l.from != l.to && l.s0_m <= s_m && s_m < l.s0_m + (l.to - l.from).norm())
                .map_or(0.0, |l| l.t0_s + (s_m - l.s0_m) / speed_mps)
        } else {
            0.0
        };
        Self {
            legs,
            cycle_s,
            offset_s,
        }
    }

    /// The leg at `t_s` and the time into the cycle; `new` leaves at least one leg.
    fn leg(&self, t_s: f64) -> (&Leg, f64) {
        let u = if self.cycle_s > 0.0 {
            (self.offset_s + t_s).rem_euclid(self.cycle_s)
        } else {
            0.0
        };
        let i = self
            .legs
            .partition_point(|l| l.t1_s <= u)
            .min(self.legs.len().saturating_sub(1));
        (&self.legs[i], u)
    }

    fn at(&self, t_s: f64) -> Vector3<f64> {
        let (leg, u) = self.leg(t_s);
        if leg.t1_s > leg.t0_s {
            let f = ((u - leg.t0_s) / (leg.t1_s - leg.t0_s)).clamp(0.0, 1.0);
            leg.from + (leg.to - leg.from) * f
        } else {
            leg.to
        }
    }

    fn heading(&self, t_s: f64) -> Option<f64> {
        self.leg(t_s).0.heading_rad
    }
}

/// A tag's true motion: position as a function of time since the start, queried at
/// non-decreasing times (the random walk draws its legs as time goes on). A clone taken
/// before the first query replays the same motion (the accuracy tools' oracle does).
#[derive(Debug, Clone)]
pub(super) enum Motion {
    Still(Vector3<f64>),
    Loop {
        line: Polyline,
        speed_mps: f64,
        start_m: f64,
    },
    Shuttle {
        line: Polyline,
        speed_mps: f64,
        pause_s: f64,
        /// Time offset into the out-and-back cycle at the start.
        start_s: f64,
    },
    Walk(Box<Walk>),
    /// A path with dwells.
    Timed(Schedule),
}

#[derive(Debug, Clone)]
pub(super) struct Walk {
    rng: ChaCha8Rng,
    min: [f64; 2],
    max: [f64; 2],
    z: f64,
    speed_mps: f64,
    pause_max_s: f64,
    from: Vector3<f64>,
    to: Vector3<f64>,
    depart_s: f64,
    arrive_s: f64,
    leave_s: f64,
}

impl Walk {
    fn draw(&mut self) -> Vector3<f64> {
        let x = self.min[0] + (self.max[0] - self.min[0]) * self.rng.random::<f64>();
        let y = self.min[1] + (self.max[1] - self.min[1]) * self.rng.random::<f64>();
        Vector3::new(x, y, self.z)
    }

    fn next_leg(&mut self) {
        self.from = self.to;
        self.to = self.draw();
        self.depart_s = self.leave_s;
        self.arrive_s = self.depart_s + (self.to - self.from).norm() / self.speed_mps;
        self.leave_s = self.arrive_s + self.pause_max_s * self.rng.random::<f64>();
    }

    fn at(&mut self, t_s: f64) -> Vector3<f64> {
        // Each leg is at least as long as a draw's distance; a leg of zero length and zero
        // pause (probability zero) still advances by drawing the next one.
        let mut guard = 0;
        while t_s >= self.leave_s && guard < 1_000_000 {
            self.next_leg();
            guard += 1;
        }
        if t_s >= self.arrive_s {
            return self.to;
        }
        let f = ((t_s - self.depart_s) / (self.arrive_s - self.depart_s)).clamp(0.0, 1.0);
        self.from + (self.to - self.from) * f
    }
}

impl Motion {
    pub(super) fn new(tag: &TagSpec, z: f64, rng: ChaCha8Rng) -> Self {
        let v = tag.speed_mps;
        match &tag.path {
            PathSpec::Stationary { position } => Motion::Still(to_point(position, z)),
            PathSpec::Loop {
                waypoints,
                start_m,
                dwell_s,
            } if dwell_s.iter().any(|&d| d > 0.0) => {
                let mut points: Vec<(Vector3<f64>, f64)> = waypoints
                    .iter()
                    .zip(dwell_s)
                    .map(|(w, &d)| (to_point(w, z), d))
                    .collect();
                points.push((points[0].0, 0.0));
                Motion::Timed(Schedule::new(&points, v, *start_m))
            }
            // Without dwells the original arithmetic, so old scenarios keep their paths bit
            // for bit.
            PathSpec::Loop {
                waypoints, start_m, ..
            } => Motion::Loop {
                line: Polyline::new(waypoints.iter().map(|w| to_point(w, z)).collect(), true),
                speed_mps: v,
                start_m: *start_m,
            },
            PathSpec::Line {
                from,
                to,
                pause_s,
                start_m,
                stops,
            } if !stops.is_empty() => {
                let (a, b) = (to_point(from, z), to_point(to, z));
                Motion::Timed(Schedule::new(
                    &line_points(a, b, *pause_s, stops),
                    v,
                    *start_m,
                ))
            }
            PathSpec::Line {
                from,
                to,
                pause_s,
                start_m,
                ..
            } => {
                let line = Polyline::new(vec![to_point(from, z), to_point(to, z)], false);
                if line.length_m == 0.0 {
                    return Motion::Still(line.points[0]);
                }
                Motion::Shuttle {
                    start_s: start_m / v,
                    line,
                    speed_mps: v,
                    pause_s: *pause_s,
                }
            }
            PathSpec::RandomWalk {
                min,
                max,
                start,
                pause_max_s,
            } => {
                let mut walk = Walk {
                    rng,
                    min: *min,
                    max: *max,
                    z,
                    speed_mps: v,
                    pause_max_s: *pause_max_s,
                    from: Vector3::zeros(),
                    to: Vector3::zeros(),
                    depart_s: 0.0,
                    arrive_s: 0.0,
                    leave_s: 0.0,
                };
                let first = match start {
                    Some(p) => Vector3::new(p[0], p[1], z),
                    None => walk.draw(),
                };
                walk.to = first;
                walk.next_leg();
                Motion::Walk(Box::new(walk))
            }
        }
    }

    pub(super) fn at(&mut self, t_s: f64) -> Vector3<f64> {
        match self {
            Motion::Still(p) => *p,
            Motion::Loop {
                line,
                speed_mps,
                start_m,
            } => line.at((*start_m + *speed_mps * t_s).rem_euclid(line.length_m)),
            Motion::Shuttle {
                line,
                speed_mps,
                pause_s,
                start_s,
            } => {
                let (u, travel_s) =
                    shuttle_cycle(line.length_m, *speed_mps, *pause_s, *start_s, t_s);
                let s_m = if u < travel_s {
                    *speed_mps * u
                } else if u < travel_s + *pause_s {
                    line.length_m
                } else if u < 2.0 * travel_s + *pause_s {
                    line.length_m - *speed_mps * (u - travel_s - *pause_s)
                } else {
                    0.0
                };
                line.at(s_m)
            }
            Motion::Walk(w) => w.at(t_s),
            Motion::Timed(s) => s.at(t_s),
        }
    }

    /// The horizontal walking direction at `t_s`, radians (during a pause: the direction
    /// of the move before it); `None` for a tag that never moves. Queried at the same
    /// non-decreasing times as [`Motion::at`].
    pub(super) fn heading(&mut self, t_s: f64) -> Option<f64> {
        match self {
            Motion::Still(_) => None,
            Motion::Loop {
                line,
                speed_mps,
                start_m,
            } => line.heading_at((*start_m + *speed_mps * t_s).rem_euclid(line.length_m)),
            Motion::Shuttle {
                line,
                speed_mps,
                pause_s,
                start_s,
            } => {
                let (u, travel_s) =
                    shuttle_cycle(line.length_m, *speed_mps, *pause_s, *start_s, t_s);
                let out = heading_of(line.points[1] - line.points[0]);
                if u < travel_s + *pause_s {
                    out
                } else {
                    out.map(|h| wrap_rad(h + PI))
                }
            }
            Motion::Walk(w) => {
                w.at(t_s);
                heading_of(w.to - w.from)
            }
            Motion::Timed(s) => s.heading(t_s),
        }
    }
}

/// Where a shuttle is in its cycle (out, pause, back, pause) at `t_s`: the seconds into the
/// cycle, and the one-way travel time.
fn shuttle_cycle(
    length_m: f64,
    speed_mps: f64,
    pause_s: f64,
    start_s: f64,
    t_s: f64,
) -> (f64, f64) {
    let travel_s = length_m / speed_mps;
    let cycle_s = 2.0 * (travel_s + pause_s);
    ((start_s + t_s).rem_euclid(cycle_s), travel_s)
}

/// The points of a line with stops: out from `a` through the stops (sorted by distance) to
/// `b`, pausing `pause_s` there, and straight back to `a`, pausing again.
fn line_points(
    a: Vector3<f64>,
    b: Vector3<f64>,
    pause_s: f64,
    stops: &[StopSpec],
) -> Vec<(Vector3<f64>, f64)> {
    let len = (b - a).norm();
    let mut sorted: Vec<&StopSpec> = stops.iter().collect();
    sorted.sort_by(|x, y| x.at_m.total_cmp(&y.at_m));
    let mut points = vec![(a, 0.0)];
    for st in sorted {
        let f = if len > 0.0 { st.at_m / len } else { 0.0 };
        points.push((a + (b - a) * f.clamp(0.0, 1.0), st.dwell_s));
    }
    points.push((b, pause_s));
    points.push((a, pause_s));
    points
}
