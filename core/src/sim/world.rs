//! The simulated world and its tags: the anchors with their drawn clock drift, bias and
//! survey error, the obstacles (with their excess fields), NLOS windows and outages, body
//! shadowing, the measurement physics (noise per technology, TWR timings, detection loss),
//! and each tag's state (motion, the pending frames of its current epoch, odometry). The
//! [`super::Simulator`] merges the tags' events in time order.

use std::collections::{HashMap, VecDeque};
use std::sync::Mutex;

use belfry_proto::frame::{MAX_DISTANCE_M, MAX_DURATION_S};
use belfry_proto::{AnchorId, Body, Frame, GatewayId, Odometry, TagId};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::excess::{ExcessDist, Field, max_moments};
use super::motion::{Motion, wrap_rad};
use super::spec::{NoiseSpec, OdometrySpec, RfFrames, TagSpec, TwrSpec, ranged_anchors};
use super::streams::{Purpose, fnv1a, normal, stream};
use super::validate::Effect;
use crate::Vector3;
use crate::geometry::sight::segment_crosses_box;
use belfry_proto::api::Ranging;

use crate::config::Facility;
use crate::ranging::{SPEED_OF_LIGHT_MPS, twr_timings};

/// The true position of a tag at one of its ranging epochs.
#[derive(Debug, Clone, PartialEq)]
pub struct TruthSample {
    /// The tag.
    pub tag: TagId,
    /// The epoch's time, Unix seconds (the `t` of the epoch's first frame).
    pub t: f64,
    /// True position in the facility frame, metres.
    pub position: [f64; 3],
}

/// What the simulator does to one anchor-tag link at one ranging epoch: the ground truth the
/// accuracy tools need to tell LOS from NLOS ranges and to weight NLOS links by their excess
/// spread. It is computed from the scenario alone (geometry, windows, range limit), draws
/// nothing from the random streams, and so leaves the frames of every seed unchanged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LinkTruth {
    /// A direct path: the range is the distance plus the technology's noise.
    Los,
    /// A reflected or delayed path: the range carries a positive excess, the largest of one
    /// excess per window, obstacle and body shadow on the link. Each is drawn per epoch, or,
    /// for obstacles with `simulation.excess.field`, read off a random field fixed by
    /// geometry; either way the mean and variance are those of the excess's marginal
    /// distribution (the field's excess has the same marginal as the per-epoch draw, over
    /// the floor and over seeds), not of its value at this point. The frame may still be
    /// lost by detection (`loss`, `loss_per_m`): this is the truth *when* a frame arrives.
    Nlos {
        /// Mean of the excess in the range, metres (RF: scaled by the anchor's bias).
        excess_mean_m: f64,
        /// Variance of the excess in the range, m^2.
        excess_variance_m2: f64,
        /// The excess this range carries when geometry alone fixes it (every excess of the
        /// link from the field, none drawn per epoch), metres, scaled like the mean.
        fixed_excess_m: Option<f64>,
    },
    /// No frame: out of the anchor's range, an obstacle or window drops it, or the anchor
    /// is in an outage.
    Lost,
}

