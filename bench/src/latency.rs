//! Latency histograms: `hdrhistogram` for the quantiles, plus the exact sum and maximum.
//!
//! Three significant digits: every quantile is within 0.1 % of the true sample (10 µs at
//! 10 ms), far finer than the run-to-run noise, in about 200 KB per histogram for anything
//! from 1 µs to an hour. Quantiles are reported as the upper edge of the sample's bucket,
//! clipped to the exact maximum.

use hdrhistogram::Histogram;

use crate::report::LatencyReport;

/// The largest latency tracked, µs (one hour); larger samples are recorded as this.
const MAX_TRACKED_US: u64 = 3_600_000_000;
/// Samples at or above this count as "over 10 ms" (a bucket boundary at three digits, so the
/// share is exact).
const OVER_US: u64 = 10_000;

/// One latency distribution, in microseconds.
#[derive(Debug, Clone)]
pub(crate) struct Latency {
    hist: Histogram<u64>,
    sum_us: u128,
    max_us: u64,
}

impl Latency {
    pub(crate) fn new() -> Self {
        Self {
            // Constant, valid bounds (low >= 1, high >= 2 * low, 3 digits): cannot fail.
            hist: Histogram::new_with_bounds(1, MAX_TRACKED_US, 3)
                .expect("constant histogram bounds are valid"),
            sum_us: 0,
            max_us: 0,
        }
    }

    pub(crate) fn add(&mut self, us: u64) {
        self.hist.saturating_record(us);
        self.sum_us += u128::from(us);
        self.max_us = self.max_us.max(us);
    }

    pub(crate) fn merge(&mut self, other: &Latency) {
        // Both have the same bounds, which is the only way `add` can fail.
        let _ = self.hist.add(&other.hist);
        self.sum_us += other.sum_us;
        self.max_us = self.max_us.max(other.max_us);
    }

    /// The `q` quantile, ms.
    pub(crate) fn quantile_ms(&self, q: f64) -> f64 {
        if self.hist.is_empty() {
            return 0.0;
        }
        self.hist.value_at_quantile(q).min(self.max_us) as f64 / 1e3
    }

    pub(crate) fn report(&self) -> LatencyReport {
        let n = self.hist.len();
        LatencyReport {
            count: n,
            mean: if n == 0 {
                0.0
            } else {
                self.sum_us as f64 / n as f64 / 1e3
            },
            p50: self.quantile_ms(0.50),
            p90: self.quantile_ms(0.90),
            p99: self.quantile_ms(0.99),
            p999: self.quantile_ms(0.999),
            max: self.max_us as f64 / 1e3,
            share_over_10ms: if n == 0 {
                0.0
            } else {
                (n - self.hist.count_between(0, OVER_US - 1)) as f64 / n as f64
            },
        }
    }
}
