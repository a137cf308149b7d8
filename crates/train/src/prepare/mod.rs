//! `cac-train prepare`: GPS CSV to the processed data set of `dataset.rs` (docs/design.md §4, §8).
//!
//! Pipeline: stream and parse in parallel chunks (`reader`) -> per plate, in parallel: sort, dedup, drop
//! teleports (`clean`), cut seeking trajectories, fares and traffic observations (`trajectories`) -> merge in
//! plate order into per-split tables (`aggregate`, with the temporal split of `split`) -> atomic write
//! (`Dataset::write_atomic`).
//! Memory: 16 bytes per valid row (the parsed records are grouped per plate), never the CSV text.
pub mod aggregate;
pub mod clean;
pub mod clock;
pub mod from_log;
pub mod reader;
pub mod split;
pub mod trajectories;

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::Instant;

use anyhow::{Context, Result};
use rayon::prelude::*;

use self::clean::{clean_plate, CleanCounts};
use self::clock::LocalClock;
use self::reader::{ChunkStream, Drop, DropCounts, ParseCtx, Rec};
use self::trajectories::{process_plate, PlateOut};
use crate::dataset::{
    Counts, Dataset, DatasetMeta, HumanSummary, Split, SplitMeta, Trajectories, FORMAT_VERSION,
};
use cac_core::city::City;

#[derive(clap::Args, Debug, Clone)]
pub struct PrepareArgs {
    /// GPS CSV, plain or gzip: plate_id,timestamp,lng,lat,occupied (timestamp: unix seconds or local
    /// "YYYY-MM-DD HH:MM:SS").
    #[arg(long, required_unless_present = "decisions")]
    pub gps: Option<PathBuf>,
    /// The city.json the grid comes from.
    #[arg(long, required_unless_present = "decisions")]
    pub city: Option<PathBuf>,
    /// Output data set folder (written to a temporary sibling and renamed into place).
    #[arg(long)]
    pub out: PathBuf,
    /// Reward trade-off: (2 - alpha) * fare on PICKUP, -alpha per other step.
    #[arg(long, default_value_t = 0.8)]
    pub alpha: f64,
    /// The last N calendar days of the log are the test split [default: a quarter of the log's span, at
    /// least 1 and at most 7: 7 of a 28-day month, 1 of `cac-train synth`'s default 7-day week].
    #[arg(long)]
    pub test_days: Option<u32>,
    /// The N days before the test days are the validation split (model selection); earlier days train
    /// [default: as --test-days].
    #[arg(long)]
    pub validation_days: Option<u32>,
    /// A fix implying a faster jump from both neighbours is a teleport.
    #[arg(long, default_value_t = 150.0)]
    pub max_speed_kmh: f64,
    /// A longer silence between fixes ends a trajectory or trip.
    #[arg(long, default_value_t = 10.0)]
    pub max_gap_min: f64,
    /// Instead of GPS: the fleet's decision log (`from_log`).
    #[command(flatten)]
    pub log: from_log::LogArgs,
}

#[derive(Debug, Clone)]
pub struct PrepareSummary {
    pub meta: DatasetMeta,
    pub seconds: f64,
    pub parse_seconds: f64,
    pub bytes_on_disk: u64,
}

pub fn run(args: PrepareArgs) -> Result<()> {
    if let Some(decisions) = &args.log.decisions {
        let base = args
            .log
            .base
            .as_ref()
            .expect("clap requires --base with --decisions");
        from_log::run(
            decisions,
            args.log.outcomes.as_ref(),
            base,
            &args.out,
            args.log.with_history,
        )?;
        return Ok(());
    }
    let s = prepare(&args)?;
    let c = &s.meta.counts;
    let h = &s.meta.human;
    println!(
        "prepare: {} -> {}",
        gps_of(&args)?.display(),
        args.out.display()
    );
    println!(
        "  rows read {}  ({:.2} M rows/s parsing, {:.1} s in all)",
        c.rows_read,
        c.rows_read as f64 / s.parse_seconds.max(1e-9) / 1e6,
        s.seconds
    );
    let dropped: u64 = c.rows_dropped.values().sum();
    let reasons: Vec<String> = c
        .rows_dropped
        .iter()
        .map(|(k, v)| format!("{k} {v}"))
        .collect();
    println!("  rows dropped {dropped}: {}", reasons.join(", "));
    println!("  rows re-sorted (out of order, kept) {}", c.rows_reordered);
    println!(
        "  plates {}  trajectories {} ({} successful)  transitions {}  goal states {}",
        c.plates, c.trajectories, c.successful_trajectories, c.transitions, c.goals
    );
    println!(
        "  humans: mean seek {:.1} min, mean fare {:.1} Yuan, earning efficiency {:.1} Yuan/h, success {:.3}",
        h.mean_seek_minutes, h.mean_fare, h.earning_efficiency_yuan_per_hour, h.success_rate
    );
    for (split, m) in &s.meta.splits {
        println!(
            "  {:<10} {} days ({} .. {}), {} trajectories, {} goal states, humans {:.1} min",
            split.name(),
            m.days.len(),
            m.days.first().map_or("-", String::as_str),
            m.days.last().map_or("-", String::as_str),
            m.trajectories,
            m.goals,
            m.human.mean_seek_minutes
        );
    }
    println!(
        "  {} trajectories cross a split boundary and are in no split",
        s.meta.boundary_trajectories
    );
    println!(
        "  data set {:.1} MB, hash {}",
        s.bytes_on_disk as f64 / 1e6,
        &s.meta.dataset_hash[..16]
    );
    Ok(())
}