/// Mean and variance of the largest of independent uniform draws on `[lo_i, hi_i]`
/// (`0 <= lo_i <= hi_i`, at least one), by integrating its distribution function
/// `F(x) = prod_i F_i(x)`: `E[X] = L + int_L^H (1 - F)`, `E[(X - L)^2] = int_L^H 2 (x - L) (1 - F)`
/// with `L = max lo_i`, `H = max hi_i`. `F` is a polynomial between the interval ends, so
/// Simpson's rule on each piece is exact up to rounding for up to two draws (the second moment's
/// integrand is then cubic) and within a fraction of a per mille for more.
pub(super) fn max_uniform_moments(intervals: &[(f64, f64)]) -> (f64, f64) {
    let lo = intervals.iter().map(|i| i.0).fold(0.0, f64::max);
    let hi = intervals.iter().map(|i| i.1).fold(lo, f64::max);
    let cdf = |x: f64| -> f64 {
        intervals
            .iter()
            .map(|&(l, h)| {
                if x >= h {
                    1.0
                } else if x <= l {
                    0.0
                } else {
                    (x - l) / (h - l)
                }
            })
            .product()
    };
    let mut cuts: Vec<f64> = intervals
        .iter()
        .flat_map(|&(l, h)| [l, h])
        .filter(|&x| x > lo && x < hi)
        .collect();
    cuts.push(lo);
    cuts.push(hi);
    cuts.sort_by(f64::total_cmp);
    cuts.dedup();
    const STEPS: usize = 64;
    let (mut m1, mut m2) = (0.0, 0.0);
    for w in cuts.windows(2) {
        let h = (w[1] - w[0]) / STEPS as f64;
        for k in 0..=STEPS {
            let x = w[0] + h * k as f64;
            let c = if k == 0 || k == STEPS {
                1.0
            } else if k % 2 == 1 {
                4.0
            } else {
                2.0
            };
            let s = 1.0 - cdf(x);
            m1 += c * h / 3.0 * s;
            m2 += c * h / 3.0 * 2.0 * (x - lo) * s;
        }
    }
    (lo + m1, (m2 - m1 * m1).max(0.0))
}

#[derive(Debug)]
pub(super) struct Obstacle {
    pub(super) min: [f64; 3],
    pub(super) max: [f64; 3],
    /// The excess distribution; `None`: the obstacle drops the frame.
    pub(super) excess: Option<ExcessDist>,
    /// Probability that a link through it loses its frame.
    pub(super) loss: f64,
}

/// Body shadowing of a worn tag (`body_shadowing` of `[[simulation.tags]]`).
#[derive(Debug)]
pub(super) struct BodyShadow {
    pub(super) excess: ExcessDist,
    pub(super) loss: f64,
    /// Cosine of the shadowed sector's half-angle.
    pub(super) cos_half: f64,
    /// Facing of a wearer who never walks (drawn once), radians.
    pub(super) facing_rad: f64,
}

/// How one excess of a link is drawn.
#[derive(Debug, Clone, Copy)]
enum Draw {
    /// From the tag's ranging stream, per epoch (the plain model).
    Epoch,
    /// From `World::fields[i]` at the tag's floor position: fixed by geometry.
    Field(usize),
    /// From the tag's body stream, per epoch.
    Body,
}

/// One effect on a link, in the order [`World::nlos`] draws them.
#[derive(Debug, Clone, Copy)]
enum Cause {
    Drop,
    Excess {
        dist: ExcessDist,
        draw: Draw,
        /// Probability that this effect alone loses the frame.
        loss: f64,
    },
}

/// The random streams a tag's epoch draws from.
#[derive(Debug)]
pub(super) struct EpochRngs<'a> {
    pub(super) ranging: &'a mut ChaCha8Rng,
    pub(super) body: &'a mut ChaCha8Rng,
    pub(super) loss: &'a mut ChaCha8Rng,
}

#[derive(Debug)]
pub(super) struct Window {
    pub(super) anchor: usize,
    pub(super) tag: Option<usize>,
    pub(super) from_s: f64,
    pub(super) to_s: f64,
    pub(super) effect: Effect,
}

#[derive(Debug)]
pub(super) struct SimAnchor {
    pub(super) id: AnchorId,
    pub(super) position: Vector3<f64>,
    pub(super) ranging: Ranging,
    /// Ultrasonic carrier wavelength in the simulated air, metres.
    pub(super) wavelength_m: f64,
    /// Proportional bias of RF ranges.
    pub(super) bias: f64,
    /// Clock rate error (node A of TWR).
    pub(super) drift: f64,
    pub(super) max_range_m: f64,
}

/// Mean and variance of the largest of a link's excesses, keyed by the sorted parameter bits
/// of its distributions ([`ExcessDist::key`]).
pub(super) type MomentsCache = HashMap<Vec<[u64; 6]>, (f64, f64)>;

