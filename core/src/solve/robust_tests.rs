//! Tests of the robust acquisition solver: hand-built NLOS geometries where the plain
//! snapshot fails, a mirror ambiguity in an edge aisle, a seeded Monte Carlo against the plain
//! snapshot, and the input checks.

use super::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

fn v(x: f64, y: f64, z: f64) -> Vector3<f64> {
    Vector3::new(x, y, z)
}

fn true_ranges(anchors: &[Vector3<f64>], x: &Vector3<f64>) -> Vec<f64> {
    anchors.iter().map(|a| (a - x).norm()).collect()
}

/// The 40 m x 25 m floor of the spec's Monte Carlo.
const FLOOR: [f64; 4] = [0.0, 0.0, 40.0, 25.0];
const TWO_D: Dims = Dims::Two { tag_height_m: 1.0 };
const UWB_SIGMA_M: f64 = 0.1;
const UWB_EXCESS: ExcessInterval = ExcessInterval::new(0.3, 2.0);

fn nlos_indices(labels: &Labels) -> Vec<usize> {
    (0..labels.len()).filter(|&j| labels.is_nlos(j)).collect()
}

/// Six ceiling anchors over the floor, a tag among them, 1.6 m and 1.1 m of excess on two
/// ranges and a few centimetres of noise on all: least squares spreads the two excesses
/// over the fix, the robust cost explains them away. Measured: plain 0.66 m off, robust
/// 2.2 cm (the noise), cost 8.0 (two NLOS labels, both residuals inside the interval).
#[test]
fn two_nlos_ranges_of_six_drag_the_snapshot_but_not_the_robust_fix() {
    let anchors = [
        v(2.0, 2.0, 6.0),
        v(20.0, 1.0, 6.0),
        v(38.0, 3.0, 6.0),
        v(3.0, 23.0, 6.0),
        v(21.0, 24.0, 6.0),
        v(37.0, 22.0, 6.0),
    ];
    let tag = v(14.0, 9.0, 1.0);
    let mut ranges = true_ranges(&anchors, &tag);
    for (r, e) in ranges.iter_mut().zip([0.02, -0.01, 1.6, 0.01, 1.1, -0.02]) {
        *r += e;
    }
    let plain = snapshot(&anchors, &ranges, None, TWO_D, Side::Below).unwrap();
    let options = RobustOptions::new(TWO_D).with_bounds(FLOOR.into());
    let sigmas = [UWB_SIGMA_M; 6];
    let excess = [UWB_EXCESS; 6];
    let fit = robust_snapshot(&anchors, &ranges, &sigmas, &excess, &[], &options).unwrap();
    let plain_err = (plain.position - tag).norm();
    let robust_err = (fit.position - tag).norm();
    assert!(plain_err > 0.3, "plain snapshot error {plain_err} m");
    assert!(robust_err < 0.05, "robust error {robust_err} m");
    assert_eq!(nlos_indices(&fit.labels), [2, 4]);
    assert_eq!(fit.los_count, 4);
    assert!(fit.converged);
}

/// Four LOS anchors along the wall of an edge aisle (y ~ 0.3, nearly in line) and two far
/// anchors across the hall.
fn edge_aisle() -> [Vector3<f64>; 6] {
    [
        v(4.0, 0.3, 6.0),
        v(14.0, 0.35, 6.0),
        v(24.0, 0.25, 6.0),
        v(34.0, 0.3, 6.0),
        v(12.0, 22.0, 6.0),
        v(28.0, 20.0, 6.0),
    ]
}

