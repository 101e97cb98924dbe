//! Tests of the hypotheses update and the odometry-driven model against independent
//! computations: a brute-force enumeration with batch formulas and explicit inverses, finite
//! differences, and a simulated robot whose gyro bias the filter must find.

use super::*;
use approx::assert_relative_eq;
use nalgebra::{DMatrix, DVector};

fn hyp_params() -> FilterParams {
    FilterParams {
        nlos: NlosMethod::Hypotheses,
        outlier_threshold: 1e12,
        ..FilterParams::default()
    }
}

/// An epoch updating the state directly (no prediction, no odometry).
fn at_rest() -> EpochInput {
    EpochInput {
        t: 0.0,
        dt_s: None,
        odometry_m: None,
        odometry_speed_mps: None,
        scale_prior: None,
    }
}

fn ceiling(xy: &[(f64, f64)]) -> Vec<Vector3<f64>> {
    xy.iter().map(|&(x, y)| Vector3::new(x, y, 6.0)).collect()
}

/// The spec's §3 written out the slow way: every label vector, the batch EKF update with an
/// explicit inverse, the weight from the Gaussian density with its determinant, collapse.
/// Returns (x, P, gamma).
fn brute_force(
    x: &[f64],
    p: &DMatrix<f64>,
    anchors: &[Vector3<f64>],
    ranges: &[EpochRange],
    tag_height_m: f64,
) -> (DVector<f64>, DMatrix<f64>, Vec<f64>) {
    let n = x.len();
    let m = ranges.len();
    let xv = DVector::from_column_slice(x);
    let pos = Vector3::new(x[0], x[1], tag_height_m);
    let mut h = DMatrix::zeros(m, n);
    let mut hx = DVector::zeros(m);
    for (k, a) in anchors.iter().enumerate() {
        let diff = pos - a;
        let d = diff.norm();
        for i in 0..2 {
            h[(k, i)] = diff[i] / d;
        }
        hx[k] = d;
    }
    let mut leaves = Vec::new();
    for labels in 0..(1u32 << m) {
        let b = |k: usize| f64::from((labels >> k) & 1);
        let mut r = DMatrix::zeros(m, m);
        let mut e = DVector::zeros(m);
        let mut ln_prior = 0.0;
        for (k, rg) in ranges.iter().enumerate() {
            r[(k, k)] = rg.variance_m2 + b(k) * rg.excess.1;
            e[k] = rg.range_m - b(k) * rg.excess.0 - hx[k];
            ln_prior += if b(k) == 1.0 {
                rg.prior_nlos.ln()
            } else {
                (1.0 - rg.prior_nlos).ln()
            };
        }
        let s = &h * p * h.transpose() + r;
        let s_inv = s.clone().try_inverse().unwrap();
        let k = p * h.transpose() * &s_inv;
        let xb = &xv + &k * &e;
        let pb = (DMatrix::identity(n, n) - &k * &h) * p;
        let ln_w =
            -0.5 * (e.transpose() * &s_inv * &e)[(0, 0)] - 0.5 * s.determinant().ln() + ln_prior;
        leaves.push((ln_w, xb, pb, labels));
    }
    let max = leaves.iter().map(|l| l.0).fold(f64::NEG_INFINITY, f64::max);
    let total: f64 = leaves.iter().map(|l| (l.0 - max).exp()).sum();
    let mut mean = DVector::zeros(n);
    let mut gamma = vec![0.0; m];
    for (ln_w, xb, _, labels) in &leaves {
        let w = (ln_w - max).exp() / total;
        mean += xb * w;
        for (k, g) in gamma.iter_mut().enumerate() {
            if (labels >> k) & 1 == 1 {
                *g += w;
            }
        }
    }
    let mut cov = DMatrix::zeros(n, n);
    for (ln_w, xb, pb, _) in &leaves {
        let w = (ln_w - max).exp() / total;
        let d = xb - &mean;
        cov += (pb + &d * d.transpose()) * w;
    }
    (mean, cov, gamma)
}

fn links(anchors: &[Vector3<f64>], ys: &[f64], priors: &[f64]) -> Vec<EpochRange> {
    anchors
        .iter()
        .zip(ys)
        .zip(priors)
        .map(|((a, &y), &pi)| EpochRange {
            anchor: *a,
            range_m: y,
            variance_m2: 0.01,
            scale_corrected: false,
            previous: None,
            excess: (1.15, 1.7f64.powi(2) / 12.0),
            prior_nlos: pi,
        })
        .collect()
}

