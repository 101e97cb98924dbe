//! The filter's unit tests: hand-derived values and an independent reference.

use super::*;
use approx::assert_relative_eq;
use nalgebra::{DMatrix, DVector};

fn params() -> FilterParams {
    FilterParams {
        process_noise: 0.01,
        nlos: NlosMethod::None,
        window_factor: 4.0,
        etoa_window: EtoaWindow::Published,
        window_sigmas: 3.0,
        max_speed_mps: 0.5,
        noise_margin_m: None,
        replaced_variance_factor: 4.0,
        gate_threshold: None,
        scale_smoothing_s: 0.0,
        ..FilterParams::default()
    }
}

fn square() -> [Vector3<f64>; 4] {
    [
        Vector3::new(0.0, 0.0, 0.0),
        Vector3::new(9.0, 0.0, 0.0),
        Vector3::new(9.0, 9.0, 0.0),
        Vector3::new(0.0, 9.0, 0.0),
    ]
}

fn ranges_of(anchors: &[Vector3<f64>], ys: &[f64], var: f64, scale: bool) -> Vec<EpochRange> {
    anchors
        .iter()
        .zip(ys)
        .map(|(a, &y)| EpochRange {
            anchor: *a,
            range_m: y,
            variance_m2: var,
            scale_corrected: scale,
            previous: None,
            excess: (1.15, 0.2),
            prior_nlos: 0.5,
        })
        .collect()
}

/// The spec's batch EKF update, written with dynamic matrices and an explicit inverse:
/// an independent computation to compare the sequential Joseph updates against.
fn batch_update(
    x: &[f64],
    p: &DMatrix<f64>,
    anchors: &[Vector3<f64>],
    y: &[f64],
    r: f64,
) -> (DVector<f64>, DMatrix<f64>) {
    let n = x.len();
    let m = anchors.len();
    let xv = DVector::from_column_slice(x);
    let mut h = DMatrix::zeros(m, n);
    let mut e = DVector::zeros(m);
    for (k, a) in anchors.iter().enumerate() {
        let pos = Vector3::new(x[0], x[1], if n == 3 { x[2] } else { 0.0 });
        let diff = pos - a;
        let d = diff.norm();
        for i in 0..n {
            h[(k, i)] = diff[i] / d;
        }
        e[k] = y[k] - d;
    }
    let q = DMatrix::identity(m, m) * r;
    let s = &h * p * h.transpose() + q;
    let k = p * h.transpose() * s.try_inverse().unwrap();
    let x_new = &xv + &k * e;
    let p_new = (DMatrix::identity(n, n) - &k * &h) * p;
    (x_new, p_new)
}

#[test]
fn sequential_update_equals_the_batch_formula() {
    let anchors = square();
    let ys = [5.1, 6.3, 7.2, 5.9];
    let mut ekf = Ekf::<2>::new(2, 0.0, Vector3::new(4.0, 3.5, 0.0), 1.0);
    ekf.p[(0, 1)] = 0.3;
    ekf.p[(1, 0)] = 0.3;
    let p0 = DMatrix::from_fn(2, 2, |i, j| ekf.p[(i, j)]);
    let (xb, pb) = batch_update(&[4.0, 3.5], &p0, &anchors, &ys, 0.8547);
    let mut out = [RangeOutcome::default(); 4];
    let input = EpochInput {
        t: 0.0,
        dt_s: None,
        odometry_m: None,
        odometry_speed_mps: None,
        scale_prior: None,
    };
    ekf.epoch(
        &params(),
        &input,
        &ranges_of(&anchors, &ys, 0.8547, false),
        &mut out,
    );
    assert_relative_eq!(ekf.x[0], xb[0], epsilon = 1e-12);
    assert_relative_eq!(ekf.x[1], xb[1], epsilon = 1e-12);
    for i in 0..2 {
        for j in 0..2 {
            assert_relative_eq!(ekf.p[(i, j)], pb[(i, j)], epsilon = 1e-12);
        }
    }
}

