//! WorldEnv: the synthetic city's ground truth (`world.json`) as a stochastic, shared world. Passengers appear
//! by the world's Poisson demand per (cell, slot), wait a limited time and ride with one taxi only; a fleet of
//! robotaxis driven by one policy seeks among them at once, so policies that send every vehicle to the same
//! goal congest it. The human drivers of the world compete as a hazard: in every slot a passenger waits,
//! their arrival slot included, a human takes them with the probability that leaves `1 - human_share` of
//! passengers untaken over a full wait, the share of passengers the world's simulated humans served. Humans
//! claim first within a slot, so a robotaxi has no slot of sole access to a new passenger.
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::sim::data_env::{EvalPolicy, FAILURE_PENALTY_MINUTES, MAX_STEPS};
use crate::sim::metrics::{Failure, Outcome};
use crate::synth::sim::{poisson, TripSampler};
use crate::synth::world::World;
use cac_core::action::Action;
use cac_core::city::{Cell, City, TimeSlot, SLOT_MINUTES};
use cac_core::mdp;

/// Road distance over straight-line distance between two cell centres, for a trip's fare.
pub const ROAD_DETOUR: f64 = 1.3;

/// What became of the passengers of one run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PassengerCounts {
    pub arrived: u64,
    pub taken_by_humans: u64,
    pub taken_by_robotaxis: u64,
}

pub struct WorldEnv<'a> {
    city: &'a City,
    world: &'a World,
    trips: TripSampler,
    /// Chance per slot that a human takes a given waiting passenger.
    human_take: f64,
    wait_slots: u32,
}

