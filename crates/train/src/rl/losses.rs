//! The losses every algorithm is assembled from (Algorithm 1 of the paper and its baselines).
use tch::{Kind, Reduction, Tensor};

/// `Q(s, a)` picked out of `[B, 10]` values.
pub fn q_of(q_all: &Tensor, a: &Tensor) -> Tensor {
    q_all.gather(1, &a.unsqueeze(1), false).squeeze_dim(1)
}

/// Soft state value under the policy: `sum_a' pi(a'|s') [Q(s', a') - zeta log pi(a'|s')]`, the expectation
/// over the 10 discrete actions (no sampling).
pub fn soft_value(q_next: &Tensor, logits_next: &Tensor, zeta: &Tensor) -> Tensor {
    let logp = logits_next.log_softmax(-1, Kind::Float);
    (logp.exp() * (q_next - zeta * &logp)).sum_dim_intlist(-1, false, Kind::Float)
}

/// Bellman target `r + gamma (1 - done) v(s')`.
pub fn td_target(r: &Tensor, done: &Tensor, gamma: f64, v_next: &Tensor) -> Tensor {
    r + (1.0 - done) * gamma * v_next
}

/// Mean squared TD error of `Q(s, a)` against a (detached) target.
pub fn td_loss(q_sa: &Tensor, target: &Tensor) -> Tensor {
    q_sa.mse_loss(target, Reduction::Mean)
}

/// The CQL regulariser `E[logsumexp_a Q(s, a) - Q(s, a_data)]` (to be scaled by beta).
pub fn conservative_gap(q_all: &Tensor, q_sa: &Tensor) -> Tensor {
    (q_all.logsumexp([-1], false) - q_sa).mean(Kind::Float)
}

/// Actor loss `E_s sum_a pi(a|s) [zeta log pi(a|s) - Q(s, a)]` with `q` already detached.
pub fn actor_loss(logits: &Tensor, q: &Tensor, zeta: &Tensor) -> Tensor {
    let logp = logits.log_softmax(-1, Kind::Float);
    (logp.exp() * (zeta * &logp - q))
        .sum_dim_intlist(-1, false, Kind::Float)
        .mean(Kind::Float)
}

/// Mean policy entropy of a batch of logits.
pub fn entropy(logits: &Tensor) -> Tensor {
    let logp = logits.log_softmax(-1, Kind::Float);
    -(logp.exp() * logp)
        .sum_dim_intlist(-1, false, Kind::Float)
        .mean(Kind::Float)
}

/// Loss of a learned log-temperature toward a target entropy (discrete SAC's automatic tuning).
pub fn temperature_loss(log_zeta: &Tensor, entropy: &Tensor, target_entropy: f64) -> Tensor {
    (log_zeta * (entropy - target_entropy).detach()).mean(Kind::Float)
}

/// Behaviour cloning: cross-entropy of the data's action.
pub fn bc_loss(logits: &Tensor, a: &Tensor) -> Tensor {
    logits.cross_entropy_for_logits(a)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(v: &[f32], shape: &[i64]) -> Tensor {
        Tensor::from_slice(v).reshape(shape)
    }

    fn close(x: &Tensor, want: f64) {
        let got = x.double_value(&[]);
        assert!((got - want).abs() < 1e-5, "got {got}, want {want}");
    }

    // A two-state batch with 10 actions where only actions 0 and 1 have non-zero Q, hand-computed below.
    fn q() -> Tensor {
        let mut v = vec![0f32; 20];
        v[0] = 1.0;
        v[1] = 2.0;
        v[10] = 3.0;
        t(&v, &[2, 10])
    }

    #[test]
    fn td_pieces_match_hand_values() {
        let a = Tensor::from_slice(&[1i64, 0]);
        let q_sa = q_of(&q(), &a);
        assert_eq!(Vec::<f32>::try_from(&q_sa).unwrap(), vec![2.0, 3.0]);
        let r = Tensor::from_slice(&[1.0f32, -0.8]);
        let done = Tensor::from_slice(&[1.0f32, 0.0]);
        let v = Tensor::from_slice(&[5.0f32, 2.0]);
        let y = td_target(&r, &done, 0.99, &v);
        cac_core::testing::assert_close(
            &Vec::<f32>::try_from(&y).unwrap(),
            &[1.0, -0.8 + 0.99 * 2.0],
            "TD targets",
        );
        // ((2 - 1)^2 + (3 - 1.18)^2) / 2
        close(&td_loss(&q_sa, &y), (1.0 + (3.0f64 - 1.18).powi(2)) / 2.0);
    }

    #[test]
    fn conservative_gap_matches_hand_value() {
        let a = Tensor::from_slice(&[1i64, 0]);
        let q_all = q();
        let gap = conservative_gap(&q_all, &q_of(&q_all, &a));
        let lse0 = (1f64.exp() + 2f64.exp() + 8.0).ln();
        let lse1 = (3f64.exp() + 9.0).ln();
        close(&gap, ((lse0 - 2.0) + (lse1 - 3.0)) / 2.0);
    }

    #[test]
    fn soft_value_and_actor_loss_with_uniform_policy() {
        // Uniform logits: pi = 1/10, log pi = -ln 10.
        let logits = Tensor::zeros([2, 10], (Kind::Float, tch::Device::Cpu));
        let zeta = Tensor::from(0.5f32);
        let v = soft_value(&q(), &logits, &zeta);
        let ln10 = 10f64.ln();
        let got: Vec<f32> = Vec::try_from(&v).unwrap();
        assert!((got[0] as f64 - (0.3 + 0.5 * ln10)).abs() < 1e-5);
        assert!((got[1] as f64 - (0.3 + 0.5 * ln10)).abs() < 1e-5);
        close(&actor_loss(&logits, &q(), &zeta), -0.5 * ln10 - 0.3);
        close(&entropy(&logits), ln10);
        let a = Tensor::from_slice(&[3i64, 4]);
        close(&bc_loss(&logits, &a), ln10);
    }
}
