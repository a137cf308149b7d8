//! WorldEnv: the synthetic city's ground truth (`world.json`) as a stochastic, shared world. Passengers appear
//! by the world's Poisson demand per (cell, slot), wait a limited time and ride with one taxi only; a fleet of
//! robotaxis driven by one policy seeks among them at once, so policies that send every vehicle to the same
//! goal congest it. The human drivers of the world compete as a hazard: each waiting passenger is taken by a
//! human with the probability per slot that leaves `1 - human_share` of passengers to the robotaxis over a full
//! wait, the share of passengers the world's simulated humans served.
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::action::Action;
use crate::city::{Cell, City, TimeSlot, SLOT_MINUTES};
use crate::sim::data_env::{EvalPolicy, FAILURE_PENALTY_MINUTES, MAX_STEPS};
use crate::sim::metrics::{Failure, Outcome};
use crate::synth::sim::{poisson, TripSampler};
use crate::synth::world::World;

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
                queue.retain(|&leaves| leaves > step && rng.random::<f64>() >= self.human_take);
                let arrivals = poisson(rates[c], &mut rng);
                queue.extend(std::iter::repeat_n(
                    step + self.wait_slots,
                    arrivals as usize,
                ));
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
                    let dest = self.city.cell_of_id(self.trips.sample(id as u32, &mut rng));
                    let km =
                        City::distance_km(self.city.cell_center(cell), self.city.cell_center(dest))
                            * 1.3;
                    done[i] = Some(Outcome {
                        seek_minutes: elapsed,
                        fare: self.city.fare.fare(km, t.hour()),
                        failure: None,
                    });
                    continue;
                }
                match if a.is_move() {
                    self.city.enter(cell, a)
                } else {
                    Some(cell)
                } {
                    Some(c) => pos[i] = c,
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
        done.into_iter().map(|o| o.unwrap_or(timeout)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Everyone picks up in place from the same cell: with one vehicle a passenger usually comes soon, while a
    /// crowd in one cell must share the same arrivals, so the average wait grows with the crowd.
    struct AlwaysPickup;
    impl EvalPolicy for AlwaysPickup {
        fn name(&self) -> String {
            "pickup".into()
        }
        fn act(
            &mut self,
            _: &[usize],
            states: &[(Cell, TimeSlot)],
            _: &mut ChaCha8Rng,
        ) -> Vec<Action> {
            vec![Action::Pickup; states.len()]
        }
    }

    #[test]
    fn one_passenger_one_taxi_so_crowds_wait_longer() {
        let preset = crate::synth::preset::tiny();
        let cfg = crate::synth::world::WorldConfig {
            preset: "tiny".into(),
            seed: 1,
            drivers: 30,
            days: 1,
            sample_secs: 30,
            defect_rate: 0.0,
            passengers_per_driver_day: 24.0,
        };
        let world = crate::synth::world::build(&preset, &cfg);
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
                .flat_map(|seed| env.run(&mut AlwaysPickup, &vec![cell; n], t0, seed))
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
            env.run(&mut AlwaysPickup, &[cell; 5], t0, 3),
            env.run(&mut AlwaysPickup, &[cell; 5], t0, 3)
        );
    }
}
