//! The MDP's rules, written once for the pipeline, the learners, both environments and the server: the reward
//! of a step, which actions a cell allows, and where an action leads.
use crate::action::{Action, NUM_ACTIONS};
use crate::city::{Cell, City, TimeSlot};

/// The paper's reward: `(2 - alpha) * fare` on a PICKUP that finds a passenger, `-alpha` on every other step
/// (a move, a STAY, or a PICKUP where nobody waits).
pub fn reward(pickup_fare: Option<f64>, alpha: f64) -> f32 {
    match pickup_fare {
        Some(fare) => ((2.0 - alpha) * fare) as f32,
        None => -alpha as f32,
    }
}

/// The reward of a logged step: the logs only hold PICKUPs that found a passenger.
pub fn logged_reward(action: u8, fare: f64, alpha: f64) -> f32 {
    reward(
        (action as usize == Action::Pickup.index()).then_some(fare),
        alpha,
    )
}

/// Where an action (that is not a successful PICKUP) leads from `(cell, t)`: one cell and one 5-minute slot
/// on, or nowhere when the move leaves the grid or enters an inaccessible cell. STAY and a PICKUP that finds
/// no passenger stay in the cell.
pub fn transition(city: &City, cell: Cell, t: TimeSlot, a: Action) -> Option<(Cell, TimeSlot)> {
    city.enter(cell, a).map(|c| (c, t.next()))
}

/// The actions a cell allows (the server's mask and the masked evaluation): every action whose
/// [`transition`] does not fail.
pub fn allowed_actions(city: &City, cell: Cell) -> [bool; NUM_ACTIONS] {
    let mut allowed = [false; NUM_ACTIONS];
    for a in Action::ALL {
        allowed[a.index()] = city.enter(cell, a).is_some();
    }
    allowed
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::city::fixtures::tiny_city;

    #[test]
    fn reward_and_transition() {
        assert!((reward(Some(20.0), 0.8) - 24.0).abs() < 1e-5);
        assert_eq!(reward(None, 0.8), -0.8);
        assert_eq!(logged_reward(Action::E.index() as u8, 20.0, 0.8), -0.8);
        let city = tiny_city();
        let t = TimeSlot { slot: 287, day: 6 };
        let c = Cell { row: 0, col: 0 };
        assert_eq!(
            transition(&city, c, t, Action::Stay),
            Some((c, TimeSlot { slot: 0, day: 0 }))
        );
        assert_eq!(transition(&city, c, t, Action::S), None);
        let allowed = allowed_actions(&city, c);
        for a in Action::ALL {
            assert_eq!(
                allowed[a.index()],
                transition(&city, c, t, a).is_some(),
                "{a:?}"
            );
        }
    }
}
