//! The planner reference row: exact dynamic programming over every (cell, slot, weekday) on the MDP's own
//! deterministic moves, with a chance per state that PICKUP finds a passenger estimated from the train days'
//! profile alone ([`PickupChance`]). It is the best that the profile supports when nobody competes, run as a
//! policy like the heuristic: a learner minus the planner is the learning gap, the planner minus the world is
//! the profile model's.
//!
//! The model it solves, per 5-minute step in cell `c` at time `t` with chance `p(c, t)`:
//! - PICKUP ends the seek with chance `p`; otherwise the vehicle waits in `c` until `t + 1` (STAY never does
//!   better, so the planner never picks it);
//! - a move spends the step and enters the neighbour at `t + 1` (moves into inaccessible cells are never
//!   options); with hails (the mixed world's product rule) a move, too, ends the seek with chance `p`, since
//!   the vehicle takes a passenger it meets in its cell.
//!
//! It minimises the expected minutes to a passenger, capped at the 60-step timeout the environments score.
use rand_chacha::ChaCha8Rng;

use crate::sim::chance::PickupChance;
use crate::sim::data_env::{EvalPolicy, MAX_STEPS};
use cac_core::action::Action;
use cac_core::city::{Cell, City, TimeSlot, SLOT_MINUTES};
use cac_core::tables::{state_index, TIMES_PER_WEEK};

/// The cost of a seek that finds nobody in the horizon, in minutes (the environments' timeout).
const TIMEOUT_MINUTES: f32 = MAX_STEPS as f32 * SLOT_MINUTES as f32;

/// The solved plan: the best action and its expected minutes to a passenger, per state.
pub struct Planner {
    city: City,
    action: Vec<u8>,
    minutes: Vec<f32>,
}

impl Planner {
    /// Value iteration backwards through the week, around it until no state's value moves by more than a
    /// thousandth of a minute (a few passes: a value depends on at most the next 60 steps once capped).
    /// With `hail` a vehicle takes a passenger it meets in its cell whatever it chose (the product rule), so
    /// every step, not only PICKUP, ends the seek with the cell's chance.
    pub fn solve(city: &City, chance: &PickupChance, hail: bool) -> Planner {
        let cells = city.num_cells() as usize;
        let times = TIMES_PER_WEEK as usize;
        let moves: Vec<Vec<(u8, u32)>> = (0..cells as u32)
            .map(|id| {
                let c = city.cell_of_id(id);
                Action::ALL[..8]
                    .iter()
                    .filter_map(|&a| city.enter(c, a).map(|n| (a.index() as u8, city.cell_id(n))))
                    .collect()
            })
            .collect();
        let accessible: Vec<bool> = (0..cells as u32)
            .map(|id| city.is_accessible(city.cell_of_id(id)))
            .collect();
        let step = SLOT_MINUTES as f32;
        let mut minutes = vec![TIMEOUT_MINUTES; cells * times];
        let mut action = vec![Action::Pickup.index() as u8; cells * times];
        for _pass in 0..20 {
            let mut moved = 0f32;
            for ti in (0..times).rev() {
                let next = ((ti + 1) % times) * cells;
                let here = ti * cells;
                for c in 0..cells {
                    if !accessible[c] {
                        continue;
                    }
                    let p = chance.at_index(here + c);
                    let mut best = (1.0 - p) * (step + minutes[next + c]);
                    let mut best_a = Action::Pickup.index() as u8;
                    let met = if hail { 1.0 - p } else { 1.0 };
                    for &(a, n) in &moves[c] {
                        let v = met * (step + minutes[next + n as usize]);
                        if v < best {
                            best = v;
                            best_a = a;
                        }
                    }
                    let best = best.min(TIMEOUT_MINUTES);
                    moved = moved.max((minutes[here + c] - best).abs());
                    minutes[here + c] = best;
                    action[here + c] = best_a;
                }
            }
            if moved < 1e-3 {
                break;
            }
        }
        Planner {
            city: city.clone(),
            action,
            minutes,
        }
    }

    pub fn action(&self, cell: Cell, t: TimeSlot) -> Action {
        let s = state_index(&self.city, &cell, t) as usize;
        Action::from_index(self.action[s] as usize).expect("a stored action")
    }

    /// The expected minutes to a passenger from `(cell, t)` under the profile model, capped at the timeout.
    pub fn minutes(&self, cell: Cell, t: TimeSlot) -> f32 {
        self.minutes[state_index(&self.city, &cell, t) as usize]
    }
}

