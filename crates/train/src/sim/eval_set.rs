//! What an evaluation scores against, from one split's days only: that split's goals (where its passengers
//! were), start states sampled uniformly from its trajectories, and its human drivers' own outcomes from the
//! same starts, on their GPS clock and on the policies' step clock.
use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::dataset::{decode_state, state_index, Dataset, Goals, Split};
use crate::sim::data_env::{GoalLookup, MAX_STEPS};
use crate::sim::metrics::{Failure, Outcome};
use cac_core::city::{Cell, City, TimeSlot, SLOT_MINUTES};

/// Seed of the start-state sample: fixed, so every policy of every run is scored from the same starts.
const START_SAMPLE_SEED: u64 = 0x0057_A775;

/// One split's goal table as the DataEnv's passengers.
pub struct SplitGoals<'a> {
    pub city: &'a City,
    pub goals: &'a Goals,
}

impl<'a> SplitGoals<'a> {
    pub fn new(ds: &'a Dataset, split: Split) -> SplitGoals<'a> {
        SplitGoals {
            city: &ds.city,
            goals: &ds.tables(split).goals,
        }
    }
}

impl GoalLookup for SplitGoals<'_> {
    fn fare(&self, cell: Cell, t: TimeSlot) -> Option<f64> {
        let s = state_index(self.city, &cell, t) as i64;
        self.goals.fare_at(s).map(f64::from)
    }
}

pub struct EvalSet {
    pub split: Split,
    pub starts: Vec<(Cell, TimeSlot)>,
    /// The absolute slot of each start (`cac_core::live`): where its day's live events stand.
    pub clock: Vec<i64>,
    /// The humans' outcomes from those starts on the GPS clock (minutes between fixes).
    pub human: Vec<Outcome>,
    /// The same trajectories on the policies' clock: one step per 5-minute slot, PICKUP within 60 steps or a
    /// timeout (300 minutes) as the DataEnv scores a policy.
    pub human_steps: Vec<Outcome>,
    /// The cells of the first few sampled trajectories (for the map).
    pub human_paths: Vec<Vec<Cell>>,
    /// Share of the starts where PICKUP at step 0 already pays (the start is one of the split's goals).
    pub starts_at_goal: f64,
    /// The split's trajectories the starts were drawn from.
    pub trajectories: usize,
    /// Share of the split's goal states that are train goal states too (the same (cell, slot, weekday) had a
    /// pickup on a train day): how far the train days' answer key carries over.
    pub goals_also_in_train: f64,
    /// Of the starts already at a goal, the share where the train profile shows pickups in that state: what
    /// the policy's demand feature can tell it.
    pub goal_starts_with_train_demand: f64,
}

/// A human trajectory of `len` steps (PICKUP last when `success`) on the step clock.
pub fn on_step_clock(len: usize, success: bool, fare: f64) -> Outcome {
    let steps_before_pickup = len.saturating_sub(1);
    if success && steps_before_pickup < MAX_STEPS {
        Outcome {
            seek_minutes: steps_before_pickup as f64 * SLOT_MINUTES,
            fare,
            failure: None,
        }
    } else {
        Outcome {
            seek_minutes: MAX_STEPS as f64 * SLOT_MINUTES,
            fare: 0.0,
            failure: Some(Failure::Timeout),
        }
    }
}

impl EvalSet {
    /// At most `limit` trajectories of `split`, sampled uniformly without replacement (seeded).
    pub fn new(ds: &Dataset, split: Split, limit: usize, map_paths: usize) -> EvalSet {
        let tj = &ds.trajectories;
        let tr = &ds.transitions;
        let all: Vec<usize> = tj.of(split).filter(|&j| tj.len[j] > 0).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(START_SAMPLE_SEED);
        let mut picked: Vec<usize> = if all.len() > limit {
            sample(&mut rng, all.len(), limit)
                .into_iter()
                .map(|i| all[i])
                .collect()
        } else {
            all.clone()
        };
        // In data-set order, so the sample does not depend on how `sample` orders its indices.
        picked.sort_unstable();
        let goals = SplitGoals::new(ds, split);
        let mut set = EvalSet {
            split,
            starts: Vec::with_capacity(picked.len()),
            clock: Vec::with_capacity(picked.len()),
            human: Vec::with_capacity(picked.len()),
            human_steps: Vec::with_capacity(picked.len()),
            human_paths: Vec::new(),
            starts_at_goal: 0.0,
            trajectories: all.len(),
            goals_also_in_train: 0.0,
            goal_starts_with_train_demand: 0.0,
        };
        let (evaluated, train) = (&ds.tables(split).goals, &ds.tables(Split::Train).goals);
        let shared = evaluated
            .state
            .iter()
            .filter(|&&s| train.fare_at(s).is_some())
            .count();
        set.goals_also_in_train = shared as f64 / evaluated.state.len().max(1) as f64;
        let mut with_demand = 0usize;
        let mut at_goal = 0usize;
        for &j in &picked {
            let (a, n) = (tj.start[j] as usize, tj.len[j] as usize);
            let start = decode_state(&ds.city, tr.state[a] as u32);
            if goals.fare(start.0, start.1).is_some() {
                at_goal += 1;
                let demand = ds.profile().get(tr.state[a] as u32).map_or(0.0, |v| v[0]);
                with_demand += (demand > 0.0) as usize;
            }
            set.starts.push(start);
            set.clock.push(crate::live_events::clock(ds, a));
            let success = tj.success[j] == 1;
            let fare = tj.fare[j] as f64;
            set.human.push(Outcome {
                seek_minutes: tj.seek_minutes[j] as f64,
                fare: if success { fare } else { 0.0 },
                failure: (!success).then_some(Failure::Timeout),
            });
            set.human_steps.push(on_step_clock(n, success, fare));
            if set.human_paths.len() < map_paths {
                let mut cells: Vec<Cell> = tr.state[a..a + n]
                    .iter()
                    .map(|&s| decode_state(&ds.city, s as u32).0)
                    .collect();
                cells.push(decode_state(&ds.city, tr.next_state[a + n - 1] as u32).0);
                set.human_paths.push(cells);
            }
        }
        set.starts_at_goal = at_goal as f64 / picked.len().max(1) as f64;
        set.goal_starts_with_train_demand = with_demand as f64 / at_goal.max(1) as f64;
        set
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn human_step_clock() {
        // PICKUP on the 4th step: 3 steps before it, 15 minutes.
        assert_eq!(on_step_clock(4, true, 20.0).seek_minutes, 15.0);
        assert_eq!(on_step_clock(4, true, 20.0).fare, 20.0);
        // PICKUP as the 61st step is past the 60-step horizon.
        let late = on_step_clock(61, true, 20.0);
        assert_eq!(
            (late.seek_minutes, late.fare, late.failure),
            (300.0, 0.0, Some(Failure::Timeout))
        );
        assert_eq!(on_step_clock(60, true, 20.0).seek_minutes, 295.0);
        assert_eq!(on_step_clock(3, false, 0.0).failure, Some(Failure::Timeout));
    }
}
