//! The ground truth of a synthetic world (`world.json`): every parameter the simulator draws from, so the same
//! world can be re-simulated later (e.g. by a multi-vehicle simulator) without this generator.
use chrono::{NaiveDate, TimeZone};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::demand::{blob_density, DemandModel, Hotspot};
use super::drivers::{population, Driver};
use super::preset::Preset;
use cac_core::city::{City, FareRule, PoiKind, SLOTS_PER_DAY};

pub const WORLD_FORMAT_VERSION: u32 = 1;

/// Which hot spot carries each POI's demand.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoiDemand {
    pub name: String,
    pub kind: PoiKind,
    pub cell: u32,
    pub hotspot: usize,
}

/// Trip destinations: a gravity model, P(j | i) ~ attract_j * exp(-d_ij / scale_i).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TripModel {
    pub attract: Vec<f64>,
    pub distance_scale_km: f64,
    /// Trips from airport cells use this (longer) scale.
    pub airport_distance_scale_km: f64,
    pub airport_cells: Vec<u32>,
}

/// Occupied speed by local hour; seeking taxis cruise at `seeking_factor` of it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SpeedModel {
    pub occupied_kmh: [f64; 24],
    pub seeking_factor: f64,
}

impl SpeedModel {
    pub fn shenzhen() -> SpeedModel {
        SpeedModel {
            occupied_kmh: [
                40.0, 42.0, 42.0, 42.0, 40.0, 36.0, 30.0, 22.0, 20.0, 24.0, 28.0, 28.0, 27.0, 28.0,
                28.0, 27.0, 25.0, 21.0, 20.0, 24.0, 28.0, 32.0, 35.0, 38.0,
            ],
            seeking_factor: 0.55,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GpsModel {
    pub sample_secs: u32,
    pub noise_m: f64,
    pub defect_rate: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct World {
    pub format_version: u32,
    pub preset: String,
    pub seed: u64,
    /// First simulated local date (a Monday) and the number of days.
    pub start_date: NaiveDate,
    pub days: u32,
    pub timezone: String,
    pub fare: FareRule,
    /// A passenger leaves after waiting this long.
    pub passenger_max_wait_min: f64,
    /// Chance per minute that a seeking taxi in a cell notices a waiting passenger there.
    pub pickup_prob_per_min: f64,
    pub tick_secs: u32,
    pub demand: DemandModel,
    pub pois: Vec<PoiDemand>,
    pub trips: TripModel,
    pub speeds: SpeedModel,
    pub gps: GpsModel,
    pub drivers: Vec<Driver>,
}

/// Tunables of `build`, with the defaults the presets are calibrated for.
#[derive(Debug, Clone)]
pub struct WorldConfig {
    pub preset: String,
    pub seed: u64,
    pub drivers: usize,
    pub days: u32,
    pub sample_secs: u32,
    pub defect_rate: f64,
    /// Passengers per working driver and day; sets the overall demand level against the fleet.
    pub passengers_per_driver_day: f64,
}

/// Passengers/hour at the peak of each POI kind's hot spot (before calibration) and its profile.
fn poi_hotspot(kind: PoiKind) -> (f64, &'static str) {
    match kind {
        PoiKind::Airport => (160.0, "steady"),
        PoiKind::TrainStation => (55.0, "steady"),
        PoiKind::ShoppingMall => (35.0, "evening"),
        PoiKind::Port => (35.0, "steady"),
        PoiKind::Hospital => (30.0, "daytime"),
    }
}

pub fn build(preset: &Preset, cfg: &WorldConfig) -> World {
    let city = &preset.city;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut hotspots: Vec<Hotspot> = preset.hotspots.clone();
    let mut pois = Vec::new();
    for p in &city.pois {
        let (peak, profile) = poi_hotspot(p.kind);
        pois.push(PoiDemand {
            name: p.name.clone(),
            kind: p.kind,
            cell: city.cell_id(city.cell_at(p.lat, p.lng).expect("POI in city")),
            hotspot: hotspots.len(),
        });
        hotspots.push(Hotspot {
            name: p.name.clone(),
            lat: p.lat,
            lng: p.lng,
            radius_km: 0.5,
            peak_per_hour: peak,
            profile: profile.into(),
        });
    }
    let background = blob_density(city, &preset.population, 0.05);
    let mut demand = DemandModel::new(city, background, hotspots);
    let daily: f64 = demand.weekly_mean_per_hour().iter().sum::<f64>() * 24.0;
    let working = cfg.drivers as f64 * 6.0 / 7.0;
    demand.scale(cfg.passengers_per_driver_day * working / daily.max(1e-9));

    let attract = demand.weekly_mean_per_hour();
    let airport_cells = pois
        .iter()
        .filter(|p| p.kind == PoiKind::Airport)
        .map(|p| p.cell)
        .collect();
    let drivers = population(city, &preset.homes, &preset.downtown, cfg.drivers, &mut rng);
    World {
        format_version: WORLD_FORMAT_VERSION,
        preset: cfg.preset.clone(),
        seed: cfg.seed,
        start_date: NaiveDate::from_ymd_opt(2016, 7, 4).expect("valid date"),
        days: cfg.days,
        timezone: city.timezone.clone(),
        fare: city.fare.clone(),
        passenger_max_wait_min: 10.0,
        pickup_prob_per_min: 0.7,
        tick_secs: 60,
        demand,
        pois,
        trips: TripModel {
            attract,
            distance_scale_km: 4.4,
            airport_distance_scale_km: 12.0,
            airport_cells,
        },
        speeds: SpeedModel::shenzhen(),
        gps: GpsModel {
            sample_secs: cfg.sample_secs,
            noise_m: 15.0,
            defect_rate: cfg.defect_rate,
        },
        drivers,
    }
}

impl World {
    /// Checks a world written elsewhere against `city` (every index inside it, every profile named, every
    /// rate and time usable by the simulator), and derives the hot spots' cells from the hot spots when the
    /// file leaves `hotspot_cells` empty. `build`'s worlds pass it unchanged.
    pub fn validate(&mut self, city: &City) -> anyhow::Result<()> {
        use anyhow::ensure;
        let cells = city.num_cells() as usize;
        let inside = |id: u32| (id as usize) < cells;
        let usable = |v: f64| v.is_finite() && v >= 0.0;
        ensure!(
            self.format_version == WORLD_FORMAT_VERSION,
            "world format {} (this build reads {WORLD_FORMAT_VERSION})",
            self.format_version
        );
        ensure!(
            self.timezone == city.timezone,
            "the world's time zone {} is not its city's {}",
            self.timezone,
            city.timezone
        );
        ensure!(
            self.days > 0 && !self.drivers.is_empty(),
            "a world needs days and drivers"
        );
        ensure!(
            self.tick_secs > 0 && 300 % self.tick_secs == 0,
            "tick_secs must divide a 5-minute slot"
        );
        ensure!(
            self.passenger_max_wait_min > 0.0
                && self.pickup_prob_per_min > 0.0
                && self.pickup_prob_per_min <= 1.0,
            "passenger_max_wait_min must be positive and pickup_prob_per_min in (0, 1]"
        );
        let d = &mut self.demand;
        let named = |name: &str| d.profiles.iter().any(|p| p.name == name);
        ensure!(
            named(&d.background_profile),
            "unknown background profile {:?}",
            d.background_profile
        );
        for h in &d.hotspots {
            ensure!(
                named(&h.profile),
                "hot spot {:?}: unknown profile {:?}",
                h.name,
                h.profile
            );
            ensure!(
                city.cell_at(h.lat, h.lng).is_some()
                    && h.radius_km > 0.0
                    && usable(h.peak_per_hour),
                "hot spot {:?} is outside the city or has no radius or peak",
                h.name
            );
        }
        for p in &d.profiles {
            ensure!(
                p.hourly.iter().chain(&p.daily).all(|&v| usable(v)),
                "profile {:?}: levels must be finite and non-negative",
                p.name
            );
        }
        ensure!(
            d.background_per_hour.len() == cells
                && d.background_per_hour.iter().all(|&v| usable(v)),
            "background_per_hour needs one non-negative rate per cell ({cells})"
        );
        if d.hotspot_cells.is_empty() {
            d.hotspot_cells = d
                .hotspots
                .iter()
                .map(|h| super::demand::spread(city, h))
                .collect();
        }
        ensure!(
            d.hotspot_cells.len() == d.hotspots.len()
                && d.hotspot_cells
                    .iter()
                    .flatten()
                    .all(|&(id, v)| inside(id) && usable(v)),
            "hotspot_cells must list each hot spot's (cell, rate) inside the city"
        );
        for p in &self.pois {
            ensure!(
                inside(p.cell) && p.hotspot < d.hotspots.len(),
                "POI {:?}: cell or hot spot out of range",
                p.name
            );
        }
        let t = &self.trips;
        ensure!(
            t.attract.len() == cells
                && t.attract.iter().all(|&v| usable(v))
                && t.attract.iter().sum::<f64>() > 0.0,
            "trips.attract needs one non-negative weight per cell ({cells}), not all zero"
        );
        ensure!(
            t.distance_scale_km > 0.0
                && t.airport_distance_scale_km > 0.0
                && t.airport_cells.iter().all(|&c| inside(c)),
            "trip distance scales must be positive and airport cells inside the city"
        );
        ensure!(
            self.speeds
                .occupied_kmh
                .iter()
                .all(|&v| v > 0.0 && v.is_finite())
                && self.speeds.seeking_factor > 0.0,
            "speeds must be positive"
        );
        for dr in &self.drivers {
            ensure!(
                inside(dr.zone_cell) && city.is_accessible(city.cell_of_id(dr.zone_cell)),
                "driver {}: zone cell {} is not an accessible cell",
                dr.plate,
                dr.zone_cell
            );
            ensure!(
                dr.shift_len_min > 0
                    && dr.shift_start_min + dr.shift_len_min <= 24 * 60
                    && dr.day_off < 7
                    && (0.0..=1.0).contains(&dr.proficiency)
                    && dr.patience_min > 0.0,
                "driver {}: a shift within one day, a day off 0-6, proficiency in [0, 1] and a positive patience",
                dr.plate
            );
        }
        Ok(())
    }

    /// Unix seconds of local midnight starting simulated day `d`.
    pub fn day_start_unix(&self, city: &City, d: u32) -> i64 {
        let tz: chrono_tz::Tz = city.timezone.parse().expect("city time zone validated");
        let date = self.start_date + chrono::Days::new(d as u64);
        tz.from_local_datetime(&date.and_hms_opt(0, 0, 0).expect("midnight"))
            .earliest()
            .expect("local midnight exists")
            .timestamp()
    }

    /// Day of the week (0 = Monday) of simulated day `d`.
    pub fn weekday(&self, d: u32) -> u32 {
        use chrono::Datelike;
        (self.start_date + chrono::Days::new(d as u64))
            .weekday()
            .num_days_from_monday()
    }

    /// Expected passengers per slot in a cell, for tests and plots.
    pub fn rate(&self, cell: u32, slot: u32, day: u32) -> f64 {
        debug_assert!(slot < SLOTS_PER_DAY);
        self.demand.rates_per_slot(slot, day)[cell as usize]
    }
}