/// The tag 2.7 m out from the wall line: its four LOS ranges alone fit the mirror image
/// across that line as well as the truth (residual 2 cm RMS there). The two far ranges are
/// NLOS (0.9 m and 1.3 m of excess): least squares spreads their excess over the fix and is
/// dragged 1.1 m towards the wall; the robust cost rules the mirror out (the far ranges would
/// be 3.8-4.2 m short there, which no positive excess explains) and labels exactly those two.
/// Measured: plain 1.12 m off, robust 3 mm.
#[test]
fn nlos_ranges_settle_the_mirror_ambiguity_of_an_edge_aisle() {
    let anchors = edge_aisle();
    let tag = v(19.0, 3.0, 1.0);
    let mirror = v(19.0, -2.4, 1.0);
    let los = true_ranges(&anchors[..4], &tag);
    let los_only = nlls(&anchors[..4], &los, None, mirror, TWO_D).unwrap();
    assert!(los_only.converged && los_only.rms_residual_m < 0.05);
    assert!(los_only.position.y < -2.0, "{los_only:?}");

    let mut ranges = true_ranges(&anchors, &tag);
    for (r, e) in ranges.iter_mut().zip([0.01, -0.01, 0.0, 0.01, 0.9, 1.3]) {
        *r += e;
    }
    let plain = snapshot(&anchors, &ranges, None, TWO_D, Side::Below).unwrap();
    let plain_err = (plain.position - tag).norm();
    assert!(plain_err > 0.8, "plain snapshot error {plain_err} m");
    let sigmas = [UWB_SIGMA_M; 6];
    let excess = [UWB_EXCESS; 6];
    // No bounds: the NLOS ranges alone decide.
    let options = RobustOptions::new(TWO_D);
    let fit = robust_snapshot(&anchors, &ranges, &sigmas, &excess, &[mirror], &options).unwrap();
    assert!((fit.position - tag).norm() < 0.03, "{fit:?}");
    assert_eq!(nlos_indices(&fit.labels), [4, 5]);
    // The covariance is honest about the weak axis: across the wall line only the NLOS
    // ranges (excess spread 0.49 m) inform y, so sigma_y is several times sigma_x.
    let (sx, sy) = (
        fit.covariance_m2[(0, 0)].sqrt(),
        fit.covariance_m2[(1, 1)].sqrt(),
    );
    assert!(sy > 2.0 * sx && sy < 0.5, "sigma_x {sx} m, sigma_y {sy} m");
}

/// The tag 1.2 m out from the wall line, the two far ranges NLOS with 1.9 m and 1.7 m of
/// excess: now the mirror image (y ~ -0.5, outside the floor) explains all six ranges as LOS,
/// better than the truth with two NLOS labels. Least squares lands there; so does the robust
/// solver without bounds (the ranges cannot tell). The floor bounds clamp every iterate, the
/// mirror is not reachable, and the robust fix is the truth with exactly those two labels.
/// Measured: plain (19.00, -0.50), robust with bounds 3 mm off.
#[test]
fn the_floor_bounds_exclude_a_mirror_that_explains_the_nlos_away() {
    let anchors = edge_aisle();
    let tag = v(19.0, 1.5, 1.0);
    let mut ranges = true_ranges(&anchors, &tag);
    for (r, e) in ranges.iter_mut().zip([0.01, -0.01, 0.0, 0.01, 1.9, 1.7]) {
        *r += e;
    }
    let plain = snapshot(&anchors, &ranges, None, TWO_D, Side::Below).unwrap();
    assert!(plain.position.y < -0.3, "{plain:?}");
    let sigmas = [UWB_SIGMA_M; 6];
    let excess = [UWB_EXCESS; 6];
    let free = RobustOptions::new(TWO_D);
    let unbounded = robust_snapshot(&anchors, &ranges, &sigmas, &excess, &[], &free).unwrap();
    assert!(unbounded.position.y < -0.3, "{unbounded:?}");
    assert_eq!(unbounded.los_count, 6);

    // A caller start outside the floor (a filter that flipped) is clamped too.
    let outside = v(19.0, -0.5, 1.0);
    let options = free.with_bounds(FLOOR.into());
    let fit = robust_snapshot(&anchors, &ranges, &sigmas, &excess, &[outside], &options).unwrap();
    assert!((fit.position - tag).norm() < 0.03, "{fit:?}");
    assert!(fit.position.y >= 0.0);
    assert_eq!(nlos_indices(&fit.labels), [4, 5]);
    assert!(fit.converged);
}

