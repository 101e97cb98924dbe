//! The NLOS excess as a distribution: uniform on `[lo, hi]`, optionally with a log-normal
//! tail; its quantile (how an excess is drawn from a uniform variate, per epoch or from the
//! field), its distribution function and the moments of the largest of several (the link
//! truth); and the smooth random field over the floor that fixes an obstacle's excess by
//! where the tag stands.
//!
//! Why a quantile map: one uniform variate gives one excess, so the per-epoch draw of the
//! plain model (`lo + (hi - lo) u`) stays bit for bit what it was, and the field only has to
//! supply a uniform variate that varies smoothly over the floor, `u = Phi(g(x, y))`.

use std::f64::consts::{PI, SQRT_2};

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::streams::normal;

/// The log-normal tail of an excess distribution: with probability `share` the excess is
/// `from_m + median_m * exp(sigma * Z)`, `Z` standard normal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Tail {
    pub(super) share: f64,
    pub(super) from_m: f64,
    pub(super) median_m: f64,
    pub(super) sigma: f64,
}

/// The marginal distribution of one excess: uniform on `[lo_m, hi_m]`, or, with a tail, that
/// uniform with probability `1 - tail.share` and the tail otherwise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct ExcessDist {
    pub(super) lo_m: f64,
    pub(super) hi_m: f64,
    pub(super) tail: Option<Tail>,
}

/// Keeps a probability off 0 and 1, where the normal quantile is infinite.
const P_EDGE: f64 = 1e-12;

impl ExcessDist {
    pub(super) fn uniform(lo_m: f64, hi_m: f64) -> Self {
        Self {
            lo_m,
            hi_m,
            tail: None,
        }
    }

    /// The excess at probability `u` in `[0, 1)`. Without a tail exactly `lo + (hi - lo) u`,
    /// the draw of the plain model (old scenarios keep their frames bit for bit).
    pub(super) fn quantile(&self, u: f64) -> f64 {
        let (lo, hi) = (self.lo_m, self.hi_m);
        match self.tail {
            None => lo + (hi - lo) * u,
            Some(t) => {
                let body = 1.0 - t.share;
                if u < body {
                    lo + (hi - lo) * (u / body)
                } else {
                    let v = ((u - body) / t.share).clamp(P_EDGE, 1.0 - P_EDGE);
                    t.from_m + t.median_m * (t.sigma * normal_quantile(v)).exp()
                }
            }
        }
    }

    /// `P(excess <= x)`.
    pub(super) fn cdf(&self, x: f64) -> f64 {
        let uniform = if x >= self.hi_m {
            1.0
        } else if x < self.lo_m {
            0.0
        } else if self.hi_m > self.lo_m {
            (x - self.lo_m) / (self.hi_m - self.lo_m)
        } else {
            1.0
        };
        match self.tail {
            None => uniform,
            Some(t) => {
                let tail = if x <= t.from_m {
                    0.0
                } else if t.sigma > 0.0 {
                    normal_cdf(((x - t.from_m) / t.median_m).ln() / t.sigma)
                } else if x >= t.from_m + t.median_m {
                    1.0
                } else {
                    0.0
                };
                (1.0 - t.share) * uniform + t.share * tail
            }
        }
    }

    /// The points where the distribution function has a kink (integration cuts).
    fn cuts(&self) -> impl Iterator<Item = f64> {
        let tail = self.tail.map(|t| t.from_m);
        [self.lo_m, self.hi_m].into_iter().chain(tail)
    }

    /// Bit patterns of the parameters: a key for the moments cache.
    pub(super) fn key(&self) -> [u64; 6] {
        let t = self.tail.unwrap_or(Tail {
            share: 0.0,
            from_m: 0.0,
            median_m: 0.0,
            sigma: 0.0,
        });
        [self.lo_m, self.hi_m, t.share, t.from_m, t.median_m, t.sigma].map(f64::to_bits)
    }
}

/// Mean and variance of the largest of independent excesses with these distributions, by
/// integrating the survival function `1 - F`, `F = prod_i F_i`: `E[X] = int_0^inf (1 - F)`,
/// `E[X^2] = int_0^inf 2 x (1 - F)`. Simpson's rule between the kinks up to the last one; the
/// tail beyond it in `w = ln(x - c)`, where the log-normal's survival is smooth. Accurate to
/// well under a per mille of the variance, which is all a bound needs.
pub(super) fn max_moments(dists: &[ExcessDist]) -> (f64, f64) {
    let lo = dists.iter().map(|d| d.lo_m).fold(0.0, f64::max);
    let mut cuts: Vec<f64> = dists
        .iter()
        .flat_map(ExcessDist::cuts)
        .filter(|&x| x > lo)
        .collect();
    cuts.push(lo);
    cuts.sort_by(f64::total_cmp);
    cuts.dedup();
    let survival = |x: f64| 1.0 - dists.iter().map(|d| d.cdf(x)).product::<f64>();
    // Below `lo` the survival is 1: E[X] gets lo, E[X^2] gets lo^2.
    let (mut m1, mut m2) = (lo, lo * lo);
    let mut simpson = |a: f64, b: f64, steps: usize, x_of: &dyn Fn(f64) -> (f64, f64)| {
        let h = (b - a) / steps as f64;
        for k in 0..=steps {
            let c = if k == 0 || k == steps {
                1.0
            } else if k % 2 == 1 {
                4.0
            } else {
                2.0
            };
            let (x, dx) = x_of(a + h * k as f64);
            let s = survival(x) * dx;
            m1 += c * h / 3.0 * s;
            m2 += c * h / 3.0 * 2.0 * x * s;
        }
    };
    for w in cuts.windows(2) {
        simpson(w[0], w[1], 64, &|x| (x, 1.0));
    }
    let last = cuts.last().copied().unwrap_or(lo);
    // Beyond the last kink only tails survive: x = last + e^w, dx = e^w dw.
    let far = dists
        .iter()
        .filter_map(|d| d.tail)
        .map(|t| t.from_m + t.median_m * (9.0 * t.sigma).exp())
        .fold(f64::NEG_INFINITY, f64::max);
    if far > last {
        let (a, b) = ((1e-7_f64).ln(), (far - last).ln());
        simpson(a, b, 512, &|w| (last + w.exp(), w.exp()));
    }
    (m1, (m2 - m1 * m1).max(0.0))
}

