//! Criterion benchmarks of the zone engine (`cargo bench -p belfry-core --bench zones`):
//! 1,000 positions through an engine with 100 zones over a 60 m x 40 m hall, against the
//! tracker's cost for the same number of estimates (1,000 four-range epochs, the `core`
//! bench's `tracker` case without the JSON parsing), so that the two figures come from one
//! run on one machine. Results: `docs/performance.md`.

use std::hint::black_box;
use std::sync::Arc;

use belfry_core::testing::{Corners, FourAnchors};
use belfry_core::tracker::{Layout, TrackerSet};
use belfry_core::zones::{EngineOptions, ZoneEngine};
use belfry_core::{HasPosition, Vector3};
use belfry_proto::api::{Ranging, Zone};
use belfry_proto::{Frame, TagId, ZoneId};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};

/// 100 zones over the hall: 80 rack bays (4 m x 2.5 m, in 8 rows of 10), 10 aisles across
/// the whole width (thin, overlapping the bays' ends), 5 L-shaped offices and 5 hexagonal
/// charging areas, some with a dwell time and a height range.
fn hall_zones() -> Vec<Zone> {
    let zone = |id: String, polygon: Vec<[f64; 2]>| Zone {
        id: ZoneId::new(&id).expect("id"),
        name: id.clone(),
        polygon,
        z_min_m: None,
        z_max_m: None,
        kind: None,
        colour: None,
        dwell_s: None,
    };
    let mut zones = Vec::new();
    for row in 0..8 {
        for col in 0..10 {
            let (x, y) = (1.0 + 5.8 * f64::from(col), 2.0 + 4.5 * f64::from(row));
            let mut z = zone(
                format!("bay-{row}-{col}"),
                vec![[x, y], [x + 4.0, y], [x + 4.0, y + 2.5], [x, y + 2.5]],
            );
            z.dwell_s = Some(30.0);
            zones.push(z);
        }
    }
    for i in 0..10 {
        let y = 0.5 + 4.0 * f64::from(i);
        let mut z = zone(
            format!("aisle-{i}"),
            vec![[0.0, y], [60.0, y], [60.0, y + 1.5], [0.0, y + 1.5]],
        );
        z.z_max_m = Some(2.0);
        zones.push(z);
    }
    for i in 0..5 {
        let x = 2.0 + 11.0 * f64::from(i);
        zones.push(zone(
            format!("office-{i}"),
            vec![
                [x, 30.0],
                [x + 6.0, 30.0],
                [x + 6.0, 33.0],
                [x + 3.0, 33.0],
                [x + 3.0, 36.0],
                [x, 36.0],
            ],
        ));
    }
    for i in 0..5 {
        let (cx, cy) = (6.0 + 12.0 * f64::from(i), 38.0);
        let hex = (0..6)
            .map(|k| {
                let a = f64::from(k) * std::f64::consts::FRAC_PI_3;
                [cx + 1.5 * a.cos(), cy + 1.5 * a.sin()]
            })
            .collect();
        zones.push(zone(format!("charger-{i}"), hex));
    }
    zones
}

/// 1,000 positions: 10 tags walking diagonal lines across the hall at 1.2 m/s, 10 Hz, with
/// a wobble and covariances between 0.05 and 0.5 m standard deviation.
fn positions() -> Vec<(TagId, f64, [f64; 3], [f64; 6])> {
    let mut out = Vec::new();
    for i in 0..100 {
        for k in 0..10 {
            let t = 1.7e9 + f64::from(i) * 0.1;
            let s = f64::from(i) * 0.12;
            let kf = f64::from(k);
            let x = (3.0 + 5.0 * kf + s * 0.8).rem_euclid(60.0);
            let y = (2.0 + 3.5 * kf + s * 0.6 + 0.2 * (s * 3.0).sin()).rem_euclid(40.0);
            let sigma: f64 = 0.05 + 0.45 * (0.5 + 0.5 * (kf + s).sin());
            let v = sigma * sigma;
            out.push((
                TagId::new(&format!("T{k}")).expect("id"),
                t,
                [x, y, 1.0],
                [v, 0.1 * v, 0.0, v, 0.0, 0.01],
            ));
        }
    }
    out
}

fn zones_observe(c: &mut Criterion) {
    let zones = hall_zones();
    assert_eq!(zones.len(), 100);
    let positions = positions();
    let mut g = c.benchmark_group("zones");
    g.throughput(Throughput::Elements(positions.len() as u64));
    let warm = {
        // The engine after one pass, so that the measured passes see known tags (the steady
        // state of a server) rather than first sightings.
        let mut e = ZoneEngine::new(zones.clone(), EngineOptions::default());
        let mut out = Vec::new();
        for (tag, t, p, cov) in &positions {
            e.observe(tag, *t - 1_000.0, *p, *cov, &mut out);
        }
        e
    };
    // One engine throughout, each pass 1,000 s after the one before (no clone in the
    // measurement, and every observation newer than the tag's last).
    let mut e = warm.clone();
    let mut out = Vec::with_capacity(1024);
    let mut pass = 0.0;
    g.bench_function("observe_1000_positions_100_zones", |b| {
        b.iter(|| {
            pass += 1_000.0;
            out.clear();
            for (tag, t, p, cov) in &positions {
                e.observe(black_box(tag), *t + pass, *p, *cov, &mut out);
            }
            black_box(out.len())
        });
    });
    let events = out.len();
    let mut e = warm.clone();
    let mut out = Vec::new();
    g.bench_function("tick_10_tags", |b| {
        b.iter(|| {
            e.tick(black_box(1.7e9), &mut out);
            out.clear();
        });
    });
    g.finish();
    eprintln!("zones: {events} events from 1000 positions");
}

fn tracker_epochs(c: &mut Criterion) {
    let facility = FourAnchors {
        width_m: 9.0,
        depth_m: 9.0,
        z_m: 0.0,
        ranging: Ranging::Css,
        corners: Corners::Around,
    }
    .facility("[tracking]\ninitial_position = [4.5, 4.5]");
    let layout = Arc::new(Layout::new(&facility));
    let frames: Vec<Frame> = (0..1000)
        .flat_map(|i| {
            let t = 1.7e9 + f64::from(i) * 0.1;
            let p = Vector3::new(4.5 + (f64::from(i) * 0.01).sin(), 4.5, 0.0);
            facility
                .anchors
                .iter()
                .map(move |a| {
                    Frame::from_json(&format!(
                        r#"{{"type":"range","t":{t},"tag":"T1","anchor":"{}","distance_m":{}}}"#,
                        a.id,
                        (p - a.position()).norm()
                    ))
                    .expect("frame")
                })
                .collect::<Vec<_>>()
        })
        .collect();
    let mut g = c.benchmark_group("zones");
    g.throughput(Throughput::Elements(1000));
    g.bench_function("tracker_1000_epochs_for_comparison", |b| {
        b.iter(|| {
            let mut set = TrackerSet::new(Arc::clone(&layout));
            let mut out = Vec::new();
            for f in &frames {
                set.push(f.clone(), &mut out);
            }
            set.flush(&mut out);
            black_box(out.len())
        });
    });
    g.finish();
}

criterion_group!(benches, zones_observe, tracker_epochs);
criterion_main!(benches);
