//! Discrete CQL: double DQN (online argmax, target value) plus the conservative regulariser; served greedily.
use tch::{nn, Device, Kind};

use super::critics::Critics;
use super::{renamed, zero, Algorithm, NamedTensors, StepStats};
use crate::rl::adam::Adam;
use crate::rl::buffer::Batch;
use crate::rl::config::HyperParams;
use crate::rl::losses;
use cac_core::checkpoint::PolicyHead;

pub struct DiscreteCql {
    q: Critics,
    opt: Adam,
    beta: f64,
    gamma: f64,
    target_every: u64,
    tau: f64,
}

impl DiscreteCql {
    pub fn new(hp: &HyperParams, device: Device) -> DiscreteCql {
        let q = Critics::new(1, &hp.net(), device);
        DiscreteCql {
            opt: Adam::new(&q.online.vs, hp.critic_lr, hp.adam_eps),
            q,
            beta: hp.beta,
            gamma: hp.gamma,
            target_every: hp.target_update_every,
            tau: hp.polyak_tau,
        }
    }
}

impl Algorithm for DiscreteCql {
    fn update(&mut self, b: &Batch, step: u64) -> StepStats {
        let target = tch::no_grad(|| {
            let best = self.q.online.q_first_no_grad(&b.s2).argmax(-1, false);
            let v_next = losses::q_of(&self.q.targets.min_no_grad(&b.s2), &best);
            losses::td_target(&b.r, &b.done, self.gamma, &v_next)
        });
        let q_all = self.q.online.q_all(&b.s).remove(0);
        let q_sa = losses::q_of(&q_all, &b.a);
        let gap = losses::conservative_gap(&q_all, &q_sa);
        let loss = losses::td_loss(&q_sa, &target) + self.beta * &gap;
        self.opt.backward_step(&loss);
        self.q.update_targets(step, self.target_every, self.tau);
        let device = b.s.device();
        StepStats {
            critic_loss: loss.detach(),
            actor_loss: zero().to_device(device),
            mean_q: q_sa.detach().mean(Kind::Float),
            entropy: zero().to_device(device),
            conservative: gap.detach(),
            zeta: zero().to_device(device),
        }
    }

    fn served(&self) -> NamedTensors {
        renamed(&self.q.online.vs, "q0", "actor")
    }

    fn policy_head(&self) -> PolicyHead {
        PolicyHead::Greedy
    }

    fn stores(&mut self) -> Vec<(&'static str, &mut nn::VarStore)> {
        vec![
            ("critics", &mut self.q.online.vs),
            ("targets", &mut self.q.targets.vs),
        ]
    }

    fn optimizers(&mut self) -> Vec<(&'static str, &mut Adam)> {
        vec![("critic", &mut self.opt)]
    }
}
