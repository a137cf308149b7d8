//! CAC (Algorithm 1) and, with beta = 0, discrete SAC: an actor, twin critics with targets, soft targets over
//! the 10 actions, and the conservative regulariser on each critic.
use tch::{nn, Device, Kind, Tensor};

use super::critics::Critics;
use super::{renamed, zero, Algorithm, NamedTensors, StepStats};
use crate::checkpoint::PolicyHead;
use crate::nn::PolicyNet;
use crate::rl::adam::Adam;
use crate::rl::buffer::Batch;
use crate::rl::config::HyperParams;
use crate::rl::losses;

/// The entropy temperature, fixed or learned as a log value.
enum Temperature {
    Fixed(Tensor),
    Learned {
        vs: nn::VarStore,
        log_zeta: Tensor,
        opt: Adam,
        target: f64,
    },
}

impl Temperature {
    fn value(&self) -> Tensor {
        match self {
            Temperature::Fixed(z) => z.shallow_clone(),
            Temperature::Learned { log_zeta, .. } => log_zeta.detach().exp(),
        }
    }
}

pub struct ActorCritic {
    actor_vs: nn::VarStore,
    actor: PolicyNet,
    critics: Critics,
    opt_actor: Adam,
    opt_critic: Adam,
    temperature: Temperature,
    beta: f64,
    gamma: f64,
    target_every: u64,
    tau: f64,
}

impl ActorCritic {
    pub fn new(hp: &HyperParams, beta: f64, device: Device) -> ActorCritic {
        let net = hp.net();
        let actor_vs = nn::VarStore::new(device);
        let actor = PolicyNet::new(&(actor_vs.root() / "actor"), &net);
        let critics = Critics::new(2, &net, device);
        let temperature = if hp.auto_entropy {
            let vs = nn::VarStore::new(device);
            let log_zeta = vs
                .root()
                .var("log_zeta", &[1], nn::Init::Const(hp.zeta.ln()));
            let opt = Adam::new(&vs, hp.temperature_lr, hp.adam_eps);
            Temperature::Learned {
                vs,
                log_zeta,
                opt,
                target: hp.target_entropy_ratio * (crate::action::NUM_ACTIONS as f64).ln(),
            }
        } else {
            Temperature::Fixed(Tensor::from(hp.zeta as f32).to_device(device))
        };
        ActorCritic {
            opt_actor: Adam::new(&actor_vs, hp.actor_lr, hp.adam_eps),
            opt_critic: Adam::new(&critics.vs, hp.critic_lr, hp.adam_eps),
            actor_vs,
            actor,
            critics,
            temperature,
            beta,
            gamma: hp.gamma,
            target_every: hp.target_update_every,
            tau: hp.polyak_tau,
        }
    }
}

impl Algorithm for ActorCritic {
    fn update(&mut self, b: &Batch, step: u64) -> StepStats {
        let zeta = self.temperature.value();
        // Soft target: expectation over a' of min_i Qbar_i(s', a') - zeta log pi(a'|s').
        let target = tch::no_grad(|| {
            let v_next = losses::soft_value(
                &self.critics.target_min(&b.s2),
                &self.actor.forward(&b.s2, false),
                &zeta,
            );
            losses::td_target(&b.r, &b.done, self.gamma, &v_next)
        });
        let q_all = self.critics.q_all(&b.s);
        let q_sa: Vec<Tensor> = q_all.iter().map(|q| losses::q_of(q, &b.a)).collect();
        let critic_loss = Tensor::stack(
            &q_sa
                .iter()
                .map(|q| losses::td_loss(q, &target))
                .collect::<Vec<_>>(),
            0,
        )
        .sum(Kind::Float);
        let gap = if self.beta > 0.0 {
            Tensor::stack(
                &q_all
                    .iter()
                    .zip(&q_sa)
                    .map(|(q, qa)| losses::conservative_gap(q, qa))
                    .collect::<Vec<_>>(),
                0,
            )
            .sum(Kind::Float)
        } else {
            zero().to_device(b.s.device())
        };
        let critic_total = &critic_loss + self.beta * &gap;
        self.opt_critic.backward_step(&critic_total);

        // The actor uses this step's critic values, detached (no second critic forward pass).
        let q_min = q_all[0].minimum(&q_all[1]).detach();
        let logits = self.actor.forward(&b.s, true);
        let actor_loss = losses::actor_loss(&logits, &q_min, &zeta);
        self.opt_actor.backward_step(&actor_loss);
        let entropy = losses::entropy(&logits.detach());
        if let Temperature::Learned {
            log_zeta,
            opt,
            target,
            ..
        } = &mut self.temperature
        {
            let loss = losses::temperature_loss(log_zeta, &entropy, *target);
            opt.backward_step(&loss);
        }
        self.critics
            .update_targets(step, self.target_every, self.tau);
        StepStats {
            critic_loss: critic_total.detach(),
            actor_loss: actor_loss.detach(),
            mean_q: q_min.mean(Kind::Float),
            entropy,
            conservative: gap.detach() / q_all.len() as f64,
            zeta: zeta.reshape([-1]).get(0),
        }
    }

    fn served(&self) -> NamedTensors {
        renamed(&self.actor_vs, "actor", "actor")
    }

    fn policy_head(&self) -> PolicyHead {
        PolicyHead::Softmax
    }

    fn stores(&mut self) -> Vec<(&'static str, &mut nn::VarStore)> {
        let mut out = vec![
            ("actor", &mut self.actor_vs),
            ("critics", &mut self.critics.vs),
            ("targets", &mut self.critics.target_vs),
        ];
        if let Temperature::Learned { vs, .. } = &mut self.temperature {
            out.push(("temperature", vs));
        }
        out
    }

    fn optimizers(&mut self) -> Vec<(&'static str, &mut Adam)> {
        let mut out = vec![
            ("actor", &mut self.opt_actor),
            ("critic", &mut self.opt_critic),
        ];
        if let Temperature::Learned { opt, .. } = &mut self.temperature {
            out.push(("temperature", opt));
        }
        out
    }
}
