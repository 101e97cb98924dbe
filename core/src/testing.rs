//! Test fixtures shared by the tests and benchmarks of every crate: the four-anchor
//! rectangle ([`FourAnchors`]: as anchors, as the `[[anchors]]` of a facility file, as a
//! parsed [`Facility`]) and the proptest strategies for random anchor layouts.
//!
//! Compiled for this crate's own tests and, behind the `testing` feature, for other crates'
//! dev-dependencies (`belfry-core = { workspace = true, features = ["testing"] }`) and this
//! crate's benchmarks (a dev-dependency on itself with the feature), so that no test writes
//! the facility file out by hand again. Test code: it panics on anything unexpected.

use belfry_proto::AnchorId;
use belfry_proto::api::{Anchor, Ranging};
use nalgebra::Vector3;
use proptest::prelude::*;
use serde::Serialize;

use crate::config::Facility;

/// Which corner of the rectangle is which anchor. Both orders start A1 at (0, 0) and A2 at
/// (width, 0); tests name anchors by id and derive expected values by hand, so each keeps
/// the order it was written for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Corners {
    /// Row by row: A3 at (0, depth), A4 at (width, depth).
    Rows,
    /// Around the rectangle: A3 at (width, depth), A4 at (0, depth).
    Around,
}

/// Four anchors `A1`..`A4` at the corners of a `width_m` x `depth_m` rectangle in the plane
/// `z = z_m`, all of one ranging technology, with every optional key left to its default.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FourAnchors {
    /// Extent along x, metres.
    pub width_m: f64,
    /// Extent along y, metres.
    pub depth_m: f64,
    /// Height of every anchor, metres.
    pub z_m: f64,
    /// Ranging technology of every anchor.
    pub ranging: Ranging,
    /// Which corner is which anchor.
    pub corners: Corners,
}

impl FourAnchors {
    /// The corner positions, A1 first.
    #[must_use]
    pub fn positions(&self) -> [Vector3<f64>; 4] {
        let (w, d, z) = (self.width_m, self.depth_m, self.z_m);
        let [a3, a4] = match self.corners {
            Corners::Rows => [[0.0, d], [w, d]],
            Corners::Around => [[w, d], [0.0, d]],
        };
        [[0.0, 0.0], [w, 0.0], a3, a4].map(|[x, y]| Vector3::new(x, y, z))
    }

    /// The anchors, A1 first.
    #[must_use]
    pub fn anchors(&self) -> Vec<Anchor> {
        self.positions()
            .iter()
            .zip(1..)
            .map(|(p, i)| Anchor {
                id: AnchorId::new(&format!("A{i}")).expect("a valid anchor id"),
                position: [p.x, p.y, p.z],
                ranging: self.ranging,
                range_variance: None,
                range_error_m: None,
                temperature_c: None,
                frequency_hz: None,
                twr_formula: None,
                scale_correction: None,
            })
            .collect()
    }

    /// The `[[anchors]]` entries of a facility file.
    #[must_use]
    pub fn toml(&self) -> String {
        anchors_toml(&self.anchors())
    }

    /// The facility of these anchors and `extra` (more tables of the facility file, e.g.
    /// `"[tracking]\ndims = 2"`), parsed and validated.
    #[must_use]
    pub fn facility(&self, extra: &str) -> Facility {
        let text = format!("{}\n{extra}\n", self.toml());
        Facility::from_toml(&text).unwrap_or_else(|e| panic!("{e}\n{text}"))
    }
}

/// `anchors` as the `[[anchors]]` entries of a facility file (for a test that changes a key
/// of one of [`FourAnchors::anchors`]).
#[must_use]
pub fn anchors_toml(anchors: &[Anchor]) -> String {
    #[derive(Serialize)]
    struct File<'a> {
        anchors: &'a [Anchor],
    }
    toml::to_string(&File { anchors }).expect("anchors serialize to TOML")
}

/// A point uniform in the box `x` x `y` x `z`, metres.
pub fn point_in(
    x: std::ops::Range<f64>,
    y: std::ops::Range<f64>,
    z: std::ops::Range<f64>,
) -> impl Strategy<Value = Vector3<f64>> {
    (x, y, z).prop_map(|(x, y, z)| Vector3::new(x, y, z))
}

/// An anchor layout: `count` points, each uniform in the box `x` x `y` x `z`, metres. Not
/// filtered: each test keeps the layouts its property needs (solid, well conditioned, ...).
pub fn points_in(
    x: std::ops::Range<f64>,
    y: std::ops::Range<f64>,
    z: std::ops::Range<f64>,
    count: std::ops::Range<usize>,
) -> impl Strategy<Value = Vec<Vector3<f64>>> {
    prop::collection::vec((x, y, z), count).prop_map(|ps| {
        ps.into_iter()
            .map(|(x, y, z)| Vector3::new(x, y, z))
            .collect::<Vec<_>>()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The serialized anchors read back as the very anchors, in both corner orders.
    #[test]
    fn the_toml_is_the_anchors() {
        for corners in [Corners::Rows, Corners::Around] {
            let four = FourAnchors {
                width_m: 10.0,
                depth_m: 8.0,
                z_m: 3.0,
                ranging: Ranging::Uwb,
                corners,
            };
            let f = four.facility("");
            assert_eq!(f.anchors, four.anchors());
            let a4 = f.anchor("A4").unwrap().position;
            let want = match corners {
                Corners::Rows => [10.0, 8.0, 3.0],
                Corners::Around => [0.0, 8.0, 3.0],
            };
            assert_eq!(a4, want);
        }
    }
}
