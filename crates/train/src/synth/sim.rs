//! The time-stepped simulation of one day: passengers arrive per cell and slot, wait a limited time and are
//! taken by the first seeking taxi that notices them; taxis seek, pick up, drive occupied to the destination,
//! drop off and seek again. GPS rows are sampled along the piecewise-linear paths.
use std::collections::{BTreeMap, HashMap, VecDeque};

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Exp, Normal, Poisson};
use rayon::prelude::*;

use super::drivers::{choose_target, zone_cells, Archetype};
use super::roads::Roads;
use super::world::{TripModel, World};
use cac_core::city::{City, PoiKind};

/// One GPS fix before defects are injected.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GpsRow {
    pub ts: i64,
    pub lat: f64,
    pub lng: f64,
    pub occupied: bool,
}

/// Ground-truth outcomes of the simulated humans (mergeable across days).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SimStats {
    pub pickups: u64,
    pub seek_minutes_sum: f64,
    pub fare_sum: f64,
    pub trip_km_sum: f64,
    /// Pickups by the POI kind of their cell ("other" elsewhere).
    pub pickups_by_kind: BTreeMap<String, u64>,
    /// Seeking stretches cut off by the end of a shift.
    pub unfinished_seeks: u64,
    pub passengers: u64,
}

impl SimStats {
    pub fn merge(&mut self, o: &SimStats) {
        self.pickups += o.pickups;
        self.seek_minutes_sum += o.seek_minutes_sum;
        self.fare_sum += o.fare_sum;
        self.trip_km_sum += o.trip_km_sum;
        for (k, v) in &o.pickups_by_kind {
            *self.pickups_by_kind.entry(k.clone()).or_default() += v;
        }
        self.unfinished_seeks += o.unfinished_seeks;
        self.passengers += o.passengers;
    }
}

pub struct DayOutput {
    /// (driver index, that driver's rows in time order) for every driver who worked.
    pub rows: Vec<(usize, Vec<GpsRow>)>,
    pub stats: SimStats,
}

/// Destination sampling by the gravity model, one cumulative table per open origin.
pub(crate) struct TripSampler {
    open: Vec<u32>,
    index: Vec<u32>,
    cdf: Vec<f32>,
}

impl TripSampler {
    pub(crate) fn new(city: &City, trips: &TripModel) -> TripSampler {
        let open: Vec<u32> = (0..city.num_cells())
            .filter(|&i| city.is_accessible(city.cell_of_id(i)))
            .collect();
        let mut index = vec![u32::MAX; city.num_cells() as usize];
        for (k, &c) in open.iter().enumerate() {
            index[c as usize] = k as u32;
        }
        let n = open.len();
        let mut cdf = vec![0f32; n * n];
        cdf.par_chunks_mut(n).zip(&open).for_each(|(row, &o)| {
            let scale = if trips.airport_cells.contains(&o) {
                trips.airport_distance_scale_km
            } else {
                trips.distance_scale_km
            };
            let oc = city.cell_center(city.cell_of_id(o));
            let mut acc = 0f64;
            for (slot, &j) in row.iter_mut().zip(&open) {
                let d = City::distance_km(oc, city.cell_center(city.cell_of_id(j)));
                // Trips inside the origin cell are rare: people walk.
                let near = if j == o { 0.3 } else { 1.0 };
                acc += trips.attract[j as usize] * (-d / scale).exp() * near;
                *slot = acc as f32;
            }
            let total = acc.max(1e-12) as f32;
            row.iter_mut().for_each(|v| *v /= total);
        });
        TripSampler { open, index, cdf }
    }

    pub(crate) fn sample(&self, origin: u32, rng: &mut impl Rng) -> u32 {
        let n = self.open.len();
        let k = self.index[origin as usize] as usize;
        let row = &self.cdf[k * n..(k + 1) * n];
        let u: f32 = rng.random();
        let j = row.partition_point(|&v| v < u).min(n - 1);
        self.open[j]
    }
}

