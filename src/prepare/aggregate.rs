//! Merges the per-plate outputs (in plate order, so the result is deterministic) into the data set tables:
//! traffic features per state, goal states, rewarded transitions and trajectories.
use std::collections::BTreeMap;

use super::trajectories::PlateOut;
use crate::action::Action;
use crate::city::{City, DAYS_PER_WEEK};
use crate::dataset::{num_states, Goals, TrafficTable, Trajectories, Transitions, TIMES_PER_WEEK};
use crate::features::TRAFFIC_CHANNELS;

pub struct Tables {
    pub traffic: TrafficTable,
    pub transitions: Transitions,
    pub trajectories: Trajectories,
    pub goals: Goals,
}

/// The paper's reward: `(2 - alpha) * fare` on PICKUP, `-alpha` on every other step.
pub fn reward(action: u8, fare: f64, alpha: f64) -> f32 {
    if action as usize == Action::Pickup.index() {
        ((2.0 - alpha) * fare) as f32
    } else {
        -alpha as f32
    }
}

pub fn merge(city: &City, plates: &[PlateOut], alpha: f64) -> Tables {
    let n = num_states(city);
    let cells = city.num_cells() as usize;
    let mut pickups = vec![0u32; n];
    let mut volume = vec![0u32; n];
    let mut speed_sum = vec![0f32; n];
    let mut speed_n = vec![0u32; n];
    let mut wait_sum = vec![0f32; n];
    let mut wait_n = vec![0u32; n];
    let mut observed = vec![0u8; n];
    let mut dates: Vec<i64> = Vec::new();
    let mut goals: BTreeMap<u32, (f64, f64)> = BTreeMap::new();
    let mut tr = Transitions::default();
    let mut tj = Trajectories::default();

    for (driver, p) in plates.iter().enumerate() {
        dates.extend(&p.dates);
        for e in &p.events {
            let s = e.state as usize;
            observed[s] = 1;
            volume[s] += e.volume as u32;
            speed_sum[s] += e.speed_sum;
            speed_n[s] += e.speed_n;
        }
        for t in &p.trajs {
            let id = tj.start.len() as i64;
            tj.start.push(tr.state.len() as i64);
            tj.len.push(t.steps.len() as i64);
            tj.split.push(0);
            tj.driver.push(driver as i64);
            tj.seek_minutes.push(t.seek_minutes as f32);
            tj.fare.push(t.fare as f32);
            tj.success.push(t.success as u8);
            for (k, &(state, action)) in t.steps.iter().enumerate() {
                let next = t.steps.get(k + 1).map_or(t.last_next, |s| s.0);
                let last = k + 1 == t.steps.len();
                tr.state.push(state as i64);
                tr.action.push(action as i64);
                tr.reward.push(reward(action, t.fare, alpha));
                tr.next_state.push(next as i64);
                tr.done.push(if last && t.success { 1.0 } else { 0.0 });
                tr.traj.push(id);
            }
            if t.success {
                let g = goals
                    .entry(t.steps.last().expect("non-empty").0)
                    .or_default();
                g.0 += 1.0;
                g.1 += t.fare;
            }
            if let Some((state, wait)) = t.pickup {
                pickups[state as usize] += 1;
                wait_sum[state as usize] += wait as f32;
                wait_n[state as usize] += 1;
            }
        }
    }

    // Demand and volume are means per observed calendar day of that weekday.
    dates.sort_unstable();
    dates.dedup();
    let mut days_seen = [0u32; DAYS_PER_WEEK as usize];
    for d in &dates {
        days_seen[(d + 3).rem_euclid(7) as usize] += 1;
    }
    let mut traffic = vec![0f32; n * TRAFFIC_CHANNELS];
    for s in 0..n {
        if observed[s] == 0 {
            continue;
        }
        let day = s / cells / (TIMES_PER_WEEK as usize / DAYS_PER_WEEK as usize);
        let per_day = days_seen[day].max(1) as f32;
        let row = &mut traffic[s * TRAFFIC_CHANNELS..(s + 1) * TRAFFIC_CHANNELS];
        row[0] = pickups[s] as f32 / per_day;
        row[1] = volume[s] as f32 / per_day;
        row[2] = if speed_n[s] > 0 {
            speed_sum[s] / speed_n[s] as f32
        } else {
            0.0
        };
        row[3] = if wait_n[s] > 0 {
            wait_sum[s] / wait_n[s] as f32
        } else {
            0.0
        };
    }

    let mut g = Goals::default();
    for (state, (count, fare_sum)) in goals {
        g.state.push(state as i64);
        g.count.push(count as f32);
        g.mean_fare.push((fare_sum / count) as f32);
    }
    Tables {
        traffic: TrafficTable {
            num_cells: city.num_cells(),
            cols: city.cols,
            traffic,
            observed,
        },
        transitions: tr,
        trajectories: tj,
        goals: g,
    }
}