/// 3-D, anchors within 0.2 m of one ceiling plane (thin: the side decides), the same two
/// NLOS ranges as the 2-D case: least squares is dragged 1.0 m (mostly in z); the robust fix
/// is within a few centimetres, below the ceiling. Measured: plain 1.0 m, robust 2.2 cm.
#[test]
fn three_d_robust_fix_below_a_ceiling_with_two_nlos_ranges() {
    let anchors = [
        v(2.0, 2.0, 6.0),
        v(20.0, 1.0, 5.8),
        v(38.0, 3.0, 6.0),
        v(3.0, 23.0, 6.1),
        v(21.0, 24.0, 6.0),
        v(37.0, 22.0, 5.9),
    ];
    let tag = v(14.0, 9.0, 1.0);
    let mut ranges = true_ranges(&anchors, &tag);
    for (r, e) in ranges.iter_mut().zip([0.02, -0.01, 1.6, 0.01, 1.1, -0.02]) {
        *r += e;
    }
    let plain = snapshot(&anchors, &ranges, None, Dims::Three, Side::Below).unwrap();
    assert!((plain.position - tag).norm() > 0.5, "{plain:?}");
    let options = RobustOptions::new(Dims::Three).with_bounds(FLOOR.into());
    let fit = robust_snapshot(
        &anchors,
        &ranges,
        &[UWB_SIGMA_M; 6],
        &[UWB_EXCESS; 6],
        &[],
        &options,
    )
    .unwrap();
    assert!((fit.position - tag).norm() < 0.05, "{fit:?}");
    assert_eq!(nlos_indices(&fit.labels), [2, 4]);
    // Asked for the other side, it gives the mirror image above the ceiling.
    let above = RobustOptions {
        side: Side::Above,
        ..options
    };
    let fit = robust_snapshot(
        &anchors,
        &ranges,
        &[UWB_SIGMA_M; 6],
        &[UWB_EXCESS; 6],
        &[],
        &above,
    )
    .unwrap();
    assert!(fit.position.z > 8.0, "{fit:?}");
}

/// The median, sorting in place (`inf` for failures sorts last).
fn median(errors: &mut [f64]) -> f64 {
    errors.sort_by(f64::total_cmp);
    errors[errors.len() / 2]
}

/// The `q` quantile of sorted errors.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() as f64 - 1.0) * q).round() as usize]
}

