//! The in-memory traffic snapshot the request path reads (never one database query per request).
use std::collections::HashMap;

use crate::city::{Cell, TimeSlot};
use crate::features::{Traffic, TrafficLookup};

/// Traffic per (cell, slot, day); cells without an entry count as missing.
#[derive(Debug, Default, Clone)]
pub struct TrafficSnapshot {
    values: HashMap<(Cell, TimeSlot), Traffic>,
    pub source: &'static str,
}

impl TrafficSnapshot {
    pub fn empty() -> TrafficSnapshot {
        TrafficSnapshot {
            values: HashMap::new(),
            source: "none",
        }
    }

    pub fn insert(&mut self, cell: Cell, t: TimeSlot, v: Traffic) {
        self.values.insert((cell, t), v);
    }

    pub fn len(&self) -> usize {
        self.values.len()
    }

    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }
}

impl TrafficLookup for TrafficSnapshot {
    fn traffic(&self, cell: Cell, t: TimeSlot) -> Option<Traffic> {
        self.values.get(&(cell, t)).copied()
    }
}
