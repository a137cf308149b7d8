//! DataEnv, the paper's evaluation world: a deterministic multi-goal grid built from the data set. PICKUP in a
//! goal state (a (cell, slot, day) with historical pickups) ends the episode with that state's mean fare, and
//! elsewhere acts as STAY; a move into an inaccessible or out-of-grid cell fails and adds 300 minutes; 60 steps
//! without a pickup fail with no fare.
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::sim::metrics::{Failure, Outcome};
use cac_core::action::Action;
use cac_core::city::{Cell, City, TimeSlot, SLOT_MINUTES};
use cac_core::live::{Event, LiveLookup, NoFeed};

pub const MAX_STEPS: usize = 60;
pub const FAILURE_PENALTY_MINUTES: f64 = 300.0;

/// Where passengers wait, and what they pay.
pub trait GoalLookup {
    fn fare(&self, cell: Cell, t: TimeSlot) -> Option<f64>;
}

/// A policy under evaluation: one action per state, for many episodes at once.
pub trait EvalPolicy {
    fn name(&self) -> String;
    /// Called before a run of `episodes` episodes (a history-conditioned policy forgets its trajectories).
    fn start(&mut self, _episodes: usize) {}
    /// `states[i]` is the current state of episode `episodes[i]`; the policy is told nothing else, so one
    /// that conditions on the trajectory so far remembers the states it saw and the actions it chose.
    fn act(
        &mut self,
        episodes: &[usize],
        states: &[(Cell, TimeSlot)],
        rng: &mut ChaCha8Rng,
    ) -> Vec<Action>;

    /// [`EvalPolicy::act`] with the live events the world has seen (`cac_core::live`), `now[i]` the absolute
    /// slot of `states[i]`: what a policy whose features read live events needs; others ignore them.
    fn act_live(
        &mut self,
        episodes: &[usize],
        states: &[(Cell, TimeSlot)],
        _live: &dyn LiveLookup,
        _now: &[i64],
        rng: &mut ChaCha8Rng,
    ) -> Vec<Action> {
        self.act(episodes, states, rng)
    }

    /// The live events a world produced since its last [`EvalPolicy::act_live`] call (the mixed world's,
    /// shown just before the call): a policy served elsewhere forwards them to its own feed; others ignore
    /// them (they read the world's feed through `act_live`).
    fn observe(&mut self, _events: &[Event]) {}
}

pub struct DataEnv<'a> {
    pub city: &'a City,
    pub goals: &'a dyn GoalLookup,
}

/// One episode's outcome and, when asked for, the cells it visited.
#[derive(Debug, Clone)]
pub struct Episode {
    pub outcome: Outcome,
    pub path: Vec<Cell>,
}

impl DataEnv<'_> {
    /// Runs one episode from each start in lockstep (one policy call per step for all live episodes), with no
    /// live feed.
    pub fn run(
        &self,
        policy: &mut dyn EvalPolicy,
        starts: &[(Cell, TimeSlot)],
        seed: u64,
        keep_paths: bool,
    ) -> Vec<Episode> {
        let clock = vec![0; starts.len()];
        self.run_live(policy, starts, &clock, &NoFeed, seed, keep_paths)
    }

    /// [`DataEnv::run`] where the policy also sees `live`'s events, start `i` at absolute slot `clock[i]`
    /// (one slot per step after it).
    pub fn run_live(
        &self,
        policy: &mut dyn EvalPolicy,
        starts: &[(Cell, TimeSlot)],
        clock: &[i64],
        live: &dyn LiveLookup,
        seed: u64,
        keep_paths: bool,
    ) -> Vec<Episode> {
        assert_eq!(clock.len(), starts.len(), "a clock per start");
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        policy.start(starts.len());
        let mut state: Vec<(Cell, TimeSlot)> = starts.to_vec();
        let mut done: Vec<Option<Outcome>> = vec![None; starts.len()];
        let mut paths: Vec<Vec<Cell>> = starts
            .iter()
            .map(|s| if keep_paths { vec![s.0] } else { Vec::new() })
            .collect();
        for step in 0..MAX_STEPS {
            let running: Vec<usize> = (0..starts.len()).filter(|&i| done[i].is_none()).collect();
            if running.is_empty() {
                break;
            }
            let running_states: Vec<(Cell, TimeSlot)> = running.iter().map(|&i| state[i]).collect();
            let now: Vec<i64> = running.iter().map(|&i| clock[i] + step as i64).collect();
            let actions = policy.act_live(&running, &running_states, live, &now, &mut rng);
            for (&i, a) in running.iter().zip(actions) {
                let (cell, t) = state[i];
                let elapsed = step as f64 * SLOT_MINUTES;
                if a == Action::Pickup {
                    if let Some(fare) = self.goals.fare(cell, t) {
                        done[i] = Some(Outcome {
                            seek_minutes: elapsed,
                            fare,
                            failure: None,
                        });
                        continue;
                    }
                }
                match cac_core::mdp::transition(self.city, cell, t, a) {
                    None => {
                        done[i] = Some(Outcome {
                            seek_minutes: elapsed + SLOT_MINUTES + FAILURE_PENALTY_MINUTES,
                            fare: 0.0,
                            failure: Some(Failure::Inaccessible),
                        });
                    }
                    Some((c, next)) => {
                        state[i] = (c, next);
                        if keep_paths {
                            paths[i].push(c);
                        }
                    }
                }
            }
        }
        let timeout = Outcome {
            seek_minutes: MAX_STEPS as f64 * SLOT_MINUTES,
            fare: 0.0,
            failure: Some(Failure::Timeout),
        };
        done.into_iter()
            .zip(paths)
            .map(|(o, path)| Episode {
                outcome: o.unwrap_or(timeout),
                path,
            })
            .collect()
    }
}

