//! `cac-train synth`: a synthetic Shenzhen-like taxi world and its GPS log (docs/design.md §8).
//!
//! Output folder: `gps.csv.gz` (`plate_id,timestamp,lng,lat,occupied`, timestamp = unix seconds, UTC-based;
//! rows grouped by day, then plate, in time order except for injected defects), `city.json`, `world.json` (the
//! ground truth, enough to re-simulate), `demand.png` and `summary.json` (what the generator printed).
//! Days are simulated independently (shifts end the same day) with one ChaCha stream per day, so the output is
//! identical for a seed whatever the number of threads.
pub mod demand;
pub mod drivers;
pub mod gps;
pub mod heatmap;
pub mod preset;
pub mod roads;
pub mod sim;
pub mod world;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

use self::gps::DefectCounts;
use self::sim::{Sim, SimStats};
use self::world::{World, WorldConfig};
use crate::dataset::write_dir_atomic;

#[derive(clap::Args, Debug, Clone)]
pub struct SynthArgs {
    /// City preset: shenzhen (40 x 50 cells) or tiny (10 x 12, for tests).
    #[arg(long, default_value = "shenzhen")]
    pub preset: String,
    /// Simulate a world written elsewhere (a `world.json` of another generator: its demand, trips, speeds
    /// and drivers, on its preset's grid) instead of building one; it is checked first
    /// ([`world::World::validate`]). Its own seed, days and drivers are used.
    #[arg(long, conflicts_with_all = ["seed", "drivers", "days", "passengers_per_driver_day"])]
    pub world: Option<PathBuf>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output folder (replaced atomically).
    #[arg(long)]
    pub out: PathBuf,
    /// Number of drivers (default: the preset's, 600 for shenzhen).
    #[arg(long)]
    pub drivers: Option<usize>,
    /// Simulated days from Monday 2016-07-04 (default: the preset's, 7 for shenzhen).
    #[arg(long)]
    pub days: Option<u32>,
    /// Seconds between GPS fixes of a taxi.
    #[arg(long, default_value_t = 30)]
    pub sample_secs: u32,
    /// Share of rows turned into defects (missing field, NaN, outside the box, duplicate timestamp, out of
    /// order, teleport), kinds drawn uniformly.
    #[arg(long, default_value_t = 0.01)]
    pub defect_rate: f64,
    /// Passengers per working driver and day: the demand level against the fleet. 24 gives a human mean seek
    /// of about 24 minutes with 600 drivers; a denser fleet finds passengers faster at the same ratio (3000
    /// drivers: use about 16 for the same seek time).
    #[arg(long, default_value_t = 24.0)]
    pub passengers_per_driver_day: f64,
}

/// What `synth` prints, also written as `summary.json`.
#[derive(Debug, Clone, Serialize)]
pub struct SynthSummary {
    pub drivers: usize,
    pub days: u32,
    pub rows: u64,
    pub passengers: u64,
    pub pickups: u64,
    pub mean_seek_minutes: f64,
    pub mean_fare: f64,
    pub mean_trip_km: f64,
    pub unfinished_seeks: u64,
    pub pickup_share_by_kind: std::collections::BTreeMap<String, f64>,
    pub defects: DefectCounts,
    pub defect_rate: f64,
    pub seconds: f64,
}

