//! Accuracy against ground truth: interpolating a truth track, summarising errors, checking
//! that the reported covariance is consistent with them (NEES and 95 % ellipse coverage), and
//! the per-epoch Cramér-Rao bound with LOS and NLOS links told apart.
//!
//! Used by `belfryd replay --truth`, the accuracy table of `docs/accuracy.md` and the
//! scenario tests, so every figure Belfry quotes comes from the same arithmetic: each of them
//! feeds its estimates and the truth into a [`Tally`].

use belfry_proto::api::Estimate;
use serde::Serialize;

use crate::geometry::{self, GeometryError};
use crate::{Dims, HasPosition, Vector3};

/// The 95 % quantile of the chi-square distribution with 2 degrees of freedom, `-2 ln 0.05`:
/// a consistent filter's x-y NEES stays at or below it in 95 % of epochs.
pub const CHI2_2DOF_95: f64 = 5.991_464_547_107_979;

/// A truth track of one tag: samples in increasing `t`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TruthTrack {
    samples: Vec<(f64, Vector3<f64>)>,
}

impl TruthTrack {
    /// A track from samples; they are sorted by time.
    #[must_use]
    pub fn new(mut samples: Vec<(f64, Vector3<f64>)>) -> Self {
        samples.sort_by(|a, b| a.0.total_cmp(&b.0));
        Self { samples }
    }

    /// Number of samples.
    #[must_use]
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether there are no samples.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The true position at `t`, linearly interpolated; `None` outside the sampled span.
    #[must_use]
    pub fn at(&self, t: f64) -> Option<Vector3<f64>> {
        let s = &self.samples;
        let i = s.partition_point(|(ts, _)| *ts < t);
        if i < s.len() && (s[i].0 - t).abs() < 1e-9 {
            return Some(s[i].1);
        }
        if i == 0 || i >= s.len() {
            return None;
        }
        let (t0, p0) = s[i - 1];
        let (t1, p1) = s[i];
        let w = (t - t0) / (t1 - t0);
        Some(p0 + (p1 - p0) * w)
    }
}

/// Error statistics of a set of position errors, metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ErrorSummary {
    /// Number of errors.
    pub n: usize,
    /// Mean error.
    pub mean_m: f64,
    /// Root mean square error.
    pub rmse_m: f64,
    /// 95th percentile (nearest rank).
    pub p95_m: f64,
    /// Largest error.
    pub max_m: f64,
}

impl ErrorSummary {
    /// Summarises `errors` (metres); `None` when empty.
    #[must_use]
    pub fn of(errors: &[f64]) -> Option<Self> {
        if errors.is_empty() {
            return None;
        }
        let mut sorted = errors.to_vec();
        sorted.sort_by(f64::total_cmp);
        let n = sorted.len();
        #[allow(clippy::cast_precision_loss)]
        let nf = n as f64;
        let mean = sorted.iter().sum::<f64>() / nf;
        let rmse = (sorted.iter().map(|e| e * e).sum::<f64>() / nf).sqrt();
        // Nearest-rank percentile: the smallest value with at least 95 % at or below it.
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let rank = ((0.95 * nf).ceil() as usize).clamp(1, n);
        Some(Self {
            n,
            mean_m: mean,
            rmse_m: rmse,
            p95_m: sorted[rank - 1],
            max_m: sorted[n - 1],
        })
    }
}

