//! The one trait the training loop (`rl::trainer`) drives. Offline algorithms (`rl::algos`: a gradient step
//! on the step's seeded minibatch) and imitation learners (`rl::imitation`: an iteration of rollouts,
//! discriminator and PPO epochs) are separate types that both implement it; each names its own step scalars.
use tch::{nn, Tensor};

use crate::rl::adam::Adam;
use cac_core::checkpoint::PolicyHead;

/// A named group of tensors saved as one file of a checkpoint.
pub type NamedTensors = Vec<(String, Tensor)>;

pub trait Learner {
    /// The names of the scalars [`Learner::step`] reports, in its order: only those this learner has.
    fn stat_names(&self) -> &'static [&'static str];
    /// One step, counted from 1; its scalars (tensors, read from the device only when logged), each of
    /// which must stay finite.
    fn step(&mut self, step: u64) -> Vec<Tensor>;
    /// The served network's variables, named `actor.*` as [`cac_core::policy::Policy`] loads them.
    fn served(&self) -> NamedTensors;
    fn policy_head(&self) -> PolicyHead;
    /// Every trainable store by file stem (for resuming); a store named `actor` is the served file.
    fn stores(&mut self) -> Vec<(&'static str, &mut nn::VarStore)>;
    fn optimizers(&mut self) -> Vec<(&'static str, &mut Adam)>;
    /// How many samples (transitions, expert steps) the learner learns from, for the manifest.
    fn samples(&self) -> i64;
    /// Anything else the manifest's training record should say about the run.
    fn notes(&self) -> serde_json::Value {
        serde_json::Value::Null
    }
}
