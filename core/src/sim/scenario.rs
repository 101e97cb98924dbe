//! A scenario file: a facility file whose `[simulation]` table says what to simulate.
//!
//! The facility's own parsing (`config`) keeps that table unparsed, so that `config` does not
//! depend on the simulator; this module parses it from the same text and validates it against
//! the facility, with the facility file's error type, so a scenario's errors read exactly like
//! a facility file's (`simulation.tags[0].speed_mps`, TOML's line for an unknown key).

use serde::Deserialize;

use super::spec::SimulationSpec;
use super::validate::SimError;
use crate::config::{ConfigError, Facility};

/// A facility and the simulation to run in it, loaded from one TOML text.
///
/// # Examples
/// ```
/// use belfry_core::sim::Scenario;
///
/// let scenario = Scenario::from_toml(r#"
/// [[anchors]]
/// id = "A1"
/// position = [0.0, 0.0, 3.0]
/// ranging = "uwb"
///
/// [[simulation.tags]]
/// id = "T1"
/// rate_hz = 10.0
/// path = { kind = "stationary", position = [1.0, 2.0] }
/// "#).unwrap();
/// assert_eq!(scenario.facility.anchors.len(), 1);
/// assert_eq!(scenario.simulation.unwrap().tags.len(), 1);
/// ```
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Scenario {
    /// The facility: anchors, tracking settings and the rest. Its unparsed `simulation`
    /// table has been moved into [`Scenario::simulation`] (one copy, the parsed one).
    pub facility: Facility,
    /// The `[simulation]` table; `None` for a plain facility file.
    pub simulation: Option<SimulationSpec>,
}

/// Only the `[simulation]` table of a facility file; every other key is the facility's.
#[derive(Deserialize)]
struct SimulationTable {
    #[serde(default)]
    simulation: Option<SimulationSpec>,
}

impl Scenario {
    /// Parses and validates a facility file and its `[simulation]` table, if any.
    ///
    /// # Errors
    /// [`ConfigError::Parse`] with TOML's location for syntax and type errors (unknown keys of
    /// the simulation too), [`ConfigError::Invalid`] naming the key for values that fail
    /// validation (`tracking.dims`, `simulation.tags[1].path`).
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let parse = |e: toml::de::Error| ConfigError::Parse(e.to_string());
        // Both parses before any validation, as when the facility held the typed table: a
        // syntax error is reported before a bad value.
        let mut facility: Facility = toml::from_str(text).map_err(parse)?;
        // Parsed from the text rather than from the facility's opaque table, so that an error
        // keeps TOML's line and column.
        let simulation = match facility.simulation.take() {
            Some(_) => {
                toml::from_str::<SimulationTable>(text)
                    .map_err(parse)?
                    .simulation
            }
            None => None,
        };
        let scenario = Self {
            facility,
            simulation,
        };
        scenario.validate()?;
        Ok(scenario)
    }

    /// Checks the facility ([`Facility::validate`]) and then the simulation against it; for
    /// whoever changes a loaded scenario (the demo's listen address, a test's duration).
    ///
    /// # Errors
    /// [`ConfigError::Invalid`] naming the first bad key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.facility.validate()?;
        if let Some(sim) = &self.simulation {
            sim.validate(&self.facility).map_err(|e| match e {
                SimError::Invalid { key, reason } => ConfigError::Invalid { key, reason },
                other => ConfigError::Invalid {
                    key: "simulation".into(),
                    reason: other.to_string(),
                },
            })?;
        }
        Ok(())
    }
}
