//! One plate's clean records to seeking trajectories, fares and traffic observations.
//!
//! A seeking stretch is a run of `occupied = 0` records (no gap longer than `max_gap_secs`); it succeeds when the
//! next record is `occupied = 1` within the gap limit: that first occupied record is the pickup, and the occupied
//! run it starts is the trip whose GPS length sets the fare.
//!
//! Steps: the state at the start is (cell, slot) of the first record; then one step per 5-minute slot boundary
//! that the stretch crosses, to the cell the taxi was in at that boundary (STAY when unchanged). When that cell is
//! more than one cell away, the jump is split into single-cell moves along the cells the taxi actually visited,
//! **one step per cell move**, each advancing the slot as every MDP step does (so such a trajectory runs a little
//! ahead of the clock). A successful stretch then moves to the pickup cell if needed and ends with PICKUP there.
use super::clock::LocalClock;
use super::reader::Rec;
use crate::dataset::state_index;
use cac_core::action::Action;
use cac_core::city::{Cell, City, TimeSlot};

/// A trajectory of one plate, states as data set state indices.
#[derive(Debug, Clone, PartialEq)]
pub struct Traj {
    /// (state, action index) of every step, PICKUP last when successful.
    pub steps: Vec<(u32, u8)>,
    /// Next state of the last step (the state itself after PICKUP).
    pub last_next: u32,
    pub success: bool,
    pub fare: f64,
    pub seek_minutes: f64,
    /// Local dates (days since 1970-01-01) of the first and the last record (the pickup when successful).
    pub date: i64,
    pub end_date: i64,
    /// The real (cell, slot) of the pickup and the minutes spent in that cell before it.
    pub pickup: Option<(u32, f64)>,
}

/// What one plate contributes to a state's traffic: seen once (volume) and its moving speeds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrafficEvent {
    pub state: u32,
    /// Local date (days since 1970-01-01).
    pub date: i64,
    pub volume: u8,
    pub speed_sum: f32,
    pub speed_n: u32,
}

#[derive(Debug, Default)]
pub struct PlateOut {
    pub trajs: Vec<Traj>,
    pub events: Vec<TrafficEvent>,
    /// Distinct local dates (days since 1970-01-01) with records.
    pub dates: Vec<i64>,
}

/// Speeds are taken between fixes at most this far apart, and count as moving above `MOVING_KMH`.
const SPEED_MAX_DT: i64 = 120;
const MOVING_KMH: f64 = 3.0;

fn chebyshev(a: Cell, b: Cell) -> u32 {
    a.row.abs_diff(b.row).max(a.col.abs_diff(b.col))
}

/// Single-cell moves from `cur` to `target`, preferring the furthest visited cell still adjacent ("string
/// pulling" along the real path); a king step towards the next visited cell bridges sampling gaps.
fn interpolate(cur: Cell, visited: &[Cell], target: Cell) -> Vec<Cell> {
    let mut seq: Vec<Cell> = visited.to_vec();
    seq.push(target);
    let mut out = Vec::new();
    let mut x = cur;
    let mut i = 0;
    while x != target {
        let best = (i..seq.len())
            .rev()
            .find(|&j| seq[j] != x && chebyshev(x, seq[j]) <= 1);
        match best {
            Some(j) => {
                x = seq[j];
                i = j + 1;
            }
            None => {
                let goal = seq[i..].iter().copied().find(|c| *c != x).unwrap_or(target);
                let step = |a: u32, b: u32| (b as i64 - a as i64).signum();
                x = Cell {
                    row: (x.row as i64 + step(x.row, goal.row)) as u32,
                    col: (x.col as i64 + step(x.col, goal.col)) as u32,
                };
            }
        }
        out.push(x);
    }
    out
}

struct Walk<'a> {
    city: &'a City,
    cell: Cell,
    t: TimeSlot,
    steps: Vec<(u32, u8)>,
}

impl Walk<'_> {
    fn push(&mut self, next: Cell) {
        let a = Action::between(
            (self.cell.row as i32, self.cell.col as i32),
            (next.row as i32, next.col as i32),
        )
        .expect("interpolated moves are single-cell");
        self.steps
            .push((state_index(self.city, &self.cell, self.t), a.index() as u8));
        self.cell = next;
        self.t = self.t.next();
    }

    fn go(&mut self, visited: &[Cell], target: Cell, stay: bool) {
        if target == self.cell {
            if stay {
                self.push(target);
            }
            return;
        }
        for c in interpolate(self.cell, visited, target) {
            self.push(c);
        }
    }

    fn state(&self) -> u32 {
        state_index(self.city, &self.cell, self.t)
    }
}

