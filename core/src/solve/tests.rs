//! Tests of the snapshot solvers: hand-computed cases, degenerate layouts, and properties
//! (noise-free ranges give back the true position).

use super::*;
use crate::testing::{point_in, points_in};
use approx::assert_relative_eq;
use proptest::prelude::*;

fn v(x: f64, y: f64, z: f64) -> Vector3<f64> {
    Vector3::new(x, y, z)
}

fn ranges(anchors: &[Vector3<f64>], x: &Vector3<f64>) -> Vec<f64> {
    anchors.iter().map(|a| (a - x).norm()).collect()
}

/// Four ceiling anchors at z = 3 over a 4 m square.
fn ceiling() -> Vec<Vector3<f64>> {
    vec![
        v(0.0, 0.0, 3.0),
        v(4.0, 0.0, 3.0),
        v(0.0, 4.0, 3.0),
        v(4.0, 4.0, 3.0),
    ]
}

#[test]
fn side_parses_and_prints() {
    assert_eq!("below".parse::<Side>(), Ok(Side::Below));
    assert_eq!("above".parse::<Side>(), Ok(Side::Above));
    assert!("up".parse::<Side>().is_err());
    assert_eq!(Side::default(), Side::Below);
    assert_eq!(Side::Above.to_string(), "above");
    assert_eq!(serde_json::to_string(&Side::Above).unwrap(), "\"above\"");
    assert_eq!(
        serde_json::from_str::<Side>("\"below\"").unwrap(),
        Side::Below
    );
}

#[test]
fn eigenvalues_match_nalgebra() {
    let m = Matrix3::new(4.0, 1.0, -2.0, 1.0, 3.0, 0.5, -2.0, 0.5, 1.0);
    let mine = symmetric_eigenvalues(&m);
    let mut theirs: Vec<f64> = m.symmetric_eigen().eigenvalues.iter().copied().collect();
    theirs.sort_by(|a, b| b.total_cmp(a));
    for (a, b) in mine.iter().zip(&theirs) {
        assert_relative_eq!(a, b, epsilon = 1e-12);
    }
    assert_eq!(
        symmetric_eigenvalues(&(Matrix3::identity() * 2.0)),
        [2.0; 3]
    );
}

/// The spec's formula in the untranslated frame, checked by hand.
///
/// Anchors at the origin and at the three unit points, tag at (1,1,1): ranges
/// (sqrt3, sqrt2, sqrt2, sqrt2). H rows: 0, (-2,0,0), (0,-2,0), (0,0,-2), so H^T H = 4 I;
/// C = rho^2 - s = (3, 1, 1, 1); m = H^T C / 4 = (-1/2, -1/2, -1/2);
/// n = H^T D / 4 = (1/2, 1/2, 1/2). Quadratic: (3/4) u^2 + (2 (-3/4) - 1) u + 3/4 = 0,
/// i.e. 3u^2 - 10u + 3 = 0, u = 3 or 1/3: X = m + 3n = (1,1,1) and
/// X = m + n/3 = (-1/3, -1/3, -1/3).
#[test]
fn direct_inverse_by_hand_in_the_spec_frame() {
    let anchors = [
        v(0.0, 0.0, 0.0),
        v(1.0, 0.0, 0.0),
        v(0.0, 1.0, 0.0),
        v(0.0, 0.0, 1.0),
    ];
    let r = [3f64.sqrt(), 2f64.sqrt(), 2f64.sqrt(), 2f64.sqrt()];
    let [a, b] = direct_inverse_in_frame(&anchors, &r, Vector3::zeros()).unwrap();
    let (low, high) = if a.z < b.z { (a, b) } else { (b, a) };
    assert_relative_eq!(low, v(-1.0 / 3.0, -1.0 / 3.0, -1.0 / 3.0), epsilon = 1e-12);
    assert_relative_eq!(high, v(1.0, 1.0, 1.0), epsilon = 1e-12);
    // The public solver (working frame moved off the origin) picks the exact root: the
    // other has range residuals of about 1.2 m.
    let x = direct_inverse(&anchors, &r, Side::Below).unwrap();
    assert_relative_eq!(x, v(1.0, 1.0, 1.0), epsilon = 1e-9);
}

