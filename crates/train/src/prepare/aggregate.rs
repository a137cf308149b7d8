//! Merges the per-plate outputs (in plate order, so the result is deterministic) into the data set tables:
//! rewarded transitions and trajectories for all days, and per split (from that split's days only) the
//! traffic features per state and the goal states.
use std::collections::BTreeMap;

use super::split::DaySplit;
use super::trajectories::PlateOut;
use crate::dataset::{
    num_states, Goals, Split, SplitTables, TrafficTable, Trajectories, Transitions, SPLIT_NONE,
    TIMES_PER_WEEK,
};
use cac_core::city::{City, DAYS_PER_WEEK};
use cac_core::features::TRAFFIC_CHANNELS;
use cac_core::mdp::logged_reward;

pub struct Tables {
    pub transitions: Transitions,
    pub trajectories: Trajectories,
    /// Indexed by [`Split::id`].
    pub splits: [SplitTables; 3],
    /// The distinct local dates of each split, ascending.
    pub dates: [Vec<i64>; 3],
    pub boundary_trajectories: u64,
}

/// One split's sums while merging.
struct Accum {
    pickups: Vec<u32>,
    volume: Vec<u32>,
    speed_sum: Vec<f32>,
    speed_n: Vec<u32>,
    wait_sum: Vec<f32>,
    wait_n: Vec<u32>,
    observed: Vec<u8>,
    dates: Vec<i64>,
    /// state -> (pickups, fare sum)
    goals: BTreeMap<u32, (f64, f64)>,
}

impl Accum {
    fn new(n: usize) -> Accum {
        Accum {
            pickups: vec![0; n],
            volume: vec![0; n],
            speed_sum: vec![0.0; n],
            speed_n: vec![0; n],
            wait_sum: vec![0.0; n],
            wait_n: vec![0; n],
            observed: vec![0; n],
            dates: Vec::new(),
            goals: BTreeMap::new(),
        }
    }

    /// Demand and volume are means per observed calendar day of that weekday (of this split's days).
    fn finish(mut self, city: &City) -> (SplitTables, Vec<i64>) {
        let n = self.observed.len();
        let cells = city.num_cells() as usize;
        self.dates.sort_unstable();
        self.dates.dedup();
        let mut days_seen = [0u32; DAYS_PER_WEEK as usize];
        for d in &self.dates {
            days_seen[(d + 3).rem_euclid(7) as usize] += 1;
        }
        let mut traffic = vec![0f32; n * TRAFFIC_CHANNELS];
        for s in 0..n {
            if self.observed[s] == 0 {
                continue;
            }
            let day = s / cells / (TIMES_PER_WEEK as usize / DAYS_PER_WEEK as usize);
            let per_day = days_seen[day].max(1) as f32;
            let row = &mut traffic[s * TRAFFIC_CHANNELS..(s + 1) * TRAFFIC_CHANNELS];
            row[0] = self.pickups[s] as f32 / per_day;
            row[1] = self.volume[s] as f32 / per_day;
            let mean = |sum: f32, k: u32| if k > 0 { sum / k as f32 } else { 0.0 };
            row[2] = mean(self.speed_sum[s], self.speed_n[s]);
            row[3] = mean(self.wait_sum[s], self.wait_n[s]);
        }
        let mut goals = Goals::default();
        for (state, (count, fare_sum)) in self.goals {
            goals.state.push(state as i64);
            goals.count.push(count as f32);
            goals.mean_fare.push((fare_sum / count) as f32);
        }
        let tables = SplitTables {
            traffic: TrafficTable::new(city.num_cells(), city.cols, traffic, self.observed),
            goals,
        };
        (tables, self.dates)
    }
}

pub fn merge(city: &City, plates: &[PlateOut], alpha: f64, days: &DaySplit) -> Tables {
    let n = num_states(city);
    let mut acc: [Accum; 3] = [Accum::new(n), Accum::new(n), Accum::new(n)];
    let mut tr = Transitions::default();
    let mut tj = Trajectories::default();
    let mut boundary = 0;

    for (driver, p) in plates.iter().enumerate() {
        for &d in &p.dates {
            acc[days.of(d).id() as usize].dates.push(d);
        }
        for e in &p.events {
            let a = &mut acc[days.of(e.date).id() as usize];
            let s = e.state as usize;
            a.observed[s] = 1;
            a.volume[s] += e.volume as u32;
            a.speed_sum[s] += e.speed_sum;
            a.speed_n[s] += e.speed_n;
        }
        for t in &p.trajs {
            let id = tj.start.len() as i64;
            let split = days.of(t.date);
            let label = if split == days.of(t.end_date) {
                split.id()
            } else {
                boundary += 1;
                SPLIT_NONE
            };
            tj.start.push(tr.state.len() as i64);
            tj.len.push(t.steps.len() as i64);
            tj.split.push(label);
            tj.date.push(t.date);
            tj.driver.push(driver as i64);
            tj.seek_minutes.push(t.seek_minutes as f32);
            tj.fare.push(t.fare as f32);
            tj.success.push(t.success as u8);
            for (k, &(state, action)) in t.steps.iter().enumerate() {
                let next = t.steps.get(k + 1).map_or(t.last_next, |s| s.0);
                let last = k + 1 == t.steps.len();
                tr.state.push(state as i64);
                tr.action.push(action as i64);
                tr.reward.push(logged_reward(action, t.fare, alpha));
                tr.next_state.push(next as i64);
                tr.done.push(if last && t.success { 1.0 } else { 0.0 });
                tr.traj.push(id);
            }
            // A pickup belongs to its own day: a goal (the real cell and slot where a passenger was found) and
            // a demand observation of that day's split.
            if let Some((state, wait)) = t.pickup {
                let a = &mut acc[days.of(t.end_date).id() as usize];
                let s = state as usize;
                a.pickups[s] += 1;
                a.wait_sum[s] += wait as f32;
                a.wait_n[s] += 1;
                let g = a.goals.entry(state).or_default();
                g.0 += 1.0;
                g.1 += t.fare;
            }
        }
    }

    let [a0, a1, a2] = acc;
    let (train, d0) = a0.finish(city);
    let (validation, d1) = a1.finish(city);
    let (test, d2) = a2.finish(city);
    debug_assert_eq!(Split::ALL.map(Split::id), [0, 1, 2]);
    Tables {
        transitions: tr,
        trajectories: tj,
        splits: [train, validation, test],
        dates: [d0, d1, d2],
        boundary_trajectories: boundary,
    }
}
