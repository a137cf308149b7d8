//! An ensemble of Q networks with target copies: twin critics for CAC and SAC, a single Q network for CQL.
use tch::{nn, Device, Tensor};

use crate::nn::{NetConfig, PolicyNet};

pub struct Critics {
    pub vs: nn::VarStore,
    nets: Vec<PolicyNet>,
    pub target_vs: nn::VarStore,
    targets: Vec<PolicyNet>,
}

impl Critics {
    pub fn new(n: usize, config: &NetConfig, device: Device) -> Critics {
        let vs = nn::VarStore::new(device);
        let nets = (0..n)
            .map(|i| PolicyNet::new(&(vs.root() / format!("q{i}")), config))
            .collect();
        let mut target_vs = nn::VarStore::new(device);
        let targets = (0..n)
            .map(|i| PolicyNet::new(&(target_vs.root() / format!("q{i}")), config))
            .collect();
        target_vs
            .copy(&vs)
            .expect("target and online critics share names");
        target_vs.freeze();
        Critics {
            vs,
            nets,
            target_vs,
            targets,
        }
    }

    /// Q values `[B, 10]` of every member, with gradients.
    pub fn q_all(&self, s: &Tensor) -> Vec<Tensor> {
        self.nets.iter().map(|q| q.forward(s, true)).collect()
    }

    /// Q values of the first member without gradients (e.g. the online network's argmax for double Q).
    pub fn q_first_no_grad(&self, s: &Tensor) -> Tensor {
        tch::no_grad(|| self.nets[0].forward(s, false))
    }

    /// Element-wise minimum over the target members, without gradients.
    pub fn target_min(&self, s: &Tensor) -> Tensor {
        tch::no_grad(|| {
            let mut it = self.targets.iter().map(|q| q.forward(s, false));
            let first = it.next().expect("at least one critic");
            it.fold(first, |acc, q| acc.minimum(&q))
        })
    }

    /// Hard copy every `every` steps, or Polyak averaging with `tau` each step when `tau > 0`.
    pub fn update_targets(&mut self, step: u64, every: u64, tau: f64) {
        if tau > 0.0 {
            let src = self.vs.variables();
            tch::no_grad(|| {
                for (name, mut t) in self.target_vs.variables() {
                    let s = &src[&name];
                    let _ = t.lerp_(s, tau);
                }
            });
        } else if step % every == 0 {
            self.target_vs
                .copy(&self.vs)
                .expect("target and online critics share names");
        }
    }
}
