//! The obstacle map's cost, for an instruction count (`docs/performance.md`, "The obstacle
//! map"): 20,000 epochs of four CSS ranges through a `TrackerSet` with the NLOS hypotheses,
//! without (`none`) or with (`map`) six rack-sized boxes near the links. Run under
//! `valgrind --tool=callgrind` and read `Tracker::close_epoch`'s inclusive count.

use std::sync::Arc;

use belfry_core::testing::{Corners, FourAnchors};
use belfry_core::tracker::{Layout, TrackerSet};
use belfry_core::{HasPosition, Vector3};
use belfry_proto::Frame;
use belfry_proto::api::Ranging;

fn main() {
    let with_map = std::env::args().nth(1).as_deref() == Some("map");
    let mut text = String::from(
        "[tracking]\ninitial_position = [4.5, 4.5]\n[tracking.nlos]\nmethod = \"hypotheses\"\n",
    );
    if with_map {
        for k in 0..6 {
            let y = 1.0 + 1.5 * f64::from(k);
            text.push_str(&format!(
                "[[obstacles]]\nmin = [6.0, {y}, -1.0]\nmax = [8.0, {}, 1.0]\n",
                y + 0.5
            ));
        }
    }
    let f = FourAnchors {
        width_m: 9.0,
        depth_m: 9.0,
        z_m: 0.0,
        ranging: Ranging::Css,
        corners: Corners::Around,
    }
    .facility(&text);
    let mut frames = Vec::new();
    for i in 0..20_000 {
        let t = 1.7e9 + f64::from(i) * 0.1;
        let p = Vector3::new(4.5 + (f64::from(i) * 0.01).sin(), 4.5, 0.0);
        for a in &f.anchors {
            let line = format!(
                r#"{{"type":"range","t":{t},"tag":"T1","anchor":"{}","distance_m":{}}}"#,
                a.id,
                (p - a.position()).norm()
            );
            match Frame::from_json(&line) {
                Ok(fr) => frames.push(fr),
                Err(e) => {
                    eprintln!("frame: {e}");
                    std::process::exit(1);
                }
            }
        }
    }
    let mut set = TrackerSet::new(Arc::new(Layout::new(&f)));
    let mut out = Vec::new();
    let mut estimates = 0;
    for fr in frames {
        set.push(fr, &mut out);
        estimates += out.len();
        out.clear();
    }
    set.flush(&mut out);
    println!("{} estimates", estimates + out.len());
}