/// Everything shared by the tags: anchors, obstacles, physics.
#[derive(Debug)]
pub(super) struct World {
    pub(super) start_t: f64,
    pub(super) duration_s: f64,
    pub(super) stagger_s: f64,
    pub(super) gateway: Option<GatewayId>,
    pub(super) anchors: Vec<SimAnchor>,
    pub(super) obstacles: Vec<Obstacle>,
    pub(super) windows: Vec<Window>,
    pub(super) speed_of_sound_mps: f64,
    pub(super) temp_c: Option<f64>,
    pub(super) rf_frames: RfFrames,
    pub(super) twr: TwrSpec,
    pub(super) noise: NoiseSpec,
    /// Excess fields, `obstacle * anchors.len() + anchor` (empty without
    /// `simulation.excess.field`).
    pub(super) fields: Vec<Field>,
    /// Body shadowing per tag index.
    pub(super) bodies: Vec<Option<BodyShadow>>,
    /// Outage windows per anchor index, `[from_s, to_s)`, in time order.
    pub(super) outages: Vec<Vec<(f64, f64)>>,
    /// `simulation.excess.loss_per_m`.
    pub(super) loss_per_m: f64,
    /// Moments of the largest of excesses with tails, by their parameters: the numeric
    /// integration is too slow to repeat for every link of every epoch.
    pub(super) moments: Mutex<MomentsCache>,
}

#[derive(Debug, Clone, Copy)]
pub(super) enum OdomForm {
    Displacement {
        noise_m: f64,
    },
    Velocity {
        speed_noise_mps: f64,
        heading_noise_rad: f64,
    },
}

#[derive(Debug)]
pub(super) struct OdomState {
    form: OdomForm,
    rate_hz: f64,
    scale: f64,
    heading_bias_rad_per_s: f64,
    rng: ChaCha8Rng,
    /// Index of the next odom frame (1-based: frame j at `phase + j / rate`).
    next_j: u64,
    prev_s: f64,
    prev_pos: Vector3<f64>,
    /// Last heading of real motion (a stopped robot keeps its heading).
    heading_rad: f64,
}

#[derive(Debug)]
pub(super) struct TagState {
    pub(super) id: TagId,
    pub(super) rate_hz: f64,
    pub(super) phase_s: f64,
    pub(super) next_k: u64,
    pub(super) motion: Motion,
    pub(super) rng: ChaCha8Rng,
    pub(super) clock_drift: f64,
    /// Anchors (indices into `World::anchors`) this tag ranges with, in stagger order.
    pub(super) slots: Vec<usize>,
    /// Frames of the current epoch not yet emitted, with their time since the start.
    pub(super) pending: VecDeque<(f64, Frame)>,
    pub(super) odom: Option<OdomState>,
    /// Body shadowing's per-epoch draws.
    pub(super) body_rng: ChaCha8Rng,
    /// Detection-loss draws.
    pub(super) loss_rng: ChaCha8Rng,
    /// The motion as it was before any query (for body-shadowed tags: the oracle replays it
    /// to find the walking direction at any time).
    pub(super) motion_template: Option<Motion>,
}

#[derive(Debug, Clone, Copy)]
pub(super) enum Next {
    Odom,
    Pending,
    Epoch,
}

impl TagState {
    pub(super) fn epoch_s(&self) -> f64 {
        // Multiply rather than accumulate, so long runs do not drift.
        self.phase_s + self.next_k as f64 / self.rate_hz
    }

    /// The tag's next event and its time since the start. On equal times odometry comes
    /// first (it applies to the epoch at that time), then the frames of the current epoch.
    pub(super) fn next(&self, duration_s: f64) -> Option<(f64, Next)> {
        let mut best: Option<(f64, Next)> = None;
        if let Some(o) = &self.odom {
            let t = self.phase_s + o.next_j as f64 / o.rate_hz;
            if t < duration_s {
                best = Some((t, Next::Odom));
            }
        }
        if let Some(&(t, _)) = self.pending.front()
            && best.is_none_or(|(b, _)| t < b)
        {
            best = Some((t, Next::Pending));
        }
        let t = self.epoch_s();
        if t < duration_s && best.is_none_or(|(b, _)| t < b) {
            best = Some((t, Next::Epoch));
        }
        best
    }

