//! The mixed world: the synthetic city's own human drivers (their archetypes, zones, proficiency, patience and
//! shifts from `world.json`) and robotaxis seek side by side on the MDP's grid, under one set of step rules.
//! A share of the drivers is replaced by robotaxis driven by one policy; humans and robotaxis are scored in
//! the same run, so the comparison shares the same passengers, the same crowding and the same clock.
//!
//! The rules, the same for both: one step is one 5-minute slot; a vehicle moves at most one cell per step
//! (into an accessible cell) or stays; a passenger waits `passenger_max_wait_min` in their cell and rides
//! with the first vehicle that takes them in a step, vehicles acting in a random order each step. A robotaxi
//! takes a passenger by choosing PICKUP; a human takes one they notice (the world's `pickup_prob_per_min`)
//! and otherwise drives to spots picked by their own habits (`synth::drivers::choose_target`). A trip lasts
//! its length at the hour's occupied speed, pays the city's fare and ends with a drop-off at the destination,
//! where the next seek begins. Seeks that begin in the measured window are scored; one without a pickup in
//! 60 steps is a timeout (300 minutes) and seeking goes on.
//!
//! The world is also the city's live feed (`cac_core::live`), as the data set's taxis were the trainer's:
//! every pickup, every drop-off and each seeking vehicle's cell at the start of a step (humans and robotaxis
//! alike) is an event of that step's slot, and a live policy reads them from the next step on (the feed
//! begins with the run, so the first hour's windows are partly unknown, as a fresh server's are).
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Exp};

use crate::sim::data_env::{EvalPolicy, FAILURE_PENALTY_MINUTES, MAX_STEPS};
use crate::sim::metrics::{Failure, Outcome};
use crate::sim::world_env::{PassengerCounts, ROAD_DETOUR};
use crate::synth::drivers::{choose_target, zone_cells};
use crate::synth::roads::Roads;
use crate::synth::sim::{poisson, TripSampler};
use crate::synth::world::World;
use cac_core::action::Action;
use cac_core::city::{Cell, City, TimeSlot, SLOT_MINUTES};
use cac_core::live::{Event, EventKind, LiveTally, MAX_WINDOW_SLOTS};
use cac_core::mdp;

/// Steps simulated before the measured window, so positions and queues are those of a running city.
pub const WARMUP_STEPS: u32 = 12;
/// Seeks that begin in this many steps after the warm-up are scored (two hours).
pub const WINDOW_STEPS: u32 = 24;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Mode {
    Off,
    Seeking {
        since: u32,
        target: u32,
        wait_left: u32,
    },
    Occupied {
        until: u32,
        dest: u32,
    },
}

impl Mode {
    /// A seek that begins at `step` in cell `here`, with no spot chosen yet.
    fn seeking(step: u32, here: u32) -> Mode {
        Mode::Seeking {
            since: step,
            target: here,
            wait_left: 0,
        }
    }
}

