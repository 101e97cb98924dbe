//! Criterion benchmarks of the filter and the tracker (`cargo bench -p belfry-core --bench core`).
//! Results and the machine they ran on: `docs/performance.md`.

use std::hint::black_box;
use std::sync::Arc;

use belfry_core::config::{EtoaWindow, NlosMethod};
use belfry_core::filter::{Ekf, EpochInput, EpochRange, FilterParams, RangeOutcome};
use belfry_core::testing::{Corners, FourAnchors};
use belfry_core::tracker::{Layout, TrackerSet};
use belfry_core::{HasPosition, Vector3};
use belfry_proto::Frame;
use belfry_proto::api::Ranging;
use criterion::{Criterion, criterion_group, criterion_main};

fn params(nlos: NlosMethod, gate: Option<f64>) -> FilterParams {
    FilterParams {
        process_noise: 0.01,
        nlos,
        window_factor: 4.0,
        etoa_window: EtoaWindow::Predicted,
        window_sigmas: 3.0,
        max_speed_mps: 0.5,
        noise_margin_m: None,
        replaced_variance_factor: 4.0,
        gate_threshold: gate,
        scale_smoothing_s: 0.0,
        ..FilterParams::default()
    }
}

fn epoch_2d(c: &mut Criterion) {
    let anchors = [
        Vector3::new(0.0, 0.0, 0.0),
        Vector3::new(9.0, 0.0, 0.0),
        Vector3::new(9.0, 9.0, 0.0),
        Vector3::new(0.0, 9.0, 0.0),
    ];
    let truth = Vector3::new(3.0, 4.0, 0.0);
    let ranges: Vec<EpochRange> = anchors
        .iter()
        .map(|a| EpochRange {
            anchor: *a,
            range_m: (truth - a).norm() * 1.18,
            variance_m2: 0.85,
            scale_corrected: true,
            previous: Some(((truth - a).norm(), -0.1)),
            excess: (1.15, 0.2),
            prior_nlos: 0.5,
        })
        .collect();
    let input = EpochInput {
        t: 0.0,
        dt_s: Some(0.1),
        odometry_m: Some(Vector3::new(0.01, 0.0, 0.0)),
        odometry_speed_mps: Some(0.1),
        scale_prior: None,
    };
    let mut out = [RangeOutcome::default(); 4];
    let mut g = c.benchmark_group("epoch_2d_4_ranges");
    for (name, p) in [
        ("plain", params(NlosMethod::None, None)),
        ("scale_etoa_gate", params(NlosMethod::Etoa, Some(9.0))),
    ] {
        let base = Ekf::<2>::new(2, 0.0, Vector3::new(3.1, 3.9, 0.0), 0.5);
        g.bench_function(name, |b| {
            b.iter(|| {
                let mut ekf = base.clone();
                black_box(ekf.epoch(&p, black_box(&input), black_box(&ranges), &mut out));
                black_box(ekf.x)
            });
        });
    }
    g.finish();
}

/// One epoch of the NLOS hypotheses method: `2^m` joint labels over `m` links of a
/// warehouse-like geometry (ceiling anchors at 6 m, 2-D at 1 m), two of them NLOS.
fn epoch_hypotheses(c: &mut Criterion) {
    let truth = Vector3::new(12.0, 7.0, 1.0);
    let anchors: Vec<Vector3<f64>> = [
        (3.0, 2.5),
        (14.5, 2.5),
        (25.5, 2.5),
        (3.0, 9.0),
        (14.5, 9.0),
        (25.5, 9.0),
        (3.0, 16.0),
        (14.5, 16.0),
    ]
    .iter()
    .map(|&(x, y)| Vector3::new(x, y, 6.0))
    .collect();
    let ranges: Vec<EpochRange> = anchors
        .iter()
        .enumerate()
        .map(|(i, a)| EpochRange {
            anchor: *a,
            range_m: (truth - a).norm() + if i % 3 == 1 { 0.9 } else { 0.02 },
            variance_m2: 0.01,
            scale_corrected: false,
            previous: None,
            excess: (1.15, (1.7f64).powi(2) / 12.0),
            prior_nlos: if i % 3 == 1 { 0.8 } else { 0.1 },
        })
        .collect();
    let input = EpochInput {
        t: 0.0,
        dt_s: Some(0.1),
        odometry_m: Some(Vector3::new(0.1, 0.0, 0.0)),
        odometry_speed_mps: Some(1.0),
        scale_prior: None,
    };
    let p = FilterParams {
        nlos: NlosMethod::Hypotheses,
        ..FilterParams::default()
    };
    let mut out = [RangeOutcome::default(); 8];
    let mut g = c.benchmark_group("epoch_hypotheses");
    for m in [4usize, 6, 8] {
        let position = Ekf::<2>::new(2, 1.0, Vector3::new(11.9, 7.1, 1.0), 0.05);
        g.bench_function(format!("position_{m}_links"), |b| {
            b.iter(|| {
                let mut ekf = position.clone();
                black_box(ekf.epoch(&p, black_box(&input), black_box(&ranges[..m]), &mut out));
                black_box(ekf.x)
            });
        });
        let odometry = Ekf::<3>::odometry(2, 1.0, Vector3::new(11.9, 7.1, 1.0), 0.05, 0.01);
        g.bench_function(format!("odometry_{m}_links"), |b| {
            b.iter(|| {
                let mut ekf = odometry.clone();
                black_box(ekf.epoch(&p, black_box(&input), black_box(&ranges[..m]), &mut out));
                black_box(ekf.x)
            });
        });
    }
    g.finish();
}