/// Shared, read-only inputs of every day's simulation.
pub struct Sim<'a> {
    city: &'a City,
    world: &'a World,
    roads: Roads,
    trips: TripSampler,
    zones: Vec<Vec<u32>>,
    poi_kind: HashMap<u32, PoiKind>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Mode {
    Off,
    Seeking { since: u32, wait_left: u32 },
    Occupied { dest: u32, km: f64, hour: u32 },
}

struct Taxi {
    cell: u32,
    to: Option<u32>,
    progress: f64,
    seg: f64,
    goal: u32,
    mode: Mode,
    done: bool,
    rows: Vec<GpsRow>,
}

impl Taxi {
    fn position(&self, city: &City) -> (f64, f64) {
        let a = city.cell_center(city.cell_of_id(self.cell));
        match self.to {
            Some(to) if self.seg > 0.0 => {
                let b = city.cell_center(city.cell_of_id(to));
                let f = self.progress / self.seg;
                (a.0 + (b.0 - a.0) * f, a.1 + (b.1 - a.1) * f)
            }
            _ => a,
        }
    }

    /// The cell the taxi is in: past the middle of a move it is in the next one.
    fn current_cell(&self) -> u32 {
        match self.to {
            Some(to) if self.progress * 2.0 >= self.seg => to,
            _ => self.cell,
        }
    }

    fn at_goal(&self) -> bool {
        self.to.is_none() && self.cell == self.goal
    }

    /// Moves up to `budget` km along the route to `goal`; returns the distance moved.
    fn advance(&mut self, city: &City, roads: &Roads, budget: f64) -> f64 {
        let mut left = budget;
        let mut moved = 0.0;
        while left > 1e-9 {
            if self.to.is_none() {
                if self.cell == self.goal {
                    break;
                }
                let Some(next) = roads.next_hop(city, self.cell, self.goal) else {
                    break;
                };
                self.to = Some(next);
                self.seg = City::distance_km(
                    city.cell_center(city.cell_of_id(self.cell)),
                    city.cell_center(city.cell_of_id(next)),
                );
                self.progress = 0.0;
            }
            let step = left.min(self.seg - self.progress);
            self.progress += step;
            left -= step;
            moved += step;
            if self.progress >= self.seg - 1e-9 {
                self.cell = self.to.take().expect("moving");
                self.progress = 0.0;
            }
        }
        moved
    }
}

pub(crate) fn poisson(rate: f64, rng: &mut impl Rng) -> u32 {
    if rate <= 0.0 {
        return 0;
    }
    if rate < 20.0 {
        // Knuth: cheap for the small per-cell rates that dominate.
        let limit = (-rate).exp();
        let mut p: f64 = rng.random();
        let mut k = 0;
        while p > limit {
            p *= rng.random::<f64>();
            k += 1;
        }
        return k;
    }
    Poisson::new(rate).map_or(0, |d| d.sample(rng) as u32)
}

fn kind_name(kind: Option<&PoiKind>) -> String {
    kind.map_or("other".to_string(), |k| {
        serde_json::to_value(k)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_default()
    })
}