impl<'a> WorldEnv<'a> {
    pub fn new(city: &'a City, world: &'a World, human_share: f64) -> WorldEnv<'a> {
        let wait_slots = ((world.passenger_max_wait_min / SLOT_MINUTES).ceil() as u32).max(1);
        let human_take = 1.0 - (1.0 - human_share.clamp(0.0, 0.999)).powf(1.0 / wait_slots as f64);
        WorldEnv {
            city,
            world,
            trips: TripSampler::new(city, &world.trips),
            human_take,
            wait_slots,
        }
    }

    /// One seeking episode per robotaxi, all starting together at `t0` from `cells`; returns each outcome.
    pub fn run(
        &self,
        policy: &mut dyn EvalPolicy,
        cells: &[Cell],
        t0: TimeSlot,
        seed: u64,
    ) -> Vec<Outcome> {
        self.run_counted(policy, cells, t0, seed).0
    }

    /// [`WorldEnv::run`], with what became of the passengers.
    pub fn run_counted(
        &self,
        policy: &mut dyn EvalPolicy,
        cells: &[Cell],
        t0: TimeSlot,
        seed: u64,
    ) -> (Vec<Outcome>, PassengerCounts) {
        let mut counts = PassengerCounts::default();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        policy.start(cells.len());
        let n_cells = self.city.num_cells() as usize;
        // Waiting passengers per cell, as the slot each one leaves at.
        let mut waiting: Vec<Vec<u32>> = vec![Vec::new(); n_cells];
        let mut pos: Vec<Cell> = cells.to_vec();
        let mut done: Vec<Option<Outcome>> = vec![None; cells.len()];
        let mut t = t0;
        for step in 0..MAX_STEPS as u32 {
            let rates = self.world.demand.rates_per_slot(t.slot, t.day);
            for (c, queue) in waiting.iter_mut().enumerate() {
                queue.retain(|&leaves| leaves > step);
                let arrivals = poisson(rates[c], &mut rng);
                counts.arrived += arrivals as u64;
                queue.extend(std::iter::repeat_n(
                    step + self.wait_slots,
                    arrivals as usize,
                ));
                let before = queue.len();
                queue.retain(|_| rng.random::<f64>() >= self.human_take);
                counts.taken_by_humans += (before - queue.len()) as u64;
            }
            let live: Vec<usize> = (0..cells.len()).filter(|&i| done[i].is_none()).collect();
            if live.is_empty() {
                break;
            }
            let states: Vec<(Cell, TimeSlot)> = live.iter().map(|&i| (pos[i], t)).collect();
            let actions = policy.act(&live, &states, &mut rng);
            // Who asks first is random, so no vehicle index is favoured when two compete for one passenger.
            let mut order: Vec<(usize, Action)> = live.into_iter().zip(actions).collect();
            order.shuffle(&mut rng);
            let elapsed = step as f64 * SLOT_MINUTES;
            for (i, a) in order {
                let cell = pos[i];
                let id = self.city.cell_id(cell) as usize;
                if a == Action::Pickup && waiting[id].pop().is_some() {
                    counts.taken_by_robotaxis += 1;
                    let dest = self.city.cell_of_id(self.trips.sample(id as u32, &mut rng));
                    let km =
                        City::distance_km(self.city.cell_center(cell), self.city.cell_center(dest))
                            * ROAD_DETOUR;
                    done[i] = Some(Outcome {
                        seek_minutes: elapsed,
                        fare: self.city.fare.fare(km, t.hour()),
                        failure: None,
                    });
                    continue;
                }
                match mdp::transition(self.city, cell, t, a) {
                    Some((c, _)) => pos[i] = c,
                    None => {
                        let minutes = elapsed + SLOT_MINUTES + FAILURE_PENALTY_MINUTES;
                        done[i] = Some(Outcome {
                            seek_minutes: minutes,
                            fare: 0.0,
                            failure: Some(Failure::Inaccessible),
                        });
                    }
                }
            }
            t = t.next();
        }
        let timeout = Outcome {
            seek_minutes: MAX_STEPS as f64 * SLOT_MINUTES,
            fare: 0.0,
            failure: Some(Failure::Timeout),
        };
        let outcomes = done.into_iter().map(|o| o.unwrap_or(timeout)).collect();
        (outcomes, counts)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::testing::{tiny_world, Constant};

    #[test]
    fn the_realised_human_share_is_the_target() {
        let (preset, world) = tiny_world(30);
        let city = &preset.city;
        let cell = city.accessible_cells().next().unwrap();
        for target in [0.3, 0.76, 0.9] {
            let env = WorldEnv::new(city, &world, target);
            let mut total = PassengerCounts::default();
            for seed in 0..40 {
                let t0 = TimeSlot { slot: 96, day: 0 };
                let (_, c) = env.run_counted(&mut Constant(Action::Stay), &[cell], t0, seed);
                total.arrived += c.arrived;
                total.taken_by_humans += c.taken_by_humans;
            }
            assert!(total.arrived > 2_000, "{total:?}");
            // Passengers still waiting at the end have not had their full wait: a small bias downwards.
            let realised = total.taken_by_humans as f64 / total.arrived as f64;
            assert!(
                (realised - target).abs() < 0.02,
                "target {target}, realised {realised:.3} ({total:?})"
            );
        }
    }

    /// Everyone picks up in place from the same cell: with one vehicle a passenger usually comes soon, while a
    /// crowd in one cell must share the same arrivals, so the average wait grows with the crowd.
    #[test]
    fn one_passenger_one_taxi_so_crowds_wait_longer() {
        let (preset, world) = tiny_world(30);
        let city = &preset.city;
        let env = WorldEnv::new(city, &world, 0.0);
        let rates = world.demand.rates_per_slot(96, 0);
        let busiest = (0..rates.len())
            .max_by(|&a, &b| rates[a].total_cmp(&rates[b]))
            .unwrap();
        let cell = city.cell_of_id(busiest as u32);
        let t0 = TimeSlot { slot: 96, day: 0 };
        let mean = |n: usize| {
            let o: Vec<Outcome> = (0..20)
                .flat_map(|seed| env.run(&mut Constant(Action::Pickup), &vec![cell; n], t0, seed))
                .collect();
            crate::sim::metrics::Metrics::of(&o)
        };
        let (one, crowd) = (mean(1), mean(40));
        assert!(
            crowd.avg_seek_minutes > one.avg_seek_minutes + 5.0,
            "1: {one:?}\n40: {crowd:?}"
        );
        assert!(crowd.failed_timeout > one.failed_timeout);
        // Deterministic for a seed.
        assert_eq!(
            env.run(&mut Constant(Action::Pickup), &[cell; 5], t0, 3),
            env.run(&mut Constant(Action::Pickup), &[cell; 5], t0, 3)
        );
    }
}
