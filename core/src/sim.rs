//! placeholder
/// Placeholder until the simulator lands.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct SimulationSpec {}