fn tracker_frames(c: &mut Criterion) {
    let facility = FourAnchors {
        width_m: 9.0,
        depth_m: 9.0,
        z_m: 0.0,
        ranging: Ranging::Css,
        corners: Corners::Around,
    }
    .facility("[tracking]\ninitial_position = [4.5, 4.5]");
    let layout = Arc::new(Layout::new(&facility));
    let lines: Vec<String> = (0..1000)
        .flat_map(|i| {
            let t = 1.7e9 + f64::from(i) * 0.1;
            let p = Vector3::new(4.5 + (f64::from(i) * 0.01).sin(), 4.5, 0.0);
            facility
                .anchors
                .iter()
                .map(move |a| {
                    format!(
                        r#"{{"type":"range","t":{t},"tag":"T1","anchor":"{}","distance_m":{}}}"#,
                        a.id,
                        (p - a.position()).norm()
                    )
                })
                .collect::<Vec<_>>()
        })
        .collect();
    let mut g = c.benchmark_group("tracker");
    g.throughput(criterion::Throughput::Elements(lines.len() as u64));
    g.bench_function("parse_and_track_4000_frames", |b| {
        b.iter(|| {
            let mut set = TrackerSet::new(Arc::clone(&layout));
            let mut out = Vec::new();
            for l in &lines {
                let f = Frame::from_json(l).expect("frame");
                set.push(f, &mut out);
                out.clear();
            }
            set.flush(&mut out);
            black_box(out.len())
        });
    });
    // The obstacle map's cost: the same frames with the NLOS hypotheses, without and with
    // six rack-sized boxes of which two stand across links (docs/performance.md).
    let frames: Vec<Frame> = lines
        .iter()
        .map(|l| Frame::from_json(l).expect("frame"))
        .collect();
    let hyp =
        "[tracking]\ninitial_position = [4.5, 4.5]\n[tracking.nlos]\nmethod = \"hypotheses\"\n";
    let mut racks = String::from(hyp);
    for k in 0..6 {
        let y = 1.0 + 1.5 * f64::from(k);
        racks.push_str(&format!(
            "[[obstacles]]\nmin = [6.0, {y}, -1.0]\nmax = [8.0, {}, 1.0]\n",
            y + 0.5
        ));
    }
    for (name, text) in [
        ("track_1000_epochs_hypotheses", hyp.to_owned()),
        ("track_1000_epochs_hypotheses_6_obstacles", racks),
    ] {
        let f = FourAnchors {
            width_m: 9.0,
            depth_m: 9.0,
            z_m: 0.0,
            ranging: Ranging::Css,
            corners: Corners::Around,
        }
        .facility(&text);
        let layout = Arc::new(Layout::new(&f));
        g.bench_function(name, |b| {
            b.iter(|| {
                let mut set = TrackerSet::new(Arc::clone(&layout));
                let mut out = Vec::new();
                for fr in &frames {
                    set.push(fr.clone(), &mut out);
                    out.clear();
                }
                set.flush(&mut out);
                black_box(out.len())
            });
        });
    }
    g.bench_function("parse_only_4000_frames", |b| {
        b.iter(|| {
            for l in &lines {
                black_box(Frame::from_json(l).expect("frame"));
            }
        });
    });
    g.finish();
}

criterion_group!(benches, epoch_2d, epoch_hypotheses, tracker_frames);
criterion_main!(benches);
