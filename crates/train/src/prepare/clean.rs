//! Per-plate cleaning: sort by time (counting rows that arrived out of order), drop repeated timestamps and
//! teleport spikes (a fix that is impossibly far from both of its neighbours).
use super::reader::{Drop, DropCounts, Rec};
use cac_core::city::City;

/// Below this distance a jump is GPS noise, whatever the time step.
const NOISE_KM: f64 = 0.2;

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CleanCounts {
    pub reordered: u64,
    pub drops: DropCounts,
}

fn too_fast(a: &Rec, b: &Rec, max_kmh: f64) -> bool {
    let km = City::distance_km(a.pos(), b.pos());
    let hours = (b.unix() - a.unix()).unsigned_abs() as f64 / 3600.0;
    km > NOISE_KM && km > max_kmh * hours
}

/// Cleans one plate's records (given in file order) in place.
pub fn clean_plate(recs: &mut Vec<Rec>, max_kmh: f64) -> CleanCounts {
    let mut counts = CleanCounts::default();
    let mut latest = i64::MIN;
    for r in recs.iter() {
        if r.unix() < latest {
            counts.reordered += 1;
        }
        latest = latest.max(r.unix());
    }
    recs.sort_by_key(|r| r.unix());
    let before = recs.len();
    recs.dedup_by_key(|r| r.unix());
    counts.drops.0[Drop::DuplicateTimestamp as usize] = (before - recs.len()) as u64;

    let mut kept: Vec<Rec> = Vec::with_capacity(recs.len());
    for i in 0..recs.len() {
        let r = &recs[i];
        let next = recs.get(i + 1);
        let spike = match (kept.last(), next) {
            (Some(p), Some(n)) => too_fast(p, r, max_kmh) && too_fast(r, n, max_kmh),
            (Some(p), None) => too_fast(p, r, max_kmh),
            // The first fix is judged by the two after it.
            (None, Some(n)) => {
                too_fast(r, n, max_kmh)
                    && recs.get(i + 2).is_some_and(|n2| !too_fast(n, n2, max_kmh))
            }
            (None, None) => false,
        };
        if spike {
            counts.drops.add(Drop::Teleport);
        } else {
            kept.push(*r);
        }
    }
    *recs = kept;
    counts
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(t: i64, lat: f32) -> Rec {
        Rec::new(1_467_590_400 + t, lat, 114.0, 0, false)
    }

    #[test]
    fn sorts_dedups_and_drops_spikes() {
        // ~110 m per 30 s is 13 km/h; the fix at t=60 jumps 11 km.
        let mut r = vec![
            rec(0, 22.5),
            rec(30, 22.501),
            rec(90, 22.503),
            rec(60, 22.6),
            rec(90, 22.503),
            rec(120, 22.504),
        ];
        let c = clean_plate(&mut r, 150.0);
        assert_eq!(c.reordered, 1);
        assert_eq!(c.drops.get(Drop::DuplicateTimestamp), 1);
        assert_eq!(c.drops.get(Drop::Teleport), 1);
        let times: Vec<i64> = r.iter().map(|x| x.unix() - 1_467_590_400).collect();
        assert_eq!(times, vec![0, 30, 90, 120]);
        // A teleport as the very first fix.
        let mut r = vec![rec(0, 22.7), rec(30, 22.5), rec(60, 22.501)];
        assert_eq!(clean_plate(&mut r, 150.0).drops.get(Drop::Teleport), 1);
        assert_eq!(r.len(), 2);
    }
}