#[test]
fn hypotheses_equal_the_brute_force_enumeration() {
    let anchors = ceiling(&[
        (3.0, 2.5),
        (14.5, 2.5),
        (3.0, 9.0),
        (14.5, 9.0),
        (8.0, 16.0),
    ]);
    let truth = Vector3::new(8.0, 6.0, 1.0);
    // Two links carry an excess (0.9 m, 1.6 m); the priors are mixed.
    let excess = [0.0, 0.9, 0.0, 1.6, 0.05];
    let ys: Vec<f64> = anchors
        .iter()
        .zip(excess)
        .map(|(a, e)| (truth - a).norm() + e)
        .collect();
    let priors = [0.1, 0.5, 0.3, 0.7, 0.5];
    let ranges = links(&anchors, &ys, &priors);
    let mut ekf = Ekf::<2>::new(2, 1.0, Vector3::new(8.3, 5.8, 1.0), 0.2);
    ekf.p[(0, 1)] = 0.05;
    ekf.p[(1, 0)] = 0.05;
    let (x0, p0) = (ekf.x, ekf.p);
    let mut out = [RangeOutcome::default(); 5];
    let input = at_rest();
    let summary = ekf.epoch(&hyp_params(), &input, &ranges, &mut out);
    assert_eq!(summary.used, 5);
    let p_dyn = DMatrix::from_fn(2, 2, |i, j| p0[(i, j)]);
    let (mean, cov, gamma) = brute_force(&[x0[0], x0[1]], &p_dyn, &anchors, &ranges, 1.0);
    for i in 0..2 {
        assert_relative_eq!(ekf.x[i], mean[i], epsilon = 1e-9);
        for j in 0..2 {
            assert_relative_eq!(ekf.p[(i, j)], cov[(i, j)], epsilon = 1e-9);
        }
    }
    for (o, g) in out.iter().zip(&gamma) {
        assert_relative_eq!(o.nlos_probability.unwrap(), *g, epsilon = 1e-9);
    }
    // And the labels come out as the excesses say.
    assert!(gamma[3] > 0.95, "{gamma:?}");
    assert!(gamma[0] < 0.05 && gamma[2] < 0.05, "{gamma:?}");
}

#[test]
fn links_beyond_the_limit_get_their_own_posterior_and_the_estimate_stays_close() {
    let anchors = ceiling(&[
        (3.0, 2.5),
        (14.5, 2.5),
        (3.0, 9.0),
        (14.5, 9.0),
        (8.0, 16.0),
        (20.0, 6.0),
    ]);
    let truth = Vector3::new(8.0, 6.0, 1.0);
    let excess = [0.0, 0.9, 0.0, 1.6, 0.0, 0.0];
    let ys: Vec<f64> = anchors
        .iter()
        .zip(excess)
        .map(|(a, e)| (truth - a).norm() + e)
        .collect();
    let ranges = links(&anchors, &ys, &[0.5; 6]);
    let input = at_rest();
    let mut full = Ekf::<2>::new(2, 1.0, Vector3::new(8.2, 5.9, 1.0), 0.1);
    let mut limited = full.clone();
    let mut out_full = [RangeOutcome::default(); 6];
    let mut out_limited = [RangeOutcome::default(); 6];
    full.epoch(&hyp_params(), &input, &ranges, &mut out_full);
    let p4 = FilterParams {
        max_hypothesis_links: 4,
        ..hyp_params()
    };
    limited.epoch(&p4, &input, &ranges, &mut out_limited);
    // Two links are unambiguous at the prediction and get their EM weight instead of being
    // enumerated: the result is near, not equal to, the full enumeration.
    assert!(
        (full.x - limited.x).norm() < 0.05,
        "{} {}",
        full.x,
        limited.x
    );
    assert!((full.x.fixed_rows::<2>(0) - truth.xy()).norm() < 0.1);
    for (a, b) in out_full.iter().zip(&out_limited) {
        let (a, b) = (a.nlos_probability.unwrap(), b.nlos_probability.unwrap());
        assert!((a - b).abs() < 0.1, "{a} {b}");
    }
}

