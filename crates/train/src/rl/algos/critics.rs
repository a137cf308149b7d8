//! An ensemble of Q networks with target copies: twin critics for CAC and SAC, a single Q network for CQL.
use tch::{nn, Device, Tensor};

use cac_core::nn::{NetConfig, PolicyNet};

/// Q networks in one variable store (members `q0`, `q1`, ...).
pub struct Ensemble {
    pub vs: nn::VarStore,
    nets: Vec<PolicyNet>,
}

impl Ensemble {
    fn new(n: usize, config: &NetConfig, device: Device) -> Ensemble {
        let vs = nn::VarStore::new(device);
        let nets = (0..n)
            .map(|i| PolicyNet::new(&(vs.root() / format!("q{i}")), config))
            .collect();
        Ensemble { vs, nets }
    }

    /// Q values `[B, 10]` of every member, with gradients.
    pub fn q_all(&self, s: &Tensor) -> Vec<Tensor> {
        self.nets.iter().map(|q| q.forward(s, true)).collect()
    }

    /// Q values of the first member without gradients (e.g. the online network's argmax for double Q).
    pub fn q_first_no_grad(&self, s: &Tensor) -> Tensor {
        tch::no_grad(|| self.nets[0].forward(s, false))
    }

    /// Element-wise minimum over the members, without gradients.
    pub fn min_no_grad(&self, s: &Tensor) -> Tensor {
        tch::no_grad(|| {
            let mut it = self.nets.iter().map(|q| q.forward(s, false));
            let first = it.next().expect("at least one critic");
            it.fold(first, |acc, q| acc.minimum(&q))
        })
    }
}

/// The online ensemble and its frozen target copy, two fields so a step may lend them to different threads.
pub struct Critics {
    pub online: Ensemble,
    pub targets: Ensemble,
}

impl Critics {
    pub fn new(n: usize, config: &NetConfig, device: Device) -> Critics {
        let online = Ensemble::new(n, config, device);
        let mut targets = Ensemble::new(n, config, device);
        targets
            .vs
            .copy(&online.vs)
            .expect("target and online critics share names");
        targets.vs.freeze();
        Critics { online, targets }
    }

    /// Hard copy every `every` steps, or Polyak averaging with `tau` each step when `tau > 0`.
    pub fn update_targets(&mut self, step: u64, every: u64, tau: f64) {
        if tau > 0.0 {
            let src = self.online.vs.variables();
            tch::no_grad(|| {
                for (name, mut t) in self.targets.vs.variables() {
                    let s = &src[&name];
                    let _ = t.lerp_(s, tau);
                }
            });
        } else if step % every == 0 {
            self.targets
                .vs
                .copy(&self.online.vs)
                .expect("target and online critics share names");
        }
    }
}