/// The steps of a seeking stretch `recs` (the pickup record last when `success`).
fn seek_steps(city: &City, clock: &mut LocalClock, recs: &[Rec], success: bool) -> Traj {
    let cell = |r: &Rec| city.cell_of_id(r.cell());
    let first = &recs[0];
    let mut walk = Walk {
        city,
        cell: cell(first),
        t: clock.at(first.unix()).slot,
        steps: Vec::new(),
    };
    let end = recs.last().expect("non-empty").unix();
    let mut ptr = 0;
    let mut seg = 0;
    let mut boundary = (first.unix().div_euclid(300) + 1) * 300;
    while boundary <= end {
        while ptr + 1 < recs.len() && recs[ptr + 1].unix() <= boundary {
            ptr += 1;
        }
        let visited: Vec<Cell> = recs[seg..=ptr].iter().map(cell).collect();
        walk.go(&visited, cell(&recs[ptr]), true);
        seg = ptr + 1;
        boundary += 300;
    }
    let seek_minutes = (end - first.unix()) as f64 / 60.0;
    let (date, end_date) = (clock.at(first.unix()).date, clock.at(end).date);
    if success {
        let p = recs.last().expect("pickup");
        let visited: Vec<Cell> = recs[seg.min(recs.len() - 1)..].iter().map(cell).collect();
        walk.go(&visited, cell(p), false);
        let s = walk.state();
        walk.steps.push((s, Action::Pickup.index() as u8));
        Traj {
            steps: walk.steps,
            last_next: s,
            success,
            fare: 0.0,
            seek_minutes,
            date,
            end_date,
            pickup: None,
        }
    } else {
        let last_next = walk.state();
        Traj {
            steps: walk.steps,
            last_next,
            success,
            fare: 0.0,
            seek_minutes,
            date,
            end_date,
            pickup: None,
        }
    }
}

fn path_km(recs: &[Rec]) -> f64 {
    recs.windows(2)
        .map(|w| City::distance_km(w[0].pos(), w[1].pos()))
        .sum()
}

/// Trajectories, fares and traffic events of one plate's clean, time-sorted records.
pub fn process_plate(
    recs: &[Rec],
    city: &City,
    clock: &mut LocalClock,
    max_gap_secs: i64,
) -> PlateOut {
    let mut out = PlateOut::default();
    let n = recs.len();
    let linked = |a: usize, b: usize| recs[b].unix() - recs[a].unix() <= max_gap_secs;
    let mut i = 0;
    while i < n {
        if recs[i].occupied() {
            i += 1;
            continue;
        }
        let mut j = i;
        while j + 1 < n && !recs[j + 1].occupied() && linked(j, j + 1) {
            j += 1;
        }
        let success = j + 1 < n && recs[j + 1].occupied() && linked(j, j + 1);
        let stretch = &recs[i..=if success { j + 1 } else { j }];
        let mut traj = seek_steps(city, clock, stretch, success);
        if success {
            let p = &recs[j + 1];
            let mut k = j + 1;
            while k + 1 < n && recs[k + 1].occupied() && linked(k, k + 1) {
                k += 1;
            }
            let local = clock.at(p.unix());
            traj.fare = city.fare.fare(path_km(&recs[j + 1..=k]), local.hour);
            let mut entered = j + 1;
            while entered > i && recs[entered - 1].cell() == p.cell() {
                entered -= 1;
            }
            let wait = (p.unix() - recs[entered].unix()) as f64 / 60.0;
            let state = state_index(city, &city.cell_of_id(p.cell()), local.slot);
            traj.pickup = Some((state, wait));
        }
        if !traj.steps.is_empty() {
            out.trajs.push(traj);
        }
        i = j + 1;
    }
    traffic_events(recs, city, clock, &mut out);
    out
}

/// One event per run of fixes in the same (absolute slot, cell); volume counts a plate once per slot and cell.
fn traffic_events(recs: &[Rec], city: &City, clock: &mut LocalClock, out: &mut PlateOut) {
    let mut seen: Vec<u32> = Vec::new();
    let mut current: Option<(i64, u32)> = None;
    let mut date = i64::MIN;
    for (k, r) in recs.iter().enumerate() {
        let key = (r.unix().div_euclid(300), r.cell());
        if current != Some(key) {
            if current.map(|c| c.0) != Some(key.0) {
                seen.clear();
            }
            let local = clock.at(r.unix());
            date = local.date;
            if out.dates.last() != Some(&local.date) {
                out.dates.push(local.date);
            }
            let fresh = !seen.contains(&key.1);
            if fresh {
                seen.push(key.1);
            }
            out.events.push(TrafficEvent {
                state: state_index(city, &city.cell_of_id(key.1), local.slot),
                date: local.date,
                volume: fresh as u8,
                speed_sum: 0.0,
                speed_n: 0,
            });
            current = Some(key);
        }
        if let Some(next) = recs.get(k + 1) {
            let dt = next.unix() - r.unix();
            // Only within one local day, so that no day's table depends on another day's fixes.
            if dt > 0 && dt <= SPEED_MAX_DT && clock.at(next.unix()).date == date {
                let kmh = City::distance_km(r.pos(), next.pos()) / (dt as f64 / 3600.0);
                if kmh >= MOVING_KMH {
                    let e = out.events.last_mut().expect("pushed above");
                    e.speed_sum += kmh as f32;
                    e.speed_n += 1;
                }
            }
        }
    }
    out.dates.sort_unstable();
    out.dates.dedup();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolation_follows_visited_cells() {
        let c = |row, col| Cell { row, col };
        // Around an obstacle at (1, 1): visited (0,1) -> (0,2) -> (1,2) -> (2,2).
        let path = interpolate(c(0, 0), &[c(0, 1), c(0, 2), c(1, 2)], c(2, 2));
        assert_eq!(path, vec![c(0, 1), c(1, 2), c(2, 2)]);
        // No visited cells: straight king steps.
        assert_eq!(
            interpolate(c(0, 0), &[], c(2, 3)),
            vec![c(1, 1), c(2, 2), c(2, 3)]
        );
    }
}
