//! Fleet-aware serving (`--fleet-aware`): the vehicles this replica answers are one fleet, and
//! `cac_core::crowding` (the rule the mixed world's fleet-aware rows are scored with) keeps them from piling
//! into one cell. A vehicle that names itself (`vehicle_id`) claims the cell its given move enters until it
//! asks again or the claim is [`CLAIM_TTL_MS`] old; its distribution is discounted by the other vehicles'
//! claims before the move is drawn. A request without a vehicle id is neither discounted nor counted.
//!
//! A replica knows only the vehicles it answers: route a fleet's vehicles to one replica (or accept the
//! partial view). The claims live in memory and start empty after a restart. At most [`MAX_VEHICLES`] vehicles
//! hold a claim (the vehicle id comes from the request, so a client inventing ids must not grow the map without
//! bound): past that a new vehicle is still discounted by the others' claims but records none of its own.
use std::collections::HashMap;
use std::sync::Mutex;

use cac_core::action::NUM_ACTIONS;
use cac_core::city::Cell;
use cac_core::crowding::{self, Claims};

/// How long a claim counts without its vehicle asking again, in ms of the server's clock (`ops::clock`, so a
/// simulation's driven clock ages claims in simulated time): one 5-minute step of the MDP.
pub const CLAIM_TTL_MS: i64 = 300_000;
/// Expired claims are dropped after this many new ones, or this long (ms) after the last sweep.
const SWEEP_EVERY: u32 = 1024;
const SWEEP_AFTER_MS: i64 = 10_000;
/// The most vehicles with a claim at once: a fleet of this size asking every step fits.
pub const MAX_VEHICLES: usize = 200_000;

#[derive(Default)]
struct Inner {
    by_vehicle: HashMap<String, (Cell, i64)>,
    claims: Claims,
    since_sweep: u32,
    last_sweep: Option<i64>,
}

impl Inner {
    fn sweep(&mut self, now_ms: i64) {
        let claims = &mut self.claims;
        self.by_vehicle.retain(|_, (cell, at)| {
            let fresh = now_ms - *at < CLAIM_TTL_MS;
            if !fresh {
                claims.release(*cell);
            }
            fresh
        });
        self.since_sweep = 0;
        self.last_sweep = Some(now_ms);
    }
}

pub struct FleetClaims {
    inner: Mutex<Inner>,
    max_vehicles: usize,
}

impl Default for FleetClaims {
    fn default() -> Self {
        FleetClaims::with_max_vehicles(MAX_VEHICLES)
    }
}

impl FleetClaims {
    pub fn with_max_vehicles(max_vehicles: usize) -> FleetClaims {
        FleetClaims {
            inner: Mutex::default(),
            max_vehicles,
        }
    }

    /// Discounts `probs` (the distribution served to `vehicle`, whose moves enter `targets`) by the other
    /// vehicles' claims, lets `choose` pick the move the vehicle is told, and records the vehicle's claim on
    /// the cell that move enters (`here` for a move that enters none) at `now_ms` on the server's clock.
    /// Returns the chosen move's index.
    pub fn serve(
        &self,
        now_ms: i64,
        vehicle: &str,
        here: Cell,
        targets: &[Option<Cell>; NUM_ACTIONS],
        probs: &mut [f32; NUM_ACTIONS],
        choose: impl FnOnce(&[f32; NUM_ACTIONS]) -> usize,
    ) -> usize {
        let mut inner = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        inner.since_sweep += 1;
        let due = inner
            .last_sweep
            .is_none_or(|at| now_ms - at >= SWEEP_AFTER_MS);
        if inner.since_sweep >= SWEEP_EVERY || due {
            inner.sweep(now_ms);
        }
        // The vehicle's own earlier claim is not competition.
        if let Some((cell, _)) = inner.by_vehicle.remove(vehicle) {
            inner.claims.release(cell);
        }
        crowding::discount(probs, targets, &inner.claims);
        let action = choose(probs);
        if inner.by_vehicle.len() < self.max_vehicles {
            let cell = targets[action].unwrap_or(here);
            inner.claims.claim(cell);
            inner.by_vehicle.insert(vehicle.to_string(), (cell, now_ms));
        }
        action
    }