impl EvalPolicy for Planner {
    fn name(&self) -> String {
        "planner".into()
    }
    fn act(
        &mut self,
        e: &[usize],
        states: &[(Cell, TimeSlot)],
        rng: &mut ChaCha8Rng,
    ) -> Vec<Action> {
        (&*self).act(e, states, rng)
    }
}

/// A solved plan shared by several users (a plan only reads itself to act).
impl EvalPolicy for &Planner {
    fn name(&self) -> String {
        "planner".into()
    }
    fn act(&mut self, _: &[usize], states: &[(Cell, TimeSlot)], _: &mut ChaCha8Rng) -> Vec<Action> {
        states.iter().map(|&(c, t)| self.action(c, t)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cac_core::city::fixtures::tiny_city;
    use cac_core::city::SLOTS_PER_DAY;
    use cac_core::tables::num_states;

    fn at(city: &City, cell: Cell, t: TimeSlot) -> usize {
        state_index(city, &cell, t) as usize
    }

    #[test]
    fn the_planner_drives_to_a_sure_passenger_waits_out_a_likely_one_and_counts_hails() {
        let city = tiny_city();
        let t = TimeSlot { slot: 100, day: 2 };
        let goal = Cell { row: 0, col: 4 };
        let start = Cell { row: 0, col: 2 };
        // A passenger is sure at the goal when the vehicle can arrive (two steps east), and nowhere else.
        let mut chance = vec![0f32; num_states(&city)];
        chance[at(&city, goal, t.next().next())] = 1.0;
        let plan = Planner::solve(&city, &PickupChance::from_vec(&city, chance.clone()), false);
        // Following the plan (any of the equally short paths) reaches the goal in two moves, then PICKUP.
        let (mut cell, mut now) = (start, t);
        for _ in 0..2 {
            let a = plan.action(cell, now);
            assert_ne!(a, Action::Pickup, "at {cell:?}");
            (cell, now) = cac_core::mdp::transition(&city, cell, now, a).expect("a possible move");
        }
        assert_eq!((cell, plan.action(cell, now)), (goal, Action::Pickup));
        assert!((plan.minutes(start, t) - 10.0).abs() < 1e-4);
        // Where nothing is ever found the value is the timeout.
        let nowhere = Planner::solve(
            &city,
            &PickupChance::from_vec(&city, vec![0.0; chance.len()]),
            false,
        );
        assert_eq!(nowhere.minutes(start, t), TIMEOUT_MINUTES);
        // A chance of one half in the start cell, every slot: PICKUP over and over, 5 minutes expected.
        let mut half = vec![0f32; chance.len()];
        for ti in 0..TIMES_PER_WEEK {
            let slot = TimeSlot {
                slot: ti % SLOTS_PER_DAY,
                day: ti / SLOTS_PER_DAY,
            };
            half[at(&city, start, slot)] = 0.5;
        }
        let plan = Planner::solve(&city, &PickupChance::from_vec(&city, half.clone()), false);
        assert_eq!(plan.action(start, t), Action::Pickup);
        assert!(
            (plan.minutes(start, t) - 5.0).abs() < 1e-3,
            "{}",
            plan.minutes(start, t)
        );
        assert_eq!(plan.action(Cell { row: 0, col: 3 }, t), Action::W);
        // With hails a move, too, finds the cell's passenger: an even chance here now, a sure one a step east.
        let mut hailed = vec![0f32; chance.len()];
        hailed[at(&city, start, t)] = 0.5;
        hailed[at(&city, Cell { row: 0, col: 3 }, t.next())] = 1.0;
        let chance = PickupChance::from_vec(&city, hailed);
        let walk = Planner::solve(&city, &chance, false);
        assert_eq!(walk.action(start, t), Action::E);
        assert!((walk.minutes(start, t) - 5.0).abs() < 1e-4);
        let hail = Planner::solve(&city, &chance, true);
        assert_eq!(hail.action(start, t), Action::E);
        assert!((hail.minutes(start, t) - 2.5).abs() < 1e-4);
        // Never a move into an inaccessible cell (cell 7 of the tiny city is blocked).
        for id in 0..city.num_cells() {
            let c = city.cell_of_id(id);
            if city.is_accessible(c) {
                assert!(city.enter(c, plan.action(c, t)).is_some());
            }
        }
    }
}
