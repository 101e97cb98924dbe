//! Accuracy against ground truth: interpolating a truth track and summarising errors.
//!
//! Used by `belfryd replay --truth`, the accuracy table of `docs/accuracy.md` and the
//! scenario tests, so every figure Belfry quotes comes from the same arithmetic.

use serde::Serialize;

use crate::Vector3;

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
}
