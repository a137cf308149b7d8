//! The 10 actions of docs/design.md §2, in their one fixed order (tensors, JSON and proto all use it).
use serde::{Deserialize, Serialize};

pub const NUM_ACTIONS: usize = 10;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, PartialOrd, Ord)]
#[serde(rename_all = "UPPERCASE")]
pub enum Action {
    N = 0,
    NE = 1,
    E = 2,
    SE = 3,
    S = 4,
    SW = 5,
    W = 6,
    NW = 7,
    Stay = 8,
    Pickup = 9,
}

impl Action {
    pub const ALL: [Action; NUM_ACTIONS] = [
        Action::N,
        Action::NE,
        Action::E,
        Action::SE,
        Action::S,
        Action::SW,
        Action::W,
        Action::NW,
        Action::Stay,
        Action::Pickup,
    ];

    pub fn from_index(i: usize) -> Option<Action> {
        Self::ALL.get(i).copied()
    }

    pub fn index(self) -> usize {
        self as usize
    }

    pub fn name(self) -> &'static str {
        match self {
            Action::N => "N",
            Action::NE => "NE",
            Action::E => "E",
            Action::SE => "SE",
            Action::S => "S",
            Action::SW => "SW",
            Action::W => "W",
            Action::NW => "NW",
            Action::Stay => "STAY",
            Action::Pickup => "PICKUP",
        }
    }

    /// Row/column offset of the move; row grows to the north, col to the east. STAY and PICKUP do not move.
    pub fn delta(self) -> (i32, i32) {
        match self {
            Action::N => (1, 0),
            Action::NE => (1, 1),
            Action::E => (0, 1),
            Action::SE => (-1, 1),
            Action::S => (-1, 0),
            Action::SW => (-1, -1),
            Action::W => (0, -1),
            Action::NW => (1, -1),
            Action::Stay | Action::Pickup => (0, 0),
        }
    }

    /// The single-cell move from one cell to a neighbouring one (STAY when equal); None if not adjacent.
    pub fn between(from: (i32, i32), to: (i32, i32)) -> Option<Action> {
        let d = (to.0 - from.0, to.1 - from.1);
        Self::ALL[..9].iter().copied().find(|a| a.delta() == d)
    }

    pub fn names() -> Vec<String> {
        Self::ALL.iter().map(|a| a.name().to_string()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn order_and_deltas_are_stable() {
        let names: Vec<_> = Action::ALL.iter().map(|a| a.name()).collect();
        assert_eq!(
            names,
            ["N", "NE", "E", "SE", "S", "SW", "W", "NW", "STAY", "PICKUP"]
        );
        for (i, a) in Action::ALL.iter().enumerate() {
            assert_eq!(a.index(), i);
            assert_eq!(Action::from_index(i), Some(*a));
        }
        assert_eq!(Action::between((3, 3), (4, 4)), Some(Action::NE));
        assert_eq!(Action::between((3, 3), (3, 3)), Some(Action::Stay));
        assert_eq!(Action::between((3, 3), (5, 3)), None);
    }
}