fn gps_of(args: &PrepareArgs) -> Result<&PathBuf> {
    args.gps.as_ref().context("--gps is required")
}

/// The valid rows grouped by plate (in file order), with what was read and dropped on the way.
struct Grouped {
    names: Vec<String>,
    per_plate: Vec<Vec<Rec>>,
    rows: u64,
    drops: DropCounts,
}

/// Streams and parses the file, grouping the records by plate in first-appearance order.
fn read_plates(args: &PrepareArgs, city: &City) -> Result<Grouped> {
    let mut stream = ChunkStream::open(gps_of(args)?)?;
    let ctx = ParseCtx {
        cols: stream.cols,
        city,
        tz: city
            .timezone
            .parse()
            .map_err(|_| anyhow::anyhow!("bad time zone"))?,
    };
    let bar = indicatif::ProgressBar::new(stream.file_bytes).with_style(
        indicatif::ProgressStyle::with_template(
            "prepare [{bar:30}] {bytes}/{total_bytes} {msg} {elapsed}",
        )
        .expect("valid template"),
    );
    let started = Instant::now();
    let mut ids: HashMap<Vec<u8>, u32> = HashMap::new();
    let mut names: Vec<String> = Vec::new();
    let mut per_plate: Vec<Vec<Rec>> = Vec::new();
    let mut rows = 0u64;
    let mut drops = DropCounts::default();
    let batch = rayon::current_num_threads().max(1) * 2;
    loop {
        let chunks = stream.next_batch(batch)?;
        if chunks.is_empty() {
            break;
        }
        let parsed: Vec<_> = chunks
            .par_iter()
            .map(|c| reader::parse_chunk(c, &ctx))
            .collect();
        for p in parsed {
            rows += p.rows;
            drops.merge(&p.drops);
            let global: Vec<u32> = p
                .plates
                .into_iter()
                .map(|name| {
                    let next = ids.len() as u32;
                    *ids.entry(name).or_insert_with_key(|k| {
                        names.push(String::from_utf8_lossy(k).into_owned());
                        per_plate.push(Vec::new());
                        next
                    })
                })
                .collect();
            for (local, rec) in p.recs {
                per_plate[global[local as usize] as usize].push(rec);
            }
        }
        bar.set_position(stream.bytes_read.load(Ordering::Relaxed));
        bar.set_message(format!(
            "{:.2} M rows/s",
            rows as f64 / started.elapsed().as_secs_f64().max(1e-9) / 1e6
        ));
    }
    bar.finish_and_clear();
    Ok(Grouped {
        names,
        per_plate,
        rows,
        drops,
    })
}