#[test]
fn single_link_posterior_by_hand() {
    // e = 1.0, s = 0.02: LOS density exp(-25) / sqrt(0.02); NLOS (mu 1.15, var 0.24):
    // exp(-0.5 * 0.0225 / 0.26) / sqrt(0.26); prior 0.5.
    let l_los = (-0.5f64 * 1.0 / 0.02).exp() / 0.02f64.sqrt();
    let l_nlos = (-0.5f64 * 0.0225 / 0.26).exp() / 0.26f64.sqrt();
    let want = l_nlos / (l_nlos + l_los);
    let got = hypotheses::single_link_posterior(1.0, 0.02, 1.15, 0.24, 0.5);
    assert_relative_eq!(got, want, epsilon = 1e-12);
    // A zero innovation with a LOS-leaning prior: 0.1 * 0.155 / (0.1 * 0.155 + 0.9 * 7.07).
    let g = hypotheses::single_link_posterior(0.0, 0.02, 1.15, 0.24, 0.1);
    assert!((g - 0.0024).abs() < 0.0002, "{g}");
}

#[test]
fn an_outlier_under_both_labels_is_refused_unless_it_outvotes() {
    let anchors = ceiling(&[(3.0, 2.5), (14.5, 2.5), (3.0, 9.0), (14.5, 9.0)]);
    let truth = Vector3::new(8.0, 6.0, 1.0);
    let mut ys: Vec<f64> = anchors.iter().map(|a| (truth - a).norm()).collect();
    ys[2] += 15.0;
    let ranges = links(&anchors, &ys, &[0.3; 4]);
    let input = at_rest();
    let p = FilterParams {
        outlier_threshold: 100.0,
        ..hyp_params()
    };
    let mut ekf = Ekf::<2>::new(2, 1.0, truth, 0.01);
    let mut out = [RangeOutcome::default(); 4];
    let s = ekf.epoch(&p, &input, &ranges, &mut out);
    assert_eq!((s.used, s.gated), (3, 1));
    assert_eq!(out[2].fate, Fate::Gated);
    assert!((ekf.position() - truth).norm() < 0.01);
}

#[test]
fn odometry_prediction_by_hand_and_its_jacobian_by_finite_differences() {
    let noise = OdometryConfig {
        noise_m: 0.003,
        noise_fraction: 0.02,
        heading_noise_rad2_per_s: 1e-6,
        initial_heading_variance_rad2: 0.09,
        unreported_speed_mps: 2.0,
    };
    let mut ekf = Ekf::<3>::odometry(2, 0.5, Vector3::new(1.0, 2.0, 0.5), 0.01, 0.04);
    let alpha = 0.1;
    ekf.x[2] = alpha;
    let u = Vector3::new(0.3, -0.1, 0.0);
    let p0 = ekf.p;
    ekf.predict_odometry(0.1, Some(&u), 0.001, &noise);
    // p += R(-alpha) u.
    let (s, c) = alpha.sin_cos();
    assert_relative_eq!(ekf.x[0], 1.0 + c * 0.3 + s * -0.1, epsilon = 1e-12);
    assert_relative_eq!(ekf.x[1], 2.0 - s * 0.3 + c * -0.1, epsilon = 1e-12);
    assert_relative_eq!(ekf.x[2], alpha, epsilon = 1e-12);
    // F by central differences of the motion in alpha.
    let f = |a: f64| {
        let (s, c) = a.sin_cos();
        (c * u.x + s * u.y, -s * u.x + c * u.y)
    };
    let hstep = 1e-6;
    let (xp, yp) = f(alpha + hstep);
    let (xm, ym) = f(alpha - hstep);
    let dfx = (xp - xm) / (2.0 * hstep);
    let dfy = (yp - ym) / (2.0 * hstep);
    let mut fm = SMatrix::<f64, 3, 3>::identity();
    fm[(0, 2)] = dfx;
    fm[(1, 2)] = dfy;
    let q_pos = (0.003 + 0.02 * u.norm()).powi(2) + 0.001 * 0.1;
    let mut want = fm * p0 * fm.transpose();
    want[(0, 0)] += q_pos;
    want[(1, 1)] += q_pos;
    want[(2, 2)] += 1e-6 * 0.1;
    for i in 0..3 {
        for j in 0..3 {
            assert_relative_eq!(ekf.p[(i, j)], want[(i, j)], epsilon = 1e-9);
        }
    }
    // Without odometry: (speed dt)^2 per axis, the state unmoved.
    let before = ekf.clone();
    ekf.predict_odometry(0.5, None, 0.0, &noise);
    assert_eq!(ekf.x, before.x);
    assert_relative_eq!(ekf.p[(0, 0)], before.p[(0, 0)] + 1.0, epsilon = 1e-12);
}

