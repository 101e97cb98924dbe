//! `[[obstacles]]`: what blocks the line of sight in the facility (racks, shelving, walls),
//! as axis-aligned boxes in facility metres.
//!
//! The tracker's obstacle map (`crate::tracker`, `docs/positioning.md`) takes a link whose line
//! of sight from the tag's estimate to the anchor crosses one of them for NLOS a priori, with
//! `tracking.nlos.map_nlos_probability`, and with the obstacle's own excess interval when it
//! has one. The boxes are what an installer reads off the floor plan: footprint and height.
//! The simulator's `[[simulation.obstacles]]` are a separate list, the physics of a scenario.

use serde::{Deserialize, Serialize};

use super::{ConfigError, invalid};

/// Most obstacles a facility may declare: each range of each epoch is tested against them.
pub const MAX_OBSTACLES: usize = 4096;

/// One `[[obstacles]]` entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Obstacle {
    /// A name for people (e.g. "rack row 3"); not used by the tracker.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// The lower corner `[x, y, z]`, metres.
    pub min: [f64; 3],
    /// The upper corner `[x, y, z]`, metres.
    pub max: [f64; 3],
    /// The excess `[lo, hi]` of a range whose path it blocks, metres; absent: the
    /// technology's `tracking.nlos.excess_m`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub excess_m: Option<[f64; 2]>,
}

/// Checks the `[[obstacles]]`: finite corners with `min < max` on every axis, an excess
/// interval `0 <= lo < hi`, at most [`MAX_OBSTACLES`].
///
/// # Errors
/// [`ConfigError::Invalid`] naming the first bad key.
pub fn validate_obstacles(obstacles: &[Obstacle]) -> Result<(), ConfigError> {
    if obstacles.len() > MAX_OBSTACLES {
        return Err(invalid(
            "obstacles",
            format!("at most {MAX_OBSTACLES} obstacles, got {}", obstacles.len()),
        ));
    }
    for (i, o) in obstacles.iter().enumerate() {
        let key = format!("obstacles[{i}]");
        let finite = o
            .min
            .iter()
            .chain(&o.max)
            .all(|v| v.is_finite() && v.abs() <= belfry_proto::api::MAX_ANCHOR_COORDINATE_M);
        if !finite {
            return Err(invalid(
                format!("{key}.min"),
                "corners must be finite coordinates in metres, each within +-1e6",
            ));
        }
        if let Some(axis) = (0..3).find(|&k| o.min[k] >= o.max[k]) {
            return Err(invalid(
                format!("{key}.max"),
                format!(
                    "must exceed min on every axis; {} is {} against min {}",
                    ["x", "y", "z"][axis],
                    o.max[axis],
                    o.min[axis]
                ),
            ));
        }
        if let Some([lo, hi]) = o.excess_m
            && !(lo.is_finite() && hi.is_finite() && lo >= 0.0 && hi > lo)
        {
            return Err(invalid(
                format!("{key}.excess_m"),
                "must be [lo, hi] with 0 <= lo < hi",
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Facility;

    fn facility(obstacles: &str) -> Result<Facility, ConfigError> {
        Facility::from_toml(&format!(
            "[[anchors]]\nid = \"A1\"\nposition = [0.0, 0.0, 3.0]\nranging = \"uwb\"\n{obstacles}"
        ))
    }

    #[test]
    fn a_rack_parses_with_and_without_its_excess() {
        let f = facility(
            "[[obstacles]]\nname = \"row 1\"\nmin = [6.0, 5.5, 0.0]\nmax = [19.0, 6.5, 3.0]\n\
             [[obstacles]]\nmin = [1.0, 1.0, 0.0]\nmax = [2.0, 2.0, 1.0]\nexcess_m = [0.1, 0.4]\n",
        )
        .unwrap();
        assert_eq!(f.obstacles.len(), 2);
        assert_eq!(f.obstacles[0].name.as_deref(), Some("row 1"));
        assert_eq!(f.obstacles[0].excess_m, None);
        assert_eq!(f.obstacles[1].excess_m, Some([0.1, 0.4]));
    }

    #[test]
    fn bad_boxes_are_refused_by_key() {
        let cases = [
            (
                "min = [0.0, 0.0, 0.0]\nmax = [1.0, 0.0, 1.0]",
                "obstacles[0].max",
            ),
            (
                "min = [0.0, 0.0, 2.0]\nmax = [1.0, 1.0, 1.0]",
                "obstacles[0].max",
            ),
            (
                "min = [0.0, 0.0, 0.0]\nmax = [1.0, 1.0, inf]",
                "obstacles[0].min",
            ),
            (
                "min = [0.0, 0.0, 0.0]\nmax = [1.0, 1.0, 1.0]\nexcess_m = [0.5, 0.5]",
                "obstacles[0].excess_m",
            ),
            (
                "min = [0.0, 0.0, 0.0]\nmax = [1.0, 1.0, 1.0]\nexcess_m = [-0.1, 0.5]",
                "obstacles[0].excess_m",
            ),
        ];
        for (body, key) in cases {
            match facility(&format!("[[obstacles]]\n{body}\n")) {
                Err(ConfigError::Invalid { key: k, .. }) => assert_eq!(k, key, "{body}"),
                other => panic!("{body}: {other:?}"),
            }
        }
        assert!(matches!(
            facility("[[obstacles]]\nmin = [0.0, 0.0, 0.0]\nmax = [1.0, 1.0, 1.0]\nheight = 2\n"),
            Err(ConfigError::Parse(_))
        ));
    }
}
