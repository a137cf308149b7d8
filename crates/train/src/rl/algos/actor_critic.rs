//! CAC (Algorithm 1) and, with beta = 0, discrete SAC: an actor, twin critics with targets, soft targets over
//! the 10 actions, and the conservative regulariser on each critic.
use tch::{nn, Kind, Tensor};

use std::sync::mpsc;

use super::critics::{Critics, Ensemble};
use super::{renamed, NamedTensors};
use crate::rl::adam::Adam;
use crate::rl::buffer::{Batch, Minibatches};
use crate::rl::config::{Algo, HyperParams};
use crate::rl::learner::Learner;
use crate::rl::losses;
use cac_core::checkpoint::PolicyHead;
use cac_core::nn::PolicyNet;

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
    data: Minibatches,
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
    /// With [`HyperParams::splits_step`], the thread that runs the actor's half of each step while the
    /// caller's thread runs the critics' half (kept for the run: a thread per step costs libtorch more than
    /// the step gains).
    pool: Option<rayon::ThreadPool>,
}

impl ActorCritic {
    pub const STATS: [&'static str; 6] = [
        "critic_loss",
        "actor_loss",
        "mean_q",
        "entropy",
        "conservative",
        "zeta",
    ];

    /// CAC, or discrete SAC (CAC with beta = 0).
    pub fn new(hp: &HyperParams, algo: Algo, data: Minibatches) -> ActorCritic {
        let device = data.device();
        let beta = if algo == Algo::Sac {
            0.0
        } else {
            hp.offline.beta
        };
        let net = hp.net();
        let actor_vs = nn::VarStore::new(device);
        let actor = PolicyNet::new(&(actor_vs.root() / "actor"), &net);
        let critics = Critics::new(2, &net, device);
        let temperature = if hp.offline.auto_entropy {
            let vs = nn::VarStore::new(device);
            let log_zeta = vs
                .root()
                .var("log_zeta", &[1], nn::Init::Const(hp.offline.zeta.ln()));
            let opt = Adam::new(&vs, hp.offline.temperature_lr, hp.common.adam_eps);
            Temperature::Learned {
                vs,
                log_zeta,
                opt,
                target: hp.offline.target_entropy_ratio
                    * (cac_core::action::NUM_ACTIONS as f64).ln(),
            }
        } else {
            Temperature::Fixed(Tensor::from(hp.offline.zeta as f32).to_device(device))
        };
        ActorCritic {
            opt_actor: Adam::new(&actor_vs, hp.offline.actor_lr, hp.common.adam_eps),
            opt_critic: Adam::new(&critics.online.vs, hp.offline.critic_lr, hp.common.adam_eps),
            actor_vs,
            actor,
            critics,
            temperature,
            beta,
            gamma: hp.common.gamma,
            target_every: hp.offline.target_update_every,
            tau: hp.offline.polyak_tau,
            pool: hp.splits_step(algo, device).then(|| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(1)
                    .thread_name(|_| "cac-actor-half".into())
                    .build()
                    .expect("spawning the actor's thread")
            }),
            data,
        }
    }
}

/// The critics' forward pass on a minibatch's states, kept for their update and lent (detached) to the actor.
struct CriticPass {
    q_all: Vec<Tensor>,
    q_sa: Vec<Tensor>,
}

impl CriticPass {
    fn new(online: &Ensemble, s: &Tensor, a: &Tensor) -> CriticPass {
        let q_all = online.q_all(s);
        let q_sa = q_all.iter().map(|q| losses::q_of(q, a)).collect();
        CriticPass { q_all, q_sa }
    }

    /// `min_i Q_i(s, a)` without gradients: the actor's critic values for this step.
    fn q_min(&self) -> Tensor {
        self.q_all[0].minimum(&self.q_all[1]).detach()
    }