pub fn run(args: SynthArgs) -> Result<()> {
    let s = generate(&args)?;
    println!(
        "synth: {} drivers x {} days -> {}",
        s.drivers,
        s.days,
        args.out.display()
    );
    println!(
        "  rows {}  passengers {}  pickups {}  unfinished seeks {}",
        s.rows, s.passengers, s.pickups, s.unfinished_seeks
    );
    println!(
        "  humans: mean seek {:.1} min, mean fare {:.1} Yuan, mean trip {:.1} km",
        s.mean_seek_minutes, s.mean_fare, s.mean_trip_km
    );
    let shares: Vec<String> = s
        .pickup_share_by_kind
        .iter()
        .map(|(k, v)| format!("{k} {:.1}%", v * 100.0))
        .collect();
    println!("  pickups by POI kind: {}", shares.join(", "));
    let kinds: Vec<String> = s
        .defects
        .by_kind
        .iter()
        .map(|(k, v)| format!("{k} {v}"))
        .collect();
    println!(
        "  defects {} ({:.2}% of rows): {}",
        s.defects.defective(),
        s.defect_rate * 100.0,
        kinds.join(", ")
    );
    println!("  took {:.1} s", s.seconds);
    Ok(())
}

/// Generates the world and writes the output folder; returns the summary.
pub fn generate(args: &SynthArgs) -> Result<SynthSummary> {
    let started = Instant::now();
    anyhow::ensure!(
        (0.0..=0.5).contains(&args.defect_rate),
        "--defect-rate must be in [0, 0.5]"
    );
    anyhow::ensure!(
        (1..=3600).contains(&args.sample_secs),
        "--sample-secs must be in 1..=3600"
    );
    if let Some(path) = &args.world {
        let mut world = crate::sim::fleet::load_world(path)?;
        let preset = preset::by_name(&world.preset)?;
        world.validate(&preset.city)?;
        world.gps.sample_secs = args.sample_secs;
        world.gps.defect_rate = args.defect_rate;
        return simulate(args, &preset.city, &world, started);
    }
    let preset = preset::by_name(&args.preset)?;
    let cfg = WorldConfig {
        preset: args.preset.clone(),
        seed: args.seed,
        drivers: args.drivers.unwrap_or(preset.default_drivers),
        days: args.days.unwrap_or(preset.default_days),
        sample_secs: args.sample_secs,
        defect_rate: args.defect_rate,
        passengers_per_driver_day: args.passengers_per_driver_day,
    };
    anyhow::ensure!(
        cfg.drivers > 0 && cfg.days > 0,
        "--drivers and --days must be positive"
    );
    let world = world::build(&preset, &cfg);
    simulate(args, &preset.city, &world, started)
}

