//! The pickup model, written once for the planner and for the learners' PICKUP outcomes: the chance, per
//! (cell, slot, weekday), that a vacant vehicle finds a passenger in one step. Two estimates, both from the
//! train days only (never a validation or test day), picked by [`PickupModel`]:
//! - `profile`: from the traffic profile a server imports, `1 - exp(-scale * lambda)` with `lambda` the mean
//!   pickups per day (a Poisson count's chance of at least one arrival). It ignores how many vacant taxis
//!   shared those pickups: a cell with 10 pickups a day among 100 vacant visits looks better than one with 3
//!   pickups among 3 visits.
//! - `hazard`: the per-step pickup hazard vacant human drivers met, `pickups / (vacant steps + 1)` over the
//!   train split's seeking transitions (the pseudo-step pulls a cell seen once toward 0, and an unvisited
//!   cell is 0). It already prices the competition a vehicle meets there, which is what a hail finds.
//!
//! Both are smoothed toward nearby slots and weekdays of the same kind; a weekday without train days reads its
//! stand-in's (`cac_core::features::weekday_stand_ins`, the rule the features follow).
use cac_core::action::Action;
use cac_core::city::{Cell, City, TimeSlot, DAYS_PER_WEEK, SLOTS_PER_DAY};
use cac_core::features::weekday_stand_ins;
use cac_core::tables::{num_states, TrafficTable};

use crate::dataset::{Dataset, Split};

/// Slots either side pooled into a state's smoothed counts.
pub const SMOOTH_SLOTS: u32 = 2;
/// Weight of the pooled neighbourhood (same cell, nearby slots, weekdays of the same kind) against the state's
/// own mean: the train days see each (cell, slot, weekday) only a few times.
pub const SMOOTH_WEIGHT: f32 = 0.5;

fn is_weekend(day: u32) -> bool {
    day >= 5
}

/// The demand scale used when none is given: chosen on the validation week (docs/results/planner.md).
pub const DEFAULT_DEMAND_SCALE: f32 = 1.0;

/// Which estimate of the pickup chance (module docs).
#[derive(
    Debug,
    Clone,
    Copy,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum PickupModel {
    #[default]
    Profile,
    Hazard,
}

#[derive(Debug, Clone)]
pub struct PickupChance {
    num_cells: u32,
    cols: u32,
    chance: Vec<f32>,
}

/// Per-state values smoothed as the module docs say: for each weekday, `(1 - w)` of its stand-in's own value
/// plus `w` of the mean over the seen weekdays of that kind and the slots within [`SMOOTH_SLOTS`].
fn smoothed(city: &City, seen: [bool; DAYS_PER_WEEK as usize], value: &[f32]) -> Vec<f32> {
    let cells = city.num_cells() as usize;
    let slots = SLOTS_PER_DAY as usize;
    let days = DAYS_PER_WEEK as usize;
    let per_day = slots * cells;
    let stand_in = weekday_stand_ins(seen);
    let of_kind = |d: usize| -> Vec<usize> {
        (0..days)
            .filter(|&e| seen[e] && is_weekend(e as u32) == is_weekend(d as u32))
            .collect()
    };
    // The mean per (slot, cell) over a set of weekdays.
    let mean_of = |ds: &[usize]| -> Vec<f32> {
        let mut out = vec![0f32; per_day];
        for &e in ds {
            for (i, v) in out.iter_mut().enumerate() {
                *v += value[e * per_day + i];
            }
        }
        let n = ds.len().max(1) as f32;
        out.iter_mut().for_each(|v| *v /= n);
        out
    };
    let mut out = vec![0f32; num_states(city)];
    for d in 0..days {
        // The day's own values are its stand-in's (itself when seen); the pool, the seen days of that kind.
        let own_day = stand_in[d] as usize;
        let own = mean_of(&[own_day]);
        let pool = mean_of(&of_kind(own_day));
        for slot in 0..slots {
            for cell in 0..cells {
                let pooled = (0..=2 * SMOOTH_SLOTS as usize)
                    .map(|k| {
                        pool[((slot + slots + k - SMOOTH_SLOTS as usize) % slots) * cells + cell]
                    })
                    .sum::<f32>()
                    / (2 * SMOOTH_SLOTS + 1) as f32;
                out[d * per_day + slot * cells + cell] =
                    (1.0 - SMOOTH_WEIGHT) * own[slot * cells + cell] + SMOOTH_WEIGHT * pooled;
            }
        }
    }
    out
}

impl PickupChance {
    /// The data set's model of `kind` (`demand_scale` applies to `profile` only).
    pub fn of(ds: &Dataset, kind: PickupModel, demand_scale: f32) -> PickupChance {
        match kind {
            PickupModel::Profile => {
                PickupChance::from_profile(&ds.city, ds.profile(), demand_scale)
            }
            PickupModel::Hazard => PickupChance::from_seeks(ds),
        }
    }

