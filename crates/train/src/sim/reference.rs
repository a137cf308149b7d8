//! Two reference policies that bracket a learner: a heuristic any dispatcher could write in an afternoon, and
//! an oracle that knows where the evaluated days' passengers were.
//! - [`Heuristic`]: from the train days' profile only, heads for the cell within a few steps whose historical
//!   pickups at the slot of arrival, discounted by the steps to get there, are highest, and presses PICKUP once
//!   there. It never sees an evaluated day.
//! - [`Oracle`]: the fewest steps (over the MDP's own moves) to any goal of the evaluated days, then PICKUP: a
//!   lower bound on the seeking time any policy can reach in the DataEnv.
use std::collections::HashMap;

use rand_chacha::ChaCha8Rng;

use crate::sim::data_env::{EvalPolicy, GoalLookup, MAX_STEPS};
use cac_core::action::Action;
use cac_core::city::{Cell, City, TimeSlot};
use cac_core::crowding::Claims;
use cac_core::features::TrafficLookup;
use cac_core::mdp;

/// How far (in steps) the heuristic looks, and how much a step away discounts a cell's pickups.
pub const HEURISTIC_RADIUS: i32 = 4;
pub const HEURISTIC_DISCOUNT: f64 = 0.7;

/// Accessible cells reachable from `start` in each number of steps (layer k: first reached after k steps),
/// with the first action on a shortest path to each, within `steps` steps.
fn layers(city: &City, start: Cell, t: TimeSlot, steps: usize) -> Vec<Vec<(Cell, Action)>> {
    let mut first: HashMap<Cell, Action> = HashMap::new();
    first.insert(start, Action::Stay);
    let mut out = vec![vec![(start, Action::Stay)]];
    for k in 0..steps {
        let mut next = Vec::new();
        for &(c, a0) in &out[k] {
            for a in Action::ALL[..8].iter().copied() {
                if let Some((n, _)) = mdp::transition(city, c, t, a) {
                    if let std::collections::hash_map::Entry::Vacant(e) = first.entry(n) {
                        let first_move = if k == 0 { a } else { a0 };
                        e.insert(first_move);
                        next.push((n, first_move));
                    }
                }
            }
        }
        if next.is_empty() {
            break;
        }
        out.push(next);
    }
    out
}

pub struct Heuristic<'a> {
    pub city: &'a City,
    /// The train days' traffic profile (channel 0: mean pickups per day in a (cell, slot, weekday)).
    pub profile: &'a dyn TrafficLookup,
}

impl Heuristic<'_> {
    fn choose(&self, cell: Cell, t: TimeSlot) -> Action {
        self.choose_shared(cell, t, |_| 0).0
    }

    /// The first action toward the best cell and that cell, a cell's discounted pickups shared among
    /// `claims(cell)` other vehicles (`pickups / (1 + claims)`).
    fn choose_shared(
        &self,
        cell: Cell,
        t: TimeSlot,
        claims: impl Fn(Cell) -> u32,
    ) -> (Action, Cell) {
        let mut best = (f64::MIN, Action::Pickup, cell);
        let mut arrival = t;
        for (k, layer) in layers(self.city, cell, t, HEURISTIC_RADIUS as usize)
            .iter()
            .enumerate()
        {
            let weight = HEURISTIC_DISCOUNT.powi(k as i32);
            for &(c, first) in layer {
                let pickups = self
                    .profile
                    .traffic(c, arrival)
                    .map_or(0.0, |v| v[0] as f64);
                let score = weight * pickups / (1 + claims(c)) as f64;
                if score > best.0 {
                    best = (score, if k == 0 { Action::Pickup } else { first }, c);
                }
            }
            arrival = arrival.next();
        }
        (best.1, best.2)
    }
}

/// The heuristic with the fleet's own vacant vehicles in view, as a dispatcher sees them: the vehicles asking
/// together choose one after another, and a cell's discounted pickups are shared among the fleet's vehicles
/// already in it or already sent to it. Only for worlds where the asking vehicles share the streets (the mixed
/// world, the WorldEnv), not the DataEnv's independent episodes. The claims are `cac_core::crowding`'s.
pub struct FleetHeuristic<'a>(pub Heuristic<'a>);