/// Simulates `world` and writes the output folder; returns the summary.
fn simulate(
    args: &SynthArgs,
    city: &cac_core::city::City,
    world: &World,
    started: Instant,
) -> Result<SynthSummary> {
    let sim = Sim::new(city, world);

    let mut stats = SimStats::default();
    let mut defects = DefectCounts::default();
    write_dir_atomic(&args.out, |dir| {
        std::fs::write(dir.join("city.json"), city.to_json())?;
        std::fs::write(dir.join("world.json"), serde_json::to_string_pretty(world)?)?;
        heatmap::write_demand_png(&dir.join("demand.png"), city, world)?;
        write_gps(
            &dir.join("gps.csv.gz"),
            &sim,
            city,
            world,
            &mut stats,
            &mut defects,
        )?;
        Ok(())
    })?;

    let n = stats.pickups.max(1) as f64;
    let summary = SynthSummary {
        drivers: world.drivers.len(),
        days: world.days,
        rows: defects.rows,
        passengers: stats.passengers,
        pickups: stats.pickups,
        mean_seek_minutes: stats.seek_minutes_sum / n,
        mean_fare: stats.fare_sum / n,
        mean_trip_km: stats.trip_km_sum / n,
        unfinished_seeks: stats.unfinished_seeks,
        pickup_share_by_kind: stats
            .pickups_by_kind
            .iter()
            .map(|(k, v)| (k.clone(), *v as f64 / n))
            .collect(),
        defect_rate: defects.defective() as f64 / defects.rows.max(1) as f64,
        defects,
        seconds: started.elapsed().as_secs_f64(),
    };
    std::fs::write(
        args.out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    Ok(summary)
}

/// Simulates the days in parallel batches and appends each as a gzip member, in day order.
fn write_gps(
    path: &Path,
    sim: &Sim,
    city: &cac_core::city::City,
    world: &World,
    stats: &mut SimStats,
    defects: &mut DefectCounts,
) -> Result<()> {
    let mut file = std::io::BufWriter::new(
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?,
    );
    file.write_all(&gps::gzip_member(gps::HEADER.as_bytes())?)?;
    let open: Vec<u32> = (0..city.num_cells())
        .filter(|&i| city.is_accessible(city.cell_of_id(i)))
        .collect();
    let bar = indicatif::ProgressBar::new(world.days as u64).with_style(
        indicatif::ProgressStyle::with_template("synth [{bar:30}] day {pos}/{len} {elapsed}")
            .expect("valid template"),
    );
    let batch = (rayon::current_num_threads() * 2).max(1) as u32;
    for first in (0..world.days).step_by(batch as usize) {
        let days: Vec<u32> = (first..(first + batch).min(world.days)).collect();
        let done: Vec<Result<(Vec<u8>, SimStats, DefectCounts)>> = days
            .par_iter()
            .map(|&d| {
                let out = sim.run_day(d);
                let mut rng = ChaCha8Rng::seed_from_u64(world.seed ^ 0x6a09_e667_f3bc_c908);
                rng.set_stream(1 + d as u64);
                let mut text = Vec::new();
                let mut counts = DefectCounts::default();
                let injector = gps::Injector {
                    city,
                    open_cells: &open,
                    rate: world.gps.defect_rate,
                };
                for (driver, rows) in &out.rows {
                    injector.write_plate(
                        &mut text,
                        &world.drivers[*driver].plate,
                        rows,
                        &mut rng,
                        &mut counts,
                    );
                }
                Ok((gps::gzip_member(&text)?, out.stats, counts))
            })
            .collect();
        for r in done {
            let (bytes, s, c) = r?;
            file.write_all(&bytes)?;
            stats.merge(&s);
            defects.merge(&c);
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    file.flush()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::gps::Injector;
    use super::sim::GpsRow;
    use super::*;
    use cac_core::city::PoiKind;

    fn tiny_world(drivers: usize) -> (preset::Preset, World) {
        let p = preset::tiny();
        let cfg = WorldConfig {
            preset: "tiny".into(),
            seed: 11,
            drivers,
            days: 1,
            sample_secs: 30,
            defect_rate: 0.0,
            passengers_per_driver_day: 24.0,
        };
        let w = world::build(&p, &cfg);
        (p, w)
    }

    #[test]
    fn demand_peaks_where_configured() {
        let (p, w) = tiny_world(20);
        let city = &p.city;
        let (lat, lng) = p.downtown[0];
        let downtown = city.cell_id(city.cell_at(lat, lng).unwrap());
        let airport = w
            .pois
            .iter()
            .find(|q| q.kind == PoiKind::Airport)
            .unwrap()
            .cell;
        let monday = 0;
        assert!(w.rate(downtown, 8 * 12, monday) > 4.0 * w.rate(downtown, 3 * 12, monday));
        assert!(
            w.rate(downtown, 8 * 12, monday) > 1.5 * w.rate(downtown, 8 * 12, 6),
            "weekday commute"
        );
        let (a, b) = (
            w.rate(airport, 10 * 12, monday),
            w.rate(airport, 16 * 12, monday),
        );
        assert!((a - b).abs() < 0.1 * a, "airport steady: {a} vs {b}");
        for &id in &city.inaccessible {
            assert_eq!(w.rate(id, 8 * 12, monday), 0.0);
        }
    }

    #[test]
    fn taxis_never_enter_inaccessible_cells_and_days_are_deterministic() {
        let (p, w) = tiny_world(25);
        let sim = Sim::new(&p.city, &w);
        let a = sim.run_day(0);
        let mut rows = 0;
        for (_, rs) in &a.rows {
            for r in rs {
                let c = p.city.cell_at(r.lat, r.lng).expect("inside the box");
                assert!(p.city.is_accessible(c), "{r:?}");
                rows += 1;
            }
            assert!(rs.windows(2).all(|w| w[0].ts < w[1].ts));
        }
        assert!(
            rows > 10_000 && a.stats.pickups > 50,
            "{rows} rows, {} pickups",
            a.stats.pickups
        );
        let b = sim.run_day(0);
        assert_eq!(a.rows, b.rows);
        assert_eq!(a.stats, b.stats);
    }

    #[test]
    fn defects_come_at_the_configured_rate() {
        let city = preset::tiny().city;
        let open: Vec<u32> = (0..city.num_cells())
            .filter(|&i| city.is_accessible(city.cell_of_id(i)))
            .collect();
        let (lat, lng) = city.cell_center(city.cell_of_id(open[0]));
        let rows: Vec<GpsRow> = (0..20_000)
            .map(|k| GpsRow {
                ts: 1_467_590_400 + 30 * k,
                lat,
                lng,
                occupied: false,
            })
            .collect();
        let injector = Injector {
            city: &city,
            open_cells: &open,
            rate: 0.1,
        };
        let mut out = Vec::new();
        let mut counts = DefectCounts::default();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        injector.write_plate(&mut out, "P", &rows, &mut rng, &mut counts);
        let rate = counts.defective() as f64 / counts.rows as f64;
        assert!((0.09..0.11).contains(&rate), "{rate}");
        assert_eq!(counts.by_kind.len(), 6);
        assert_eq!(
            counts.rows as usize,
            String::from_utf8(out).unwrap().lines().count()
        );
    }

    #[test]
    fn a_world_written_elsewhere_is_checked_completed_and_simulated_like_a_built_one() {
        let (p, built) = tiny_world(12);
        let city = &p.city;
        // A built world passes unchanged.
        let mut same = built.clone();
        same.validate(city).unwrap();
        assert_eq!(same, built);
        // A file may leave the hot spots' cells out: they are derived as the generator does.
        let mut bare = built.clone();
        bare.demand.hotspot_cells.clear();
        bare.validate(city).unwrap();
        // (`build` scales the rates after spreading them, so they agree to rounding.)
        let (a, b) = (&bare.demand.hotspot_cells, &built.demand.hotspot_cells);
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().flatten().zip(b.iter().flatten()) {
            assert_eq!(x.0, y.0);
            assert!((x.1 - y.1).abs() <= 1e-9 * y.1.abs(), "{x:?} vs {y:?}");
        }
        assert_eq!(a.iter().flatten().count(), b.iter().flatten().count());
        // A world read back from its file simulates the same day as the world itself.
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("world.json");
        std::fs::write(&file, serde_json::to_string(&bare).unwrap()).unwrap();
        let args = SynthArgs {
            preset: "ignored: the world names its preset".into(),
            world: Some(file),
            seed: 1,
            out: dir.path().join("out"),
            drivers: None,
            days: None,
            sample_secs: 30,
            defect_rate: 0.0,
            passengers_per_driver_day: 24.0,
        };
        let summary = generate(&args).unwrap();
        let direct = Sim::new(city, &bare).run_day(0);
        assert_eq!(summary.drivers, 12);
        assert_eq!(summary.pickups, direct.stats.pickups);
        // What cannot be simulated is refused with the reason.
        let inaccessible = city.inaccessible[0];
        let mut broken = built.clone();
        broken.drivers[0].zone_cell = inaccessible;
        let err = broken.validate(city).unwrap_err().to_string();
        assert!(err.contains("not an accessible cell"), "{err}");
        let mut unknown = built.clone();
        unknown.demand.hotspots[0].profile = "carnival".into();
        assert!(unknown.validate(city).is_err());
        let mut short = built;
        short.trips.attract.pop();
        assert!(short.validate(city).is_err());
    }
}