    pub(super) fn epoch(&mut self, world: &World, tag_index: usize, t_s: f64) -> TruthSample {
        self.next_k += 1;
        let p = self.motion.at(t_s);
        let heading = if world.bodies[tag_index].is_some() {
            self.motion.heading(t_s)
        } else {
            None
        };
        for (slot, &ai) in self.slots.iter().enumerate() {
            let a = &world.anchors[ai];
            let d_m = (a.position - p).norm();
            if d_m > a.max_range_m || world.silent(ai, t_s) {
                continue;
            }
            let mut rngs = EpochRngs {
                ranging: &mut self.rng,
                body: &mut self.body_rng,
                loss: &mut self.loss_rng,
            };
            let Some(excess_m) = world.nlos(ai, tag_index, t_s, a, &p, heading, &mut rngs) else {
                continue;
            };
            let Some(body) = world.measure(a, d_m + excess_m, self.clock_drift, &mut self.rng)
            else {
                continue;
            };
            let frame_s = t_s + slot as f64 * world.stagger_s;
            self.pending.push_back((
                frame_s,
                Frame {
                    t: world.start_t + frame_s,
                    tag: self.id.clone(),
                    gateway: world.gateway.clone(),
                    body,
                },
            ));
        }
        TruthSample {
            tag: self.id.clone(),
            t: world.start_t + t_s,
            position: p.into(),
        }
    }

    pub(super) fn odometry(&mut self, world: &World) -> Option<Frame> {
        let o = self.odom.as_mut()?;
        let t_s = self.phase_s + o.next_j as f64 / o.rate_hz;
        o.next_j += 1;
        let p = self.motion.at(t_s);
        let d = p - o.prev_pos;
        let dt_s = t_s - o.prev_s;
        o.prev_pos = p;
        o.prev_s = t_s;
        // The odometry's frame is rotated by the accumulated heading error.
        let (sin, cos) = (o.heading_bias_rad_per_s * (t_s - self.phase_s)).sin_cos();
        let mx = o.scale * (cos * d.x - sin * d.y);
        let my = o.scale * (sin * d.x + cos * d.y);
        let odom = match o.form {
            OdomForm::Displacement { noise_m } => Odometry::Displacement {
                dx_m: mx + noise_m * normal(&mut o.rng),
                dy_m: my + noise_m * normal(&mut o.rng),
                dz_m: None,
            },
            OdomForm::Velocity {
                speed_noise_mps,
                heading_noise_rad,
            } => {
                let dist_m = mx.hypot(my);
                if dist_m > 1e-12 {
                    o.heading_rad = my.atan2(mx);
                }
                let speed_mps = if dt_s > 0.0 { dist_m / dt_s } else { 0.0 };
                Odometry::Velocity {
                    speed_mps: speed_mps + speed_noise_mps * normal(&mut o.rng),
                    heading_rad: wrap_rad(o.heading_rad + heading_noise_rad * normal(&mut o.rng)),
                }
            }
        };
        Some(Frame {
            t: world.start_t + t_s,
            tag: self.id.clone(),
            gateway: world.gateway.clone(),
            body: Body::Odom(odom),
        })
    }
}

impl World {
    /// Whether anchor `ai` is in an outage at `t_s` seconds since the start.
    pub(super) fn silent(&self, ai: usize, t_s: f64) -> bool {
        let Some(list) = self.outages.get(ai) else {
            return false;
        };
        // The last window starting at or before t_s is the only candidate (they are sorted
        // and do not overlap).
        let i = list.partition_point(|w| w.0 <= t_s);
        i > 0 && t_s < list[i - 1].1
    }

    /// Whether the wearer of a tag at `p` walking along `heading` shadows anchor `a_m`.
    fn shadows(
        body: &BodyShadow,
        heading: Option<f64>,
        a_m: Vector3<f64>,
        p: Vector3<f64>,
    ) -> bool {
        let h = heading.unwrap_or(body.facing_rad);
        let (dx, dy) = (a_m.x - p.x, a_m.y - p.y);
        let r = dx.hypot(dy);
        // An anchor straight overhead is not behind anyone.
        r > 1e-9 && -(dx * h.cos() + dy * h.sin()) / r >= body.cos_half
    }