/// Runs the whole pipeline and writes the data set; returns its metadata and timings.
pub fn prepare(args: &PrepareArgs) -> Result<PrepareSummary> {
    let started = Instant::now();
    anyhow::ensure!(
        (0.0..=2.0).contains(&args.alpha),
        "--alpha must be in [0, 2]"
    );
    let city = City::load(args.city.as_ref().context("--city is required")?)?;
    let Grouped {
        names: plates,
        per_plate,
        rows: rows_read,
        mut drops,
    } = read_plates(args, &city)?;
    let parse_seconds = started.elapsed().as_secs_f64();

    let tz: chrono_tz::Tz = city
        .timezone
        .parse()
        .map_err(|_| anyhow::anyhow!("bad time zone"))?;
    let max_gap = (args.max_gap_min * 60.0).round() as i64;
    let results: Vec<(CleanCounts, PlateOut)> = per_plate
        .into_par_iter()
        .map(|mut recs| {
            let counts = clean_plate(&mut recs, args.max_speed_kmh);
            let out = process_plate(&recs, &city, &mut LocalClock::new(tz), max_gap);
            (counts, out)
        })
        .collect();
    let mut reordered = 0;
    for (c, _) in &results {
        drops.merge(&c.drops);
        reordered += c.reordered;
    }
    let outs: Vec<PlateOut> = results.into_iter().map(|(_, o)| o).collect();
    let all_dates: Vec<i64> = outs.iter().flat_map(|o| o.dates.iter().copied()).collect();
    let days = split::DaySplit::new(&all_dates, args.validation_days, args.test_days)
        .map_err(anyhow::Error::msg)?;
    let tables = aggregate::merge(&city, &outs, args.alpha, &days);
    drop(outs);

    let tj = &tables.trajectories;
    let all = humans(tj, plates.len(), |_| true);
    let splits = Split::ALL
        .iter()
        .map(|&split| {
            let h = humans(tj, plates.len(), |j| tj.split[j] == split.id());
            let dates = &tables.dates[split.id() as usize];
            let meta = SplitMeta {
                days: dates.iter().map(|&d| split::date_string(d)).collect(),
                trajectories: h.trajectories,
                successful_trajectories: h.successful,
                goals: tables.splits[split.id() as usize].goals.state.len() as u64,
                human: h.summary,
                driver_earnings_per_hour: h.per_driver,
            };
            (split, meta)
        })
        .collect();
    let meta = DatasetMeta {
        format_version: FORMAT_VERSION,
        created_at: chrono::Utc::now().to_rfc3339(),
        source: gps_of(args)?.display().to_string(),
        alpha: args.alpha,
        splits,
        boundary_trajectories: tables.boundary_trajectories,
        counts: Counts {
            rows_read,
            rows_dropped: Drop::ALL
                .iter()
                .map(|d| (d.name().to_string(), drops.get(*d)))
                .collect(),
            rows_reordered: reordered,
            plates: plates.len() as u64,
            trajectories: tj.len() as u64,
            successful_trajectories: all.successful,
            transitions: tables.transitions.len() as u64,
            goals: tables
                .splits
                .iter()
                .map(|s| s.goals.state.len() as u64)
                .sum(),
        },
        human: all.summary,
        plates,
        files: Default::default(),
        dataset_hash: String::new(),
    };
    let dataset = Dataset {
        city,
        transitions: tables.transitions,
        trajectories: tables.trajectories,
        splits: tables.splits,
        meta,
    };
    let meta = dataset
        .write_atomic(&args.out)
        .with_context(|| format!("writing data set {}", args.out.display()))?;
    let bytes_on_disk = std::fs::read_dir(&args.out)?
        .filter_map(|e| e.ok()?.metadata().ok())
        .map(|m| m.len())
        .sum();
    Ok(PrepareSummary {
        meta,
        seconds: started.elapsed().as_secs_f64(),
        parse_seconds,
        bytes_on_disk,
    })
}

/// The humans' outcomes over the trajectories `keep` selects (real GPS clock).
struct Humans {
    trajectories: u64,
    successful: u64,
    summary: HumanSummary,
    per_driver: Vec<f64>,
}

fn humans(tj: &Trajectories, drivers: usize, keep: impl Fn(usize) -> bool) -> Humans {
    let mut fare_sum = vec![0f64; drivers];
    let mut seek_sum = vec![0f64; drivers];
    let (mut n, mut ok, mut total_fare, mut total_seek) = (0u64, 0u64, 0f64, 0f64);
    for j in (0..tj.len()).filter(|&j| keep(j)) {
        n += 1;
        if tj.success[j] == 1 {
            ok += 1;
            total_fare += tj.fare[j] as f64;
            total_seek += tj.seek_minutes[j] as f64;
            fare_sum[tj.driver[j] as usize] += tj.fare[j] as f64;
            seek_sum[tj.driver[j] as usize] += tj.seek_minutes[j] as f64;
        }
    }
    let per_hour = |fare: f64, minutes: f64| {
        if minutes > 0.0 {
            fare / (minutes / 60.0)
        } else {
            0.0
        }
    };
    Humans {
        trajectories: n,
        successful: ok,
        summary: HumanSummary {
            mean_seek_minutes: total_seek / ok.max(1) as f64,
            mean_fare: total_fare / ok.max(1) as f64,
            earning_efficiency_yuan_per_hour: per_hour(total_fare, total_seek),
            success_rate: ok as f64 / n.max(1) as f64,
        },
        per_driver: fare_sum
            .iter()
            .zip(&seek_sum)
            .map(|(f, s)| per_hour(*f, *s))
            .collect(),
    }
}
