//! Tools of `belfryd` besides `serve`: the offline ones (`solve`, `plan`, `replay`,
//! `simulate`, `accuracy`), which read files and standard input, run the same `belfry-core`
//! code the server runs and write plain text; and `demo`. (The load generator is its own
//! binary, `belfry-loadgen`, outside the production server.)

use std::path::Path;

use anyhow::Context;
use belfry_core::config::Facility;
use belfry_core::sim::Scenario;

pub mod accuracy;
pub mod demo;
pub mod plan;
pub mod replay;
pub mod simulate;
pub mod solve;

/// Reads and validates a facility (or scenario) file; a `[simulation]` table is validated
/// too (see [`load_scenario`]), so every tool refuses the same files.
///
/// # Errors
/// The file cannot be read, or it is not a valid facility file; the message names the file
/// and the key.
pub fn load_facility(path: &Path) -> anyhow::Result<Facility> {
    Ok(load_scenario(path)?.facility)
}

/// Reads and validates a scenario file: a facility file and its `[simulation]` table.
///
/// # Errors
/// As [`load_facility`].
pub fn load_scenario(path: &Path) -> anyhow::Result<Scenario> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    Scenario::from_toml(&text).with_context(|| format!("invalid facility file {}", path.display()))
}
