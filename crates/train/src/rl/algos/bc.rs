//! Behaviour cloning: the actor fitted to the data's actions by cross-entropy.
use tch::{nn, Device};

use super::{renamed, zero, Algorithm, NamedTensors, StepStats};
use crate::rl::adam::Adam;
use crate::rl::buffer::Batch;
use crate::rl::config::HyperParams;
use crate::rl::losses;
use cac_core::checkpoint::PolicyHead;
use cac_core::nn::PolicyNet;

pub struct BehaviourCloning {
    vs: nn::VarStore,
    actor: PolicyNet,
    opt: Adam,
}

impl BehaviourCloning {
    pub fn new(hp: &HyperParams, device: Device) -> BehaviourCloning {
        let vs = nn::VarStore::new(device);
        let actor = PolicyNet::new(&(vs.root() / "actor"), &hp.net());
        BehaviourCloning {
            opt: Adam::new(&vs, hp.actor_lr, hp.adam_eps),
            vs,
            actor,
        }
    }
}

impl Algorithm for BehaviourCloning {
    fn update(&mut self, b: &Batch, _step: u64) -> StepStats {
        let logits = self.actor.forward(&b.s, true);
        let loss = losses::bc_loss(&logits, &b.a);
        self.opt.backward_step(&loss);
        let device = b.s.device();
        StepStats {
            critic_loss: zero().to_device(device),
            actor_loss: loss.detach(),
            mean_q: zero().to_device(device),
            entropy: losses::entropy(&logits.detach()),
            conservative: zero().to_device(device),
            zeta: zero().to_device(device),
        }
    }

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
