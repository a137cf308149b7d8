//! Passenger demand: a time-varying Poisson rate per cell, built from a background density and hot spots, each
//! with a named daily/weekly profile. Everything here is plain data so `world.json` can re-create it exactly.
use serde::{Deserialize, Serialize};

use cac_core::city::{Cell, City, SLOTS_PER_DAY};

/// A daily curve (24 hourly levels, linearly interpolated) times a day-of-week factor (Monday first).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Profile {
    pub name: String,
    pub hourly: [f64; 24],
    pub daily: [f64; 7],
}

impl Profile {
    /// Level at a 5-minute slot of a day of the week (the value at the slot's middle).
    pub fn level(&self, slot: u32, day: u32) -> f64 {
        let h = (slot as f64 + 0.5) * 24.0 / SLOTS_PER_DAY as f64 - 0.5;
        let h = if h < 0.0 { h + 24.0 } else { h };
        let i = h.floor() as usize % 24;
        let f = h - h.floor();
        let v = self.hourly[i] * (1.0 - f) + self.hourly[(i + 1) % 24] * f;
        v * self.daily[day as usize % 7]
    }
}

/// The standard profiles; hot spots refer to them by name.
pub fn standard_profiles() -> Vec<Profile> {
    let weekday = [1.0, 1.0, 1.0, 1.0, 1.05, 0.45, 0.4];
    vec![
        Profile {
            // Commuters: sharp morning and evening peaks on working days.
            name: "commute".into(),
            hourly: [
                0.08, 0.05, 0.04, 0.03, 0.05, 0.15, 0.45, 1.0, 1.6, 1.2, 0.6, 0.5, 0.55, 0.5, 0.5,
                0.55, 0.7, 1.1, 1.6, 1.3, 0.8, 0.5, 0.3, 0.15,
            ],
            daily: weekday,
        },
        Profile {
            // Airports and stations: steady from early morning to late night.
            name: "steady".into(),
            hourly: [
                0.45, 0.3, 0.2, 0.15, 0.15, 0.3, 0.7, 0.9, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0,
                1.0, 1.0, 1.0, 1.0, 1.0, 0.95, 0.85, 0.65,
            ],
            daily: [1.0, 0.95, 0.95, 0.95, 1.15, 1.05, 1.15],
        },
        Profile {
            // Shopping malls: afternoon and evening, busier at weekends.
            name: "evening".into(),
            hourly: [
                0.2, 0.1, 0.05, 0.02, 0.02, 0.02, 0.05, 0.1, 0.15, 0.25, 0.4, 0.55, 0.6, 0.6, 0.6,
                0.65, 0.75, 0.9, 1.1, 1.35, 1.5, 1.3, 0.9, 0.5,
            ],
            daily: [0.85, 0.85, 0.85, 0.9, 1.1, 1.4, 1.3],
        },
        Profile {
            // Hospitals: daytime, quieter at weekends.
            name: "daytime".into(),
            hourly: [
                0.1, 0.08, 0.06, 0.05, 0.05, 0.08, 0.2, 0.55, 1.0, 1.2, 1.2, 1.1, 0.8, 0.9, 1.1,
                1.1, 1.0, 0.8, 0.5, 0.35, 0.25, 0.2, 0.15, 0.12,
            ],
            daily: [1.1, 1.05, 1.0, 1.0, 1.0, 0.7, 0.6],
        },
        Profile {
            // Everything else: people going about their day.
            name: "background".into(),
            hourly: [
                0.3, 0.2, 0.12, 0.08, 0.08, 0.15, 0.4, 0.8, 1.0, 0.9, 0.85, 0.9, 1.0, 0.95, 0.9,
                0.9, 0.95, 1.0, 1.05, 1.05, 1.0, 0.9, 0.7, 0.5,
            ],
            daily: [1.0, 1.0, 1.0, 1.0, 1.05, 0.95, 0.9],
        },
    ]
}

/// A demand hot spot: a Gaussian bump of `peak_per_hour` passengers/hour at its centre cell.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hotspot {
    pub name: String,
    pub lat: f64,
    pub lng: f64,
    pub radius_km: f64,
    pub peak_per_hour: f64,
    pub profile: String,
}

/// The demand model: per-cell rates (passengers per hour before profiles) for the background and each hot spot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemandModel {
    pub profiles: Vec<Profile>,
    pub background_profile: String,
    /// Background passengers/hour per cell id (0 on inaccessible cells).
    pub background_per_hour: Vec<f64>,
    pub hotspots: Vec<Hotspot>,
    /// Per hot spot, the (cell id, passengers/hour) it contributes; derived from the hot spot, stored so the model
    /// is self-contained.
    pub hotspot_cells: Vec<Vec<(u32, f64)>>,
}

