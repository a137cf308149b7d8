//! Simulation and evaluation: the paper's DataEnv, the metrics of Table I, and policies to score.
pub mod data_env;
pub mod eval;
pub mod metrics;
pub mod policies;
pub mod report;
pub mod world_env;
