//! A candidate model beside the live one. A *shadow* scores the same states as the live model, off the
//! response path: its agreement with the live model's move, the KL divergence between the two distributions
//! and each model's action shares go to `/metrics`, and its distribution to the decision log. A *canary*
//! answers a share of the vehicles instead of the live model, sticky by a hash of the vehicle id (the same
//! vehicle gets the same model on every replica and every request). An admin promotes it (it becomes the live
//! model) or drops it. The rules here are pure; the registry holds the candidate, the core applies it.
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::ops::metrics;
use crate::serving::inference::ActiveModel;
use cac_core::action::Action;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(tag = "role", rename_all = "snake_case")]
pub enum Role {
    /// Scores every state off the response path; never answers.
    Shadow,
    /// Answers vehicles whose id hashes below `share` (in [0, 1]).
    Canary { share: f64 },
}

pub struct Candidate {
    pub model: Arc<ActiveModel>,
    pub role: Role,
}

impl Candidate {
    /// Whether this candidate answers `vehicle_id` (a canary's share; a vehicle without an id, or any
    /// vehicle for a shadow, is answered by the live model).
    pub fn answers(&self, vehicle_id: Option<&str>) -> bool {
        match (self.role, vehicle_id) {
            (Role::Canary { share }, Some(id)) => bucket(id) < share,
            _ => false,
        }
    }
}

/// Where `vehicle_id` falls in [0, 1): the first 8 bytes of its sha256, stable across processes, replicas
/// and releases (unlike the standard library's hasher).
pub fn bucket(vehicle_id: &str) -> f64 {
    let hex = cac_core::files::sha256_bytes(vehicle_id.as_bytes());
    let head = u64::from_str_radix(&hex[..16], 16).expect("sha256 is hex");
    head as f64 / (u64::MAX as f64 + 1.0)
}

/// KL(live || shadow) in nats: how much the shadow's distribution differs where the live one puts its mass.
/// A move the live model gives mass and the shadow none counts as if the shadow gave it 1e-9.
pub fn kl(live: &[f32], shadow: &[f32]) -> f64 {
    live.iter()
        .zip(shadow)
        .filter(|(p, _)| **p > 0.0)
        .map(|(&p, &q)| {
            let (p, q) = (p as f64, (q as f64).max(1e-9));
            p * (p / q).ln()
        })
        .sum::<f64>()
        .max(0.0)
}

/// Counts one compared state: whether the two greedy moves agree, their KL divergence, and each model's
/// greedy move (the action shares).
pub fn record_comparison(live: &[f32], shadow: &[f32]) {
    let (a, b) = (
        cac_core::policy::argmax(live),
        cac_core::policy::argmax(shadow),
    );
    metrics::shadow_compared(
        a == b,
        kl(live, shadow),
        Action::ALL[a].name(),
        Action::ALL[b].name(),
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_are_stable_and_spread() {
        assert_eq!(bucket("taxi-7"), bucket("taxi-7"));
        let ids: Vec<String> = (0..2000).map(|i| format!("taxi-{i}")).collect();
        let below = ids.iter().filter(|id| bucket(id) < 0.3).count();
        assert!((500..700).contains(&below), "{below} of 2000 below 0.3");
        assert!(ids.iter().all(|id| (0.0..1.0).contains(&bucket(id))));
    }

    #[test]
    fn kl_is_zero_for_the_same_distribution_and_positive_otherwise() {
        let p = [0.5, 0.5, 0.0];
        assert_eq!(kl(&p, &p), 0.0);
        assert!(
            (kl(&p, &[0.25, 0.75, 0.0]) - (0.5 * 2f64.ln() + 0.5 * (2.0f64 / 3.0).ln())).abs()
                < 1e-6
        );
        assert!(
            kl(&p, &[1.0, 0.0, 0.0]) > 5.0,
            "mass where the shadow has none"
        );
    }
}