#[test]
fn prediction_by_hand() {
    let mut ekf = Ekf::<2>::new(2, 0.0, Vector3::new(1.0, 2.0, 0.0), 1.0);
    ekf.predict(0.5, Some(&Vector3::new(0.2, -0.1, 0.0)), 0.01);
    assert_relative_eq!(ekf.x[0], 1.2);
    assert_relative_eq!(ekf.x[1], 1.9);
    assert_relative_eq!(ekf.p[(0, 0)], 1.005);
    assert_relative_eq!(ekf.p[(0, 1)], 0.0);
    // Constant velocity, 1-D view of x: F = [[1, dt], [0, 1]], P0 = I, dt = 2, q = 0.5:
    // F P F^T = [[1 + 4, 2], [2, 1]]; Q = [[0.5*8/3, 0.5*4/2], [1, 0.5*2]].
    let mut cv = Ekf::<4>::new(2, 0.0, Vector3::new(0.0, 0.0, 0.0), 1.0);
    cv.x[2] = 0.3; // vx
    cv.predict(2.0, None, 0.5);
    assert_relative_eq!(cv.x[0], 0.6);
    assert_relative_eq!(cv.p[(0, 0)], 5.0 + 4.0 / 3.0);
    assert_relative_eq!(cv.p[(0, 2)], 2.0 + 1.0);
    assert_relative_eq!(cv.p[(2, 2)], 1.0 + 1.0);
    assert_relative_eq!(cv.p[(0, 1)], 0.0);
}

#[test]
fn scale_correction_by_hand() {
    // Prediction at the centre of the 9 m square: every predicted range is
    // sqrt(2) * 4.5 = 6.3640 m. Measured ranges 18 % long: the factor must be 1/1.18 and
    // the corrected ranges equal the predicted ones, so the innovation vanishes.
    let anchors = square();
    let h = (2.0f64).sqrt() * 4.5;
    let ys = [h * 1.18; 4];
    let mut ekf = Ekf::<2>::new(2, 0.0, Vector3::new(4.5, 4.5, 0.0), 1.0);
    let mut out = [RangeOutcome::default(); 4];
    let input = EpochInput {
        t: 0.0,
        dt_s: None,
        odometry_m: None,
        odometry_speed_mps: None,
        scale_prior: None,
    };
    let s = ekf.epoch(
        &params(),
        &input,
        &ranges_of(&anchors, &ys, 0.85, true),
        &mut out,
    );
    assert_relative_eq!(s.scale_factor.unwrap(), 1.0 / 1.18, epsilon = 1e-12);
    for o in out {
        assert_relative_eq!(o.used_m, h, epsilon = 1e-12);
        assert_relative_eq!(o.innovation_m, 0.0, epsilon = 1e-12);
    }
    assert_relative_eq!(ekf.x[0], 4.5, epsilon = 1e-12);
    // Without the correction the same ranges pull the estimate nowhere (symmetry) but the
    // innovation is the full 18 %.
    let mut plain = Ekf::<2>::new(2, 0.0, Vector3::new(4.5, 4.5, 0.0), 1.0);
    plain.epoch(
        &params(),
        &input,
        &ranges_of(&anchors, &ys, 0.85, false),
        &mut out,
    );
    assert_relative_eq!(out[0].innovation_m, h * 0.18, epsilon = 1e-12);
}

#[test]
fn smoothed_scale_factor_moves_by_dt_over_tau() {
    // Raw factor 1/1.18 (as in `scale_correction_by_hand`); prior 1.0, dt 0.5 s, tau 5 s:
    // applied = 1 + (0.5 / 5) (1/1.18 - 1) = 0.98474...
    let anchors = square();
    let h = (2.0f64).sqrt() * 4.5;
    let ys = [h * 1.18; 4];
    let mut p = params();
    p.scale_smoothing_s = 5.0;
    p.process_noise = 0.0;
    let mut ekf = Ekf::<2>::new(2, 0.0, Vector3::new(4.5, 4.5, 0.0), 1.0);
    let mut out = [RangeOutcome::default(); 4];
    let input = EpochInput {
        t: 0.0,
        dt_s: Some(0.5),
        odometry_m: None,
        odometry_speed_mps: None,
        scale_prior: Some(1.0),
    };
    let s = ekf.epoch(&p, &input, &ranges_of(&anchors, &ys, 0.85, true), &mut out);
    assert_relative_eq!(
        s.scale_factor.unwrap(),
        1.0 + 0.1 * (1.0 / 1.18 - 1.0),
        epsilon = 1e-12
    );
    assert_relative_eq!(
        out[0].used_m,
        h * 1.18 * s.scale_factor.unwrap(),
        epsilon = 1e-12
    );
}