/// The spec's Monte Carlo (issue 11 item 4): 500 seeded trials, 4-8 anchors uniform on a 6 m
/// ceiling over the 40 m x 25 m floor, a tag uniform on the floor at 1 m (2-D), UWB noise
/// sigma 0.1 m, each link NLOS with probability 0.3 and then an excess uniform on
/// [0.3, 2] m. The robust solver knows sigma, the interval and the floor; the plain snapshot
/// weighs every range alike. The yardstick is an oracle that knows every link's label (a
/// weighted NLLS from the truth with the NLOS ranges debiased by the mean excess and their
/// variance widened by its spread, spec §2).
///
/// Measured (seed 114): median error plain 0.657 m, robust 0.127 m, oracle 0.115 m; p90
/// plain 1.57 m, robust 0.75 m; all labels right in 375 of 500 trials; the start grid missed
/// a cheaper minimum (found from a start at the truth) in 7 of 500. The robust fix's large
/// errors are the model's, not the search's: where 2 of 4 links are NLOS a wrong point with
/// fewer NLOS labels is often the cheaper explanation.
#[test]
fn monte_carlo_robust_beats_the_plain_snapshot_where_nlos_is_common() {
    let mut rng = ChaCha8Rng::seed_from_u64(114);
    let noise = Normal::new(0.0, UWB_SIGMA_M).unwrap();
    let options = RobustOptions::new(TWO_D).with_bounds(FLOOR.into());
    let truth_only = RobustOptions {
        grid: [0, 0],
        ..options
    };
    let trials = 500;
    let mut plain_err = Vec::with_capacity(trials);
    let mut robust_err = Vec::with_capacity(trials);
    let mut oracle_err = Vec::with_capacity(trials);
    let (mut labels_right, mut missed) = (0, 0);
    for _ in 0..trials {
        let n = rng.random_range(4..=8);
        let anchors: Vec<Vector3<f64>> = (0..n)
            .map(|_| {
                v(
                    rng.random_range(0.0..40.0),
                    rng.random_range(0.0..25.0),
                    6.0,
                )
            })
            .collect();
        let tag = v(
            rng.random_range(0.0..40.0),
            rng.random_range(0.0..25.0),
            1.0,
        );
        let nlos: Vec<bool> = (0..n).map(|_| rng.random_bool(0.3)).collect();
        let ranges: Vec<f64> = anchors
            .iter()
            .zip(&nlos)
            .map(|(a, &is_nlos)| {
                let e = if is_nlos {
                    rng.random_range(0.3..2.0)
                } else {
                    0.0
                };
                ((a - tag).norm() + e + noise.sample(&mut rng)).max(0.0)
            })
            .collect();
        let sigmas = vec![UWB_SIGMA_M; n];
        let excess = vec![UWB_EXCESS; n];
        plain_err.push(
            snapshot(&anchors, &ranges, None, TWO_D, Side::Below)
                .map_or(f64::INFINITY, |f| (f.position - tag).norm()),
        );
        let mean_e = 0.5 * (UWB_EXCESS.lo_m + UWB_EXCESS.hi_m);
        let debiased: Vec<f64> = ranges
            .iter()
            .zip(&nlos)
            .map(|(&r, &b)| if b { r - mean_e } else { r })
            .collect();
        let weights: Vec<f64> = nlos
            .iter()
            .map(|&b| 1.0 / (UWB_SIGMA_M.powi(2) + if b { UWB_EXCESS.variance_m2() } else { 0.0 }))
            .collect();
        oracle_err.push(
            nlls(&anchors, &debiased, Some(&weights), tag, TWO_D)
                .map_or(f64::INFINITY, |f| (f.position - tag).norm()),
        );
        match robust_snapshot(&anchors, &ranges, &sigmas, &excess, &[], &options) {
            Ok(fit) => {
                robust_err.push((fit.position - tag).norm());
                if (0..n).all(|j| fit.labels.is_nlos(j) == nlos[j]) {
                    labels_right += 1;
                }
                let from_truth =
                    robust_snapshot(&anchors, &ranges, &sigmas, &excess, &[tag], &truth_only)
                        .unwrap();
                if from_truth.cost < fit.cost - 1e-9 {
                    missed += 1;
                }
            }
            Err(_) => robust_err.push(f64::INFINITY),
        }
    }
    let plain = median(&mut plain_err);
    let robust = median(&mut robust_err);
    let oracle = median(&mut oracle_err);
    let (plain_p90, robust_p90) = (quantile(&plain_err, 0.9), quantile(&robust_err, 0.9));
    eprintln!(
        "median plain {plain:.3} m, robust {robust:.3} m, oracle {oracle:.3} m; p90 plain \
         {plain_p90:.2} m, robust {robust_p90:.2} m; labels right {labels_right}/{trials}; \
         missed {missed}"
    );
    assert!(
        robust < 0.4 * plain,
        "median robust {robust} m, plain {plain} m"
    );
    assert!(robust < 0.2, "median robust {robust} m");
    assert!(
        robust < 2.0 * oracle,
        "median robust {robust} m, oracle {oracle} m"
    );
    assert!(
        robust_p90 < 0.6 * plain_p90,
        "p90 robust {robust_p90} m, plain {plain_p90} m"
    );
    assert!(
        labels_right >= 325,
        "labels right in {labels_right} of {trials}"
    );
    assert!(
        missed <= 20,
        "the grid missed a cheaper minimum in {missed} of {trials}"
    );
    assert!(
        robust_err.iter().all(|e| e.is_finite()),
        "a robust solve failed"
    );
}

