//! Robust (re-)acquisition (`solve::robust_snapshot`): the cost of one re-acquisition, 8
//! ranges of which 2 are NLOS, from the default 5 x 4 start grid plus the linear start.

use std::hint::black_box;

use belfry_core::solve::{self, ExcessInterval, RobustOptions};
use belfry_core::{Dims, Vector3};
use belfry_proto::Bounds;
use criterion::{Criterion, criterion_group, criterion_main};

/// Eight ceiling anchors (6 m) over a 40 m x 25 m floor, a tag at 1 m, a few centimetres of
/// noise on every range and 1.4 m / 0.8 m of excess on two of them.
fn epoch() -> (Vec<Vector3<f64>>, Vec<f64>) {
    let anchors = vec![
        Vector3::new(2.0, 2.0, 6.0),
        Vector3::new(20.0, 1.0, 6.0),
        Vector3::new(38.0, 3.0, 6.0),
        Vector3::new(3.0, 23.0, 6.0),
        Vector3::new(21.0, 24.0, 6.0),
        Vector3::new(37.0, 22.0, 6.0),
        Vector3::new(12.0, 12.0, 6.0),
        Vector3::new(29.0, 13.0, 6.0),
    ];
    let tag = Vector3::new(14.0, 9.0, 1.0);
    let error = [0.02, -0.01, 1.4, 0.01, -0.03, 0.8, 0.05, -0.02];
    let ranges = anchors
        .iter()
        .zip(error)
        .map(|(a, e)| (a - tag).norm() + e)
        .collect();
    (anchors, ranges)
}

fn robust(c: &mut Criterion) {
    let (anchors, ranges) = epoch();
    let sigmas = [0.1; 8];
    let excess = [ExcessInterval::new(0.3, 2.0); 8];
    let options = RobustOptions::new(Dims::Two { tag_height_m: 1.0 })
        .with_bounds(Bounds::from([0.0, 0.0, 40.0, 25.0]));
    let mut g = c.benchmark_group("solve");
    g.bench_function("robust_2d_8_grid_20", |b| {
        b.iter(|| {
            solve::robust_snapshot(
                black_box(&anchors),
                black_box(&ranges),
                &sigmas,
                &excess,
                &[],
                &options,
            )
        })
    });
    let three = RobustOptions {
        dims: Dims::Three,
        ..options
    };
    g.bench_function("robust_3d_8_grid_20", |b| {
        b.iter(|| {
            solve::robust_snapshot(
                black_box(&anchors),
                black_box(&ranges),
                &sigmas,
                &excess,
                &[],
                &three,
            )
        })
    });
    g.finish();
}

criterion_group!(benches, robust);
criterion_main!(benches);