#[test]
fn etoa_window_by_hand() {
    // prev 2.5 m, dz 1.5 m -> horizontal 2.0 m; reach 0.4 m -> [1.6, 2.4] horizontally:
    // r_low = sqrt(1.6^2 + 1.5^2) = 2.19317, r_high = sqrt(2.4^2 + 1.5^2) = 2.83019.
    let (lo, hi) = etoa_window(2.5, 1.5, 0.4);
    assert_relative_eq!(lo, (1.6f64 * 1.6 + 2.25).sqrt(), epsilon = 1e-12);
    assert_relative_eq!(hi, (2.4f64 * 2.4 + 2.25).sqrt(), epsilon = 1e-12);
    // A reach beyond the horizontal distance clamps r_low at dz.
    assert_relative_eq!(etoa_window(2.5, 1.5, 3.0).0, 1.5, epsilon = 1e-12);
}

#[test]
fn predicted_etoa_window_by_hand() {
    // Predicted range 5.0 m, reach 4 * 0.5 m/s * 0.1 s = 0.2 m, spread 3 * 0.1 m = 0.3 m:
    // [4.5, 5.5]; clamped at zero close to the anchor.
    let (lo, hi) = etoa_predicted_window(5.0, 0.2, 0.3);
    assert_relative_eq!(lo, 4.5, epsilon = 1e-12);
    assert_relative_eq!(hi, 5.5, epsilon = 1e-12);
    assert_relative_eq!(etoa_predicted_window(0.3, 0.2, 0.3).0, 0.0);
    // In an epoch: prediction at (3, 4) with P = 0.01 I, so sqrt(H P H^T) = 0.1 m for every
    // anchor; dt 0.1 s, V 0.5 m/s, k 4: reach 0.2 m; 3 sigma = 0.3 m; noise margin
    // 3 * 0.01 m. Half-width 0.53 m: an excess of 0.52 m is used, 0.54 m replaced.
    let anchors = square();
    let truth = Vector3::new(3.0, 4.0, 0.0);
    let mut p = params();
    p.nlos = NlosMethod::Etoa;
    p.etoa_window = EtoaWindow::Predicted;
    p.process_noise = 0.0;
    let input = EpochInput {
        t: 0.0,
        dt_s: Some(0.1),
        odometry_m: None,
        odometry_speed_mps: None,
        scale_prior: None,
    };
    for (excess, fate) in [
        (0.52, Fate::Used),
        (0.54, Fate::ReplacedNlos),
        (-0.52, Fate::Used),
        (-0.54, Fate::ReplacedNlos),
    ] {
        let mut ys: Vec<f64> = anchors.iter().map(|a| (truth - a).norm()).collect();
        ys[1] += excess;
        let mut ranges = ranges_of(&anchors, &ys, 0.0001, false);
        for r in &mut ranges {
            // Far in the past: the published window would accept anything.
            r.previous = Some((0.0, -100.0));
        }
        let mut ekf = Ekf::<2>::new(2, 0.0, truth, 0.01);
        let mut out = [RangeOutcome::default(); 4];
        ekf.epoch(&p, &input, &ranges, &mut out);
        assert_eq!(out[1].fate, fate, "excess {excess}");
    }
}

