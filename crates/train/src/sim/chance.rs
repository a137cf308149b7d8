//! The profile's pickup model, written once for the planner and for the learners' PICKUP outcomes: the chance,
//! per (cell, slot, weekday), that PICKUP finds a passenger, estimated from the train days' traffic profile
//! alone (what a server imports), so it never sees a validation or test day.
use cac_core::city::{Cell, City, TimeSlot, DAYS_PER_WEEK, SLOTS_PER_DAY};
use cac_core::features::weekday_stand_ins;
use cac_core::tables::{num_states, TrafficTable};

/// Slots either side pooled into a state's smoothed demand.
pub const SMOOTH_SLOTS: u32 = 2;
/// Weight of the pooled neighbourhood (same cell, nearby slots, weekdays of the same kind) against the state's
/// own mean: the train days see each (cell, slot, weekday) only a few times.
pub const SMOOTH_WEIGHT: f32 = 0.5;

fn is_weekend(day: u32) -> bool {
    day >= 5
}

/// The demand scale used when none is given: chosen on the validation week (docs/results/planner.md).
pub const DEFAULT_DEMAND_SCALE: f32 = 1.0;

/// The chance, per state index, that PICKUP finds a passenger: `1 - exp(-scale * lambda)` with `lambda` the
/// train profile's mean pickups per day in that (cell, slot, weekday), smoothed toward nearby slots and
/// weekdays of the same kind (a Poisson count's chance of at least one arrival when `scale` is 1; the logged
/// pickups are what human drivers took, so the scale is the one free parameter, set on validation). A weekday
/// without train days reads its stand-in's (`cac_core::features::weekday_stand_ins`, the rule the features
/// follow), so an unseen weekday still has a model.
#[derive(Debug, Clone)]
pub struct PickupChance {
    num_cells: u32,
    cols: u32,
    chance: Vec<f32>,
}

impl PickupChance {
    pub fn from_profile(city: &City, profile: &TrafficTable, demand_scale: f32) -> PickupChance {
        let cells = city.num_cells() as usize;
        let slots = SLOTS_PER_DAY as usize;
        let days = DAYS_PER_WEEK as usize;
        let per_day = slots * cells;
        // A state's demand by index (`TrafficTable::get`: unobserved is None), not through the weekday
        // stand-ins: the smoothing below applies them itself.
        let demand = |s: usize| profile.get(s as u32).map_or(0.0, |v| v[0].max(0.0));
        let seen = profile.seen_weekdays();
        let stand_in = weekday_stand_ins(seen);
        // The seen weekdays of `d`'s kind (weekday or weekend).
        let of_kind = |d: usize| -> Vec<usize> {
            (0..days)
                .filter(|&e| seen[e] && is_weekend(e as u32) == is_weekend(d as u32))
                .collect()
        };
        // The mean demand per (slot, cell) over a set of weekdays.
        let mean_of = |ds: &[usize]| -> Vec<f32> {
            let mut out = vec![0f32; per_day];
            for &e in ds {
                for (i, v) in out.iter_mut().enumerate() {
                    *v += demand(e * per_day + i);
                }
            }
            let n = ds.len().max(1) as f32;
            out.iter_mut().for_each(|v| *v /= n);
            out
        };
        let mut chance = vec![0f32; num_states(city)];
        for d in 0..days {
            // The day's own means are its stand-in's (itself when seen); the pool, the seen days of that kind.
            let own_day = stand_in[d] as usize;
            let own = mean_of(&[own_day]);
            let pool = mean_of(&of_kind(own_day));
            for slot in 0..slots {
                for cell in 0..cells {
                    let pooled = (0..=2 * SMOOTH_SLOTS as usize)
                        .map(|k| {
                            pool[((slot + slots + k - SMOOTH_SLOTS as usize) % slots) * cells
                                + cell]
                        })
                        .sum::<f32>()
                        / (2 * SMOOTH_SLOTS + 1) as f32;
                    let lambda =
                        (1.0 - SMOOTH_WEIGHT) * own[slot * cells + cell] + SMOOTH_WEIGHT * pooled;
                    chance[d * per_day + slot * cells + cell] =
                        1.0 - (-demand_scale * lambda).exp();
                }
            }
        }
        PickupChance {
            num_cells: city.num_cells(),
            cols: city.cols,
            chance,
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
