//! The adversarial pieces shared by the three learners: the discriminator's loss and reward, generalised
//! advantage estimates, and PPO's clipped surrogate.
use tch::{Kind, Reduction, Tensor};

/// Binary cross-entropy of the discriminator's logits: expert steps labelled 1, learner steps 0.
pub fn discriminator_loss(expert: &Tensor, learner: &Tensor) -> Tensor {
    let bce = |l: &Tensor, label: f64| {
        l.binary_cross_entropy_with_logits::<Tensor>(
            &l.full_like(label),
            None,
            None,
            Reduction::Mean,
        )
    };
    bce(expert, 1.0) + bce(learner, 0.0)
}

/// The learner's reward `log D(s, a)`, floored at `-clip`: never positive, so every step costs the more the
/// less expert-like it is and ending the episode by a pickup (the experts' ending) is what pays, as with the
/// DataEnv's own step penalty. A reward that can be positive pays for dragging episodes out to the timeout
/// instead: with the logit `log D - log(1 - D)`, GAIL's Shenzhen rollouts went from 16 to 259 minutes (GAIL's
/// original `-log(1 - D)` is positive everywhere).
pub fn reward(logits: &Tensor, clip: f64) -> Tensor {
    logits.log_sigmoid().clamp_min(-clip)
}

/// GAE over one episode with rewards `r`, values `v` and `after`, the value of what follows the last step;
/// returns the advantages and the value targets (advantage + value).
pub fn gae(r: &[f32], v: &[f32], after: f32, gamma: f32, lambda: f32) -> (Vec<f32>, Vec<f32>) {
    let n = r.len();
    let mut adv = vec![0f32; n];
    let mut acc = 0f32;
    for t in (0..n).rev() {
        let next = if t + 1 < n { v[t + 1] } else { after };
        let delta = r[t] + gamma * next - v[t];
        acc = delta + gamma * lambda * acc;
        adv[t] = acc;
    }
    let ret = adv.iter().zip(v).map(|(a, v)| a + v).collect();
    (adv, ret)
}

/// PPO's clipped surrogate loss (to minimise) for log-probabilities `logp` of the taken actions.
pub fn clipped_surrogate(logp: &Tensor, old_logp: &Tensor, adv: &Tensor, clip: f64) -> Tensor {
    let ratio = (logp - old_logp).exp();
    let clipped = ratio.clamp(1.0 - clip, 1.0 + clip);
    -(&ratio * adv).minimum(&(clipped * adv)).mean(Kind::Float)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gae_matches_hand_values() {
        // Two steps, gamma 0.5, lambda 1: advantages are discounted returns minus values.
        let (adv, ret) = gae(&[1.0, 2.0], &[0.5, 1.0], 4.0, 0.5, 1.0);
        // Returns: step 1: 2 + 0.5 * 4 = 4; step 0: 1 + 0.5 * 4 = 3.
        assert_eq!(ret, vec![3.0, 4.0]);
        assert_eq!(adv, vec![2.5, 3.0]);
    }

    #[test]
    fn surrogate_clips_large_ratios() {
        let adv = Tensor::from_slice(&[1.0f32]);
        let old = Tensor::from_slice(&[0.0f32]);
        let far = clipped_surrogate(&Tensor::from_slice(&[1.0f32]), &old, &adv, 0.2);
        assert!((far.double_value(&[]) + 1.2).abs() < 1e-6);
    }
}
