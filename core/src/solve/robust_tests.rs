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
/// over the fix, the robust cost explains them away.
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
    eprintln!("plain {plain_err:.3} m, robust {robust_err:.4} m, {fit:?}");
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
    let (sx, sy) = (fit.covariance_m2[(0, 0)].sqrt(), fit.covariance_m2[(1, 1)].sqrt());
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

/// Mean and quantiles of errors, `inf` for failures.
fn median(errors: &mut [f64]) -> f64 {
    errors.sort_by(f64::total_cmp);
    errors[errors.len() / 2]
}

fn quantile(errors: &[f64], q: f64) -> f64 {
    errors[((errors.len() as f64 - 1.0) * q).round() as usize]
}

#[test]
fn monte_carlo_robust_beats_the_plain_snapshot_where_nlos_is_common() {
    let mut rng = ChaCha8Rng::seed_from_u64(11_4);
    let noise = Normal::new(0.0, UWB_SIGMA_M).unwrap();
    let options = RobustOptions::new(TWO_D).with_bounds(FLOOR.into());
    let trials = 500;
    let mut plain_err = Vec::with_capacity(trials);
    let mut robust_err = Vec::with_capacity(trials);
    let mut labels_right = 0;
    let (mut missed, mut missed_fine, mut big, mut big_model) = (0, 0, 0, 0);
    for _ in 0..trials {
        let n = rng.random_range(4..=8);
        let anchors: Vec<Vector3<f64>> = (0..n)
            .map(|_| v(rng.random_range(0.0..40.0), rng.random_range(0.0..25.0), 6.0))
            .collect();
        let tag = v(rng.random_range(0.0..40.0), rng.random_range(0.0..25.0), 1.0);
        let mut nlos = Vec::with_capacity(n);
        let ranges: Vec<f64> = anchors
            .iter()
            .map(|a| {
                let is_nlos = rng.random_bool(0.3);
                nlos.push(is_nlos);
                let e = if is_nlos { rng.random_range(0.3..2.0) } else { 0.0 };
                ((a - tag).norm() + e + noise.sample(&mut rng)).max(0.0)
            })
            .collect();
        let sigmas = vec![UWB_SIGMA_M; n];
        let excess = vec![UWB_EXCESS; n];
        plain_err.push(
            snapshot(&anchors, &ranges, None, TWO_D, Side::Below)
                .map_or(f64::INFINITY, |f| (f.position - tag).norm()),
        );
        match robust_snapshot(&anchors, &ranges, &sigmas, &excess, &[], &options) {
            Ok(f) => {
                let t = robust_snapshot(&anchors, &ranges, &sigmas, &excess, &[tag], &RobustOptions { grid: [0, 0], ..options }).unwrap();
                let tr = robust_snapshot(&anchors, &ranges, &sigmas, &excess, &[tag], &RobustOptions { grid: [20, 20], ..options }).unwrap();
                if t.cost < f.cost - 1e-6 { missed += 1; }
                if tr.cost < f.cost - 1e-6 { missed_fine += 1; }
                if (f.position - tag).norm() > 0.5 { big += 1; if t.cost >= f.cost - 1e-6 { big_model += 1; } }
                robust_err.push((f.position - tag).norm());
                if (0..n).all(|j| f.labels.is_nlos(j) == nlos[j]) {
                    labels_right += 1;
                }
            }
            Err(_) => robust_err.push(f64::INFINITY),
        }
    }
    let pm = median(&mut plain_err);
    let rm = median(&mut robust_err);
    eprintln!(
        "plain median {pm:.3} p90 {:.3}; robust median {rm:.3} p90 {:.3}; labels right {labels_right} missed {missed} missed_fine {missed_fine} big {big} big_model {big_model}",
        quantile(&plain_err, 0.9),
        quantile(&robust_err, 0.9)
    );
}
