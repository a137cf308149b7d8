//! Adam over one variable store, with its moment estimates held as named tensors so that a checkpoint can save
//! and restore the optimiser exactly (tch's own optimisers keep their state out of reach).
use tch::{nn, Tensor};

pub struct Adam {
    params: Vec<(String, Tensor)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub step: i64,
}

impl Adam {
    pub fn new(vs: &nn::VarStore, lr: f64, eps: f64) -> Adam {
        let mut params: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(_, t)| t.requires_grad())
            .collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let m = params.iter().map(|(_, p)| p.zeros_like()).collect();
        let v = params.iter().map(|(_, p)| p.zeros_like()).collect();
        Adam {
            params,
            m,
            v,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps,
            step: 0,
        }
    }

    pub fn zero_grad(&mut self) {
        for (_, p) in self.params.iter_mut() {
            p.zero_grad();
        }
    }

    /// Back-propagates `loss` and applies one Adam update to every parameter.
    pub fn backward_step(&mut self, loss: &Tensor) {
        self.zero_grad();
        loss.backward();
        self.step += 1;
        let bc1 = 1.0 - self.beta1.powi(self.step as i32);
        let bc2 = 1.0 - self.beta2.powi(self.step as i32);
        let step_size = self.lr / bc1;
        tch::no_grad(|| {
            for (((_, p), m), v) in self.params.iter_mut().zip(&mut self.m).zip(&mut self.v) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = m.lerp_(&g, 1.0 - self.beta1);
                let _ = v.lerp_(&(&g * &g), 1.0 - self.beta2);
                let denom = (v.sqrt() / bc2.sqrt()) + self.eps;
                let _ = p.g_sub_(&(&*m / denom * step_size));
            }
        });
    }

    /// Named state tensors (`m.<param>`, `v.<param>`, `step`) for a checkpoint.
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.params.len() + 1);
        for (((name, _), m), v) in self.params.iter().zip(&self.m).zip(&self.v) {
            out.push((format!("{prefix}.m.{name}"), m.shallow_clone()));
            out.push((format!("{prefix}.v.{name}"), v.shallow_clone()));
        }
        out.push((format!("{prefix}.step"), Tensor::from_slice(&[self.step])));
        out
    }

    /// Restores what [`Adam::state`] saved.
    pub fn load_state(
        &mut self,
        prefix: &str,
        stored: &std::collections::HashMap<String, Tensor>,
    ) -> Result<(), String> {
        let get = |k: String| {
            stored
                .get(&k)
                .ok_or_else(|| format!("optimiser state lacks {k}"))
        };
        tch::no_grad(|| -> Result<(), String> {
            for (((name, p), m), v) in self.params.iter().zip(&mut self.m).zip(&mut self.v) {
                for (dst, key) in [
                    (&mut *m, format!("{prefix}.m.{name}")),
                    (&mut *v, format!("{prefix}.v.{name}")),
                ] {
                    let src = get(key.clone())?;
                    if src.size() != p.size() {
                        return Err(format!(
                            "{key} has shape {:?}, expected {:?}",
                            src.size(),
                            p.size()
                        ));
                    }
                    dst.copy_(src);
                }
            }
            Ok(())
        })?;
        self.step = get(format!("{prefix}.step"))?.int64_value(&[0]);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn matches_the_adam_update_rule() {
        let vs = nn::VarStore::new(Device::Cpu);
        let w = vs.root().var("w", &[2], nn::Init::Const(1.0));
        let mut opt = Adam::new(&vs, 0.1, 1e-8);
        let loss = (&w * Tensor::from_slice(&[2.0f32, -3.0])).sum(Kind::Float);
        opt.backward_step(&loss);
        // First step: m_hat = g, v_hat = g^2, so the update is lr * sign(g).
        let got: Vec<f32> = Vec::try_from(&w.detach()).unwrap();
        assert!(
            (got[0] - 0.9).abs() < 1e-6 && (got[1] - 1.1).abs() < 1e-6,
            "{got:?}"
        );
        assert_eq!(opt.step, 1);
    }
}
