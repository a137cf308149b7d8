//! Adam over one variable store, with its moment estimates held as named tensors so that a checkpoint can save
//! and restore the optimiser exactly (tch's own optimisers keep their state out of reach).
use tch::{nn, Tensor};

pub struct Adam {
    params: Vec<(String, Tensor)>,
    /// Every parameter's values, end to end: each parameter's data is a view into it, so one update of a
    /// handful of kernels moves them all (per-parameter updates cost ~10 small kernels each, and a step's
    /// three optimisers hold 30 parameters). `m` and `v` share its layout.
    flat: Tensor,
    m: Tensor,
    v: Tensor,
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
        let flat = tch::no_grad(|| {
            let pieces: Vec<Tensor> = params
                .iter()
                .map(|(_, p)| p.detach().reshape([-1]))
                .collect();
            if pieces.is_empty() {
                Tensor::zeros([0], (tch::Kind::Float, vs.device()))
            } else {
                Tensor::cat(&pieces, 0)
            }
        });
        let mut offset = 0;
        for (_, p) in params.iter_mut() {
            let n = p.numel() as i64;
            p.set_data(&flat.narrow(0, offset, n).view(p.size().as_slice()));
            offset += n;
        }
        Adam {
            params,
            m: flat.zeros_like(),
            v: flat.zeros_like(),
            flat,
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

    /// `(offset, length)` of each parameter in the flat buffers.
    fn spans(&self) -> impl Iterator<Item = (i64, i64)> + '_ {
        self.params.iter().scan(0i64, |off, (_, p)| {
            let n = p.numel() as i64;
            *off += n;
            Some((*off - n, n))
        })
    }

    /// Back-propagates `loss` and applies one Adam update to every parameter (a parameter the loss does not
    /// reach counts as a zero gradient).
    pub fn backward_step(&mut self, loss: &Tensor) {
        self.zero_grad();
        loss.backward();
        self.step += 1;
        let bc1 = 1.0 - self.beta1.powi(self.step as i32);
        let bc2 = 1.0 - self.beta2.powi(self.step as i32);
        let step_size = self.lr / bc1;
        tch::no_grad(|| {
            let grads: Vec<Tensor> = self
                .params
                .iter()
                .map(|(_, p)| {
                    let g = p.grad();
                    if g.defined() {
                        g.reshape([-1])
                    } else {
                        p.zeros_like().reshape([-1])
                    }
                })
                .collect();
            if grads.is_empty() {
                return;
            }
            let g = Tensor::cat(&grads, 0);
            let _ = self.m.lerp_(&g, 1.0 - self.beta1);
            let _ = self.v.lerp_(&(&g * &g), 1.0 - self.beta2);
            // p -= step_size * m / (sqrt(v / bc2) + eps), with the scale folded into the divisor.
            let denom = ((self.v.sqrt() / bc2.sqrt()) + self.eps) / -step_size;
            let _ = self.flat.addcdiv_(&self.m, &denom);
        });
    }

    /// Named state tensors (`m.<param>`, `v.<param>`, `step`) for a checkpoint.
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.params.len() + 1);
        for ((name, p), (off, n)) in self.params.iter().zip(self.spans()) {
            let shape = p.size();
            for (kind, buf) in [("m", &self.m), ("v", &self.v)] {
                let piece = buf.narrow(0, off, n).view(shape.as_slice());
                out.push((format!("{prefix}.{kind}.{name}"), piece));
            }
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
        let spans: Vec<(i64, i64)> = self.spans().collect();
        tch::no_grad(|| -> Result<(), String> {
            for ((name, p), (off, n)) in self.params.iter().zip(spans) {
                for (buf, key) in [
                    (&self.m, format!("{prefix}.m.{name}")),
                    (&self.v, format!("{prefix}.v.{name}")),
                ] {
                    let mut dst = buf.narrow(0, off, n).view(p.size().as_slice());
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