    /// The NLOS effects on the link between anchor `ai` (at `a_m`) and tag `tag_index` at
    /// `p` (walking along `heading`) at `t_s` seconds since the start, in the order
    /// [`World::nlos`] draws them: the timed windows first, then the obstacles, then the
    /// wearer's body. One list serves both the frames and the ground truth
    /// ([`World::link_truth`]), so the two cannot disagree.
    fn effects(
        &self,
        ai: usize,
        tag_index: usize,
        t_s: f64,
        a_m: Vector3<f64>,
        p: Vector3<f64>,
        heading: Option<f64>,
    ) -> impl Iterator<Item = Cause> + '_ {
        let (a3, p3): ([f64; 3], [f64; 3]) = (a_m.into(), p.into());
        let windows = self
            .windows
            .iter()
            .filter(move |w| {
                w.anchor == ai
                    && w.tag.is_none_or(|t| t == tag_index)
                    && (w.from_s..w.to_s).contains(&t_s)
            })
            .map(|w| match w.effect {
                Effect::Drop => Cause::Drop,
                Effect::Excess { lo_m, hi_m } => Cause::Excess {
                    dist: ExcessDist::uniform(lo_m, hi_m),
                    draw: Draw::Epoch,
                    loss: 0.0,
                },
            });
        let n_anchors = self.anchors.len();
        let obstacles = self
            .obstacles
            .iter()
            .enumerate()
            .filter(move |(_, o)| segment_crosses_box(a3, p3, o.min, o.max))
            .map(move |(i, o)| match o.excess {
                None => Cause::Drop,
                Some(dist) => Cause::Excess {
                    dist,
                    draw: if self.fields.is_empty() {
                        Draw::Epoch
                    } else {
                        Draw::Field(i * n_anchors + ai)
                    },
                    loss: o.loss,
                },
            });
        let body = self
            .bodies
            .get(tag_index)
            .and_then(Option::as_ref)
            .filter(move |b| Self::shadows(b, heading, a_m, p))
            .map(|b| Cause::Excess {
                dist: b.excess,
                draw: Draw::Body,
                loss: b.loss,
            });
        windows.chain(obstacles).chain(body)
    }

    /// The extra path length of the link between anchor `ai` and the tag at `p`, or `None`
    /// when the frame is lost. A drop wins over any excess; of several excesses the largest
    /// counts (one reflected path is measured, the longest-delayed detection dominates).
    /// Detection then fails with the effects' own losses and with the excess
    /// (`loss_per_m`), one draw from the loss stream when the probability is not zero.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn nlos(
        &self,
        ai: usize,
        tag_index: usize,
        t_s: f64,
        a: &SimAnchor,
        p: &Vector3<f64>,
        heading: Option<f64>,
        rngs: &mut EpochRngs<'_>,
    ) -> Option<f64> {
        let mut excess_m = 0.0_f64;
        let mut kept = 1.0_f64;
        // One draw per excess, in effect order, stopping at the first drop: the random
        // sequence (and so every frame of a seed) depends on this order.
        for c in self.effects(ai, tag_index, t_s, a.position, *p, heading) {
            match c {
                Cause::Drop => return None,
                Cause::Excess { dist, draw, loss } => {
                    let u = match draw {
                        Draw::Epoch => rngs.ranging.random::<f64>(),
                        Draw::Field(i) => self.fields[i].uniform(p.x, p.y),
                        Draw::Body => rngs.body.random::<f64>(),
                    };
                    excess_m = excess_m.max(dist.quantile(u));
                    kept *= 1.0 - loss;
                }
            }
        }
        if self.loss_per_m > 0.0 {
            kept *= (-self.loss_per_m * excess_m).exp();
        }
        if kept < 1.0 && rngs.loss.random::<f64>() >= kept {
            return None;
        }
        Some(excess_m)
    }

    /// The truth of one link (see [`LinkTruth`]) for a tag walking along `heading` (its
    /// body shadow); `None` for an index out of range.
    pub(super) fn link_truth(
        &self,
        ai: usize,
        tag_index: usize,
        t_s: f64,
        p: Vector3<f64>,
        heading: Option<f64>,
    ) -> Option<LinkTruth> {
        let a = self.anchors.get(ai)?;
        if (a.position - p).norm() > a.max_range_m || self.silent(ai, t_s) {
            return Some(LinkTruth::Lost);
        }
        let mut dists = Vec::new();
        // The excess geometry fixes, while no excess is drawn per epoch.
        let mut fixed = Some(0.0_f64);
        for c in self.effects(ai, tag_index, t_s, a.position, p, heading) {
            match c {
                Cause::Drop => return Some(LinkTruth::Lost),
                Cause::Excess { dist, draw, .. } => {
                    dists.push(dist);
                    fixed = match draw {
                        Draw::Field(i) => {
                            fixed.map(|f| f.max(dist.quantile(self.fields[i].uniform(p.x, p.y))))
                        }
                        Draw::Epoch | Draw::Body => None,
                    };
                }
            }
        }
        if dists.is_empty() {
            return Some(LinkTruth::Los);
        }
        let (mean_m, var_m2) = if dists.iter().all(|d| d.tail.is_none()) {
            let intervals: Vec<(f64, f64)> = dists.iter().map(|d| (d.lo_m, d.hi_m)).collect();
            max_uniform_moments(&intervals)
        } else {
            let mut key: Vec<[u64; 6]> = dists.iter().map(ExcessDist::key).collect();
            key.sort_unstable();
            let mut cache = self
                .moments
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            *cache.entry(key).or_insert_with(|| max_moments(&dists))
        };
        // Ultrasonic ranges carry no proportional bias; RF ranges scale the whole path,
        // excess included (`measure`).
        let gain = match a.ranging {
            Ranging::Ultrasonic => 1.0,
            Ranging::Css | Ranging::Uwb => 1.0 + a.bias,
        };
        Some(LinkTruth::Nlos {
            excess_mean_m: gain * mean_m,
            excess_variance_m2: gain * gain * var_m2,
            fixed_excess_m: fixed.map(|f| gain * f),
        })
    }

    /// The frame body for a path of length `path_m` to anchor `a`, with the technology's
    /// noise; `None` when the value would not be a valid frame.
    fn measure(
        &self,
        a: &SimAnchor,
        path_m: f64,
        tag_drift: f64,
        rng: &mut ChaCha8Rng,
    ) -> Option<Body> {
        // Draw the same number of variates whatever the settings, so that one setting does
        // not shift the random sequence of the others.
        let u: f64 = rng.random();
        let z = normal(rng);
        match a.ranging {
            Ranging::Ultrasonic => {
                let n = &self.noise.ultrasonic;
                let range_m =
                    (path_m + n.threshold_wavelengths * a.wavelength_m * u + n.sigma_m * z)
                        .max(0.0);
                let tof_s = range_m / self.speed_of_sound_mps;
                (tof_s <= MAX_DURATION_S).then(|| Body::Toa {
                    anchor: a.id.clone(),
                    tof_s,
                    temp_c: self.temp_c,
                })
            }
            Ranging::Css | Ranging::Uwb => {
                let var = match a.ranging {
                    Ranging::Css => self.noise.css.variance_m2,
                    _ => self.noise.uwb.variance_m2,
                };
                let range_m = (path_m * (1.0 + a.bias) + var.sqrt() * z).max(0.0);
                let reply_a_s = self.reply_s(rng);
                let reply_b_s = self.reply_s(rng);
                if range_m > MAX_DISTANCE_M {
                    return None;
                }
                Some(match self.rf_frames {
                    RfFrames::Range => Body::Range {
                        anchor: a.id.clone(),
                        distance_m: range_m,
                    },
                    RfFrames::Twr => {
                        let [round_a_s, reply_a_s, round_b_s, reply_b_s] = twr_timings(
                            range_m / SPEED_OF_LIGHT_MPS,
                            reply_a_s,
                            reply_b_s,
                            a.drift,
                            tag_drift,
                        );
                        Body::Twr {
                            anchor: a.id.clone(),
                            round_a_s,
                            reply_a_s,
                            round_b_s,
                            reply_b_s,
                        }
                    }
                })
            }
        }
    }

    fn reply_s(&self, rng: &mut ChaCha8Rng) -> f64 {
        self.twr.reply_min_s + (self.twr.reply_max_s - self.twr.reply_min_s) * rng.random::<f64>()
    }
}