/// Noise-free LOS ranges give back the truth with every label LOS, and the covariance is the
/// Cramer-Rao bound of `geometry` (an independent computation); with one range NLOS its
/// sigma is widened by the excess's spread, as the covariance's doc says.
#[test]
fn noise_free_ranges_give_the_truth_and_the_covariance_is_the_crlb() {
    let anchors = [
        v(0.0, 0.0, 6.0),
        v(20.0, 0.0, 6.0),
        v(0.0, 15.0, 6.0),
        v(20.0, 15.0, 6.0),
        v(10.0, 7.0, 5.0),
    ];
    let sigmas = [0.1, 0.2, 0.1, 0.15, 0.1];
    let excess = [UWB_EXCESS; 5];
    for (dims, tag) in [(TWO_D, v(6.0, 4.0, 1.0)), (Dims::Three, v(6.0, 4.0, 1.0))] {
        let mut ranges = true_ranges(&anchors, &tag);
        let options = RobustOptions::new(dims);
        let fit = robust_snapshot(&anchors, &ranges, &sigmas, &excess, &[], &options).unwrap();
        assert!((fit.position - tag).norm() < 1e-6, "{fit:?}");
        assert_eq!(fit.los_count, 5);
        assert!(fit.converged && fit.cost < 1e-9);
        assert_eq!(fit.starts, 21, "the linear start and the 5 x 4 grid");
        let crlb = crate::geometry::crlb_covariance(&anchors, tag, dims, &sigmas).unwrap();
        let d = dims.count();
        for (i, row) in crlb.iter().enumerate() {
            for (k, &c) in row.iter().enumerate() {
                approx::assert_relative_eq!(fit.covariance_m2[(i, k)], c, max_relative = 1e-6);
            }
        }
        for i in d..3 {
            assert_eq!(fit.covariance_m2.row(i).amax(), 0.0);
        }

        ranges[3] += 1.0;
        let fit = robust_snapshot(&anchors, &ranges, &sigmas, &excess, &[], &options).unwrap();
        assert!((fit.position - tag).norm() < 1e-6, "{fit:?}");
        assert_eq!(nlos_indices(&fit.labels), [3]);
        approx::assert_relative_eq!(fit.cost, DEFAULT_NLOS_COST, epsilon = 1e-9);
        let mut widened = sigmas;
        widened[3] = (sigmas[3].powi(2) + UWB_EXCESS.variance_m2()).sqrt();
        let crlb = crate::geometry::crlb_covariance(&anchors, tag, dims, &widened).unwrap();
        approx::assert_relative_eq!(fit.covariance_m2[(0, 0)], crlb[0][0], max_relative = 1e-6);
        approx::assert_relative_eq!(fit.covariance_m2[(1, 1)], crlb[1][1], max_relative = 1e-6);
    }
}

/// With no grid only the linear start and the caller's are refined; a caller's start near
/// the truth is enough where the linear one (dragged by the NLOS ranges) is not.
#[test]
fn caller_starts_are_refined_and_an_empty_grid_is_allowed() {
    let anchors = edge_aisle();
    let tag = v(19.0, 1.5, 1.0);
    let mut ranges = true_ranges(&anchors, &tag);
    ranges[4] += 1.9;
    ranges[5] += 1.7;
    let sigmas = [UWB_SIGMA_M; 6];
    let excess = [UWB_EXCESS; 6];
    let options = RobustOptions {
        grid: [0, 0],
        ..RobustOptions::new(TWO_D).with_bounds(FLOOR.into())
    };
    let last = v(18.5, 2.0, 7.0);
    let fit = robust_snapshot(&anchors, &ranges, &sigmas, &excess, &[last], &options).unwrap();
    assert_eq!(fit.starts, 2);
    assert!((fit.position - tag).norm() < 1e-6, "{fit:?}");
    assert_eq!(fit.position.z, 1.0, "2-D: the start's z is ignored");
    let alone = robust_snapshot(&anchors, &ranges, &sigmas, &excess, &[], &options).unwrap();
    assert_eq!(alone.starts, 1);
    assert!(alone.cost > fit.cost);
}