#[test]
fn a_replaced_range_leaves_the_covariance_at_the_prediction() {
    // One range, replaced: with the predicted window P after the epoch equals the predicted
    // P (no update); with the published window the replaced range shrinks it.
    let anchor = [Vector3::new(0.0, 0.0, 0.0)];
    let truth = Vector3::new(3.0, 4.0, 0.0);
    let mut ranges = ranges_of(&anchor, &[5.0 + 1.5], 0.0001, false);
    ranges[0].previous = Some((5.0, -0.1));
    let input = EpochInput {
        t: 0.0,
        dt_s: Some(0.1),
        odometry_m: None,
        odometry_speed_mps: None,
        scale_prior: None,
    };
    let mut p = params();
    p.nlos = NlosMethod::Etoa;
    let mut predicted_p = Ekf::<2>::new(2, 0.0, truth, 0.01);
    predicted_p.predict(0.1, None, p.process_noise);
    let mut out = [RangeOutcome::default(); 1];

    p.etoa_window = EtoaWindow::Predicted;
    let mut ekf = Ekf::<2>::new(2, 0.0, truth, 0.01);
    let s = ekf.epoch(&p, &input, &ranges, &mut out);
    assert_eq!((s.used, s.replaced), (0, 1));
    assert_eq!(out[0].fate, Fate::ReplacedNlos);
    assert_relative_eq!(out[0].used_m, 5.0, epsilon = 1e-12);
    assert_eq!(ekf.p, predicted_p.p);
    assert_eq!(ekf.x, predicted_p.x);

    p.etoa_window = EtoaWindow::Published;
    let mut ekf = Ekf::<2>::new(2, 0.0, truth, 0.01);
    ekf.epoch(&p, &input, &ranges, &mut out);
    assert_eq!(out[0].fate, Fate::ReplacedNlos);
    assert!(ekf.p.trace() < predicted_p.p.trace() - 1e-3);
}

#[test]
fn etoa_replaces_an_outlier_with_the_predicted_range() {
    let anchors = square();
    let truth = Vector3::new(3.0, 4.0, 0.0);
    let mut ys: Vec<f64> = anchors.iter().map(|a| (truth - a).norm()).collect();
    ys[1] += 1.2; // NLOS excess on anchor 1
    let mut ranges = ranges_of(&anchors, &ys, 0.0001, false);
    for (r, a) in ranges.iter_mut().zip(&anchors) {
        r.previous = Some(((truth - a).norm(), -0.1));
    }
    let mut p = params();
    p.nlos = NlosMethod::Etoa;
    let mut ekf = Ekf::<2>::new(2, 0.0, truth, 0.01);
    let mut out = [RangeOutcome::default(); 4];
    let input = EpochInput {
        t: 0.0,
        dt_s: Some(0.1),
        odometry_m: None,
        odometry_speed_mps: None,
        scale_prior: None,
    };
    let s = ekf.epoch(&p, &input, &ranges, &mut out);
    assert_eq!((s.used, s.replaced), (3, 1));
    assert_eq!(out[1].fate, Fate::ReplacedNlos);
    assert_relative_eq!(out[1].used_m, (truth - anchors[1]).norm(), epsilon = 1e-9);
    assert!((ekf.position() - truth).norm() < 1e-3);
    // The same epoch without ETOA is pulled off by the excess.
    let mut plain = Ekf::<2>::new(2, 0.0, truth, 0.01);
    plain.epoch(&params(), &input, &ranges, &mut out);
    assert!((plain.position() - truth).norm() > 0.05);
}

#[test]
fn gate_refuses_a_wild_range() {
    let anchors = square();
    let truth = Vector3::new(3.0, 4.0, 0.0);
    let mut ys: Vec<f64> = anchors.iter().map(|a| (truth - a).norm()).collect();
    ys[2] += 5.0;
    let mut p = params();
    p.gate_threshold = Some(9.0);
    let mut ekf = Ekf::<2>::new(2, 0.0, truth, 0.01);
    let mut out = [RangeOutcome::default(); 4];
    let input = EpochInput {
        t: 0.0,
        dt_s: Some(0.1),
        odometry_m: None,
        odometry_speed_mps: None,
        scale_prior: None,
    };
    let s = ekf.epoch(&p, &input, &ranges_of(&anchors, &ys, 0.01, false), &mut out);
    assert_eq!(s.gated, 1);
    assert_eq!(out[2].fate, Fate::Gated);
    assert!((ekf.position() - truth).norm() < 1e-6);
}