    /// Vehicles with a live claim.
    pub fn vehicles(&self) -> usize {
        self.inner
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .by_vehicle
            .len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cac_core::action::Action;

    #[test]
    fn a_second_vehicle_is_steered_off_the_first_one_s_cell_and_asking_again_replaces_a_claim() {
        let here = Cell { row: 5, col: 5 };
        let east = Cell { row: 5, col: 6 };
        let mut targets = [Some(here); NUM_ACTIONS];
        targets[Action::E.index()] = Some(east);
        let fleet = FleetClaims::default();
        let argmax = |p: &[f32; NUM_ACTIONS]| cac_core::policy::argmax(p);
        let base = {
            let mut p = [0.05f32; NUM_ACTIONS];
            p[Action::E.index()] = 0.55;
            p
        };
        // Alone: unchanged, and it claims east.
        let mut a = base;
        assert_eq!(
            fleet.serve(0, "a", here, &targets, &mut a, argmax),
            Action::E.index()
        );
        assert_eq!(a, base);
        // A second vehicle: east shared with one claim, the rest with none... but every other move enters
        // `here`, claimed by nobody now that "a" left it.
        let mut b = base;
        fleet.serve(0, "b", here, &targets, &mut b, |_| Action::E.index());
        let ratio = b[Action::E.index()] / b[Action::N.index()];
        assert!(
            (ratio - 0.55 * crowding::share(1) / 0.05).abs() < 1e-4,
            "{ratio}"
        );
        // "a" asking again does not compete with its own claim.
        let mut a2 = base;
        fleet.serve(0, "a", here, &targets, &mut a2, |_| Action::N.index());
        assert_eq!(fleet.vehicles(), 2);
        let mut c = base;
        fleet.serve(0, "c", here, &targets, &mut c, argmax);
        // "b" is bound east (it was told E), "a" now stays here: both cells carry one claim.
        let ratio = c[Action::E.index()] / c[Action::N.index()];
        assert!((ratio - 0.55 / 0.05).abs() < 1e-3, "{ratio}");
    }

    #[test]
    fn past_the_vehicle_limit_a_new_vehicle_is_discounted_but_claims_nothing() {
        let here = Cell { row: 5, col: 5 };
        let east = Cell { row: 5, col: 6 };
        let mut targets = [Some(here); NUM_ACTIONS];
        targets[Action::E.index()] = Some(east);
        let fleet = FleetClaims::with_max_vehicles(2);
        let east_move = |_: &[f32; NUM_ACTIONS]| Action::E.index();
        for v in ["a", "b", "c", "d"] {
            fleet.serve(0, v, here, &targets, &mut [0.1; NUM_ACTIONS], east_move);
        }
        assert_eq!(fleet.vehicles(), 2);
        // East carries the two recorded claims: a fifth vehicle is discounted by exactly those.
        let mut p = [0.1f32; NUM_ACTIONS];
        fleet.serve(0, "e", here, &targets, &mut p, east_move);
        let ratio = p[Action::E.index()] / p[Action::N.index()];
        assert!((ratio - crowding::share(2)).abs() < 1e-6, "{ratio}");
        // A recorded vehicle asking again still moves its claim.
        fleet.serve(0, "a", here, &targets, &mut [0.1; NUM_ACTIONS], |_| {
            Action::N.index()
        });
        assert_eq!(fleet.vehicles(), 2);
    }

    #[test]
    fn claims_age_on_the_server_clock() {
        let here = Cell { row: 5, col: 5 };
        let east = Cell { row: 5, col: 6 };
        let mut targets = [Some(here); NUM_ACTIONS];
        targets[Action::E.index()] = Some(east);
        let fleet = FleetClaims::default();
        let east_move = |_: &[f32; NUM_ACTIONS]| Action::E.index();
        fleet.serve(0, "a", here, &targets, &mut [0.1; NUM_ACTIONS], east_move);
        // A second later (on whatever clock the server keeps) the claim counts...
        let mut p = [0.1f32; NUM_ACTIONS];
        fleet.serve(1_000, "b", here, &targets, &mut p, |_| Action::N.index());
        assert!(p[Action::E.index()] < p[Action::N.index()]);
        // ...a step later it does not, however little wall time passed (a simulation's driven clock): only
        // b's claim on `here` (where N leads) is left.
        let mut p = [0.1f32; NUM_ACTIONS];
        fleet.serve(CLAIM_TTL_MS, "c", here, &targets, &mut p, east_move);
        assert!(p[Action::E.index()] > p[Action::N.index()]);
    }
}