#[test]
fn labels_are_a_bit_set_in_input_order() {
    let mut l = Labels::all_los(3);
    l.set_nlos(1);
    assert_eq!(l.len(), 3);
    assert!(!l.is_empty());
    assert_eq!(
        l.iter().collect::<Vec<_>>(),
        [RangeLabel::Los, RangeLabel::Nlos, RangeLabel::Los]
    );
    assert_eq!(l.get(3), None);
    assert!(!l.is_nlos(3));
    assert_eq!((l.los_count(), l.nlos_count()), (2, 1));
    let mut full = Labels::all_los(MAX_RANGES);
    full.set_nlos(MAX_RANGES - 1);
    assert!(full.is_nlos(MAX_RANGES - 1));
    assert!(Labels::default().is_empty());
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let anchors = edge_aisle();
    let tag = v(19.0, 3.0, 1.0);
    let ranges = true_ranges(&anchors, &tag);
    let sigmas = [UWB_SIGMA_M; 6];
    let excess = [UWB_EXCESS; 6];
    let options = RobustOptions::new(TWO_D).with_bounds(FLOOR.into());
    let solve = |anchors: &[Vector3<f64>],
                 ranges: &[f64],
                 sigmas: &[f64],
                 excess: &[ExcessInterval],
                 starts: &[Vector3<f64>],
                 options: &RobustOptions| {
        robust_snapshot(anchors, ranges, sigmas, excess, starts, options).unwrap_err()
    };
    let solve_err = |e: SolveError| RobustError::Solve(e);

    // Too few: d + 1.
    assert_eq!(
        solve(
            &anchors[..2],
            &ranges[..2],
            &sigmas[..2],
            &excess[..2],
            &[],
            &options
        ),
        solve_err(SolveError::TooFewAnchors { needed: 3, got: 2 })
    );
    let three = RobustOptions {
        dims: Dims::Three,
        ..options
    };
    assert_eq!(
        solve(
            &anchors[..3],
            &ranges[..3],
            &sigmas[..3],
            &excess[..3],
            &[],
            &three
        ),
        solve_err(SolveError::TooFewAnchors { needed: 4, got: 3 })
    );
    // Lengths.
    for (s, e) in [(&sigmas[..5], &excess[..]), (&sigmas[..], &excess[..5])] {
        assert_eq!(
            solve(&anchors, &ranges, s, e, &[], &options),
            solve_err(SolveError::LengthMismatch)
        );
    }
    assert_eq!(
        solve(&anchors, &ranges[..5], &sigmas, &excess, &[], &options),
        solve_err(SolveError::LengthMismatch)
    );
    // Not finite, anywhere.
    let mut bad = ranges.clone();
    bad[2] = f64::NAN;
    assert_eq!(
        solve(&anchors, &bad, &sigmas, &excess, &[], &options),
        solve_err(SolveError::NotFinite)
    );
    let mut bad_anchors = anchors;
    bad_anchors[0].x = f64::INFINITY;
    assert_eq!(
        solve(&bad_anchors, &ranges, &sigmas, &excess, &[], &options),
        solve_err(SolveError::NotFinite)
    );
    let mut bad_sigmas = sigmas;
    bad_sigmas[1] = f64::NAN;
    assert_eq!(
        solve(&anchors, &ranges, &bad_sigmas, &excess, &[], &options),
        solve_err(SolveError::NotFinite)
    );
    let mut bad_excess = excess;
    bad_excess[1].hi_m = f64::INFINITY;
    assert_eq!(
        solve(&anchors, &ranges, &sigmas, &bad_excess, &[], &options),
        solve_err(SolveError::NotFinite)
    );
    assert_eq!(
        solve(
            &anchors,
            &ranges,
            &sigmas,
            &excess,
            &[v(f64::NAN, 0.0, 0.0)],
            &options
        ),
        solve_err(SolveError::NotFinite)
    );
    let nan_height = RobustOptions {
        dims: Dims::Two {
            tag_height_m: f64::NAN,
        },
        ..options
    };
    assert_eq!(
        solve(&anchors, &ranges, &sigmas, &excess, &[], &nan_height),
        solve_err(SolveError::NotFinite)
    );
    // Signs and orders.
    let mut negative = ranges.clone();
    negative[0] = -1.0;
    assert!(matches!(
        solve(&anchors, &negative, &sigmas, &excess, &[], &options),
        RobustError::Solve(SolveError::NegativeRange { index: 0, .. })
    ));
    for sigma in [0.0, -0.1, 1e-200] {
        let mut s = sigmas;
        s[4] = sigma;
        assert!(matches!(
            solve(&anchors, &ranges, &s, &excess, &[], &options),
            RobustError::InvalidSigma { index: 4, .. }
        ));
    }
    for interval in [
        ExcessInterval::new(1.0, 0.5),
        ExcessInterval::new(-0.1, 1.0),
    ] {
        let mut e = excess;
        e[5] = interval;
        assert!(matches!(
            solve(&anchors, &ranges, &sigmas, &e, &[], &options),
            RobustError::InvalidExcess { index: 5, .. }
        ));
    }
    for c in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let o = RobustOptions {
            nlos_cost: c,
            ..options
        };
        assert!(matches!(
            solve(&anchors, &ranges, &sigmas, &excess, &[], &o),
            RobustError::InvalidNlosCost(_)
        ));
    }
    for b in [[0.0, 0.0, -1.0, 25.0], [0.0, f64::NAN, 40.0, 25.0]] {
        let o = RobustOptions {
            bounds: Some(b.into()),
            ..options
        };
        assert_eq!(
            solve(&anchors, &ranges, &sigmas, &excess, &[], &o),
            RobustError::InvalidBounds
        );
    }
    let huge = RobustOptions {
        grid: [usize::MAX, 2],
        ..options
    };
    assert!(matches!(
        solve(&anchors, &ranges, &sigmas, &excess, &[], &huge),
        RobustError::InvalidStarts { .. }
    ));
    // Too many ranges for the label set.
    let many = vec![v(1.0, 2.0, 6.0); MAX_RANGES + 1];
    let n = many.len();
    assert_eq!(
        solve(
            &many,
            &vec![5.0; n],
            &vec![0.1; n],
            &vec![UWB_EXCESS; n],
            &[],
            &options
        ),
        RobustError::TooManyRanges { got: n }
    );
    // Degenerate geometry: collinear in x-y (2-D), in a vertical plane (3-D).
    let line: Vec<Vector3<f64>> = (0..4).map(|i| v(f64::from(i) * 5.0, 2.0, 6.0)).collect();
    let r = true_ranges(&line, &tag);
    assert_eq!(
        solve(&line, &r, &sigmas[..4], &excess[..4], &[], &options),
        solve_err(SolveError::Collinear)
    );
    let wall: Vec<Vector3<f64>> = (0..4)
        .map(|i| v(f64::from(i % 2) * 10.0, 0.0, 1.0 + f64::from(i / 2) * 4.0))
        .collect();
    let r = true_ranges(&wall, &tag);
    assert_eq!(
        solve(&wall, &r, &sigmas[..4], &excess[..4], &[], &three),
        solve_err(SolveError::CoplanarNoSide)
    );
    // The errors say what is wrong.
    let msg = RobustError::InvalidSigma {
        index: 4,
        sigma_m: 0.0,
    }
    .to_string();
    assert!(msg.contains("sigma 4"), "{msg}");
}
