//! Routing on the grid: shortest paths over accessible cells with king moves. A diagonal move is allowed only
//! when both cells beside it are open too, so a straight line between centres never clips a blocked corner.
use std::cmp::Ordering;
use std::collections::BinaryHeap;

use rayon::prelude::*;

use cac_core::action::Action;
use cac_core::city::{Cell, City};

const NONE: u8 = u8::MAX;

pub struct Roads {
    n: usize,
    /// `next[target * n + from]`: the action index of the first move from `from` towards `target`.
    next: Vec<u8>,
}

/// The moves allowed from a cell: (action index, neighbour id, length in km).
pub fn moves(city: &City, c: Cell) -> Vec<(u8, u32, f64)> {
    let open = |dr, dc| city.offset(c, dr, dc).filter(|n| city.is_accessible(*n));
    Action::ALL[..8]
        .iter()
        .filter_map(|a| {
            let (dr, dc) = a.delta();
            let n = open(dr, dc)?;
            if dr != 0 && dc != 0 && (open(dr, 0).is_none() || open(0, dc).is_none()) {
                return None;
            }
            let km = City::distance_km(city.cell_center(c), city.cell_center(n));
            Some((a.index() as u8, city.cell_id(n), km))
        })
        .collect()
}

#[derive(PartialEq)]
struct Item(f64, u32);
impl Eq for Item {}
impl Ord for Item {
    fn cmp(&self, o: &Self) -> Ordering {
        o.0.total_cmp(&self.0).then(o.1.cmp(&self.1))
    }
}
impl PartialOrd for Item {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}

impl Roads {
    pub fn new(city: &City) -> Roads {
        let n = city.num_cells() as usize;
        let adj: Vec<Vec<(u8, u32, f64)>> = (0..n as u32)
            .map(|id| {
                let c = city.cell_of_id(id);
                if city.is_accessible(c) {
                    moves(city, c)
                } else {
                    Vec::new()
                }
            })
            .collect();
        let mut next = vec![NONE; n * n];
        next.par_chunks_mut(n)
            .enumerate()
            .for_each(|(target, row)| {
                if !city.is_accessible(city.cell_of_id(target as u32)) {
                    return;
                }
                // Moves are symmetric, so distances *to* the target are Dijkstra distances from it.
                let mut dist = vec![f64::INFINITY; n];
                dist[target] = 0.0;
                let mut heap = BinaryHeap::from([Item(0.0, target as u32)]);
                while let Some(Item(d, u)) = heap.pop() {
                    if d > dist[u as usize] {
                        continue;
                    }
                    for &(_, v, w) in &adj[u as usize] {
                        let nd = d + w;
                        if nd < dist[v as usize] {
                            dist[v as usize] = nd;
                            heap.push(Item(nd, v));
                        }
                    }
                }
                for from in 0..n {
                    if from == target || !dist[from].is_finite() {
                        continue;
                    }
                    row[from] = adj[from]
                        .iter()
                        .min_by(|a, b| {
                            (a.2 + dist[a.1 as usize]).total_cmp(&(b.2 + dist[b.1 as usize]))
                        })
                        .map_or(NONE, |m| m.0);
                }
            });
        Roads { n, next }
    }

    /// The neighbour to move to from `from` towards `to`; None when already there or unreachable.
    pub fn next_hop(&self, city: &City, from: u32, to: u32) -> Option<u32> {
        let a = self.next[to as usize * self.n + from as usize];
        if a == NONE {
            return None;
        }
        let action = Action::from_index(a as usize)?;
        city.step(city.cell_of_id(from), action)
            .map(|c| city.cell_id(c))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::preset;

    #[test]
    fn routes_stay_on_open_cells_and_arrive() {
        let city = preset::tiny().city;
        let roads = Roads::new(&city);
        let open: Vec<u32> = (0..city.num_cells())
            .filter(|&i| city.is_accessible(city.cell_of_id(i)))
            .collect();
        for &a in open.iter().step_by(7) {
            for &b in open.iter().step_by(5) {
                let mut cur = a;
                let mut steps = 0;
                while cur != b {
                    cur = roads.next_hop(&city, cur, b).expect("connected");
                    assert!(city.is_accessible(city.cell_of_id(cur)));
                    steps += 1;
                    assert!(steps < 200);
                }
            }
        }
    }
}
