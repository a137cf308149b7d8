//! Behaviour cloning: the actor fitted to the data's actions by cross-entropy.
use tch::{nn, Tensor};

use super::{renamed, NamedTensors};
use crate::rl::adam::Adam;
use crate::rl::buffer::{Batch, Minibatches};
use crate::rl::config::HyperParams;
use crate::rl::learner::Learner;
use crate::rl::losses;
use cac_core::checkpoint::PolicyHead;
use cac_core::nn::PolicyNet;

pub struct BehaviourCloning {
    data: Minibatches,
    vs: nn::VarStore,
    actor: PolicyNet,
    opt: Adam,
}

impl BehaviourCloning {
    pub const STATS: [&'static str; 2] = ["actor_loss", "entropy"];

    pub fn new(hp: &HyperParams, data: Minibatches) -> BehaviourCloning {
        let vs = nn::VarStore::new(data.device());
        let actor = PolicyNet::new(&(vs.root() / "actor"), &hp.net());
        BehaviourCloning {
            opt: Adam::new(&vs, hp.offline.actor_lr, hp.common.adam_eps),
            vs,
            actor,
            data,
        }
    }

    /// One cross-entropy step on `b` (BC has no step-dependent schedule); the scalars of [`Self::STATS`].
    pub fn update(&mut self, b: &Batch, _step: u64) -> Vec<Tensor> {
        let logits = self.actor.forward(&b.s, true);
        let loss = losses::bc_loss(&logits, &b.a);
        self.opt.backward_step(&loss);
        vec![loss.detach(), losses::entropy(&logits.detach())]
    }
}

impl Learner for BehaviourCloning {
    offline_steps!();

    fn served(&self) -> NamedTensors {
        renamed(&self.vs, "actor", "actor")
    }

    fn policy_head(&self) -> PolicyHead {
        PolicyHead::Softmax
    }

    fn stores(&mut self) -> Vec<(&'static str, &mut nn::VarStore)> {
        vec![("actor", &mut self.vs)]
    }

    fn optimizers(&mut self) -> Vec<(&'static str, &mut Adam)> {
        vec![("actor", &mut self.opt)]
    }
}