/// A robot drives a 20 m x 6 m loop at 1 m/s for 10 minutes with odometry whose heading
/// drifts by 1 mrad/s (so after 10 minutes it points 0.6 rad off) and four UWB ranges an
/// epoch at 10 Hz: the filter must estimate the heading offset and keep centimetres.
#[test]
fn the_odometry_model_estimates_a_drifting_heading_offset() {
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let noise = Normal::new(0.0, 0.1).unwrap();
    let anchors = ceiling(&[(0.0, 0.0), (20.0, 0.0), (20.0, 6.0), (0.0, 6.0)]);
    let corners: [(f64, f64); 4] = [(1.0, 1.0), (19.0, 1.0), (19.0, 5.0), (1.0, 5.0)];
    let perimeter = 2.0 * (18.0 + 4.0);
    let at = |s: f64| {
        let mut s = s.rem_euclid(perimeter);
        for k in 0..4 {
            let (a, b) = (corners[k], corners[(k + 1) % 4]);
            let len = (b.0 - a.0).hypot(b.1 - a.1);
            if s <= len {
                let f = s / len;
                return Vector3::new(a.0 + f * (b.0 - a.0), a.1 + f * (b.1 - a.1), 0.5);
            }
            s -= len;
        }
        Vector3::new(corners[0].0, corners[0].1, 0.5)
    };
    let bias_rad_per_s = 1e-3;
    let mut params = FilterParams {
        process_noise: 1e-4,
        ..FilterParams::default()
    };
    // The offset is a random walk in the model but a ramp here: its intensity must let the
    // estimate follow 1 mrad/s (the default 1e-6 rad^2/s lags by about 0.03 rad).
    params.odometry.heading_noise_rad2_per_s = 1e-5;
    params.nlos = NlosMethod::None;
    let mut ekf = Ekf::<3>::odometry(2, 0.5, at(0.0), 0.01, 0.09);
    let mut out = [RangeOutcome::default(); 4];
    let dt = 0.1;
    let (mut sum_err, mut n) = (0.0, 0);
    for k in 1..=6000 {
        let t = f64::from(k) * dt;
        let (p0, p1) = (at(t - dt), at(t));
        let step = p1 - p0;
        // What the odometry reports: the true step rotated by the accumulated heading error.
        let a = bias_rad_per_s * t;
        let (s, c) = a.sin_cos();
        let u = Vector3::new(c * step.x - s * step.y, s * step.x + c * step.y, 0.0);
        let ys: Vec<f64> = anchors
            .iter()
            .map(|an| (p1 - an).norm() + noise.sample(&mut rng))
            .collect();
        let ranges: Vec<EpochRange> = anchors
            .iter()
            .zip(&ys)
            .map(|(an, &y)| EpochRange {
                anchor: *an,
                range_m: y,
                variance_m2: 0.01,
                scale_corrected: false,
                previous: None,
                excess: (1.0, 0.1),
                prior_nlos: 0.1,
            })
            .collect();
        let input = EpochInput {
            t,
            dt_s: Some(dt),
            odometry_m: Some(u),
            odometry_speed_mps: Some(1.0),
            scale_prior: None,
        };
        ekf.epoch(&params, &input, &ranges, &mut out);
        if t > 60.0 {
            sum_err += (ekf.position() - p1).norm();
            n += 1;
        }
    }
    let (alpha, var) = ekf.heading_offset().unwrap();
    let truth_alpha = bias_rad_per_s * 600.0;
    assert!(
        (alpha - truth_alpha).abs() < (3.0 * var.sqrt()).max(0.01),
        "alpha {alpha} against {truth_alpha} (sd {})",
        var.sqrt()
    );
    let mean = sum_err / f64::from(n);
    // Single-epoch UWB (4 ranges of 0.1 m) alone gives about 0.07 m; the odometry makes it
    // several times better.
    assert!(mean < 0.03, "mean error {mean}");
}
