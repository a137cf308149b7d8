//! The human driver population (paper Fig. 1): comfort zones, airport queuers, downtown and mall drivers,
//! roamers; each with a proficiency (how well they know where demand is) and a shift.
use rand::seq::IndexedRandom;
use rand::Rng;
use rand_distr::{Beta, Distribution};
use serde::{Deserialize, Serialize};

use super::demand::{blob_density, Blob};
use cac_core::city::{Cell, City, PoiKind};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Archetype {
    /// Works a comfort zone around home.
    Home,
    /// Works the business districts.
    Downtown,
    /// Works around one shopping mall.
    Mall,
    /// Queues at the airport for long trips and drives back after each one.
    Airport,
    /// Goes wherever it thinks demand is, within a wide radius of where it is.
    Roamer,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Driver {
    pub plate: String,
    pub archetype: Archetype,
    /// Centre of the comfort zone (cell id) and its Chebyshev radius in cells.
    pub zone_cell: u32,
    pub zone_radius: u32,
    /// 0 = picks targets at random in the zone, 1 = always the best-known demand.
    pub proficiency: f64,
    /// Shift start and length in minutes after local midnight; shifts end the same day.
    pub shift_start_min: u32,
    pub shift_len_min: u32,
    /// Day of the week (0 = Monday) the driver does not work.
    pub day_off: u32,
    /// Mean minutes the driver waits at a chosen spot before trying another.
    pub patience_min: f64,
}

fn sample_weighted(rng: &mut impl Rng, weights: &[f64]) -> usize {
    let total: f64 = weights.iter().sum();
    let mut u = rng.random::<f64>() * total;
    for (i, w) in weights.iter().enumerate() {
        if u < *w {
            return i;
        }
        u -= w;
    }
    weights.len() - 1
}

fn shift(rng: &mut impl Rng) -> (u32, u32) {
    let u: f64 = rng.random();
    let (start_h, len_h) = if u < 0.35 {
        (rng.random_range(6.0..8.0), rng.random_range(9.0..11.0))
    } else if u < 0.6 {
        (rng.random_range(8.0..12.0), rng.random_range(8.0..10.0))
    } else if u < 0.9 {
        (rng.random_range(14.0..16.5), rng.random_range(7.0..9.0))
    } else {
        (rng.random_range(0.0..1.0), rng.random_range(6.0..8.0))
    };
    let start = (start_h * 60.0) as u32;
    let len = ((len_h * 60.0) as u32).min(24 * 60 - 20 - start);
    (start, len)
}

/// Draws `n` drivers: homes from the `homes` density, archetypes by share, proficiency ~ Beta(2, 2.5).
pub fn population(
    city: &City,
    homes: &[Blob],
    downtown: &[(f64, f64)],
    n: usize,
    rng: &mut impl Rng,
) -> Vec<Driver> {
    let home_density = blob_density(city, homes, 0.02);
    let cell_of =
        |lat: f64, lng: f64| city.cell_id(city.cell_at(lat, lng).expect("inside the city"));
    let airports: Vec<u32> = city
        .pois
        .iter()
        .filter(|p| p.kind == PoiKind::Airport)
        .map(|p| cell_of(p.lat, p.lng))
        .collect();
    let malls: Vec<u32> = city
        .pois
        .iter()
        .filter(|p| p.kind == PoiKind::ShoppingMall)
        .map(|p| cell_of(p.lat, p.lng))
        .collect();
    let centres: Vec<u32> = downtown
        .iter()
        .map(|&(lat, lng)| cell_of(lat, lng))
        .collect();
    let skill = Beta::new(2.0, 2.5).expect("valid beta");
    (0..n)
        .map(|i| {
            let home = sample_weighted(rng, &home_density) as u32;
            let u: f64 = rng.random();
            let (archetype, zone_cell, zone_radius) = match u {
                _ if u < 0.45 => (Archetype::Home, home, rng.random_range(3..=6)),
                _ if u < 0.70 && !centres.is_empty() => (
                    Archetype::Downtown,
                    *centres.choose(rng).unwrap(),
                    rng.random_range(2..=4),
                ),
                _ if u < 0.80 && !malls.is_empty() => {
                    (Archetype::Mall, *malls.choose(rng).unwrap(), 2)
                }
                _ if u < 0.90 && !airports.is_empty() => {
                    (Archetype::Airport, *airports.choose(rng).unwrap(), 1)
                }
                _ => (Archetype::Roamer, home, 8),
            };
            let (shift_start_min, shift_len_min) = shift(rng);
            Driver {
                plate: format!("B{:05}", i + 1),
                archetype,
                zone_cell,
                zone_radius,
                proficiency: skill.sample(rng),
                shift_start_min,
                shift_len_min,
                day_off: rng.random_range(0..7),
                patience_min: if archetype == Archetype::Airport {
                    45.0
                } else {
                    rng.random_range(2.0..8.0)
                },
            }
        })
        .collect()
}

/// Accessible cells within `radius` (Chebyshev) of `centre`.
pub fn zone_cells(city: &City, centre: u32, radius: u32) -> Vec<u32> {
    let c = city.cell_of_id(centre);
    let r = radius as i32;
    let mut out = Vec::new();
    for dr in -r..=r {
        for dc in -r..=r {
            if let Some(n) = city.offset(c, dr, dc).filter(|n| city.is_accessible(*n)) {
                out.push(city.cell_id(n));
            }
        }
    }
    out
}

fn chebyshev(a: Cell, b: Cell) -> u32 {
    a.row.abs_diff(b.row).max(a.col.abs_diff(b.col))
}

/// The next spot to seek at: a few candidates from the zone scored by a mix of known demand (weighted by
/// proficiency) and whim, with a small cost for distance.
pub fn choose_target(
    city: &City,
    driver: &Driver,
    zone: &[u32],
    here: u32,
    rates: &[f64],
    rng: &mut impl Rng,
) -> u32 {
    if driver.archetype == Archetype::Airport && rng.random::<f64>() < 0.85 {
        return driver.zone_cell;
    }
    let roam;
    let zone = if driver.archetype == Archetype::Roamer {
        roam = zone_cells(city, here, driver.zone_radius);
        &roam
    } else {
        zone
    };
    if zone.is_empty() {
        return here;
    }
    let candidates: Vec<u32> = (0..10).map(|_| *zone.choose(rng).unwrap()).collect();
    let best_rate = candidates
        .iter()
        .map(|&c| rates[c as usize])
        .fold(1e-9, f64::max);
    let q = driver.proficiency;
    let here_cell = city.cell_of_id(here);
    candidates
        .into_iter()
        .map(|c| {
            let d = chebyshev(here_cell, city.cell_of_id(c)) as f64;
            let score =
                q * rates[c as usize] / best_rate + (1.0 - q) * rng.random::<f64>() - 0.02 * d;
            (c, score)
        })
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .map_or(here, |(c, _)| c)
}