/// Sees each robotaxi decision and the end of each robotaxi seek of a run: the world's own decision log
/// (`sim::ope` records the seeks a logging policy drove).
pub trait SeekSink {
    /// Robotaxi `vehicle` was told `action` in `(cell, t)`.
    fn decided(&mut self, vehicle: usize, cell: Cell, t: TimeSlot, action: Action);
    /// The seek of `vehicle` ended (see [`SeekEnd`]).
    fn ended(&mut self, vehicle: usize, end: SeekEnd<'_>);
}

/// How a robotaxi's seek ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SeekEnd<'a> {
    /// With a pickup or a failure, in a seek that began in the measured window (it is scored).
    Scored(&'a Outcome),
    /// The same, in a seek that began before the window (not scored).
    Unscored(&'a Outcome),
    /// The vehicle's shift ended while it was seeking.
    ShiftEnded,
}

impl<'a> SeekEnd<'a> {
    fn of(scored: bool, o: &'a Outcome) -> SeekEnd<'a> {
        if scored {
            SeekEnd::Scored(o)
        } else {
            SeekEnd::Unscored(o)
        }
    }

    /// The scored outcome, if the seek is scored.
    pub fn scored(self) -> Option<&'a Outcome> {
        match self {
            SeekEnd::Scored(o) => Some(o),
            _ => None,
        }
    }
}

/// A run whose decisions nobody records.
pub struct Unrecorded;

impl SeekSink for Unrecorded {
    fn decided(&mut self, _: usize, _: Cell, _: TimeSlot, _: Action) {}
    fn ended(&mut self, _: usize, _: SeekEnd<'_>) {}
}

/// The world's live feed: the tally its live policies read, and the events since the policy was last asked
/// (for a policy that keeps its own feed, [`EvalPolicy::observe`]). Slots are the run's steps; each event
/// names the vehicle it is about (the same vehicle is vacant at most once a step).
struct Feed {
    tally: LiveTally,
    since_asked: Vec<Event>,
}

impl Feed {
    fn record(&mut self, kind: EventKind, vehicle: usize, cell: u32, step: i64) {
        let e = Event {
            kind,
            cell,
            slot: step,
            vehicle: vehicle as u64,
            time: 0,
        };
        self.tally.record(&e);
        self.since_asked.push(e);
    }
}

/// The outcomes of one run.
#[derive(Debug, Clone, Default)]
pub struct MixedRun {
    pub humans: Vec<Outcome>,
    pub robotaxis: Vec<Outcome>,
    pub passengers: PassengerCounts,
}

pub struct MixedWorld<'a> {
    city: &'a City,
    world: &'a World,
    roads: Roads,
    trips: TripSampler,
    zones: Vec<Vec<u32>>,
    wait_slots: u32,
    /// Chance that a seeking human notices a waiting passenger in their cell during one step.
    notice: f64,
    /// Robotaxis, too, take a passenger they notice in their cell whatever their policy chose (a hail), as
    /// humans do: the comparison of routing alone, without the policy's blindness to waiting passengers.
    hail: bool,
}

impl<'a> MixedWorld<'a> {
    pub fn new(city: &'a City, world: &'a World) -> MixedWorld<'a> {
        let ticks_per_step = SLOT_MINUTES * 60.0 / world.tick_secs.max(1) as f64;
        MixedWorld {
            city,
            world,
            roads: Roads::new(city),
            trips: TripSampler::new(city, &world.trips),
            zones: world
                .drivers
                .iter()
                .map(|d| zone_cells(city, d.zone_cell, d.zone_radius))
                .collect(),
            wait_slots: ((world.passenger_max_wait_min / SLOT_MINUTES).ceil() as u32).max(1),
            notice: 1.0 - (1.0 - world.pickup_prob_per_min.clamp(0.0, 1.0)).powf(ticks_per_step),
            hail: false,
        }
    }

    /// The same world where robotaxis take hails (see [`MixedWorld`]'s `hail`).
    pub fn with_hail(mut self, hail: bool) -> MixedWorld<'a> {
        self.hail = hail;
        self
    }

    fn on_shift(&self, driver: usize, t: TimeSlot) -> bool {
        let d = &self.world.drivers[driver];
        let minute = t.slot * SLOT_MINUTES as u32;
        d.day_off != t.day
            && minute >= d.shift_start_min
            && minute < d.shift_start_min + d.shift_len_min
    }

    /// One run: each driver is a robotaxi with probability `robotaxi_share`; the window starts at `start`
    /// (after `WARMUP_STEPS` simulated before it).
    pub fn run(
        &self,
        policy: &mut dyn EvalPolicy,
        robotaxi_share: f64,
        start: TimeSlot,
        seed: u64,
    ) -> MixedRun {
        self.run_recorded(policy, robotaxi_share, start, seed, &mut Unrecorded)
    }