/// Tag at (1,2,1) under the ceiling square: ranges 3, sqrt17, 3, sqrt17 (e.g.
/// |(0,0,3) - (1,2,1)|^2 = 1 + 4 + 4 = 9). The mirror image across z = 3 is (1,2,5).
#[test]
fn coplanar_ceiling_gives_mirror_candidates() {
    let anchors = ceiling();
    let r = [3.0, 17f64.sqrt(), 3.0, 17f64.sqrt()];
    let [low, high] = direct_inverse_candidates(&anchors, &r).unwrap();
    assert_relative_eq!(low, v(1.0, 2.0, 1.0), epsilon = 1e-9);
    assert_relative_eq!(high, v(1.0, 2.0, 5.0), epsilon = 1e-9);
    assert_relative_eq!(
        direct_inverse(&anchors, &r, Side::Below).unwrap(),
        low,
        epsilon = 1e-12
    );
    assert_relative_eq!(
        direct_inverse(&anchors, &r, Side::Above).unwrap(),
        high,
        epsilon = 1e-12
    );
}

/// Three floor anchors at z = 0 (the plane through the origin the spec's frame cannot
/// handle): tag at (1,1,2) above them, mirror (1,1,-2).
#[test]
fn three_anchors_in_the_origin_plane() {
    let anchors = [v(0.0, 0.0, 0.0), v(3.0, 0.0, 0.0), v(0.0, 3.0, 0.0)];
    let truth = v(1.0, 1.0, 2.0);
    let r = ranges(&anchors, &truth);
    assert_relative_eq!(
        direct_inverse(&anchors, &r, Side::Above).unwrap(),
        truth,
        epsilon = 1e-9
    );
    assert_relative_eq!(
        direct_inverse(&anchors, &r, Side::Below).unwrap(),
        v(1.0, 1.0, -2.0),
        epsilon = 1e-9
    );
}

/// Inconsistent ranges: all equal. Differencing leaves the point equidistant from all
/// anchors (every equation minus the mean loses rho). For the tetrahedron at the origin
/// and the unit points that is the circumcentre (1/2, 1/2, 1/2): centroid c = (1/4)(1,1,1),
/// sum q q^T = I - J/4 (J all ones) with inverse I + J, e = rho^2 - |q|^2 =
/// (13/16, 5/16, 5/16, 5/16), sum q_k e_k = q_1 (13/16 - 5/16) = -(1/8)(1,1,1),
/// p = -1/2 (I + J)(-(1/8)(1,1,1)) = (1/4)(1,1,1), X = c + p.
#[test]
fn linear_3d_by_hand() {
    let anchors = [
        v(0.0, 0.0, 0.0),
        v(1.0, 0.0, 0.0),
        v(0.0, 1.0, 0.0),
        v(0.0, 0.0, 1.0),
    ];
    let x = linear_3d(&anchors, &[1.0; 4]).unwrap();
    assert_relative_eq!(x, v(0.5, 0.5, 0.5), epsilon = 1e-12);
}