impl<'a> Sim<'a> {
    pub fn new(city: &'a City, world: &'a World) -> Sim<'a> {
        let zones = world
            .drivers
            .iter()
            .map(|d| zone_cells(city, d.zone_cell, d.zone_radius))
            .collect();
        let mut poi_kind = HashMap::new();
        for p in &world.pois {
            poi_kind.entry(p.cell).or_insert(p.kind);
        }
        Sim {
            city,
            world,
            roads: Roads::new(city),
            trips: TripSampler::new(city, &world.trips),
            zones,
            poi_kind,
        }
    }

    fn rng(&self, day: u32) -> ChaCha8Rng {
        let mut rng = ChaCha8Rng::seed_from_u64(self.world.seed);
        rng.set_stream(1 + day as u64);
        rng
    }

    /// Simulates simulated day `d` (0-based from `world.start_date`); deterministic for (seed, d).
    pub fn run_day(&self, d: u32) -> DayOutput {
        let (city, world) = (self.city, self.world);
        let mut rng = self.rng(d);
        let weekday = world.weekday(d);
        let day_start = world.day_start_unix(city, d);
        let tick_min = world.tick_secs as f64 / 60.0;
        let ticks = (24.0 * 60.0 / tick_min) as u32;
        let ticks_per_slot = (5.0 / tick_min).round().max(1.0) as u32;
        let max_wait = (world.passenger_max_wait_min / tick_min).round() as u32;
        let sample = world.gps.sample_secs.max(1) as i64;
        let noise = Normal::new(0.0, world.gps.noise_m.max(0.0)).expect("valid noise");

        let drivers = &world.drivers;
        let mut taxis: Vec<Taxi> = drivers
            .iter()
            .map(|dr| Taxi {
                cell: dr.zone_cell,
                to: None,
                progress: 0.0,
                seg: 0.0,
                goal: dr.zone_cell,
                mode: Mode::Off,
                done: dr.day_off == weekday,
                rows: Vec::new(),
            })
            .collect();
        let phases: Vec<i64> = drivers
            .iter()
            .map(|_| rng.random_range(0..sample))
            .collect();
        let patience: Vec<Exp<f64>> = drivers
            .iter()
            .map(|dr| Exp::new(1.0 / dr.patience_min.max(0.1)).expect("valid patience"))
            .collect();
        let mut queues: Vec<VecDeque<(u32, u32)>> =
            vec![VecDeque::new(); city.num_cells() as usize];
        let mut rates = Vec::new();
        let mut order: Vec<usize> = (0..taxis.len()).collect();
        let mut stats = SimStats::default();

        for t in 0..ticks {
            if t % ticks_per_slot == 0 {
                let slot = t / ticks_per_slot;
                rates = world.demand.rates_per_slot(slot, weekday);
                for (cell, &rate) in rates.iter().enumerate() {
                    let n = poisson(rate, &mut rng);
                    if n == 0 {
                        continue;
                    }
                    let mut arrivals: Vec<u32> = (0..n)
                        .map(|_| t + rng.random_range(0..ticks_per_slot))
                        .collect();
                    arrivals.sort_unstable();
                    queues[cell].extend(arrivals.into_iter().map(|a| (a, a + max_wait)));
                    stats.passengers += n as u64;
                }
            }
            let hour = ((t as f64 * tick_min) / 60.0) as u32;
            let occupied_km = world.speeds.occupied_kmh[hour as usize % 24] * tick_min / 60.0;
            let seeking_km = occupied_km * world.speeds.seeking_factor;
            order.shuffle(&mut rng);
            for &i in &order {
                let dr = &drivers[i];
                let taxi = &mut taxis[i];
                let minute = (t as f64 * tick_min) as u32;
                if taxi.done {
                    continue;
                }
                if taxi.mode == Mode::Off {
                    if minute < dr.shift_start_min {
                        continue;
                    }
                    let zone = &self.zones[i];
                    taxi.cell = if dr.archetype == Archetype::Home || zone.is_empty() {
                        dr.zone_cell
                    } else {
                        zone[rng.random_range(0..zone.len())]
                    };
                    taxi.goal = taxi.cell;
                    taxi.mode = Mode::Seeking {
                        since: t,
                        wait_left: 0,
                    };
                }
                let shift_over = minute >= dr.shift_start_min + dr.shift_len_min;
                let before = taxi.mode;
                let p0 = taxi.position(city);
                match taxi.mode {
                    Mode::Off => unreachable!("started above"),
                    Mode::Seeking { since, wait_left } => {
                        if shift_over {
                            stats.unfinished_seeks += 1;
                            taxi.mode = Mode::Off;
                            taxi.done = true;
                            continue;
                        }
                        let here = taxi.current_cell();
                        let queue = &mut queues[here as usize];
                        while queue.front().is_some_and(|p| p.1 <= t) {
                            queue.pop_front();
                        }
                        // Not in the first tick of a seek: a drop-off and the next pickup are never one fix apart.
                        let can_pick = t > since;
                        if can_pick
                            && queue.front().is_some_and(|p| p.0 <= t)
                            && rng.random::<f64>() < world.pickup_prob_per_min
                        {
                            queue.pop_front();
                            let dest = self.trips.sample(here, &mut rng);
                            stats.pickups += 1;
                            stats.seek_minutes_sum += (t - since) as f64 * tick_min;
                            *stats
                                .pickups_by_kind
                                .entry(kind_name(self.poi_kind.get(&here)))
                                .or_default() += 1;
                            taxi.goal = dest;
                            taxi.mode = Mode::Occupied {
                                dest,
                                km: 0.0,
                                hour,
                            };
                        } else if taxi.at_goal() && wait_left > 0 {
                            taxi.mode = Mode::Seeking {
                                since,
                                wait_left: wait_left - 1,
                            };
                        } else {
                            if taxi.at_goal() {
                                taxi.goal =
                                    choose_target(city, dr, &self.zones[i], here, &rates, &mut rng);
                                let wait = patience[i].sample(&mut rng) / tick_min;
                                taxi.mode = Mode::Seeking {
                                    since,
                                    wait_left: wait.round() as u32,
                                };
                            }
                            taxi.advance(city, &self.roads, seeking_km);
                        }
                    }
                    Mode::Occupied { .. } => {}
                }
                if let Mode::Occupied { dest, km, hour } = taxi.mode {
                    let km = km + taxi.advance(city, &self.roads, occupied_km);
                    taxi.mode = Mode::Occupied { dest, km, hour };
                    if taxi.at_goal() {
                        stats.fare_sum += world.fare.fare(km, hour);
                        stats.trip_km_sum += km;
                        let here = taxi.cell;
                        taxi.goal = choose_target(city, dr, &self.zones[i], here, &rates, &mut rng);
                        taxi.mode = Mode::Seeking {
                            since: t + 1,
                            wait_left: 0,
                        };
                    }
                }
                let p1 = taxi.position(city);
                let occupied = matches!(before, Mode::Occupied { .. })
                    || matches!(taxi.mode, Mode::Occupied { .. });
                let t0 = (t as f64 * world.tick_secs as f64) as i64;
                let t1 = t0 + world.tick_secs as i64;
                let first = t0 + (phases[i] - t0).rem_euclid(sample);
                let mut s = first;
                while s < t1 {
                    let f = (s - t0) as f64 / (t1 - t0) as f64;
                    let clean = (p0.0 + (p1.0 - p0.0) * f, p0.1 + (p1.1 - p0.1) * f);
                    let (lat, lng) = self.jitter(clean, &noise, &mut rng);
                    taxi.rows.push(GpsRow {
                        ts: day_start + s,
                        lat,
                        lng,
                        occupied,
                    });
                    s += sample;
                }
                if shift_over && matches!(taxi.mode, Mode::Seeking { .. }) {
                    // Dropped off after the shift's end: go home.
                    taxi.mode = Mode::Off;
                    taxi.done = true;
                }
            }
        }
        for taxi in &taxis {
            if matches!(taxi.mode, Mode::Seeking { .. }) {
                stats.unfinished_seeks += 1;
            }
        }
        DayOutput {
            rows: taxis
                .into_iter()
                .enumerate()
                .filter(|(_, t)| !t.rows.is_empty())
                .map(|(i, t)| (i, t.rows))
                .collect(),
            stats,
        }
    }

    /// GPS noise, redrawn as no noise where it would leave the open part of the grid.
    fn jitter(&self, p: (f64, f64), noise: &Normal<f64>, rng: &mut impl Rng) -> (f64, f64) {
        let m_per_deg = 111_195.0;
        let lat = p.0 + noise.sample(rng) / m_per_deg;
        let lng = p.1 + noise.sample(rng) / (m_per_deg * p.0.to_radians().cos());
        match self.city.cell_at(lat, lng) {
            Some(c) if self.city.is_accessible(c) => (lat, lng),
            _ => p,
        }
    }
}
