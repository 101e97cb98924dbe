//! Snapshot solvers and geometry analysis: the per-epoch cost of a first fix and of one
//! point of a `belfryd plan` grid.

use std::hint::black_box;

use belfry_core::solve::{self, Side};
use belfry_core::{Dims, Vector3, geometry};
use criterion::{Criterion, criterion_group, criterion_main};

/// Four ceiling anchors over a 9 m x 9 m floor (the published CSS layout), one at a slightly
/// different height, and a tag below them.
fn layout() -> (Vec<Vector3<f64>>, Vector3<f64>, Vec<f64>) {
    let anchors = vec![
        Vector3::new(0.0, 0.0, 3.0),
        Vector3::new(9.0, 0.0, 3.0),
        Vector3::new(0.0, 9.0, 3.0),
        Vector3::new(9.0, 9.0, 3.02),
    ];
    let tag = Vector3::new(3.1, 5.7, 0.8);
    // Slightly noisy ranges, so the solvers do real iterations.
    let noise = [0.03, -0.02, 0.01, -0.04];
    let ranges = anchors
        .iter()
        .zip(noise)
        .map(|(a, e)| (a - tag).norm() + e)
        .collect();
    (anchors, tag, ranges)
}

fn solvers(c: &mut Criterion) {
    let (anchors, tag, ranges) = layout();
    let two = Dims::Two {
        tag_height_m: tag.z,
    };
    let mut g = c.benchmark_group("solve");
    g.bench_function("direct_inverse_4", |b| {
        b.iter(|| solve::direct_inverse(black_box(&anchors), black_box(&ranges), Side::Below))
    });
    g.bench_function("linear_2d_4", |b| {
        b.iter(|| solve::linear_2d(black_box(&anchors), black_box(&ranges), tag.z))
    });
    g.bench_function("nlls_2d_4", |b| {
        let start = tag + Vector3::new(0.4, -0.3, 0.0);
        b.iter(|| solve::nlls(black_box(&anchors), black_box(&ranges), None, start, two))
    });
    g.bench_function("nlls_3d_4", |b| {
        let start = tag + Vector3::new(0.4, -0.3, 0.2);
        b.iter(|| {
            solve::nlls(
                black_box(&anchors),
                black_box(&ranges),
                None,
                start,
                Dims::Three,
            )
        })
    });
    g.bench_function("snapshot_2d_4", |b| {
        b.iter(|| {
            solve::snapshot(
                black_box(&anchors),
                black_box(&ranges),
                None,
                two,
                Side::Below,
            )
        })
    });
    g.bench_function("snapshot_3d_4", |b| {
        b.iter(|| {
            solve::snapshot(
                black_box(&anchors),
                black_box(&ranges),
                None,
                Dims::Three,
                Side::Below,
            )
        })
    });
    g.finish();
}

fn geometry_analysis(c: &mut Criterion) {
    let (anchors, tag, _) = layout();
    let two = Dims::Two {
        tag_height_m: tag.z,
    };
    let mut g = c.benchmark_group("geometry");
    g.bench_function("analyze_2d_4", |b| {
        b.iter(|| geometry::analyze(black_box(&anchors), black_box(tag), two, 0.0136, 0.1))
    });
    g.bench_function("analyze_3d_4", |b| {
        b.iter(|| {
            geometry::analyze(
                black_box(&anchors),
                black_box(tag),
                Dims::Three,
                0.0136,
                0.1,
            )
        })
    });
    g.finish();
}

criterion_group!(benches, solvers, geometry_analysis);
criterion_main!(benches);