#[test]
fn gate_stands_aside_when_redundant_ranges_outvote_the_prediction() {
    // Six anchors, the prediction 2 m off the truth: most ranges disagree with it, so the
    // gate must not lock the filter out; the update pulls the estimate towards the truth.
    let anchors = [
        Vector3::new(0.0, 0.0, 0.0),
        Vector3::new(9.0, 0.0, 0.0),
        Vector3::new(9.0, 9.0, 0.0),
        Vector3::new(0.0, 9.0, 0.0),
        Vector3::new(4.5, 0.0, 0.0),
        Vector3::new(4.5, 9.0, 0.0),
    ];
    let truth = Vector3::new(3.0, 4.0, 0.0);
    let ys: Vec<f64> = anchors.iter().map(|a| (truth - a).norm()).collect();
    let mut p = params();
    p.gate_threshold = Some(9.0);
    let mut ekf = Ekf::<2>::new(2, 0.0, Vector3::new(5.0, 4.0, 0.0), 0.01);
    let mut out = [RangeOutcome::default(); 6];
    let input = EpochInput {
        t: 0.0,
        dt_s: None,
        odometry_m: None,
        odometry_speed_mps: None,
        scale_prior: None,
    };
    let s = ekf.epoch(&p, &input, &ranges_of(&anchors, &ys, 0.01, false), &mut out);
    assert!(out.iter().filter(|o| o.nis > 9.0).count() > 3);
    assert_eq!(s.gated, 0);
    assert!((ekf.position() - truth).norm() < 1.0);
    // Three anchors, two outliers: no redundancy, both are refused.
    let mut ys3: Vec<f64> = anchors[..3].iter().map(|a| (truth - a).norm()).collect();
    ys3[0] += 1.0;
    ys3[1] += 1.5;
    let mut ekf = Ekf::<2>::new(2, 0.0, truth, 0.01);
    let mut out = [RangeOutcome::default(); 3];
    let s = ekf.epoch(
        &p,
        &input,
        &ranges_of(&anchors[..3], &ys3, 0.01, false),
        &mut out,
    );
    assert_eq!(s.gated, 2);
    assert_eq!(out[2].fate, Fate::Used);
}

/// The filter against `core/tests/fixtures/ekf_steps.json`, written by an independent
/// pure-Python implementation of the spec's batch EKF (see the script beside it).
#[test]
fn matches_the_independent_python_reference() {
    let fx: serde_json::Value =
        serde_json::from_str(include_str!("../../tests/fixtures/ekf_steps.json")).unwrap();
    let num = |v: &serde_json::Value| v.as_f64().unwrap();
    let anchors: Vec<Vector3<f64>> = fx["anchors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| Vector3::new(num(&a[0]), num(&a[1]), num(&a[2])))
        .collect();
    let mut p = params();
    p.process_noise = num(&fx["q"]);
    let r = num(&fx["r"]);
    let mut ekf = Ekf::<2>::new(
        2,
        0.0,
        Vector3::new(num(&fx["x0"][0]), num(&fx["x0"][1]), 0.0),
        1.0,
    );
    let mut out = [RangeOutcome::default(); 4];
    for step in fx["steps"].as_array().unwrap() {
        let ys: Vec<f64> = step["ranges"].as_array().unwrap().iter().map(num).collect();
        let input = EpochInput {
            t: 0.0,
            dt_s: step["dt"].as_f64(),
            odometry_m: Some(Vector3::new(
                num(&step["odometry"][0]),
                num(&step["odometry"][1]),
                0.0,
            )),
            odometry_speed_mps: None,
            scale_prior: None,
        };
        let scale = step["scale"].as_bool().unwrap();
        ekf.epoch(&p, &input, &ranges_of(&anchors, &ys, r, scale), &mut out);
        for i in 0..2 {
            assert_relative_eq!(ekf.x[i], num(&step["x"][i]), epsilon = 1e-10);
            for j in 0..2 {
                assert_relative_eq!(ekf.p[(i, j)], num(&step["p"][i][j]), epsilon = 1e-10);
            }
        }
    }
}

mod prop {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn covariance_stays_symmetric_positive_definite(
            steps in proptest::collection::vec(
                (0.0..2.0f64, -0.5..0.5f64, -0.5..0.5f64, proptest::collection::vec(-2.0..2.0f64, 4)),
                1..40),
            var in 1e-6..2.0f64,
        ) {
            let anchors = square();
            let mut ekf = Ekf::<4>::new(2, 0.0, Vector3::new(4.0, 4.0, 0.0), 1.0);
            let mut out = [RangeOutcome::default(); 4];
            for (dt, dx, dy, noise) in steps {
                let truth = ekf.position();
                let ys: Vec<f64> = anchors.iter().zip(&noise).map(|(a, n)| ((truth - a).norm() + n).max(0.0)).collect();
                let input = EpochInput { t: 0.0, dt_s: Some(dt), odometry_m: Some(Vector3::new(dx, dy, 0.0)), odometry_speed_mps: None, scale_prior: None };
                ekf.epoch(&params(), &input, &ranges_of(&anchors, &ys, var, true), &mut out);
                prop_assert!(ekf.x.iter().all(|v| v.is_finite()));
                let asym = (ekf.p - ekf.p.transpose()).abs().max();
                prop_assert!(asym < 1e-12);
                let eig = ekf.p.symmetric_eigen().eigenvalues;
                prop_assert!(eig.iter().all(|&l| l > 0.0), "eigenvalues {:?}", eig);
            }
        }
    }
}

