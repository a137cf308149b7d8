//! Discrete CQL: double DQN (online argmax, target value) plus the conservative regulariser; served greedily.
use tch::{nn, Kind, Tensor};

use super::critics::Critics;
use super::{renamed, NamedTensors};
use crate::rl::adam::Adam;
use crate::rl::buffer::{Batch, Minibatches};
use crate::rl::config::HyperParams;
use crate::rl::learner::Learner;
use crate::rl::losses;
use cac_core::checkpoint::PolicyHead;

pub struct DiscreteCql {
    data: Minibatches,
    q: Critics,
    opt: Adam,
    beta: f64,
    gamma: f64,
    target_every: u64,
    tau: f64,
}

impl DiscreteCql {
    pub const STATS: [&'static str; 3] = ["critic_loss", "mean_q", "conservative"];

    pub fn new(hp: &HyperParams, data: Minibatches) -> DiscreteCql {
        let q = Critics::new(1, &hp.net(), data.device());
        DiscreteCql {
            opt: Adam::new(&q.online.vs, hp.offline.critic_lr, hp.common.adam_eps),
            q,
            beta: hp.offline.beta,
            gamma: hp.common.gamma,
            target_every: hp.offline.target_update_every,
            tau: hp.offline.polyak_tau,
            data,
        }
    }

    /// One double-DQN step with the conservative gap on `b`; the scalars of [`Self::STATS`].
    pub fn update(&mut self, b: &Batch, step: u64) -> Vec<Tensor> {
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
        vec![loss.detach(), q_sa.detach().mean(Kind::Float), gap.detach()]
    }
}

impl Learner for DiscreteCql {
    offline_steps!();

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