/// Square (+-2, +-2, 0), tag height 0, ranges (2, 3, 3, 3) to the corners (2,2),
/// (-2,2), (-2,-2), (2,-2). The centroid is 0, sum q q^T = 16 I, sum q_k |q_k|^2 = 0, so
/// p = -(1/32) sum q_k rho_k^2: p_x = -(1/16)(rho1^2 + rho4^2 - rho2^2 - rho3^2)
/// = -(1/16)(4 + 9 - 9 - 9) = 5/16, and p_y = -(1/16)(4 + 9 - 9 - 9) = 5/16 likewise.
/// (Differencing against the first anchor would give a different point.)
#[test]
fn linear_2d_by_hand() {
    let anchors = [
        v(2.0, 2.0, 0.0),
        v(-2.0, 2.0, 0.0),
        v(-2.0, -2.0, 0.0),
        v(2.0, -2.0, 0.0),
    ];
    let x = linear_2d(&anchors, &[2.0, 3.0, 3.0, 3.0], 0.0).unwrap();
    assert_relative_eq!(x, v(0.3125, 0.3125, 0.0), epsilon = 1e-12);
    // Known height: anchors on a 3 m ceiling, tag at (1, 1, 0.5) -> exact.
    let anchors = [v(0.0, 0.0, 3.0), v(5.0, 0.0, 3.0), v(0.0, 5.0, 3.0)];
    let truth = v(1.0, 1.0, 0.5);
    let x = linear_2d(&anchors, &ranges(&anchors, &truth), 0.5).unwrap();
    assert_relative_eq!(x, truth, epsilon = 1e-12);
}

/// Ranges all 3 to the corners of the square (+-2, +-2, 0): by symmetry the minimum is
/// the centre (the Hessian there is 4I - 2 (3 - 2 sqrt2) / (2 sqrt2) * 2I > 0), with every
/// residual 3 - 2 sqrt2.
#[test]
fn nlls_by_hand_symmetric() {
    let anchors = [
        v(2.0, 2.0, 0.0),
        v(-2.0, 2.0, 0.0),
        v(-2.0, -2.0, 0.0),
        v(2.0, -2.0, 0.0),
    ];
    let dims = Dims::Two { tag_height_m: 0.0 };
    let fit = nlls(&anchors, &[3.0; 4], None, v(0.3, -0.2, 7.0), dims).unwrap();
    assert!(fit.converged);
    assert_relative_eq!(fit.position, v(0.0, 0.0, 0.0), epsilon = 1e-8);
    assert_relative_eq!(fit.rms_residual_m, 3.0 - 8f64.sqrt(), epsilon = 1e-9);
    assert!(fit.iterations >= 1);
}

/// Two anchors 10 m apart with ranges 4 and 5 that do not meet: on the axis the cost is
/// w1 (4 - x)^2 + w2 (x - 5)^2, minimised at x = (4 w1 + 5 w2) / (w1 + w2) = 19/4 for
/// weights (1, 3); off the axis both distances grow, so y = 0.
#[test]
fn nlls_by_hand_weighted() {
    let anchors = [v(0.0, 0.0, 0.0), v(10.0, 0.0, 0.0)];
    let dims = Dims::Two { tag_height_m: 0.0 };
    let fit = nlls(
        &anchors,
        &[4.0, 5.0],
        Some(&[1.0, 3.0]),
        v(3.0, 1.0, 0.0),
        dims,
    )
    .unwrap();
    assert!(fit.converged);
    assert_relative_eq!(fit.position, v(4.75, 0.0, 0.0), epsilon = 1e-7);
    // Unweighted residuals 4 - 4.75 and 5 - 5.25: rms sqrt((0.5625 + 0.0625) / 2).
    assert_relative_eq!(fit.rms_residual_m, (0.3125f64).sqrt(), epsilon = 1e-7);
    let fit = nlls(&anchors, &[4.0, 5.0], None, v(3.0, 1.0, 0.0), dims).unwrap();
    assert_relative_eq!(fit.position, v(4.5, 0.0, 0.0), epsilon = 1e-7);
}

#[test]
fn nlls_keeps_the_side_of_its_start_with_collinear_anchors() {
    // A corridor along x: the mirror images across the line are both exact.
    let anchors = [v(0.0, 0.0, 2.0), v(5.0, 0.0, 2.0), v(10.0, 0.0, 2.0)];
    let truth = v(3.0, 1.5, 0.0);
    let r = ranges(&anchors, &truth);
    let dims = Dims::Two { tag_height_m: 0.0 };
    let fit = nlls(&anchors, &r, None, v(2.0, 1.0, 0.0), dims).unwrap();
    assert_relative_eq!(fit.position, truth, epsilon = 1e-7);
    let fit = nlls(&anchors, &r, None, v(2.0, -1.0, 0.0), dims).unwrap();
    assert_relative_eq!(fit.position, v(3.0, -1.5, 0.0), epsilon = 1e-7);
}