/// The reflection by hand, across the line x + y = 4 (centre (2, 2), normal (1, 1)/sqrt 2):
/// T = I - 2 n n^T = [[0, -1], [-1, 0]], so (x, y) -> (4 - y, 4 - x) for the position and
/// (vx, vy) -> (-vy, -vx) for the velocity; the covariance's x-y variances swap and the
/// covariances change sign with one of the two swapped axes (`T P T^T` by hand).
#[test]
fn reflection_by_hand() {
    let mut ekf = Ekf::<4>::new(2, 1.0, Vector3::new(1.0, 0.5, 1.0), 1.0);
    ekf.x[2] = 0.3;
    ekf.x[3] = -0.2;
    ekf.p = SMatrix::<f64, 4, 4>::from_row_slice(&[
        0.5, 0.1, 0.02, 0.0, //
        0.1, 0.2, 0.0, 0.03, //
        0.02, 0.0, 0.4, 0.05, //
        0.0, 0.03, 0.05, 0.6,
    ]);
    let normal = [std::f64::consts::FRAC_1_SQRT_2; 2];
    assert!(ekf.reflect_xy([2.0, 2.0], normal));
    assert_relative_eq!(ekf.x[0], 3.5, epsilon = 1e-12);
    assert_relative_eq!(ekf.x[1], 3.0, epsilon = 1e-12);
    assert_relative_eq!(ekf.x[2], 0.2, epsilon = 1e-12);
    assert_relative_eq!(ekf.x[3], -0.3, epsilon = 1e-12);
    // By hand: P'[0][0] = P[1][1], P'[1][1] = P[0][0], P'[0][1] = P[1][0], P'[0][2] = P[1][3],
    // P'[0][3] = P[1][2], P'[1][2] = P[0][3], P'[1][3] = P[0][2], P'[2][2] = P[3][3],
    // P'[3][3] = P[2][2], P'[2][3] = P[3][2].
    let by_hand = SMatrix::<f64, 4, 4>::from_row_slice(&[
        0.2, 0.1, 0.03, 0.0, //
        0.1, 0.5, 0.0, 0.02, //
        0.03, 0.0, 0.6, 0.05, //
        0.0, 0.02, 0.05, 0.4,
    ]);
    assert_relative_eq!(ekf.p, by_hand, epsilon = 1e-12);
    // Twice is the identity; the odometry model refuses.
    assert!(ekf.reflect_xy([2.0, 2.0], normal));
    assert_relative_eq!(ekf.x[0], 1.0, epsilon = 1e-12);
    let mut odo = Ekf::<3>::odometry(2, 1.0, Vector3::new(1.0, 0.5, 1.0), 1.0, 0.01);
    let before = odo.clone();
    assert!(!odo.reflect_xy([2.0, 2.0], normal));
    assert_eq!(odo, before);
}
