//! belfry-core: the positioning mathematics of Belfry, sans-IO.
//!
//! Nothing in this crate touches a socket, a file, a clock or an async runtime: time comes in
//! as frame timestamps, configuration as parsed text, and results go out as plain data. That
//! makes every module deterministic, so the server, `belfryd replay`, the benchmarks and the
//! tests run the very same code and can never disagree.
//!
//! - [`ranging`]: a frame to a distance (speed of sound, SDS-TWR).
//! - [`solve`]: snapshot solvers (direct inverse, linear least squares, Gauss-Newton/LM) and
//!   the robust multi-start fix for epochs with NLOS ranges.
//! - [`geometry`]: error bound, sensitivity, GDOP and the Cramer-Rao bound of a layout.
//! - [`filter`]: the EKF models, CSS scale correction, ETOA and the innovation gate.
//! - [`tracker`]: the per-tag state machine from frames to estimates.
//! - [`zones`]: estimates to zone events (enter, exit, dwell, lost, found), with hysteresis
//!   from the estimates' uncertainty.
//!
//! The data this crate takes and gives (anchors, estimates, statuses, fates) are
//! `belfry_proto::api` types, the one vocabulary of every Belfry crate; [`HasPosition`] gives
//! them the linear algebra that proto does without.
//! - [`config`]: the facility file's types and validation.
//! - [`sim`]: seeded scenarios with ground truth.
//! - [`accuracy`]: errors against ground truth.
//! - `testing` (tests, and the `testing` feature): the shared test fixtures and strategies.
//!
//! Inside the crate the dependencies point one way: [`ranging`] is a leaf (it needs only the
//! proto vocabulary); [`config`] uses it; [`sim`] uses both and owns the
//! `[simulation]` table of a scenario file, which [`config`] keeps unparsed
//! ([`sim::Scenario`] parses and validates it).

pub mod accuracy;
pub mod config;
pub mod filter;
pub mod geometry;
pub mod ranging;
pub mod sim;
pub mod solve;
#[cfg(any(test, feature = "testing"))]
pub mod testing;
pub mod tracker;
pub mod zones;

use belfry_proto::api::{Anchor, Estimate};
pub use nalgebra::{Vector2, Vector3};

/// The position of a vocabulary type as a vector (`belfry_proto` has no linear algebra).
pub trait HasPosition {
    /// The position in the facility frame, metres.
    fn position(&self) -> Vector3<f64>;
}

impl HasPosition for Anchor {
    fn position(&self) -> Vector3<f64> {
        Vector3::from(self.position)
    }
}

impl HasPosition for Estimate {
    fn position(&self) -> Vector3<f64> {
        Vector3::new(self.x, self.y, self.z)
    }
}

/// How many coordinates of the tag are estimated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Dims {
    /// x and y; the tag is at a known height `z`, metres.
    Two {
        /// The tag's fixed height in the facility frame, metres.
        tag_height_m: f64,
    },
    /// x, y and z.
    Three,
}

impl Dims {
    /// Number of estimated coordinates (2 or 3).
    #[must_use]
    pub fn count(self) -> usize {
        match self {
            Dims::Two { .. } => 2,
            Dims::Three => 3,
        }
    }
}
