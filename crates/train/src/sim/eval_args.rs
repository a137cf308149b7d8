//! The settings of `cac-train eval`, which the DataEnv table and the world runs (`fleet`) both read.
use std::path::PathBuf;

use crate::dataset::Split;

#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    #[arg(long)]
    pub data: PathBuf,
    /// Checkpoints to score (version folders or model folders with a `latest`); several with one model name
    /// are training seeds of one configuration.
    #[arg(long, num_args = 1.., required = true)]
    pub model: Vec<PathBuf>,
    /// The days to score on: test (the final score, once) or validation (model selection).
    #[arg(long, value_enum, default_value_t = EvalSplit::Test)]
    pub split: EvalSplit,
    /// Evaluation seeds (the policies' draws) per checkpoint.
    #[arg(long, default_value_t = 10)]
    pub seeds: u64,
    /// Start states, sampled uniformly (seeded) from the split's trajectories.
    #[arg(long, default_value_t = 10_000)]
    pub episodes: usize,
    #[arg(long)]
    pub out: PathBuf,
    /// The synthetic world's ground truth (`synth`'s world.json): also run the multi-vehicle WorldEnv.
    #[arg(long)]
    pub world: Option<PathBuf>,
    /// Fleet sizes for the WorldEnv.
    #[arg(long, value_delimiter = ',', default_values_t = [1, 10, 100, 1000])]
    pub fleet: Vec<usize>,
    /// Share of passengers the world's human drivers take; default: pickups / passengers from the synth run's
    /// summary.json beside world.json.
    #[arg(long)]
    pub human_share: Option<f64>,
    /// The mixed world without hails (an ablation): robotaxis then take only the passengers their policy
    /// chose PICKUP for. By default a robotaxi takes a passenger it meets in its cell, as a ride service's
    /// vehicle would (docs/evaluation.md).
    #[arg(long)]
    pub no_hail: bool,
    /// The planner's demand scale: PICKUP finds a passenger with chance 1 - exp(-scale x the profile's
    /// smoothed pickups per day) (`sim::chance`).
    #[arg(long, default_value_t = crate::sim::chance::DEFAULT_DEMAND_SCALE)]
    pub planner_demand_scale: f32,
    /// The planner's pickup model (`sim::chance`): the profile's pickups per day, or the hazard vacant
    /// drivers met on the train days' seeks.
    #[arg(long, value_enum, default_value_t = crate::sim::chance::PickupModel::Profile)]
    pub planner_pickup_model: crate::sim::chance::PickupModel,
    /// In the mixed world and the WorldEnv, also score each checkpoint fleet-aware: the robotaxis asking
    /// together draw one after another under `cac_core::crowding` (what `cac-server --fleet-aware` serves).
    #[arg(long)]
    pub fleet_aware: bool,
    /// Serve live schemas (v3) without their live feed, an ablation: their live windows read as unknown, as a
    /// server without ingestion serves them. By default the DataEnv's policies see the evaluated day's events
    /// before each state's slot and the worlds' robotaxis the events the world has produced so far.
    #[arg(long)]
    pub no_live: bool,
}

impl EvalArgs {
    /// Whether the mixed world's robotaxis take hails (the product rule; `--no-hail` turns it off).
    pub fn hail(&self) -> bool {
        !self.no_hail
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EvalSplit {
    Validation,
    Test,
}

impl EvalSplit {
    pub fn split(self) -> Split {
        match self {
            EvalSplit::Validation => Split::Validation,
            EvalSplit::Test => Split::Test,
        }
    }
}
