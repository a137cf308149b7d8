//! The algorithms: each is a small update rule over the shared networks ([`cac_core::nn::PolicyNet`]), critics,
//! losses and optimiser; the trainer loop, checkpoints and progress reporting are common to all.
mod actor_critic;
mod bc;
mod cql;
pub mod critics;

use std::collections::HashMap;

use tch::{nn, Device, Tensor};

use crate::rl::adam::Adam;
use crate::rl::buffer::Batch;
use crate::rl::config::{Algo, HyperParams};
use cac_core::checkpoint::PolicyHead;

pub use actor_critic::ActorCritic;
pub use bc::BehaviourCloning;
pub use cql::DiscreteCql;

/// Scalars of one gradient step, kept as tensors so they are read from the device only when logged.
pub struct StepStats {
    pub critic_loss: Tensor,
    pub actor_loss: Tensor,
    pub mean_q: Tensor,
    pub entropy: Tensor,
    pub conservative: Tensor,
    pub zeta: Tensor,
}

impl StepStats {
    pub const NAMES: [&'static str; 6] = [
        "critic_loss",
        "actor_loss",
        "mean_q",
        "entropy",
        "conservative",
        "zeta",
    ];

    /// In the order of [`StepStats::NAMES`].
    pub fn into_vec(self) -> Vec<Tensor> {
        vec![
            self.critic_loss,
            self.actor_loss,
            self.mean_q,
            self.entropy,
            self.conservative,
            self.zeta,
        ]
    }
}

pub fn zero() -> Tensor {
    Tensor::from(0.0f32)
}

/// A named group of tensors saved as one file of a checkpoint.
pub type NamedTensors = Vec<(String, Tensor)>;

pub trait Algorithm {
    /// One gradient step on a minibatch; `step` counts from 1.
    fn update(&mut self, batch: &Batch, step: u64) -> StepStats;
    /// The served network's variables, named `actor.*` as [`cac_core::policy::Policy`] loads them.
    fn served(&self) -> NamedTensors;
    fn policy_head(&self) -> PolicyHead;
    /// Every trainable store by file stem (for resuming).
    fn stores(&mut self) -> Vec<(&'static str, &mut nn::VarStore)>;
    fn optimizers(&mut self) -> Vec<(&'static str, &mut Adam)>;
}

pub fn build(algo: Algo, hp: &HyperParams, device: Device) -> Box<dyn Algorithm> {
    match algo {
        Algo::Cac | Algo::Sac => Box::new(ActorCritic::new(hp, algo, device)),
        Algo::Cql => Box::new(DiscreteCql::new(hp, device)),
        Algo::Bc => Box::new(BehaviourCloning::new(hp, device)),
        Algo::Gail | Algo::Cgail | Algo::Trajgail => {
            panic!("{} learns online: rl::imitation builds it", algo.name())
        }
    }
}

/// Variables of `vs` under `from.` renamed to `to.` (so any network can be served as `actor`).
pub fn renamed(vs: &nn::VarStore, from: &str, to: &str) -> NamedTensors {
    let mut out: NamedTensors = vs
        .variables()
        .into_iter()
        .filter_map(|(k, t)| {
            k.strip_prefix(&format!("{from}."))
                .map(|rest| (format!("{to}.{rest}"), t))
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// The state of named optimisers as one group.
pub fn optimizer_state(optimizers: Vec<(&'static str, &mut Adam)>) -> NamedTensors {
    optimizers
        .into_iter()
        .flat_map(|(name, opt)| opt.state(name))
        .collect()
}

pub fn load_optimizer_state(
    optimizers: Vec<(&'static str, &mut Adam)>,
    stored: &HashMap<String, Tensor>,
) -> Result<(), String> {
    for (name, opt) in optimizers {
        opt.load_state(name, stored)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests;
