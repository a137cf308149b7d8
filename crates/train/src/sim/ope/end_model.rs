//! The direct method's model of the world, fitted on a log: the chance that a decision ends its seek, and
//! the candidate's values in it by rollouts.
use std::collections::HashMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{Episode, Probabilities};
use crate::sim::data_env::MAX_STEPS;
use cac_core::action::{Action, NUM_ACTIONS};
use cac_core::city::{Cell, City, TimeSlot, SLOT_MINUTES};
use cac_core::mdp;
use cac_core::policy::sample_index;

/// The log's model of the world: the chance that a decision ends its seek, by (cell, hour, PICKUP or not),
/// smoothed (a prior worth [`PRIOR_VISITS`] visits) toward the train days' pickup hazard of the state when one
/// is given, else toward the log's own rate of that kind. The log only visits where the behaviour drives, so
/// its own rate is that of the behaviour's favourite cells: an optimistic prior for anywhere else.
pub struct EndModel {
    counts: HashMap<(u32, u32, bool), (f64, f64)>,
    /// Ends and decisions of each kind (not PICKUP, PICKUP) over the whole log.
    kind: [(f64, f64); 2],
    hazard: Option<crate::sim::chance::PickupChance>,
    /// The hazard's scale: a chance `p` is used as `1 - (1 - p)^scale` (1 until [`EndModel::calibrate`]).
    scale: f64,
}

const PRIOR_VISITS: f64 = 2.0;

impl EndModel {
    pub fn fit(
        city: &City,
        episodes: &[Episode],
        hazard: Option<crate::sim::chance::PickupChance>,
    ) -> EndModel {
        let mut model = EndModel::new(hazard);
        for e in episodes {
            model.add(city, e);
        }
        model
    }

    /// A model of no seeks yet ([`EndModel::add`] them one at a time, as a log streams).
    pub fn new(hazard: Option<crate::sim::chance::PickupChance>) -> EndModel {
        EndModel {
            counts: HashMap::new(),
            kind: [(0.0, 0.0); 2],
            hazard,
            scale: 1.0,
        }
    }

    pub fn add(&mut self, city: &City, e: &Episode) {
        // Every decision but the last went on; the last ended the seek unless it timed out (a full horizon
        // of decisions costing the whole horizon's minutes).
        let timed_out =
            e.steps.len() == MAX_STEPS && e.seek_minutes == MAX_STEPS as f64 * SLOT_MINUTES;
        let ended_last = !timed_out;
        for (k, s) in e.steps.iter().enumerate() {
            let end = (k + 1 == e.steps.len() && ended_last) as u8 as f64;
            let pickup = s.action == Action::Pickup;
            let c = self
                .counts
                .entry((city.cell_id(s.cell), s.t.hour(), pickup))
                .or_default();
            c.0 += end;
            c.1 += 1.0;
            let g = &mut self.kind[pickup as usize];
            g.0 += end;
            g.1 += 1.0;
        }
    }

    /// Scales the model's end chances so that the behaviour, rolled out in the model from the log's seek
    /// starts, costs what its seeks cost in the log: the one policy whose value the log shows directly.
    /// A model that is off by a common factor (the world ends seeks faster than the train days' hazard
    /// says, as hails do) is then off by less for every candidate; one that is off in some cells only is
    /// not repaired. Bisection on the scale (log-spaced in 1/16 .. 16, common random numbers, so the
    /// value falls with it); returns the scale.
    pub fn calibrate(
        &mut self,
        city: &City,
        episodes: &[Episode],
        behaviour: &mut dyn Probabilities,
        rollouts: usize,
        seed: u64,
    ) -> f64 {
        let starts: Vec<(Cell, TimeSlot, usize)> = episodes
            .iter()
            .filter_map(|e| e.steps.first().map(|s| (s.cell, s.t, MAX_STEPS)))
            .collect();
        if starts.is_empty() {
            return self.scale;
        }
        let target = episodes.iter().map(|e| e.seek_minutes).sum::<f64>() / episodes.len() as f64;
        let (mut lo, mut hi) = ((1.0f64 / 16.0).ln(), 16f64.ln());
        for _ in 0..14 {
            let mid = 0.5 * (lo + hi);
            self.scale = mid.exp();
            let v = model_values(city, self, behaviour, &starts, rollouts, seed ^ 0xCA11);
            let mean = v.iter().sum::<f64>() / v.len() as f64;
            // A larger scale ends seeks sooner: too long a mean wants a larger scale.
            if mean > target {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        self.scale = (0.5 * (lo + hi)).exp();
        self.scale
    }

    pub fn scale(&self) -> f64 {
        self.scale
    }

    pub fn end_chance(&self, city: &City, cell: Cell, t: TimeSlot, a: Action) -> f64 {
        let pickup = a == Action::Pickup;
        let p0 = match &self.hazard {
            Some(h) => h.at(cell, t) as f64,
            None => {
                let (e, n) = self.kind[pickup as usize];
                if n > 0.0 {
                    e / n
                } else {
                    0.0
                }
            }
        };
        let (e, n) = self
            .counts
            .get(&(city.cell_id(cell), t.hour(), pickup))
            .copied()
            .unwrap_or_default();
        let p = (e + PRIOR_VISITS * p0) / (n + PRIOR_VISITS);
        if self.scale == 1.0 {
            p
        } else {
            1.0 - (1.0 - p).powf(self.scale)
        }
    }
}

/// Mean remaining seek minutes of the candidate from each `(cell, t, decisions left)`, over `rollouts`
/// rollouts each in the fitted model (all rollouts advance together, one batch of states per step).
pub fn model_values(
    city: &City,
    model: &EndModel,
    candidate: &mut dyn Probabilities,
    starts: &[(Cell, TimeSlot, usize)],
    rollouts: usize,
    seed: u64,
) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = starts.len() * rollouts;
    let mut state: Vec<(Cell, TimeSlot)> = (0..n)
        .map(|i| (starts[i / rollouts].0, starts[i / rollouts].1))
        .collect();
    let mut left: Vec<usize> = (0..n).map(|i| starts[i / rollouts].2).collect();
    let mut cost = vec![0f64; n];
    let mut alive: Vec<usize> = (0..n).filter(|&i| left[i] > 0).collect();
    while !alive.is_empty() {
        let states: Vec<(Cell, TimeSlot)> = alive.iter().map(|&i| state[i]).collect();
        let probs = candidate.probs(&states);
        let mut next = Vec::with_capacity(alive.len());
        for (k, &i) in alive.iter().enumerate() {
            let a = Action::ALL[sample_index(
                &probs[k * NUM_ACTIONS..(k + 1) * NUM_ACTIONS],
                rng.random::<f32>(),
            )];
            let (cell, t) = state[i];
            if rng.random::<f64>() < model.end_chance(city, cell, t, a) {
                continue;
            }
            cost[i] += SLOT_MINUTES;
            left[i] -= 1;
            state[i] = mdp::transition(city, cell, t, a).unwrap_or((cell, t.next()));
            if left[i] > 0 {
                next.push(i);
            }
        }
        alive = next;
    }
    cost.chunks(rollouts.max(1))
        .map(|c| c.iter().sum::<f64>() / c.len() as f64)
        .collect()
}