/// Uniformly random moves, the floor any learner must beat.
pub struct UniformPolicy;

impl EvalPolicy for UniformPolicy {
    fn name(&self) -> String {
        "random".into()
    }
    fn act(
        &mut self,
        _: &[usize],
        states: &[(Cell, TimeSlot)],
        rng: &mut ChaCha8Rng,
    ) -> Vec<Action> {
        use rand::Rng;
        states
            .iter()
            .map(|_| Action::ALL[rng.random_range(0..Action::ALL.len())])
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cac_core::city::fixtures::tiny_city;

    struct OneGoal(Cell, TimeSlot, f64);
    impl GoalLookup for OneGoal {
        fn fare(&self, cell: Cell, t: TimeSlot) -> Option<f64> {
            (cell == self.0 && t == self.1).then_some(self.2)
        }
    }

    struct Script(Vec<Action>, usize);
    impl EvalPolicy for Script {
        fn name(&self) -> String {
            "script".into()
        }
        fn act(
            &mut self,
            _: &[usize],
            states: &[(Cell, TimeSlot)],
            _: &mut ChaCha8Rng,
        ) -> Vec<Action> {
            let a = self.0[self.1.min(self.0.len() - 1)];
            self.1 += 1;
            vec![a; states.len()]
        }
    }

    const T0: TimeSlot = TimeSlot { slot: 100, day: 1 };

    fn run(script: Vec<Action>, goal_t: TimeSlot) -> Outcome {
        let city = tiny_city();
        let goals = OneGoal(Cell { row: 0, col: 2 }, goal_t, 25.0);
        let env = DataEnv {
            city: &city,
            goals: &goals,
        };
        env.run(
            &mut Script(script, 0),
            &[(Cell { row: 0, col: 0 }, T0)],
            1,
            false,
        )[0]
        .outcome
    }

    #[test]
    fn pickup_in_a_goal_state_ends_with_its_fare() {
        let t2 = T0.next().next();
        let o = run(vec![Action::E, Action::E, Action::Pickup], t2);
        assert_eq!(
            o,
            Outcome {
                seek_minutes: 10.0,
                fare: 25.0,
                failure: None
            }
        );
    }

    #[test]
    fn pickup_elsewhere_acts_as_stay_and_time_runs_out() {
        // Arrives at the goal cell one slot late: the passenger is not there then.
        let o = run(
            vec![Action::Pickup, Action::E, Action::E, Action::Pickup],
            T0.next().next(),
        );
        assert_eq!(o.failure, Some(Failure::Timeout));
        assert_eq!((o.seek_minutes, o.fare), (300.0, 0.0));
    }

    #[test]
    fn leaving_the_grid_or_entering_blocked_cells_fails_with_the_penalty() {
        assert_eq!(
            run(vec![Action::S], T0).failure,
            Some(Failure::Inaccessible)
        );
        assert_eq!(run(vec![Action::S], T0).seek_minutes, 305.0);
        // Cell 7 of the tiny city is (1, 2): NE from (0, 1).
        let o = run(vec![Action::E, Action::NE], T0);
        assert_eq!(
            (o.failure, o.seek_minutes),
            (Some(Failure::Inaccessible), 310.0)
        );
    }

    #[test]
    fn evaluation_is_deterministic_for_a_seed() {
        let city = tiny_city();
        let goals = OneGoal(Cell { row: 2, col: 2 }, T0, 10.0);
        let env = DataEnv {
            city: &city,
            goals: &goals,
        };
        let starts = vec![(Cell { row: 0, col: 0 }, T0); 50];
        let a: Vec<_> = env
            .run(&mut UniformPolicy, &starts, 9, true)
            .into_iter()
            .map(|e| (e.outcome, e.path))
            .collect();
        let b: Vec<_> = env
            .run(&mut UniformPolicy, &starts, 9, true)
            .into_iter()
            .map(|e| (e.outcome, e.path))
            .collect();
        assert_eq!(
            a.iter().map(|x| x.0).collect::<Vec<_>>(),
            b.iter().map(|x| x.0).collect::<Vec<_>>()
        );
        assert_eq!(
            a.iter().map(|x| x.1.clone()).collect::<Vec<_>>(),
            b.iter().map(|x| x.1.clone()).collect::<Vec<_>>()
        );
    }
}