    pub fn from_profile(city: &City, profile: &TrafficTable, demand_scale: f32) -> PickupChance {
        // A state's demand by index (`TrafficTable::get`: unobserved is None), not through the weekday
        // stand-ins: the smoothing applies them itself.
        let demand: Vec<f32> = (0..num_states(city))
            .map(|s| profile.get(s as u32).map_or(0.0, |v| v[0].max(0.0)))
            .collect();
        let lambda = smoothed(city, profile.seen_weekdays(), &demand);
        PickupChance {
            num_cells: city.num_cells(),
            cols: city.cols,
            chance: lambda
                .into_iter()
                .map(|l| 1.0 - (-demand_scale * l).exp())
                .collect(),
        }
    }

    /// The hazard vacant drivers met on the train split's seeks: smoothed pickups over smoothed vacant steps
    /// plus one.
    pub fn from_seeks(ds: &Dataset) -> PickupChance {
        let n = num_states(&ds.city);
        let (mut pickups, mut steps) = (vec![0f32; n], vec![0f32; n]);
        let tr = &ds.transitions;
        for i in ds.transitions_of(Split::Train) {
            let s = tr.state[i] as usize;
            steps[s] += 1.0;
            if tr.action[i] == Action::Pickup as i64 {
                pickups[s] += 1.0;
            }
        }
        let seen = ds.profile().seen_weekdays();
        let (p, v) = (
            smoothed(&ds.city, seen, &pickups),
            smoothed(&ds.city, seen, &steps),
        );
        PickupChance {
            num_cells: ds.city.num_cells(),
            cols: ds.city.cols,
            chance: p.iter().zip(&v).map(|(p, v)| p / (v + 1.0)).collect(),
        }
    }

    /// A table given directly (tests).
    pub fn from_vec(city: &City, chance: Vec<f32>) -> PickupChance {
        assert_eq!(chance.len(), num_states(city));
        PickupChance {
            num_cells: city.num_cells(),
            cols: city.cols,
            chance,
        }
    }

    pub fn at(&self, cell: Cell, t: TimeSlot) -> f32 {
        self.at_index(
            (t.index() as u32 * self.num_cells + cell.row * self.cols + cell.col) as usize,
        )
    }

    /// The chance at a state index (`cac_core::tables::state_index`).
    pub fn at_index(&self, state: usize) -> f32 {
        self.chance[state]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cac_core::city::fixtures::tiny_city;
    use cac_core::tables::state_index;

    #[test]
    fn the_hazard_is_pickups_over_vacant_steps_where_drivers_sought() {
        let dir = tempfile::tempdir().unwrap();
        let data = crate::sim::testing::tiny_data_set(dir.path(), 3, 20, 2, 1);
        let ds = Dataset::load(&data).unwrap();
        let h = PickupChance::of(&ds, PickupModel::Hazard, 1.0);
        assert!(h.chance.iter().all(|&c| (0.0..1.0).contains(&c)));
        // Where no train seek ever stepped (in any slot nearby, any weekday), the hazard is 0; where
        // pickups happened, it is positive.
        let tr = &ds.transitions;
        let mut visited = vec![false; ds.city.num_cells() as usize];
        for i in ds.transitions_of(Split::Train) {
            visited[tr.state[i] as usize % ds.city.num_cells() as usize] = true;
            if tr.action[i] == Action::Pickup as i64 {
                assert!(h.at_index(tr.state[i] as usize) > 0.0);
            }
        }
        let cells = ds.city.num_cells() as usize;
        for (s, &c) in h.chance.iter().enumerate() {
            if !visited[s % cells] {
                assert_eq!(c, 0.0);
            }
        }
    }

    #[test]
    fn an_unseen_weekday_borrows_the_profile_of_its_kind() {
        let city = tiny_city();
        let mut profile = TrafficTable::zeros(&city);
        let cell = Cell { row: 1, col: 1 };
        // Mondays and Tuesdays only: 2 pickups per day in the cell at slot 100.
        for day in [0, 1] {
            let s = state_index(&city, &cell, TimeSlot { slot: 100, day }) as usize;
            profile.observed[s] = 1;
            profile.traffic[s * cac_core::features::TRAFFIC_CHANNELS] = 2.0;
        }
        let p = PickupChance::from_profile(&city, &profile, 1.0);
        let monday = p.at(cell, TimeSlot { slot: 100, day: 0 });
        let wednesday = p.at(cell, TimeSlot { slot: 100, day: 2 });
        assert!(monday > 0.5, "{monday}");
        assert!((monday - wednesday).abs() < 1e-6, "{monday} vs {wednesday}");
        // Weekend days borrow from all seen days when none of their kind was seen.
        assert!((p.at(cell, TimeSlot { slot: 100, day: 6 }) - monday).abs() < 1e-6);
        // Smoothing spreads the chance to nearby slots, less than at the slot itself.
        let near = p.at(cell, TimeSlot { slot: 101, day: 0 });
        assert!(near > 0.0 && near < monday, "{near}");
        assert_eq!(p.at(cell, TimeSlot { slot: 110, day: 0 }), 0.0);
        assert_eq!(
            p.at(Cell { row: 0, col: 0 }, TimeSlot { slot: 100, day: 0 }),
            0.0
        );
    }
}