/// A smooth, stationary Gaussian random field over the floor: `g(x, y) = sqrt(2 / n)
/// sum_i cos(k_i . (x, y) + phi_i)` with wave vectors `k_i ~ N(0, I / l^2)` and phases
/// uniform, the spectral method. Its covariance over the draws is `exp(-r^2 / (2 l^2))`, its
/// marginal standard normal for many terms (24 terms: a Monte Carlo of the sum gives
/// 5.02 % +- 0.04 % above the normal 95 % quantile).
#[derive(Debug, Clone)]
pub(super) struct Field {
    /// `(kx, ky, phase)` per term, in 1/m and radians.
    terms: Vec<(f64, f64, f64)>,
    amplitude: f64,
}

impl Field {
    pub(super) fn new(correlation_m: f64, n: usize, rng: &mut ChaCha8Rng) -> Self {
        let terms = (0..n)
            .map(|_| {
                let kx = normal(rng) / correlation_m;
                let ky = normal(rng) / correlation_m;
                (kx, ky, 2.0 * PI * rng.random::<f64>())
            })
            .collect();
        Self {
            terms,
            amplitude: (2.0 / n.max(1) as f64).sqrt(),
        }
    }

    /// The field's value at `(x, y)`, about standard normal.
    pub(super) fn value(&self, x: f64, y: f64) -> f64 {
        self.amplitude
            * self
                .terms
                .iter()
                .map(|&(kx, ky, phase)| (kx * x + ky * y + phase).cos())
                .sum::<f64>()
    }

    /// A uniform variate in `(0, 1)` at `(x, y)`: `Phi(g(x, y))`.
    pub(super) fn uniform(&self, x: f64, y: f64) -> f64 {
        normal_cdf(self.value(x, y)).clamp(P_EDGE, 1.0 - P_EDGE)
    }
}

/// The standard normal distribution function, `Phi(x) = erfc(-x / sqrt 2) / 2`.
pub(super) fn normal_cdf(x: f64) -> f64 {
    0.5 * erfc(-x / SQRT_2)
}

/// The complementary error function, W. J. Cody's rational approximations as in Numerical
/// Recipes (`erfc` via Chebyshev fit, fractional error below 1.2e-7 everywhere): enough for
/// mapping a field value to a probability; no dependency for one function.
fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let r = t
        * (-z * z - 1.265_512_23
            + t * (1.000_023_68
                + t * (0.374_091_96
                    + t * (0.096_784_18
                        + t * (-0.186_288_06
                            + t * (0.278_868_07
                                + t * (-1.135_203_98
                                    + t * (1.488_515_87
                                        + t * (-0.822_152_23 + t * 0.170_872_77)))))))))
            .exp();
    if x >= 0.0 { r } else { 2.0 - r }
}

/// The standard normal quantile for `p` in `(0, 1)`, P. J. Acklam's rational approximation
/// (relative error below 1.2e-9).
pub(super) fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969_683_028_665_376e1,
        2.209_460_984_245_205e2,
        -2.759_285_104_469_687e2,
        1.383_577_518_672_69e2,
        -3.066_479_806_614_716e1,
        2.506_628_277_459_239,
    ];
    const B: [f64; 5] = [
        -5.447_609_879_822_406e1,
        1.615_858_368_580_409e2,
        -1.556_989_798_598_866e2,
        6.680_131_188_771_972e1,
        -1.328_068_155_288_572e1,
    ];
    const C: [f64; 6] = [
        -7.784_894_002_430_293e-3,
        -3.223_964_580_411_365e-1,
        -2.400_758_277_161_838,
        -2.549_732_539_343_734,
        4.374_664_141_464_968,
        2.938_163_982_698_783,
    ];
    const D: [f64; 4] = [
        7.784_695_709_041_462e-3,
        3.224_671_290_700_398e-1,
        2.445_134_137_142_996,
        3.754_408_661_907_416,
    ];
    const LOW: f64 = 0.024_25;
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    if p < LOW {
        tail((-2.0 * p.ln()).sqrt())
    } else if p <= 1.0 - LOW {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    } else {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    }
}
