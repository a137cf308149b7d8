//! cac-train: from GPS to trained, evaluated checkpoints (docs/design.md).
//!
//! [`synth`] makes a city, its ground-truth world and a GPS log; [`prepare`] turns GPS into the [`dataset`]
//! (trajectories, features, rewarded transitions, per-split tables), [`live_events`] its days' live events;
//! [`rl`] holds the offline and imitation
//! learners and `fit` / `sweep`; [`sim`] the DataEnv, the fleet and mixed worlds and the evaluator; [`plot`]
//! the figures.
pub mod dataset;
pub mod live_events;
pub mod plot;
pub mod prepare;
pub mod rl;
pub mod sim;
pub mod synth;