pub(super) fn tag_state(t: &TagSpec, seed: u64, facility: &Facility, drift_ppm: f64) -> TagState {
    let id = t.id.as_str();
    let z = t.height_m.unwrap_or(facility.tracking.tag_height_m);
    let mut motion = Motion::new(t, z, stream(seed, "tag", id, Purpose::Motion));
    let motion_template = t.body_shadowing.is_some().then(|| motion.clone());
    // Default phase from the id (not the seed): spreads many tags' epochs evenly over the
    // period and keeps the time grid when only the seed changes.
    let phase_s = t.phase_s.unwrap_or_else(|| {
        (fnv1a(&[b"phase", id.as_bytes()]) >> 11) as f64 / (1u64 << 53) as f64 / t.rate_hz
    });
    let mut clock = stream(seed, "tag", id, Purpose::Clock);
    let clock_drift = drift_ppm * 1e-6 * (2.0 * clock.random::<f64>() - 1.0);
    let odom = match t.odometry {
        OdometrySpec::None => None,
        OdometrySpec::Displacement {
            rate_hz,
            scale_error,
            heading_bias_rad_per_s,
            noise_m,
        } => Some((
            OdomForm::Displacement { noise_m },
            rate_hz,
            scale_error,
            heading_bias_rad_per_s,
        )),
        OdometrySpec::Velocity {
            rate_hz,
            scale_error,
            heading_bias_rad_per_s,
            speed_noise_mps,
            heading_noise_rad,
        } => Some((
            OdomForm::Velocity {
                speed_noise_mps,
                heading_noise_rad,
            },
            rate_hz,
            scale_error,
            heading_bias_rad_per_s,
        )),
    }
    .map(
        |(form, rate_hz, scale_error, heading_bias_rad_per_s)| OdomState {
            form,
            rate_hz,
            scale: 1.0 + scale_error,
            heading_bias_rad_per_s,
            rng: stream(seed, "tag", id, Purpose::Odometry),
            next_j: 1,
            prev_s: phase_s,
            // The odometry counts from the tag's first epoch; the motion is queried there first.
            prev_pos: motion.at(phase_s),
            heading_rad: 0.0,
        },
    );
    TagState {
        id: t.id.clone(),
        rate_hz: t.rate_hz,
        phase_s,
        next_k: 0,
        motion,
        rng: stream(seed, "tag", id, Purpose::Ranging),
        clock_drift,
        slots: ranged_anchors(t, facility).collect(),
        pending: VecDeque::with_capacity(facility.anchors.len()),
        odom,
        body_rng: stream(seed, "tag", id, Purpose::Body),
        loss_rng: stream(seed, "tag", id, Purpose::Loss),
        motion_template,
    }
}

/// The body shadowing of tag `t`, with the facing of a wearer who never walks drawn from
/// its own stream (not the per-epoch body stream, which it would shift).
pub(super) fn body(t: &TagSpec, seed: u64) -> Option<BodyShadow> {
    let b = t.body_shadowing.as_ref()?;
    let mut rng = stream(seed, "tag", t.id.as_str(), Purpose::Facing);
    Some(BodyShadow {
        excess: ExcessDist::uniform(b.excess_m[0], b.excess_m[1]),
        loss: b.loss,
        cos_half: b.half_angle_deg.to_radians().cos(),
        facing_rad: wrap_rad(2.0 * std::f64::consts::PI * rng.random::<f64>()),
    })
}