    /// [`MixedWorld::run`], with every robotaxi decision and seek end shown to `sink`.
    pub fn run_recorded(
        &self,
        policy: &mut dyn EvalPolicy,
        robotaxi_share: f64,
        start: TimeSlot,
        seed: u64,
        sink: &mut dyn SeekSink,
    ) -> MixedRun {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = self.world.drivers.len();
        let robot: Vec<bool> = (0..n)
            .map(|_| rng.random::<f64>() < robotaxi_share)
            .collect();
        let robots = robot.iter().filter(|&&r| r).count();
        policy.start(n);
        let mut t = start;
        for _ in 0..WARMUP_STEPS {
            t = t.prev();
        }
        let mut mode = vec![Mode::Off; n];
        let mut cell = vec![0u32; n];
        let mut queues: Vec<Vec<u32>> = vec![Vec::new(); self.city.num_cells() as usize];
        let mut out = MixedRun::default();
        let scored = |since: u32| (WARMUP_STEPS..WARMUP_STEPS + WINDOW_STEPS).contains(&since);
        let total = WARMUP_STEPS + WINDOW_STEPS + MAX_STEPS as u32;
        let mut order: Vec<usize> = (0..n).collect();
        let mut feed = Feed {
            tally: LiveTally::new(Some(0)),
            since_asked: Vec::new(),
        };
        for step in 0..total {
            let now = step as i64;
            feed.tally.forget_before(now - MAX_WINDOW_SLOTS);
            let rates = self.world.demand.rates_per_slot(t.slot, t.day);
            let counting = step >= WARMUP_STEPS;
            for (c, q) in queues.iter_mut().enumerate() {
                q.retain(|&leaves| leaves > step);
                let k = poisson(rates[c], &mut rng);
                if counting {
                    out.passengers.arrived += k as u64;
                }
                q.extend(std::iter::repeat_n(step + self.wait_slots, k as usize));
            }
            // Shifts begin and end; trips end with a drop-off and a new seek.
            for i in 0..n {
                let working = self.on_shift(i, t);
                match mode[i] {
                    Mode::Off if working => {
                        let zone = &self.zones[i];
                        cell[i] = if zone.is_empty() {
                            self.world.drivers[i].zone_cell
                        } else {
                            zone[rng.random_range(0..zone.len())]
                        };
                        mode[i] = Mode::seeking(step, cell[i]);
                    }
                    Mode::Seeking { .. } if !working => {
                        if robot[i] {
                            sink.ended(i, SeekEnd::ShiftEnded);
                        }
                        mode[i] = Mode::Off
                    }
                    Mode::Occupied { until, dest } if until <= step => {
                        cell[i] = dest;
                        feed.record(EventKind::Dropoff, i, dest, now);
                        mode[i] = if working {
                            Mode::seeking(step, dest)
                        } else {
                            Mode::Off
                        };
                    }
                    _ => {}
                }
            }
            // Seeks past the horizon time out and begin again where the vehicle is.
            for i in 0..n {
                if let Mode::Seeking { since, .. } = mode[i] {
                    if step - since >= MAX_STEPS as u32 {
                        let o = Outcome {
                            seek_minutes: MAX_STEPS as f64 * SLOT_MINUTES,
                            fare: 0.0,
                            failure: Some(Failure::Timeout),
                        };
                        if robot[i] {
                            sink.ended(i, SeekEnd::of(scored(since), &o));
                        }
                        if scored(since) {
                            if robot[i] {
                                &mut out.robotaxis
                            } else {
                                &mut out.humans
                            }
                            .push(o);
                        }
                        mode[i] = Mode::seeking(step, cell[i]);
                    }
                }
            }
            for i in 0..n {
                if matches!(mode[i], Mode::Seeking { .. }) {
                    feed.record(EventKind::Vacant, i, cell[i], now);
                }
            }
            // The robotaxis' moves, in one batch.
            let asking: Vec<usize> = (0..n)
                .filter(|&i| robot[i] && matches!(mode[i], Mode::Seeking { .. }))
                .collect();
            let states: Vec<(Cell, TimeSlot)> = asking
                .iter()
                .map(|&i| (self.city.cell_of_id(cell[i]), t))
                .collect();
            let mut action = vec![Action::Stay; n];
            if robots > 0 && !asking.is_empty() {
                let clock = vec![now; asking.len()];
                policy.observe(&feed.since_asked);
                feed.since_asked.clear();
                let told = policy.act_live(
                    &asking,
                    &states,
                    &feed.tally.view(self.city),
                    &clock,
                    &mut rng,
                );
                for ((&i, a), &(c, _)) in asking.iter().zip(told).zip(&states) {
                    action[i] = a;
                    sink.decided(i, c, t, a);
                }
            }
            order.shuffle(&mut rng);
            for &i in &order {
                let Mode::Seeking {
                    since,
                    target,
                    wait_left,
                } = mode[i]
                else {
                    continue;
                };
                let here = cell[i];
                let takes = if robot[i] {
                    action[i] == Action::Pickup || (self.hail && rng.random::<f64>() < self.notice)
                } else {
                    rng.random::<f64>() < self.notice
                };
                if takes && queues[here as usize].pop().is_some() {
                    feed.record(EventKind::Pickup, i, here, now);
                    let (trip, o) = self.trip(here, step, since, t, &mut rng);
                    if robot[i] {
                        sink.ended(i, SeekEnd::of(scored(since), &o));
                    }
                    if scored(since) {
                        if robot[i] {
                            &mut out.robotaxis
                        } else {
                            &mut out.humans
                        }
                        .push(o);
                        if counting {
                            *if robot[i] {
                                &mut out.passengers.taken_by_robotaxis
                            } else {
                                &mut out.passengers.taken_by_humans
                            } += 1;
                        }
                    }
                    mode[i] = trip;
                    continue;
                }
                if robot[i] {
                    match mdp::transition(self.city, self.city.cell_of_id(here), t, action[i]) {
                        Some((c, _)) => cell[i] = self.city.cell_id(c),
                        None => {
                            // Into an inaccessible cell: the seek fails with the penalty, the vehicle stays.
                            let o = Outcome {
                                seek_minutes: (step - since) as f64 * SLOT_MINUTES
                                    + SLOT_MINUTES
                                    + FAILURE_PENALTY_MINUTES,
                                fare: 0.0,
                                failure: Some(Failure::Inaccessible),
                            };
                            sink.ended(i, SeekEnd::of(scored(since), &o));
                            if scored(since) {
                                out.robotaxis.push(o);
                            }
                            mode[i] = Mode::seeking(step + 1, here);
                        }
                    }
                } else {
                    mode[i] = self.human_move(
                        i, here, since, target, wait_left, &rates, &mut cell, &mut rng,
                    );
                }
            }
            if robots == 0 {
                feed.since_asked.clear(); // nobody to show them to
            }
            t = t.next();
        }
        out
    }

