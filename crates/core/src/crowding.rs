//! The fleet's crowding rule, written once: vehicles of one fleet that ask together should not all drive into
//! the same cell. A move's probability is multiplied by [`share`] of the number of the fleet's vacant vehicles
//! already in, or already sent to, the cell it enters (STAY and PICKUP enter the vehicle's own cell, where the
//! vehicle itself does not count), and the row renormalised; the vehicles choose one after another, each
//! claiming the cell of the move it was given. With no other vehicle around the distribution is unchanged.
//!
//! [`POWER`] was chosen on the validation week in the mixed world (docs/results/policy-ablation.md): a
//! one-over-claims share (power 1) barely spread the robotaxis at a 50 % share, and spreading the claims over
//! nearby cells (a distance kernel) made it worse.
//!
//! The mixed world's fleet-aware rows use it (`cac_train::sim::policies`); the fleet heuristic
//! (`cac_train::sim::reference::FleetHeuristic`) shares a cell's pickups the same way.
use std::collections::HashMap;

use crate::action::{Action, NUM_ACTIONS};
use crate::city::{Cell, City};

/// The fleet's vacant vehicles per cell: where they are, then where they were sent.
#[derive(Debug, Clone, Default)]
pub struct Claims(HashMap<Cell, u32>);

impl Claims {
    /// One claim per vehicle on the cell it is in.
    pub fn of(cells: impl IntoIterator<Item = Cell>) -> Claims {
        let mut claims = Claims::default();
        for c in cells {
            claims.claim(c);
        }
        claims
    }

    pub fn get(&self, cell: Cell) -> u32 {
        self.0.get(&cell).copied().unwrap_or(0)
    }

    pub fn claim(&mut self, cell: Cell) {
        *self.0.entry(cell).or_default() += 1;
    }

    /// Takes back one claim on `cell` (a vehicle about to choose gives up the cell it is in).
    pub fn release(&mut self, cell: Cell) {
        if let Some(n) = self.0.get_mut(&cell) {
            *n = n.saturating_sub(1);
        }
    }
}

/// The cell each action enters from `cell` (None where the move fails).
pub fn targets(city: &City, cell: Cell) -> [Option<Cell>; NUM_ACTIONS] {
    Action::ALL.map(|a| city.enter(cell, a))
}

/// How strongly a claim repels: a move into a cell with `n` claims keeps `(1 + n)^-POWER` of its probability,
/// a penalty of `POWER * ln(1 + n)` on its logit.
pub const POWER: i32 = 8;

/// The part of its probability a move into a cell with `claims` claims keeps (before renormalising).
pub fn share(claims: u32) -> f32 {
    (1.0 + claims as f32).powi(-POWER)
}

/// Multiplies each action's probability in `row` by the [`share`] of the claims on the cell it enters, and
/// renormalises.
/// A row whose mass would vanish (every reachable cell crowded into underflow) is left as it was.
pub fn discount(row: &mut [f32], targets: &[Option<Cell>; NUM_ACTIONS], claims: &Claims) {
    if targets.iter().flatten().all(|&c| claims.get(c) == 0) {
        // Nobody around: the row as the policy gave it, bit for bit.
        return;
    }
    let mut shared = [0f32; NUM_ACTIONS];
    for (a, (&p, t)) in row.iter().zip(targets).enumerate() {
        shared[a] = match t {
            Some(c) => p * share(claims.get(*c)),
            None => p,
        };
    }
    let total: f32 = shared.iter().sum();
    if total > 0.0 && total.is_finite() {
        for (p, s) in row.iter_mut().zip(shared) {
            *p = s / total;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::city::fixtures::tiny_city;

    #[test]
    fn a_crowded_cell_loses_mass_to_the_others_and_an_empty_fleet_changes_nothing() {
        let city = tiny_city();
        let here = Cell { row: 2, col: 3 };
        let t = targets(&city, here);
        let east = t[Action::E.index()].unwrap();
        let mut row = [0.1f32; NUM_ACTIONS];
        let before = row;
        discount(&mut row, &t, &Claims::default());
        assert_eq!(row, before);
        // Three vehicles already bound east: E keeps share(3) of its weight against the others, the rest gain.
        let claims = Claims::of([east, east, east]);
        discount(&mut row, &t, &claims);
        let sum: f32 = row.iter().sum();
        assert!((sum - 1.0).abs() < 1e-6);
        let other = row[Action::W.index()];
        assert!((row[Action::E.index()] / share(3) - other).abs() < 1e-6);
        // Releasing and claiming move the count.
        let mut claims = claims;
        claims.release(east);
        assert_eq!(claims.get(east), 2);
        claims.release(here);
        assert_eq!(claims.get(here), 0);
    }
}