    /// Each critic's TD error against `target` plus beta times its conservative gap, one Adam step on their
    /// sum. Returns the loss and the members' mean gap.
    fn update(&self, target: &Tensor, beta: f64, opt: &mut Adam) -> (Tensor, Tensor) {
        let sum = |terms: Vec<Tensor>| Tensor::stack(&terms, 0).sum(Kind::Float);
        let td = sum(self
            .q_sa
            .iter()
            .map(|q| losses::td_loss(q, target))
            .collect());
        let gap = if beta > 0.0 {
            sum(self
                .q_all
                .iter()
                .zip(&self.q_sa)
                .map(|(q, qa)| losses::conservative_gap(q, qa))
                .collect())
        } else {
            Tensor::from(0.0f32).to_device(target.device())
        };
        let total = &td + beta * &gap;
        opt.backward_step(&total);
        (total.detach(), gap.detach() / self.q_all.len() as f64)
    }
}

/// The actor's half of a step, apart from the critics: the soft target (it needs the actor and the target
/// critics) and the actor's own update.
struct ActorSide<'a> {
    actor: &'a mut PolicyNet,
    opt: &'a mut Adam,
    temperature: &'a mut Temperature,
    targets: &'a mut Ensemble,
    zeta: Tensor,
    gamma: f64,
}

impl ActorSide<'_> {
    /// `r + gamma (1 - done) sum_a' pi(a'|s') [min_i Qbar_i(s', a') - zeta log pi(a'|s')]`.
    fn soft_target(&self, b: &ActorBatch) -> Tensor {
        tch::no_grad(|| {
            let v_next = losses::soft_value(
                &self.targets.min_no_grad(&b.s2),
                &self.actor.forward(&b.s2, false),
                &self.zeta,
            );
            losses::td_target(&b.r, &b.done, self.gamma, &v_next)
        })
    }

    /// One actor step against `q_min` (and, when learned, one temperature step); returns the loss and the
    /// policy's entropy.
    fn update(&mut self, logits: &Tensor, q_min: &Tensor) -> (Tensor, Tensor) {
        let loss = losses::actor_loss(logits, q_min, &self.zeta);
        self.opt.backward_step(&loss);
        let entropy = losses::entropy(&logits.detach());
        if let Temperature::Learned {
            log_zeta,
            opt,
            target,
            ..
        } = self.temperature
        {
            let loss = losses::temperature_loss(log_zeta, &entropy, *target);
            opt.backward_step(&loss);
        }
        (loss.detach(), entropy)
    }
}

/// The minibatch tensors the actor's side reads, as handles of their own (a tensor may move to another
/// thread but not be shared with one).
struct ActorBatch {
    s: Tensor,
    s2: Tensor,
    r: Tensor,
    done: Tensor,
}

impl ActorBatch {
    fn of(b: &Batch) -> ActorBatch {
        ActorBatch {
            s: b.s.shallow_clone(),
            s2: b.s2.shallow_clone(),
            r: b.r.shallow_clone(),
            done: b.done.shallow_clone(),
        }
    }
}

impl ActorCritic {
    /// One CAC step on `b`: the critics' and the actor's halves (side by side on two threads, or in turn);
    /// the scalars of [`Self::STATS`].
    pub fn update(&mut self, b: &Batch, step: u64) -> Vec<Tensor> {
        let zeta = self.temperature.value();
        let Critics { online, targets } = &mut self.critics;
        let actor = ActorSide {
            actor: &mut self.actor,
            opt: &mut self.opt_actor,
            temperature: &mut self.temperature,
            targets,
            zeta: zeta.shallow_clone(),
            gamma: self.gamma,
        };
        let critic = CriticSide {
            online,
            opt: &mut self.opt_critic,
            beta: self.beta,
        };
        let (c, a) = match &self.pool {
            Some(pool) => side_by_side(pool, critic, actor, b),
            None => in_turn(critic, actor, b),
        };
        self.critics
            .update_targets(step, self.target_every, self.tau);
        vec![
            c.loss,
            a.loss,
            c.q_min.mean(Kind::Float),
            a.entropy,
            c.gap,
            zeta.reshape([-1]).get(0),
        ]
    }
}