impl EvalPolicy for FleetHeuristic<'_> {
    fn name(&self) -> String {
        "fleet-heuristic".into()
    }
    fn act(&mut self, _: &[usize], states: &[(Cell, TimeSlot)], _: &mut ChaCha8Rng) -> Vec<Action> {
        let mut claims = Claims::of(states.iter().map(|s| s.0));
        states
            .iter()
            .map(|&(c, t)| {
                // A vehicle does not compete with itself for the cell it is in.
                claims.release(c);
                let (action, target) = self.0.choose_shared(c, t, |cell| claims.get(cell));
                claims.claim(target);
                action
            })
            .collect()
    }
}

impl EvalPolicy for Heuristic<'_> {
    fn name(&self) -> String {
        "heuristic".into()
    }
    fn act(&mut self, _: &[usize], states: &[(Cell, TimeSlot)], _: &mut ChaCha8Rng) -> Vec<Action> {
        states.iter().map(|&(c, t)| self.choose(c, t)).collect()
    }
}

pub struct Oracle<'a> {
    pub city: &'a City,
    /// The evaluated days' goals.
    pub goals: &'a dyn GoalLookup,
    /// The remaining plan of each episode, last action first.
    plans: HashMap<usize, Vec<Action>>,
}

impl<'a> Oracle<'a> {
    pub fn new(city: &'a City, goals: &'a dyn GoalLookup) -> Oracle<'a> {
        Oracle {
            city,
            goals,
            plans: HashMap::new(),
        }
    }

    /// The shortest plan to a goal from `(cell, t)`: moves, then PICKUP; STAY until the horizon when none.
    fn plan(&self, cell: Cell, t: TimeSlot) -> Vec<Action> {
        // Breadth first over (cell, time): the cells reachable in k steps grow by one ring each step, and
        // staying is always allowed, so the first k with a reachable goal at t + k is the shortest.
        let mut reach: HashMap<Cell, Option<(Cell, Action)>> = HashMap::new();
        reach.insert(cell, None);
        let mut frontier = vec![cell];
        let mut time = t;
        for k in 0..MAX_STEPS {
            let hit = reach
                .keys()
                .filter(|&&c| self.goals.fare(c, time).is_some())
                .min_by_key(|c| (c.row, c.col));
            if let Some(&goal) = hit {
                return self.path_to(&reach, goal, cell, k);
            }
            let mut next = Vec::new();
            for &c in &frontier {
                for a in Action::ALL[..8].iter().copied() {
                    if let Some(n) = mdp::transition(self.city, c, time, a).map(|s| s.0) {
                        if let std::collections::hash_map::Entry::Vacant(e) = reach.entry(n) {
                            e.insert(Some((c, a)));
                            next.push(n);
                        }
                    }
                }
            }
            frontier = next;
            time = time.next();
        }
        vec![Action::Stay; MAX_STEPS]
    }

    /// The moves from `start` to `goal` (first reached along the parents in `reach`), padded with STAYs to
    /// `k` steps, then PICKUP; returned last action first.
    fn path_to(
        &self,
        reach: &HashMap<Cell, Option<(Cell, Action)>>,
        goal: Cell,
        start: Cell,
        k: usize,
    ) -> Vec<Action> {
        let mut moves = Vec::new();
        let mut c = goal;
        while c != start {
            let (parent, a) = reach[&c].expect("every reached cell but the start has a parent");
            moves.push(a);
            c = parent;
        }
        let mut plan = vec![Action::Pickup];
        plan.extend(std::iter::repeat_n(Action::Stay, k - moves.len()));
        plan.extend(moves);
        plan
    }
}