#[test]
fn snapshot_solves_the_ceiling_in_2d_and_3d() {
    let anchors = ceiling();
    let truth = v(1.0, 2.0, 1.0);
    let r = ranges(&anchors, &truth);
    let fit = snapshot(&anchors, &r, None, Dims::Three, Side::Below).unwrap();
    assert!(fit.converged);
    assert_relative_eq!(fit.position, truth, epsilon = 1e-7);
    assert!(fit.rms_residual_m < 1e-9);
    let fit = snapshot(&anchors, &r, None, Dims::Three, Side::Above).unwrap();
    assert_relative_eq!(fit.position, v(1.0, 2.0, 5.0), epsilon = 1e-7);
    let fit = snapshot(
        &anchors,
        &r,
        None,
        Dims::Two { tag_height_m: 1.0 },
        Side::Below,
    )
    .unwrap();
    assert_relative_eq!(fit.position, truth, epsilon = 1e-7);
}

#[test]
fn thin_layout_is_resolved_by_side() {
    // Ceiling mounts within 3 cm of 3 m over 8 m (thin: the spread in z is 0.5 % of that in
    // x), noisy ranges.
    let anchors = [
        v(0.0, 0.0, 3.0),
        v(8.0, 0.0, 3.03),
        v(0.0, 8.0, 2.98),
        v(8.0, 8.0, 3.01),
    ];
    let truth = v(2.0, 5.0, 1.0);
    let noise = [0.05, -0.04, 0.03, -0.02];
    let r: Vec<f64> = ranges(&anchors, &truth)
        .iter()
        .zip(noise)
        .map(|(r, e)| r + e)
        .collect();
    let below = snapshot(&anchors, &r, None, Dims::Three, Side::Below).unwrap();
    assert!((below.position - truth).norm() < 0.5, "{below:?}");
    let above = snapshot(&anchors, &r, None, Dims::Three, Side::Above).unwrap();
    assert!(above.position.z > 4.0, "{above:?}");
    let x = direct_inverse(&anchors, &r, Side::Below).unwrap();
    assert!((x - truth).norm() < 0.5, "{x:?}");
}