impl DemandModel {
    /// Spreads the hot spots over accessible cells; `background_per_hour` must already be per cell.
    pub fn new(city: &City, background_per_hour: Vec<f64>, hotspots: Vec<Hotspot>) -> DemandModel {
        let hotspot_cells = hotspots.iter().map(|h| spread(city, h)).collect();
        DemandModel {
            profiles: standard_profiles(),
            background_profile: "background".into(),
            background_per_hour,
            hotspots,
            hotspot_cells,
        }
    }

    fn profile(&self, name: &str) -> &Profile {
        self.profiles
            .iter()
            .find(|p| p.name == name)
            .unwrap_or_else(|| panic!("unknown demand profile {name:?}"))
    }

    /// Multiplies every rate by `k` (used to calibrate total demand to the fleet size).
    pub fn scale(&mut self, k: f64) {
        self.background_per_hour.iter_mut().for_each(|v| *v *= k);
        for h in &mut self.hotspots {
            h.peak_per_hour *= k;
        }
        for cells in &mut self.hotspot_cells {
            cells.iter_mut().for_each(|(_, v)| *v *= k);
        }
    }

    /// Expected arrivals per 5-minute slot in every cell id at (slot, day).
    pub fn rates_per_slot(&self, slot: u32, day: u32) -> Vec<f64> {
        let to_slot = 5.0 / 60.0;
        let bg = self.profile(&self.background_profile).level(slot, day) * to_slot;
        let mut out: Vec<f64> = self.background_per_hour.iter().map(|v| v * bg).collect();
        for (h, cells) in self.hotspots.iter().zip(&self.hotspot_cells) {
            let k = self.profile(&h.profile).level(slot, day) * to_slot;
            for &(id, v) in cells {
                out[id as usize] += v * k;
            }
        }
        out
    }

    /// Mean passengers per hour of every cell over the week.
    pub fn weekly_mean_per_hour(&self) -> Vec<f64> {
        let mut sum = vec![0.0; self.background_per_hour.len()];
        let n = (SLOTS_PER_DAY * 7) as f64;
        for day in 0..7 {
            for slot in 0..SLOTS_PER_DAY {
                for (s, r) in sum.iter_mut().zip(self.rates_per_slot(slot, day)) {
                    *s += r * 12.0 / n;
                }
            }
        }
        sum
    }
}

/// A hot spot's passengers/hour per accessible cell: its Gaussian bump cut at 1 % of the peak.
pub fn spread(city: &City, h: &Hotspot) -> Vec<(u32, f64)> {
    let reach = (3.0 * h.radius_km / (city.cell_m / 1000.0)).ceil() as i32 + 1;
    let Some(centre) = city.cell_at(h.lat, h.lng) else {
        return Vec::new();
    };
    let mut out = Vec::new();
    for dr in -reach..=reach {
        for dc in -reach..=reach {
            let Some(c) = city.offset(centre, dr, dc) else {
                continue;
            };
            if !city.is_accessible(c) {
                continue;
            }
            let d = City::distance_km(city.cell_center(c), city.cell_center(centre));
            let w = (-0.5 * (d / h.radius_km).powi(2)).exp();
            if w > 0.01 {
                out.push((city.cell_id(c), h.peak_per_hour * w));
            }
        }
    }
    out
}

/// A Gaussian density bump in (lat, lng), used for background population and driver homes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Blob {
    pub lat: f64,
    pub lng: f64,
    pub radius_km: f64,
    pub weight: f64,
}

/// Density of a sum of blobs at each cell id (0 on inaccessible cells).
pub fn blob_density(city: &City, blobs: &[Blob], floor: f64) -> Vec<f64> {
    (0..city.num_cells())
        .map(|id| {
            let c: Cell = city.cell_of_id(id);
            if !city.is_accessible(c) {
                return 0.0;
            }
            let p = city.cell_center(c);
            floor
                + blobs
                    .iter()
                    .map(|b| {
                        let d = City::distance_km(p, (b.lat, b.lng));
                        b.weight * (-0.5 * (d / b.radius_km).powi(2)).exp()
                    })
                    .sum::<f64>()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commute_peaks_and_steady_stays_flat() {
        let p = standard_profiles();
        let commute = &p[0];
        let steady = &p[1];
        assert!(commute.level(8 * 12 + 6, 1) > 5.0 * commute.level(3 * 12, 1));
        assert!(commute.level(8 * 12 + 6, 6) < 0.5 * commute.level(8 * 12 + 6, 1));
        let (a, b) = (steady.level(10 * 12, 2), steady.level(16 * 12, 2));
        assert!((a - b).abs() < 1e-9);
    }
}