/// The critics' half of a step: their forward pass, then (given the soft target) their update.
struct CriticSide<'a> {
    online: &'a Ensemble,
    opt: &'a mut Adam,
    beta: f64,
}

impl CriticSide<'_> {
    fn values(&self, b: &Batch) -> CriticPass {
        CriticPass::new(self.online, &b.s, &b.a)
    }

    fn update(&mut self, pass: &CriticPass, target: &Tensor) -> (Tensor, Tensor) {
        pass.update(target, self.beta, self.opt)
    }
}

/// What the critics' half reports: its loss, the members' conservative gap and the values the actor used.
struct CriticOut {
    loss: Tensor,
    gap: Tensor,
    q_min: Tensor,
}

/// What the actor's half reports: its loss and the policy's entropy.
struct ActorOut {
    loss: Tensor,
    entropy: Tensor,
}

// The scheduler. The halves meet twice: the critics' update needs the soft target (from the actor and the
// target critics), the actor's update the critics' values. Neither waits for the other's backward pass, so
// they may run in turn on one thread or side by side on two; the arithmetic is the same either way.

/// Both halves on the calling thread, one after the other.
fn in_turn(mut critic: CriticSide, mut actor: ActorSide, b: &Batch) -> (CriticOut, ActorOut) {
    let target = actor.soft_target(&ActorBatch::of(b));
    let pass = critic.values(b);
    let (loss, gap) = critic.update(&pass, &target);
    let q_min = pass.q_min();
    let logits = actor.actor.forward(&b.s, true);
    let (actor_loss, entropy) = actor.update(&logits, &q_min);
    (
        CriticOut { loss, gap, q_min },
        ActorOut {
            loss: actor_loss,
            entropy,
        },
    )
}

/// The actor's half on `pool`'s thread while the critics' half runs on the calling one; they exchange the
/// soft target and the critics' values over two channels.
fn side_by_side(
    pool: &rayon::ThreadPool,
    mut critic: CriticSide,
    mut actor: ActorSide,
    b: &Batch,
) -> (CriticOut, ActorOut) {
    let actor_batch = ActorBatch::of(b);
    let (q_tx, q_rx) = mpsc::channel::<Tensor>();
    let (target_tx, target_rx) = mpsc::channel::<Tensor>();
    let mut actor_out = None;
    let actor_slot = &mut actor_out;
    let critic_out = pool.in_place_scope(|scope| {
        scope.spawn(move |_| {
            let _ = target_tx.send(actor.soft_target(&actor_batch));
            let logits = actor.actor.forward(&actor_batch.s, true);
            // A closed channel means the critics' half panicked; the scope re-raises that.
            if let Ok(q_min) = q_rx.recv() {
                let (loss, entropy) = actor.update(&logits, &q_min);
                *actor_slot = Some(ActorOut { loss, entropy });
            }
        });
        let pass = critic.values(b);
        let q_min = pass.q_min();
        let _ = q_tx.send(q_min.shallow_clone());
        let target = target_rx.recv().expect("the actor's half sends the target");
        let (loss, gap) = critic.update(&pass, &target);
        CriticOut { loss, gap, q_min }
    });
    (critic_out, actor_out.expect("the actor's half ran"))
}

impl Learner for ActorCritic {
    offline_steps!();

    fn served(&self) -> NamedTensors {
        renamed(&self.actor_vs, "actor", "actor")
    }

    fn policy_head(&self) -> PolicyHead {
        PolicyHead::Softmax
    }

    fn stores(&mut self) -> Vec<(&'static str, &mut nn::VarStore)> {
        let mut out = vec![
            ("actor", &mut self.actor_vs),
            ("critics", &mut self.critics.online.vs),
            ("targets", &mut self.critics.targets.vs),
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
