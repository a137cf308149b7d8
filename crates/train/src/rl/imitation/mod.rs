//! The adversarial imitation baselines of Table I: GAIL, cGAIL and TrajGAIL. All three learn from the top
//! earners' demonstrations ([`experts`]) by acting on the DataEnv ([`rollout`]): each iteration collects
//! rollouts, trains the discriminator to tell expert from learner (state, action) pairs, and updates the
//! policy by PPO with the discriminator's reward ([`ppo`]). They differ only in how their networks are
//! conditioned ([`conditioned`]); the loop, checkpoints and progress reporting are the trainer's.
pub mod conditioned;
pub mod episodes;
pub mod experts;
mod learner;
pub mod ppo;
pub mod rollout;

use tch::Device;

use crate::dataset::Dataset;
use crate::rl::trainer::{self, RunOutcome, RunSpec, TrainError};

pub use experts::{select as select_experts, Demonstrations};
pub use learner::Imitation;

/// Trains `spec.algo` (gail, cgail or trajgail) on `demos` of `ds`; `spec.normalization` must be the
/// demonstrations'.
pub fn train(
    ds: &Dataset,
    demos: Demonstrations,
    spec: &RunSpec,
    device: Device,
) -> Result<RunOutcome, TrainError> {
    if !spec.algo.is_imitation() {
        return Err(TrainError::Config(format!(
            "{} is not an imitation learner",
            spec.algo.name()
        )));
    }
    trainer::seed_run(spec, device)?;
    let mut learner = Imitation::new(ds, demos, spec, device);
    trainer::run(&mut learner, spec)
}

#[cfg(test)]
mod tests;