#[test]
fn degenerate_inputs_return_their_errors() {
    let anchors = ceiling();
    let r = [3.0, 17f64.sqrt(), 3.0, 17f64.sqrt()];
    let two = Dims::Two { tag_height_m: 0.0 };
    // Too few.
    assert_eq!(
        direct_inverse(&anchors[..2], &r[..2], Side::Below),
        Err(SolveError::TooFewAnchors { needed: 3, got: 2 })
    );
    assert_eq!(
        linear_3d(&anchors[..3], &r[..3]),
        Err(SolveError::TooFewAnchors { needed: 4, got: 3 })
    );
    assert_eq!(
        linear_2d(&anchors[..2], &r[..2], 0.0),
        Err(SolveError::TooFewAnchors { needed: 3, got: 2 })
    );
    assert_eq!(
        nlls(&anchors[..2], &r[..2], None, Vector3::zeros(), Dims::Three),
        Err(SolveError::TooFewAnchors { needed: 3, got: 2 })
    );
    assert_eq!(
        snapshot(&anchors[..2], &r[..2], None, two, Side::Below),
        Err(SolveError::TooFewAnchors { needed: 3, got: 2 })
    );
    // Mismatched lengths.
    assert_eq!(
        direct_inverse(&anchors, &r[..3], Side::Below),
        Err(SolveError::LengthMismatch)
    );
    assert_eq!(
        nlls(&anchors, &r, Some(&[1.0; 3]), Vector3::zeros(), Dims::Three),
        Err(SolveError::LengthMismatch)
    );
    assert_eq!(
        linear_2d(&anchors, &r[..3], 0.0),
        Err(SolveError::LengthMismatch)
    );
    // NaN and infinity anywhere.
    let mut bad = r;
    bad[1] = f64::NAN;
    assert_eq!(
        direct_inverse(&anchors, &bad, Side::Below),
        Err(SolveError::NotFinite)
    );
    assert_eq!(linear_2d(&anchors, &bad, 0.0), Err(SolveError::NotFinite));
    assert_eq!(
        snapshot(&anchors, &bad, None, Dims::Three, Side::Below),
        Err(SolveError::NotFinite)
    );
    let mut bad_anchors = anchors.clone();
    bad_anchors[0].x = f64::INFINITY;
    assert_eq!(linear_3d(&bad_anchors, &r), Err(SolveError::NotFinite));
    assert_eq!(
        nlls(&anchors, &r, None, v(f64::NAN, 0.0, 0.0), Dims::Three),
        Err(SolveError::NotFinite)
    );
    assert_eq!(
        linear_2d(&anchors, &r, f64::NAN),
        Err(SolveError::NotFinite)
    );
    // Overflowing ranges are finite input but not a finite solution.
    assert_eq!(
        direct_inverse(&anchors, &[1e200; 4], Side::Below),
        Err(SolveError::NotFinite)
    );
    // Negative ranges and bad weights.
    let mut neg = r;
    neg[2] = -1.0;
    assert_eq!(
        direct_inverse(&anchors, &neg, Side::Below),
        Err(SolveError::NegativeRange {
            index: 2,
            range_m: -1.0
        })
    );
    assert_eq!(
        nlls(
            &anchors,
            &r,
            Some(&[1.0, 0.0, 1.0, 1.0]),
            Vector3::zeros(),
            Dims::Three
        ),
        Err(SolveError::InvalidWeight {
            index: 1,
            weight: 0.0
        })
    );
    // Collinear (3-D) and collinear in x-y (2-D).
    let line = [
        v(0.0, 0.0, 3.0),
        v(1.0, 1.0, 3.0),
        v(2.0, 2.0, 3.0),
        v(3.0, 3.0, 3.0),
    ];
    assert_eq!(
        direct_inverse(&line, &r, Side::Below),
        Err(SolveError::Collinear)
    );
    assert_eq!(linear_3d(&line, &r), Err(SolveError::Collinear));
    assert_eq!(
        snapshot(&line, &r, None, Dims::Three, Side::Below),
        Err(SolveError::Collinear)
    );
    let wall = [
        v(0.0, 0.0, 1.0),
        v(0.0, 4.0, 1.0),
        v(0.0, 0.0, 3.0),
        v(0.0, 4.0, 3.0),
    ];
    assert_eq!(linear_2d(&wall, &r, 0.0), Err(SolveError::Collinear));
    assert_eq!(
        snapshot(&wall, &r, None, two, Side::Below),
        Err(SolveError::Collinear)
    );
    let same = [v(1.0, 1.0, 1.0); 4];
    assert_eq!(
        direct_inverse(&same, &r, Side::Below),
        Err(SolveError::Collinear)
    );
    // Coplanar for linear_3d; vertical plane for side selection.
    assert_eq!(linear_3d(&anchors, &r), Err(SolveError::Coplanar));
    assert_eq!(
        direct_inverse(&wall, &r, Side::Below),
        Err(SolveError::CoplanarNoSide)
    );
    assert_eq!(
        snapshot(&wall, &r, None, Dims::Three, Side::Above),
        Err(SolveError::CoplanarNoSide)
    );
    // ... but the raw candidates of a wall exist: mirror images across x = 0.
    let truth = v(2.0, 1.0, 1.5);
    let [a, b] = direct_inverse_candidates(&wall, &ranges(&wall, &truth)).unwrap();
    let (front, back) = if a.x > b.x { (a, b) } else { (b, a) };
    assert_relative_eq!(front, truth, epsilon = 1e-9);
    assert_relative_eq!(back, v(-2.0, 1.0, 1.5), epsilon = 1e-9);
    // Messages are readable.
    assert_eq!(
        SolveError::TooFewAnchors { needed: 3, got: 2 }.to_string(),
        "need at least 3 anchors, got 2"
    );
}