/// The normalised estimation error squared of the x-y position, `e^T P_xy^-1 e`, with `e` the
/// x-y error (estimate minus truth, metres) and `P_xy` the 2x2 x-y block of the covariance
/// `cov_m2` (upper triangle `[xx, xy, xz, yy, yz, zz]`, m^2, as in an [`Estimate`]). With a
/// consistent covariance it is chi-square with 2 degrees of freedom (mean 2). `None` when the
/// block is not positive definite (or not finite): such an estimate claims an ellipse that
/// does not exist.
#[must_use]
pub fn nees_xy(error_m: [f64; 2], cov_m2: &[f64; 6]) -> Option<f64> {
    let (xx, xy, yy) = (cov_m2[0], cov_m2[1], cov_m2[3]);
    let det = xx * yy - xy * xy;
    if !(xx > 0.0 && det > 0.0 && det.is_finite()) {
        return None;
    }
    let [ex, ey] = error_m;
    // The inverse of [[xx, xy], [xy, yy]] is [[yy, -xy], [-xy, xx]] / det.
    let nees = (yy * ex * ex - 2.0 * xy * ex * ey + xx * ey * ey) / det;
    nees.is_finite().then_some(nees)
}

/// Consistency of reported covariances with the errors they describe.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ConsistencySummary {
    /// Number of estimates scored.
    pub n: usize,
    /// Mean x-y NEES over the estimates with a positive definite x-y covariance; 2 when
    /// consistent, above when overconfident, below when too cautious.
    pub mean_nees: f64,
    /// Share of the `n` estimates whose truth lies in the 95 % ellipse
    /// (NEES <= [`CHI2_2DOF_95`]), percent; 95 when consistent. An estimate without a positive
    /// definite covariance counts as outside.
    pub coverage_95_pct: f64,
    /// Estimates whose x-y covariance was not positive definite.
    pub not_positive_definite: usize,
}

impl ConsistencySummary {
    /// Summarises per-estimate NEES values (`None`: no positive definite covariance); `None`
    /// when empty.
    #[must_use]
    pub fn of(nees: &[Option<f64>]) -> Option<Self> {
        if nees.is_empty() {
            return None;
        }
        let valid: Vec<f64> = nees.iter().filter_map(|x| *x).collect();
        let inside = valid.iter().filter(|&&x| x <= CHI2_2DOF_95).count();
        #[allow(clippy::cast_precision_loss)]
        let (n, nv) = (nees.len() as f64, valid.len() as f64);
        Some(Self {
            n: nees.len(),
            mean_nees: if valid.is_empty() {
                f64::NAN
            } else {
                valid.iter().sum::<f64>() / nv
            },
            #[allow(clippy::cast_precision_loss)]
            coverage_95_pct: 100.0 * inside as f64 / n,
            not_positive_definite: nees.len() - valid.len(),
        })
    }
}

/// The scores of a set of estimates against the truth: the 3-D error and the x-y NEES of each.
/// One type for every tool, so that a figure means the same wherever it is printed.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Tally {
    errors_m: Vec<f64>,
    nees: Vec<Option<f64>>,
}

impl Tally {
    /// An empty tally.
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// Scores `est` against the true position `truth_m` at its time.
    pub fn push(&mut self, est: &Estimate, truth_m: Vector3<f64>) {
        let e = est.position() - truth_m;
        self.errors_m.push(e.norm());
        self.nees.push(nees_xy([e.x, e.y], &est.cov));
    }

    /// Number of estimates scored.
    #[must_use]
    pub fn len(&self) -> usize {
        self.errors_m.len()
    }

    /// Whether nothing was scored.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.errors_m.is_empty()
    }

    /// The 3-D errors, metres, in the order scored.
    #[must_use]
    pub fn errors_m(&self) -> &[f64] {
        &self.errors_m
    }

    /// Error statistics; `None` when empty.
    #[must_use]
    pub fn errors(&self) -> Option<ErrorSummary> {
        ErrorSummary::of(&self.errors_m)
    }

    /// Consistency statistics; `None` when empty.
    #[must_use]
    pub fn consistency(&self) -> Option<ConsistencySummary> {
        ConsistencySummary::of(&self.nees)
    }
}

/// Errors and consistency together, as `belfryd replay --truth` reports them per tag: the
/// error fields at the top level (as before), the consistency under `consistency`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AccuracySummary {
    /// Error statistics.
    #[serde(flatten)]
    pub errors: ErrorSummary,
    /// Consistency of the reported covariances.
    pub consistency: ConsistencySummary,
}