impl EvalPolicy for Oracle<'_> {
    fn name(&self) -> String {
        "oracle".into()
    }
    fn start(&mut self, _: usize) {
        self.plans.clear();
    }
    fn act(
        &mut self,
        episodes: &[usize],
        states: &[(Cell, TimeSlot)],
        _: &mut ChaCha8Rng,
    ) -> Vec<Action> {
        episodes
            .iter()
            .zip(states)
            .map(|(&e, &(c, t))| {
                if !self.plans.contains_key(&e) {
                    let plan = self.plan(c, t);
                    self.plans.insert(e, plan);
                }
                self.plans
                    .get_mut(&e)
                    .and_then(Vec::pop)
                    .unwrap_or(Action::Stay)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::data_env::DataEnv;
    use cac_core::city::fixtures::tiny_city;
    use cac_core::features::Traffic;
    use rand::SeedableRng;

    const T0: TimeSlot = TimeSlot { slot: 100, day: 1 };

    struct Goal(Cell, TimeSlot);
    impl GoalLookup for Goal {
        fn fare(&self, c: Cell, t: TimeSlot) -> Option<f64> {
            (c == self.0 && t == self.1).then_some(30.0)
        }
    }

    struct Hot(Cell);
    impl TrafficLookup for Hot {
        fn traffic(&self, c: Cell, _: TimeSlot) -> Option<Traffic> {
            Some([if c == self.0 { 2.0 } else { 0.1 }, 0.0, 0.0, 0.0])
        }
    }

    #[test]
    fn oracle_reaches_the_goal_in_the_fewest_steps_and_waits_for_it() {
        let city = tiny_city();
        // Two cells east, three slots later: two moves, a STAY, PICKUP at 15 minutes.
        let goal = Goal(Cell { row: 0, col: 2 }, T0.next().next().next());
        let env = DataEnv {
            city: &city,
            goals: &goal,
        };
        let mut oracle = Oracle::new(&city, &goal);
        let o = env.run(&mut oracle, &[(Cell { row: 0, col: 0 }, T0)], 0, false)[0].outcome;
        assert_eq!((o.seek_minutes, o.fare, o.failure), (15.0, 30.0, None));
        // A goal that is gone before it can be reached: timeout.
        let late = Goal(Cell { row: 0, col: 4 }, T0.next());
        let env = DataEnv {
            city: &city,
            goals: &late,
        };
        let mut oracle = Oracle::new(&city, &late);
        let o = env.run(&mut oracle, &[(Cell { row: 0, col: 0 }, T0)], 0, false)[0].outcome;
        assert!(o.failure.is_some());
    }

    #[test]
    fn the_fleet_heuristic_sends_a_second_vehicle_elsewhere_when_sharing_pays_less() {
        let city = tiny_city();
        let hot = Cell { row: 2, col: 2 };
        let warm = Cell { row: 2, col: 4 };
        struct Two(Cell, Cell);
        impl TrafficLookup for Two {
            fn traffic(&self, c: Cell, _: TimeSlot) -> Option<Traffic> {
                let d = if c == self.0 {
                    4.0
                } else if c == self.1 {
                    3.0
                } else {
                    0.0
                };
                Some([d, 0.0, 0.0, 0.0])
            }
        }
        let profile = Two(hot, warm);
        let t = TimeSlot { slot: 100, day: 0 };
        let at = Cell { row: 2, col: 3 };
        let mut rng = <ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
        let alone = || Heuristic {
            city: &city,
            profile: &profile,
        };
        // Alone, both vehicles head west for the hot cell; as a fleet the second takes the warm one east,
        // since 4 / 2 shared is less than 3.
        let mut plain = alone();
        let both = [(at, t), (at, t)];
        assert_eq!(
            plain.act(&[0, 1], &both, &mut rng),
            vec![Action::W, Action::W]
        );
        let mut fleet = FleetHeuristic(alone());
        assert_eq!(
            fleet.act(&[0, 1], &both, &mut rng),
            vec![Action::W, Action::E]
        );
        // One vehicle alone chooses as the heuristic does.
        assert_eq!(fleet.act(&[0], &both[..1], &mut rng), vec![Action::W]);
    }

    #[test]
    fn heuristic_heads_for_historical_pickups_and_waits_there() {
        let city = tiny_city();
        let hot = Hot(Cell { row: 0, col: 2 });
        let mut h = Heuristic {
            city: &city,
            profile: &hot,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let far = h.act(&[0], &[(Cell { row: 0, col: 0 }, T0)], &mut rng)[0];
        let next = city.enter(Cell { row: 0, col: 0 }, far).unwrap();
        assert_eq!(
            next.col, 1,
            "{far:?} is a first step of a shortest way to (0, 2)"
        );
        let there = h.act(&[0], &[(Cell { row: 0, col: 2 }, T0)], &mut rng);
        assert_eq!(there, vec![Action::Pickup]);
    }
}