/// Anchor layouts spanning three dimensions (thickness at least 10 % of the extent, so
/// the residual test is not at the edge of the thin tolerance) and well conditioned.
fn solid_layout() -> impl Strategy<Value = Vec<Vector3<f64>>> {
    points_in(-10.0..10.0, -10.0..10.0, 0.0..6.0, 4..9).prop_filter("solid", |a| {
        Layout::of(a).is_ok_and(|l| l.variance[2] >= 0.01 * l.variance[0])
    })
}

/// Ceiling layouts: every anchor at the same height, well spread in x-y.
fn ceiling_layout() -> impl Strategy<Value = (Vec<Vector3<f64>>, f64)> {
    (
        prop::collection::vec((-10.0..10.0f64, -10.0..10.0f64), 3..9),
        2.0..6.0f64,
    )
        .prop_map(|(ps, h)| {
            (
                ps.into_iter().map(|(x, y)| v(x, y, h)).collect::<Vec<_>>(),
                h,
            )
        })
        .prop_filter("spread", |(a, _)| {
            Layout::of(a)
                .is_ok_and(|l| l.variance[1] >= 0.05 * l.variance[0] && l.variance[1] > 1.0)
        })
}

fn tag() -> impl Strategy<Value = Vector3<f64>> {
    point_in(-8.0..8.0, -8.0..8.0, 0.0..6.0)
}