impl AccuracySummary {
    /// Both summaries of a tally; `None` when empty.
    #[must_use]
    pub fn of(tally: &Tally) -> Option<Self> {
        Some(Self {
            errors: tally.errors()?,
            consistency: tally.consistency()?,
        })
    }
}

/// One ranging link of an epoch, as a bound sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoundLink {
    /// Anchor position, metres.
    pub anchor_m: Vector3<f64>,
    /// Standard deviation of the range noise of the anchor's technology, metres.
    pub sigma_m: f64,
    /// For an NLOS link, the variance of its excess, m^2; `None` for a LOS link.
    pub nlos_excess_variance_m2: Option<f64>,
}

/// How a bound treats an epoch's NLOS links.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NlosTreatment {
    /// Leave them out: the Fisher information of the LOS links only.
    Drop,
    /// Keep them with their excess spread added to the noise: `s_j^2 = sigma_j^2 + sigma_e^2`
    /// (the information of an NLOS range entered as `y - mu_e`, Gaussian with that variance).
    Inflate,
}

/// The per-epoch Cramér-Rao figure `sqrt(trace(J^-1))`, metres, at the true position `at`,
/// with `J = sum_j H_j^T H_j / s_j^2` over the links `treatment` keeps.
///
/// # Errors
/// [`GeometryError::TooFewAnchors`] or [`GeometryError::Singular`] when the kept links do
/// not bound the position (fewer than the coordinates, or collinear with the tag); the other
/// errors of [`geometry::crlb_rms_m`].
pub fn epoch_crlb_m(
    links: &[BoundLink],
    at: Vector3<f64>,
    dims: Dims,
    treatment: NlosTreatment,
) -> Result<f64, GeometryError> {
    let mut anchors = Vec::with_capacity(links.len());
    let mut sigmas_m = Vec::with_capacity(links.len());
    for l in links {
        let s2 = match (treatment, l.nlos_excess_variance_m2) {
            (_, None) => l.sigma_m * l.sigma_m,
            (NlosTreatment::Drop, Some(_)) => continue,
            (NlosTreatment::Inflate, Some(v)) => l.sigma_m * l.sigma_m + v,
        };
        anchors.push(l.anchor_m);
        sigmas_m.push(s2.sqrt());
    }
    geometry::crlb_rms_m(&anchors, at, dims, &sigmas_m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn interpolates_and_refuses_to_extrapolate() {
        let tr = TruthTrack::new(vec![
            (2.0, Vector3::new(2.0, 0.0, 0.0)),
            (1.0, Vector3::new(0.0, 0.0, 0.0)),
        ]);
        assert_relative_eq!(tr.at(1.25).unwrap().x, 0.5);
        assert_relative_eq!(tr.at(2.0).unwrap().x, 2.0);
        assert!(tr.at(0.5).is_none());
        assert!(tr.at(2.5).is_none());
    }

    #[test]
    fn summary_by_hand() {
        // Errors 1..=20: mean 10.5, rms sqrt(2870/20), p95 = 19 (rank ceil(19.0) = 19), max 20.
        let e: Vec<f64> = (1..=20).map(f64::from).collect();
        let s = ErrorSummary::of(&e).unwrap();
        assert_eq!(s.n, 20);
        assert_relative_eq!(s.mean_m, 10.5);
        assert_relative_eq!(s.rmse_m, (2870.0f64 / 20.0).sqrt());
        assert_relative_eq!(s.p95_m, 19.0);
        assert_relative_eq!(s.max_m, 20.0);
        assert!(ErrorSummary::of(&[]).is_none());
    }

    /// `P_xy = [[4, 1], [1, 2]]` (det 7, inverse [[2, -1], [-1, 4]] / 7) and e = (1, 2):
    /// NEES = (2 - 4 + 16) / 7 = 2. A block with |xy| > sqrt(xx yy) is no covariance.
    #[test]
    fn nees_by_hand() {
        let cov = [4.0, 1.0, 0.7, 2.0, 0.3, 9.0];
        assert_relative_eq!(nees_xy([1.0, 2.0], &cov).unwrap(), 2.0, epsilon = 1e-12);
        assert_relative_eq!(nees_xy([-1.0, -2.0], &cov).unwrap(), 2.0, epsilon = 1e-12);
        // e = (1, -2): (2 + 4 + 16) / 7.
        assert_relative_eq!(
            nees_xy([1.0, -2.0], &cov).unwrap(),
            22.0 / 7.0,
            epsilon = 1e-12
        );
        assert_eq!(nees_xy([0.0, 0.0], &cov), Some(0.0));
        assert!(nees_xy([1.0, 0.0], &[1.0, 2.0, 0.0, 1.0, 0.0, 1.0]).is_none());
        assert!(nees_xy([1.0, 0.0], &[0.0, 0.0, 0.0, 0.0, 0.0, 1.0]).is_none());
        assert!(nees_xy([1.0, 0.0], &[f64::NAN, 0.0, 0.0, 1.0, 0.0, 1.0]).is_none());
    }

    fn estimate(x: f64, y: f64, cov: [f64; 6]) -> Estimate {
        Estimate {
            tag: "T1".parse().unwrap(),
            t: 0.0,
            x,
            y,
            z: 1.0,
            cov,
            velocity: None,
            status: belfry_proto::api::Status::Ok,
            scale_factor: None,
            snapshot: false,
            ranges: Vec::new(),
        }
    }

    /// Errors drawn from N(0, P) with P = [[0.09, 0.03], [0.03, 0.04]] (Cholesky L =
    /// [[0.3, 0], [0.1, sqrt(0.03)]]): the 95 % ellipse holds about 95 % of them and the mean
    /// NEES is about 2 (chi-square, 2 dof: the standard error of the mean over 20,000 is
    /// 0.014, of the share 0.15 %). Reporting half the standard deviation (P / 4) makes the
    /// filter overconfident: the truth is inside for P(chi2_2 <= 5.991 / 4) =
    /// 1 - exp(-0.749) = 52.7 % and the mean NEES is 8.
    #[test]
    fn coverage_of_gaussian_errors() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut normal = || {
            // Box-Muller; 1 - u keeps the logarithm finite.
            let u: f64 = 1.0 - rng.random::<f64>();
            let v: f64 = rng.random();
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        };
        let cov = [0.09, 0.03, 0.0, 0.04, 0.0, 0.01];
        let small = cov.map(|c| c / 4.0);
        let (mut honest, mut over) = (Tally::new(), Tally::new());
        let truth = Vector3::new(3.0, 4.0, 1.0);
        for _ in 0..20_000 {
            let (z1, z2) = (normal(), normal());
            let (ex, ey) = (0.3 * z1, 0.1 * z1 + 0.03f64.sqrt() * z2);
            honest.push(&estimate(3.0 + ex, 4.0 + ey, cov), truth);
            over.push(&estimate(3.0 + ex, 4.0 + ey, small), truth);
        }
        let h = honest.consistency().unwrap();
        assert_eq!(h.n, 20_000);
        assert_eq!(h.not_positive_definite, 0);
        assert!((h.coverage_95_pct - 95.0).abs() < 0.6, "{h:?}");
        assert!((h.mean_nees - 2.0).abs() < 0.06, "{h:?}");
        let o = over.consistency().unwrap();
        assert!((o.coverage_95_pct - 52.7).abs() < 1.5, "{o:?}");
        assert!((o.mean_nees - 8.0).abs() < 0.25, "{o:?}");
        assert_eq!(honest.errors(), ErrorSummary::of(honest.errors_m()));
        let both = AccuracySummary::of(&honest).unwrap();
        assert_eq!(both.consistency, h);
        assert!(AccuracySummary::of(&Tally::new()).is_none());
    }

    #[test]
    fn consistency_counts_missing_covariances_as_outside() {
        let s = ConsistencySummary::of(&[Some(1.0), Some(7.0), None, Some(3.0)]).unwrap();
        assert_eq!(s.n, 4);
        assert_eq!(s.not_positive_definite, 1);
        assert_relative_eq!(s.mean_nees, 11.0 / 3.0);
        assert_relative_eq!(s.coverage_95_pct, 50.0);
        assert!(ConsistencySummary::of(&[]).is_none());
    }

    /// Four anchors in a square (0,0), (2,0), (0,2), (2,2), tag in the centre, 2-D, sigma
    /// 0.1 m, NLOS excess variance 3 sigma^2 (so s^2 = 4 sigma^2). The unit vectors are
    /// (+-1, +-1)/sqrt2, each H^T H a rank-one matrix with entries +-1/2.
    /// - All LOS: J = 2 / sigma^2 I, CRLB = sqrt(2 sigma^2 / 2) = sigma.
    /// - (0,2), (2,2) NLOS: the LOS pair (-1,-1)/sqrt2, (1,-1)/sqrt2 gives J = I / sigma^2,
    ///   CRLB = sqrt2 sigma; inflated J = (1 + 1/4) I / sigma^2, CRLB = sigma sqrt(2 / 1.25).
    /// - (0,0), (2,2) NLOS: the LOS pair is (1,-1)/sqrt2 and its opposite: J has rank one, no
    ///   bound; inflated J = 2 / sigma^2 u u^T + 1 / (2 sigma^2) v v^T (u, v the diagonals),
    ///   trace J^-1 = sigma^2 / 2 + 2 sigma^2, CRLB = sigma sqrt(2.5).
    /// - One LOS link: too few for two coordinates.
    #[test]
    fn los_only_and_inflated_bounds_by_hand() {
        let sigma = 0.1;
        let dims = Dims::Two { tag_height_m: 0.0 };
        let at = Vector3::new(1.0, 1.0, 0.0);
        let square = [(0.0, 0.0), (2.0, 0.0), (0.0, 2.0), (2.0, 2.0)];
        let links = |nlos: [bool; 4]| -> Vec<BoundLink> {
            square
                .iter()
                .zip(nlos)
                .map(|(&(x, y), n)| BoundLink {
                    anchor_m: Vector3::new(x, y, 0.0),
                    sigma_m: sigma,
                    nlos_excess_variance_m2: n.then_some(3.0 * sigma * sigma),
                })
                .collect()
        };
        let bound = |nlos, t| epoch_crlb_m(&links(nlos), at, dims, t);
        for t in [NlosTreatment::Drop, NlosTreatment::Inflate] {
            assert_relative_eq!(bound([false; 4], t).unwrap(), sigma, epsilon = 1e-12);
        }
        let top = [false, false, true, true];
        assert_relative_eq!(
            bound(top, NlosTreatment::Drop).unwrap(),
            2f64.sqrt() * sigma,
            epsilon = 1e-12
        );
        assert_relative_eq!(
            bound(top, NlosTreatment::Inflate).unwrap(),
            sigma * (2.0f64 / 1.25).sqrt(),
            epsilon = 1e-12
        );
        let diagonal = [true, false, false, true];
        assert!(matches!(
            bound(diagonal, NlosTreatment::Drop),
            Err(GeometryError::Singular { .. })
        ));
        assert_relative_eq!(
            bound(diagonal, NlosTreatment::Inflate).unwrap(),
            sigma * 2.5f64.sqrt(),
            epsilon = 1e-12
        );
        assert!(matches!(
            bound([true, true, true, false], NlosTreatment::Drop),
            Err(GeometryError::TooFewAnchors { needed: 2, got: 1 })
        ));
        assert!(matches!(
            bound([true; 4], NlosTreatment::Drop),
            Err(GeometryError::TooFewAnchors { needed: 2, got: 0 })
        ));
    }
}
