//! The rows of the evaluation's tables (Table I, the fleet and the mixed world), which the scorers fill and
//! the report writes.
use serde::Serialize;

use crate::sim::metrics::{MetricSpread, Outcome};
use cac_core::city::Cell;

/// Trajectories drawn per policy on the map.
pub const MAP_PATHS: usize = 12;

/// One row of Table I.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub name: String,
    /// `name/version` of each checkpoint of the row (one per training seed), or the row's kind.
    pub labels: Vec<String>,
    pub algorithm: String,
    /// As served: over training seeds for checkpoints (each seed's mean over evaluation seeds), over
    /// evaluation seeds for the random policy, one value for the deterministic rows.
    pub metrics: MetricSpread,
    /// The paper's protocol (no mask), checkpoints only.
    pub unmasked: Option<MetricSpread>,
    /// Each training seed's average seeking time as served.
    pub per_seed_seek_minutes: Vec<f64>,
    #[serde(skip)]
    pub outcomes: Vec<Outcome>,
    #[serde(skip)]
    pub paths: Vec<Vec<Cell>>,
}

/// WorldEnv metrics of one policy at one fleet size.
#[derive(Debug, Clone, Serialize)]
pub struct FleetRow {
    pub name: String,
    pub fleet: usize,
    pub metrics: MetricSpread,
}

/// Mixed-world metrics of one policy at one robotaxi share, with the humans of the same runs.
#[derive(Debug, Clone, Serialize)]
pub struct MixedRow {
    pub name: String,
    pub robotaxi_share: f64,
    pub robotaxis: MetricSpread,
    pub humans: MetricSpread,
    /// Checkpoints (training seeds) in the row; with more than one the spreads are over them.
    pub training_seeds: usize,
    /// Seeks scored over all runs.
    pub robotaxi_seeks: usize,
    pub human_seeks: usize,
}

/// A checkpoint's row name: its algorithm, plus its model name when that says more (e.g. `CAC (cac-beta1)`).
pub fn row_name(m: &cac_core::checkpoint::Manifest) -> String {
    // The paper's spelling of the imitation baselines; the others are acronyms.
    let algo = match m.algorithm.as_str() {
        "cgail" => "cGAIL".to_string(),
        "trajgail" => "TrajGAIL".to_string(),
        other => other.to_uppercase(),
    };
    if m.name == m.algorithm {
        algo
    } else {
        format!("{algo} ({})", m.name)
    }
}
