//! Simulation and evaluation: the paper's DataEnv, the metrics of Table I, and policies to score.
pub mod chance;
pub mod data_env;
pub mod eval;
pub mod eval_args;
pub mod eval_set;
pub mod fleet;
pub mod metrics;
pub mod mixed_world;
pub mod ope;
pub mod page;
pub mod planner;
pub mod policies;
pub mod reference;
pub mod report;
pub mod table;
#[cfg(any(test, feature = "fixtures"))]
pub mod testing;
pub mod world_env;
