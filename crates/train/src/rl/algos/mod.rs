//! The offline algorithms: each is a small update rule over the shared networks ([`cac_core::nn::PolicyNet`]),
//! critics, losses and optimiser, and a [`Learner`] that applies it to each step's minibatch; the trainer loop,
//! checkpoints and progress reporting are common to all.
/// The `Learner` methods every offline algorithm shares, written once: its `STATS`, one `update` on the step's
/// seeded minibatch, and its buffer's size (each algorithm holds its `data: Minibatches`).
macro_rules! offline_steps {
    () => {
        fn stat_names(&self) -> &'static [&'static str] {
            &Self::STATS
        }

        fn step(&mut self, step: u64) -> Vec<Tensor> {
            let b = self.data.sample(step);
            self.update(&b, step)
        }

        fn samples(&self) -> i64 {
            self.data.transitions()
        }
    };
}

mod actor_critic;
mod bc;
mod cql;
pub mod critics;

use std::collections::HashMap;

use tch::{nn, Tensor};

use crate::rl::adam::Adam;
use crate::rl::buffer::Minibatches;
use crate::rl::config::{Algo, HyperParams, OfflineAlgo};
use crate::rl::learner::Learner;
pub use crate::rl::learner::NamedTensors;

pub use actor_critic::ActorCritic;
pub use bc::BehaviourCloning;
pub use cql::DiscreteCql;

/// The offline learner of `algo` on `data`.
pub fn build(algo: OfflineAlgo, hp: &HyperParams, data: Minibatches) -> Box<dyn Learner> {
    match algo {
        OfflineAlgo::Cac => Box::new(ActorCritic::new(hp, Algo::Cac, data)),
        OfflineAlgo::Sac => Box::new(ActorCritic::new(hp, Algo::Sac, data)),
        OfflineAlgo::Cql => Box::new(DiscreteCql::new(hp, data)),
        OfflineAlgo::Bc => Box::new(BehaviourCloning::new(hp, data)),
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
