//! The same mixed-world runs three ways, side by side: in process as every results table runs them (draws
//! from the world's generator), in process with the server's seeded draws (the served run's twin), and
//! through the server. The twin and the served run make the same draws from distributions computed by two
//! builders from the same events: they agree run for run unless a probability differs in its last bits
//! between the two (libtorch's and the host form's arithmetic) and a draw lands on the boundary it moves.
use anyhow::Context;

use crate::served::{Endpoints, LoopStats, ServedPolicy};
use cac_train::dataset::{Dataset, Split};
use cac_train::sim::data_env::EvalPolicy;
use cac_train::sim::eval_set::EvalSet;
use cac_train::sim::fleet::{load_world, run_share_recorded};
use cac_train::sim::metrics::{MetricSpread, Metrics};
use cac_train::sim::mixed_world::{MixedWorld, SeekSink, Unrecorded};
use cac_train::sim::policies::{CheckpointPolicy, Draw, Model};

pub struct LoopArgs {
    pub data: std::path::PathBuf,
    pub world: std::path::PathBuf,
    /// The checkpoint the server serves (scored in process beside it).
    pub model: std::path::PathBuf,
    pub split: Split,
    pub shares: Vec<f64>,
    /// Evaluation seeds 0..seeds, each `MIXED_WINDOWS` runs (as `cac-train eval --world`).
    pub seeds: u64,
    pub hail: bool,
    /// The in-process runs discount by the fleet's claims (`cac_core::crowding`), as the server does when it
    /// was started with `--fleet-aware`. The two keep different claims (in process: the cells of the
    /// vehicles asking in the same step; served: the moves told in the last five minutes of its clock), so
    /// the twin is then a reference within the spread, not a copy.
    pub fleet_aware: bool,
    /// Report each served seek's end over `ReportOutcomes`, so the server's decision log exports with its
    /// outcomes (`cac-server decisions export --outcomes`; needs the server's decision log).
    pub report_outcomes: bool,
    pub server: Endpoints,
}

/// One way of running at one share: robotaxis' and humans' metrics per evaluation seed.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Scored {
    pub robotaxis: Vec<Metrics>,
    pub humans: Vec<Metrics>,
    pub robotaxi_seeks: usize,
}

impl Scored {
    /// Robotaxi seek over the humans' (means over the evaluation seeds).
    pub fn ratio(&self) -> f64 {
        let mean = |m: &[Metrics]| MetricSpread::of(m).mean.avg_seek_minutes;
        mean(&self.robotaxis) / mean(&self.humans).max(1e-9)
    }

    pub fn robotaxi_spread(&self) -> MetricSpread {
        MetricSpread::of(&self.robotaxis)
    }
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct LoopRow {
    pub robotaxi_share: f64,
    pub in_process: Scored,
    pub twin: Scored,
    pub served: Scored,
    /// Evaluation seeds whose served robotaxi and human metrics equal the twin's exactly.
    pub seeds_identical_to_twin: usize,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct LoopReport {
    pub model: String,
    pub hail: bool,
    pub fleet_aware: bool,
    pub seeds: u64,
    pub rows: Vec<LoopRow>,
    pub stats: LoopStats,
    pub served_secs: f64,
    pub in_process_secs: f64,
}

fn scored(
    env: &MixedWorld,
    starts: &[(cac_core::city::Cell, cac_core::city::TimeSlot)],
    policy: &mut dyn EvalPolicy,
    share: f64,
    seeds: &[u64],
    sink: &mut dyn SeekSink,
) -> Scored {
    let (robotaxis, humans, robotaxi_seeks, _) =
        run_share_recorded(env, starts, policy, share, seeds, sink);
    Scored {
        robotaxis,
        humans,
        robotaxi_seeks,
    }
}

/// Runs every share in process and through the server (which must serve `args.model`, with its traffic
/// profile imported from `args.data`, on a driven clock). Blocks on `rt`: call it off the runtime's threads.
pub fn compare(args: &LoopArgs, rt: tokio::runtime::Handle) -> anyhow::Result<LoopReport> {
    let ds = Dataset::load(&args.data)?;
    let world = load_world(&args.world)?;
    let env = MixedWorld::new(&ds.city, &world).with_hail(args.hail);
    let starts = EvalSet::new(&ds, args.split, usize::MAX, 0).starts;
    anyhow::ensure!(!starts.is_empty(), "the data set has no start states");
    let load = |draw| -> anyhow::Result<CheckpointPolicy<'_>> {
        let model = Model::load(&args.model, tch::Device::Cpu)
            .with_context(|| format!("loading {}", args.model.display()))?;
        Ok(CheckpointPolicy {
            label: model.version(),
            model,
            traffic: ds.profile(),
            mask: true,
            crowding: args.fleet_aware,
            live: true,
            draw,
        })
    };
    let mut in_process = load(Draw::World)?;
    let mut twin = load(Draw::Seeded)?;
    let mut served = ServedPolicy::connect(ds.city.clone(), args.server.clone(), rt)?;
    let mut outcomes = args.report_outcomes.then(|| served.outcome_sink());
    let seeds: Vec<u64> = (0..args.seeds.max(1)).collect();
    let (mut rows, mut served_secs, mut in_process_secs) = (Vec::new(), 0.0, 0.0);
    for &share in &args.shares {
        let started = std::time::Instant::now();
        let a = scored(
            &env,
            &starts,
            &mut in_process,
            share,
            &seeds,
            &mut Unrecorded,
        );
        let b = scored(&env, &starts, &mut twin, share, &seeds, &mut Unrecorded);
        in_process_secs += started.elapsed().as_secs_f64();
        let started = std::time::Instant::now();
        let sink: &mut dyn SeekSink = match &mut outcomes {
            Some(reports) => reports,
            None => &mut Unrecorded,
        };
        let c = scored(&env, &starts, &mut served, share, &seeds, sink);
        served_secs += started.elapsed().as_secs_f64();
        let identical = (0..seeds.len())
            .filter(|&i| b.robotaxis[i] == c.robotaxis[i] && b.humans[i] == c.humans[i])
            .count();
        eprintln!(
            "share {share}: robotaxi/human seek in process {:.3}, twin {:.3}, served {:.3} ({identical}/{} seeds identical to the twin)",
            a.ratio(),
            b.ratio(),
            c.ratio(),
            seeds.len()
        );
        rows.push(LoopRow {
            robotaxi_share: share,
            in_process: a,
            twin: b,
            served: c,
            seeds_identical_to_twin: identical,
        });
    }
    Ok(LoopReport {
        model: in_process.label.clone(),
        hail: args.hail,
        fleet_aware: args.fleet_aware,
        seeds: args.seeds,
        rows,
        stats: served.stats.clone(),
        served_secs,
        in_process_secs,
    })
}