    /// A human who found nobody: waits at the chosen spot while patient, else picks the next spot by habit
    /// and drives one cell towards it.
    #[allow(clippy::too_many_arguments)]
    fn human_move(
        &self,
        i: usize,
        here: u32,
        since: u32,
        mut target: u32,
        mut wait_left: u32,
        rates: &[f64],
        cell: &mut [u32],
        rng: &mut ChaCha8Rng,
    ) -> Mode {
        let driver = &self.world.drivers[i];
        if here == target {
            if wait_left > 0 {
                wait_left -= 1;
            } else {
                target = choose_target(self.city, driver, &self.zones[i], here, rates, rng);
                let patience =
                    Exp::new(1.0 / driver.patience_min.max(0.1)).expect("valid patience");
                wait_left = (patience.sample(rng) / SLOT_MINUTES).round() as u32;
            }
        }
        if here != target {
            if let Some(next) = self.roads.next_hop(self.city, here, target) {
                cell[i] = next;
            }
        }
        Mode::Seeking {
            since,
            target,
            wait_left,
        }
    }

    /// A pickup in `here` at `step`: the trip it starts and the seek's outcome.
    fn trip(
        &self,
        here: u32,
        step: u32,
        since: u32,
        t: TimeSlot,
        rng: &mut ChaCha8Rng,
    ) -> (Mode, Outcome) {
        let dest = self.trips.sample(here, rng);
        let km = City::distance_km(
            self.city.cell_center(self.city.cell_of_id(here)),
            self.city.cell_center(self.city.cell_of_id(dest)),
        ) * ROAD_DETOUR;
        let kmh = self.world.speeds.occupied_kmh[t.hour() as usize % 24].max(1.0);
        let steps = ((km / kmh * 60.0 / SLOT_MINUTES).ceil() as u32).max(1);
        let outcome = Outcome {
            seek_minutes: (step - since) as f64 * SLOT_MINUTES,
            fare: self.city.fare.fare(km, t.hour()),
            failure: None,
        };
        (
            Mode::Occupied {
                until: step + steps,
                dest,
            },
            outcome,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::metrics::Metrics;
    use crate::sim::testing::{tiny_world, Constant};

    #[test]
    fn humans_and_robotaxis_share_one_world() {
        let (preset, world) = tiny_world(40);
        let env = MixedWorld::new(&preset.city, &world);
        let start = TimeSlot { slot: 120, day: 2 };
        let humans_only = env.run(&mut Constant(Action::Pickup), 0.0, start, 1);
        assert!(humans_only.robotaxis.is_empty());
        assert!(
            humans_only.humans.len() > 20,
            "{}",
            humans_only.humans.len()
        );
        let m = Metrics::of(&humans_only.humans);
        assert!(m.success_rate > 0.5, "{m:?}");
        let p = humans_only.passengers;
        assert!(
            p.taken_by_humans > 0 && p.taken_by_humans <= p.arrived,
            "{p:?}"
        );
        let mixed = env.run(&mut Constant(Action::Pickup), 0.5, start, 1);
        assert!(!mixed.robotaxis.is_empty() && !mixed.humans.is_empty());
        assert!(mixed.passengers.taken_by_robotaxis > 0);
        // Deterministic for a seed.
        let again = env.run(&mut Constant(Action::Pickup), 0.5, start, 1);
        assert_eq!(again.robotaxis, mixed.robotaxis);
        assert_eq!(again.humans, mixed.humans);
        // Robotaxis that never choose PICKUP take passengers only when they take hails.
        let blind = env.run(&mut Constant(Action::Stay), 0.5, start, 1);
        assert_eq!(blind.passengers.taken_by_robotaxis, 0);
        let hailed = MixedWorld::new(&preset.city, &world).with_hail(true);
        let seen = hailed.run(&mut Constant(Action::Stay), 0.5, start, 1);
        assert!(
            seen.passengers.taken_by_robotaxis > 0,
            "{:?}",
            seen.passengers
        );
    }

    /// Sums what the live feed shows at the asking robotaxis' cells.
    struct Spy {
        city: City,
        seen: cac_core::live::SlotCounts,
        calls: usize,
        uncovered_at_start: bool,
    }

    impl EvalPolicy for Spy {
        fn name(&self) -> String {
            "spy".into()
        }
        fn act(
            &mut self,
            _: &[usize],
            states: &[(Cell, TimeSlot)],
            _: &mut ChaCha8Rng,
        ) -> Vec<Action> {
            vec![Action::Stay; states.len()]
        }
        fn act_live(
            &mut self,
            episodes: &[usize],
            states: &[(Cell, TimeSlot)],
            live: &dyn cac_core::live::LiveLookup,
            now: &[i64],
            rng: &mut ChaCha8Rng,
        ) -> Vec<Action> {
            if self.calls == 0 {
                self.uncovered_at_start = cac_core::live::coverage(live, now[0]) == [0.0, 0.0];
            }
            self.calls += 1;
            for (&(cell, _), &t) in states.iter().zip(now) {
                // Every cell around the vehicle, so that pickups and drop-offs nearby show too.
                for dr in -2..=2 {
                    for dc in -2..=2 {
                        let Some(c) = self.city.offset(cell, dr, dc) else {
                            continue;
                        };
                        let w = cac_core::live::windows(live, c, t);
                        self.seen.pickups += w.pickups[1] as u32;
                        self.seen.dropoffs += w.dropoffs[1] as u32;
                        self.seen.vacant += w.supply as u32;
                    }
                }
                assert_eq!(
                    live.counts(cell, t + 1),
                    Default::default(),
                    "nothing of the future"
                );
            }
            self.act(episodes, states, rng)
        }
    }

    #[test]
    fn the_world_is_the_live_feed_of_its_own_pickups_drop_offs_and_vacant_vehicles() {
        let (preset, world) = tiny_world(40);
        let env = MixedWorld::new(&preset.city, &world).with_hail(true);
        let mut spy = Spy {
            city: preset.city.clone(),
            seen: Default::default(),
            calls: 0,
            uncovered_at_start: false,
        };
        env.run(&mut spy, 0.5, TimeSlot { slot: 120, day: 2 }, 1);
        assert!(spy.calls > 0 && spy.uncovered_at_start);
        let s = spy.seen;
        assert!(s.pickups > 0 && s.dropoffs > 0 && s.vacant > 0, "{s:?}");
    }
}