proptest! {
    #[test]
    fn noise_free_solid_layouts_give_the_truth(anchors in solid_layout(), truth in tag(), seed in 0usize..1000) {
        // Gauss-Newton is local: started 0.45 m off, a tag much closer than that to an
        // anchor (where the range surface bends sharply) can converge to a nearby local
        // minimum with a nonzero residual (a found case: 0.27 m from an anchor, 4.5 cm
        // RMS). Real tags are not within a metre of a ceiling or wall anchor.
        prop_assume!(anchors.iter().all(|a| (a - truth).norm() > 1.0));
        let r = ranges(&anchors, &truth);
        let tol = 1e-6;
        prop_assert!((direct_inverse(&anchors, &r, Side::Below).unwrap() - truth).norm() < tol);
        prop_assert!((linear_3d(&anchors, &r).unwrap() - truth).norm() < tol);
        let fit = snapshot(&anchors, &r, None, Dims::Three, Side::Below).unwrap();
        prop_assert!((fit.position - truth).norm() < tol, "{:?}", fit);
        let start = truth + v(0.3, -0.2, 0.25);
        let fit = nlls(&anchors, &r, None, start, Dims::Three).unwrap();
        prop_assert!(fit.converged && (fit.position - truth).norm() < tol, "{:?}", fit);
        // 2-D at the known height.
        let two = Dims::Two { tag_height_m: truth.z };
        prop_assert!((linear_2d(&anchors, &r, truth.z).unwrap() - truth).norm() < tol);
        let fit = snapshot(&anchors, &r, None, two, Side::Below).unwrap();
        prop_assert!((fit.position - truth).norm() < tol, "{:?}", fit);
        // Anchor order does not matter.
        let mut order: Vec<usize> = (0..anchors.len()).collect();
        order.rotate_left(seed % anchors.len());
        order.swap(0, seed % anchors.len());
        let pa: Vec<_> = order.iter().map(|&i| anchors[i]).collect();
        let pr: Vec<_> = order.iter().map(|&i| r[i]).collect();
        let noisy: Vec<f64> = r.iter().enumerate().map(|(i, r)| r + 0.01 * ((i * 7 + seed) % 5) as f64).collect();
        let pn: Vec<_> = order.iter().map(|&i| noisy[i]).collect();
        prop_assert!((direct_inverse(&pa, &pr, Side::Below).unwrap() - truth).norm() < tol);
        let a = linear_3d(&anchors, &noisy).unwrap();
        let b = linear_3d(&pa, &pn).unwrap();
        prop_assert!((a - b).norm() < 1e-9);
        let a = linear_2d(&anchors, &noisy, 1.0).unwrap();
        let b = linear_2d(&pa, &pn, 1.0).unwrap();
        prop_assert!((a - b).norm() < 1e-9);
        let a = snapshot(&anchors, &noisy, None, Dims::Three, Side::Below).unwrap();
        let b = snapshot(&pa, &pn, None, Dims::Three, Side::Below).unwrap();
        prop_assert!((a.position - b.position).norm() < 1e-6);
    }

    #[test]
    fn noise_free_ceiling_layouts_give_both_mirrors((anchors, h) in ceiling_layout(), truth in tag(), weights in prop::collection::vec(0.5..2.0f64, 8)) {
        prop_assume!((truth.z - h).abs() > 0.2);
        let r = ranges(&anchors, &truth);
        let mirror = v(truth.x, truth.y, 2.0 * h - truth.z);
        let (low, high) = if truth.z < h { (truth, mirror) } else { (mirror, truth) };
        let tol = 1e-6;
        let [a, b] = direct_inverse_candidates(&anchors, &r).unwrap();
        prop_assert!((a - low).norm() < tol && (b - high).norm() < tol, "{a:?} {b:?}");
        prop_assert!((direct_inverse(&anchors, &r, Side::Below).unwrap() - low).norm() < tol);
        prop_assert!((direct_inverse(&anchors, &r, Side::Above).unwrap() - high).norm() < tol);
        let w = &weights[..anchors.len()];
        let fit = snapshot(&anchors, &r, Some(w), Dims::Three, Side::Below).unwrap();
        prop_assert!((fit.position - low).norm() < tol, "{fit:?}");
        let fit = snapshot(&anchors, &r, Some(w), Dims::Three, Side::Above).unwrap();
        prop_assert!((fit.position - high).norm() < tol, "{fit:?}");
        let coplanar = matches!(
            linear_3d(&anchors, &r),
            Err(SolveError::Coplanar | SolveError::TooFewAnchors { .. })
        );
        prop_assert!(coplanar);
        let two = Dims::Two { tag_height_m: truth.z };
        prop_assert!((linear_2d(&anchors, &r, truth.z).unwrap() - truth).norm() < tol);
        let fit = snapshot(&anchors, &r, Some(w), two, Side::Below).unwrap();
        prop_assert!((fit.position - truth).norm() < tol, "{fit:?}");
    }

    #[test]
    fn solvers_never_return_nan(
        (anchors, r) in (0usize..7).prop_flat_map(|n| (
            prop::collection::vec((-1e3..1e3f64, -1e3..1e3f64, -1e3..1e3f64), n),
            prop::collection::vec(0.0..1e4f64, n),
        )),
        flat in any::<bool>(),
    ) {
        let anchors: Vec<_> = anchors.into_iter().map(|(x, y, z)| v(x, y, if flat { 0.0 } else { z })).collect();
        let ok = |x: &Vector3<f64>| x.iter().all(|c| c.is_finite());
        if let Ok(x) = direct_inverse(&anchors, &r, Side::Below) { prop_assert!(ok(&x)); }
        if let Ok(x) = linear_2d(&anchors, &r, 0.0) { prop_assert!(ok(&x)); }
        if let Ok(x) = linear_3d(&anchors, &r) { prop_assert!(ok(&x)); }
        if let Ok(f) = snapshot(&anchors, &r, None, Dims::Three, Side::Below) {
            prop_assert!(ok(&f.position) && f.rms_residual_m.is_finite());
        }
    }
}
