//! `cac-train prepare --decisions`: the fleet's own experience as training data. The decision log and the
//! outcomes that `cac-server decisions export --outcomes` writes (JSON lines or Parquet) become seeking trajectories in
//! the data set's format, in its train split, beside a base data set's city, traffic tables and evaluation
//! splits (the features of a logged state are rebuilt from the base's train profile, as for GPS history).
//!
//! The rules, each a choice about what the log can show:
//! - a vehicle's decisions in time order form a seek while each next decision comes at most [`MAX_GAP_MS`]
//!   later *in the cell the told move enters* (the vehicle followed it): that pair is one transition, the
//!   next decision's (cell, slot, day) its next state. A vehicle that did not follow ends the seek there,
//!   without a transition for the move it did not make (it is no evidence of what that move does);
//! - an outcome joined to a decision ends the seek at it: a pickup where the told move led (the hail rule: the
//!   vehicle took a passenger it met) adds that move and a PICKUP there with `mdp::reward` of the fare; a pickup
//!   in the decision's own cell is that PICKUP; a seek abandoned or a shift ended is the move, unsuccessful;
//! - decisions without a vehicle id cannot be chained and are skipped; the counts say how many of each.
mod read;
mod seeks;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use crate::dataset::{Dataset, Split, Trajectories, Transitions};
use crate::prepare::clock::LocalClock;
use cac_core::city::City;
pub use read::{each_decision, outcomes, read_outcomes, LoggedDecision, LoggedOutcome, Outcomes};
pub use seeks::SeekDecision;
use seeks::{Seek, Seeker};

/// `prepare --decisions EXPORT --base DATASET [--outcomes FILE] [--with-history] --out DIR`.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct LogArgs {
    /// A decision log export (`cac-server decisions export`: JSON lines, a Parquet file or a folder of
    /// day partitions), read as it streams: prepare the fleet's own experience instead of GPS.
    #[arg(long, requires = "base")]
    pub decisions: Option<PathBuf>,
    /// Its outcomes (`decisions export --outcomes`, joined to the decisions; JSON lines or Parquet).
    #[arg(long, requires = "decisions")]
    pub outcomes: Option<PathBuf>,
    /// The data set whose city, traffic tables and validation / test splits the log's seeks join.
    #[arg(long, requires = "decisions")]
    pub base: Option<PathBuf>,
    /// Keep the base's train trajectories beside the log's (default: the log's alone).
    #[arg(long, requires = "decisions")]
    pub with_history: bool,
}

/// The longest wait between two decisions of one seek: two 5-minute steps.
pub const MAX_GAP_MS: i64 = 10 * 60 * 1000;

/// What turning a log into trajectories kept and skipped.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct LogCounts {
    pub decisions: u64,
    pub without_vehicle: u64,
    /// Decisions whose next decision of the vehicle was not in the cell the told move enters.
    pub not_followed: u64,
    pub outcomes: u64,
    /// Outcomes the export could not join to a decision.
    pub unjoined_outcomes: u64,
    /// Pickups neither in the decision's cell nor where its move led.
    pub pickups_elsewhere: u64,
    pub trajectories: u64,
    pub successful: u64,
    pub transitions: u64,
    /// Every seek the log has (off-policy evaluation may keep a sample of them).
    #[serde(default)]
    pub seeks: u64,
}

/// The seeks of an export read as it streams (a JSON lines file, a Parquet file or a folder of days).
fn seeks_of(
    city: &City,
    alpha: f64,
    (decisions, outcomes): (&Path, Option<&Path>),
    keep_decisions: bool,
    sample: Option<usize>,
) -> Result<(Vec<Seek>, Vec<String>, LogCounts)> {
    let mut seeker = Seeker::new(city, alpha, read::outcomes(outcomes)?, keep_decisions);
    if let Some(n) = sample {
        seeker = seeker.sampled(n, 0);
    }
    each_decision(decisions, |d| seeker.see(d))?;
    seeker.finish()
}

/// One seek of the log as off-policy evaluation reads it: the decisions it is made of (each with the
/// distribution that was served) and its minutes on the step clock (5 per decision after which it went on, and
/// 5 for a last move that led where its pickup or abandonment was reported).
#[derive(Debug, Clone)]
pub struct LoggedSeek {
    pub decisions: Vec<SeekDecision>,
    pub step_minutes: f64,
}

/// The reward's alpha for seeks that off-policy evaluation reads: only their steps and ends matter.
const ANY_ALPHA: f64 = 0.8;

/// The log's seeks (by the same rules as the training data) for off-policy evaluation, from an export read
/// as it streams: it holds the outcomes and the kept seeks' decisions (state, move, served distribution),
/// not the export's rows; with `sample`, a uniform sample of at most that many seeks (seeded, so a log gives
/// the same sample every time).
pub fn logged_seeks_of(
    city: &City,
    (decisions, outcomes): (&Path, Option<&Path>),
    sample: Option<usize>,
) -> Result<(Vec<LoggedSeek>, LogCounts)> {
    let (seeks, _, counts) = seeks_of(city, ANY_ALPHA, (decisions, outcomes), true, sample)?;
    Ok((seeks.into_iter().map(logged).collect(), counts))
}

/// Every seek of an export by the rules of [`logged_seeks_of`], handed to `each` as it closes (in the order
/// seeks close), so that a log of any length is read in the memory of its open seeks and the join's window;
/// returns the counts.
pub fn each_logged_seek(
    city: &City,
    (decisions, outcomes): (&Path, Option<&Path>),
    mut each: impl FnMut(LoggedSeek) -> Result<()>,
) -> Result<LogCounts> {
    let mut seeker = Seeker::new(city, ANY_ALPHA, read::outcomes(outcomes)?, true)
        .streaming(|s| each(logged(s)));
    each_decision(decisions, |d| seeker.see(d))?;
    Ok(seeker.finish()?.2)
}

/// [`logged_seeks_of`] for decisions and outcomes already in memory.
pub fn logged_seeks(
    city: &City,
    decisions: &[LoggedDecision],
    outcomes: &[LoggedOutcome],
) -> Result<(Vec<LoggedSeek>, LogCounts)> {
    let mut seeker = Seeker::new(city, ANY_ALPHA, in_time_order(outcomes), true);
    decisions.iter().try_for_each(|d| seeker.see(d.clone()))?;
    let (seeks, _, counts) = seeker.finish()?;
    Ok((seeks.into_iter().map(logged).collect(), counts))
}

/// Outcomes in memory as the seeker reads them: in time order.
fn in_time_order(outcomes: &[LoggedOutcome]) -> Outcomes {
    let mut sorted = outcomes.to_vec();
    sorted.sort_by_key(|o| o.occurred_at_ms);
    Box::new(sorted.into_iter().map(Ok))
}

fn logged(s: Seek) -> LoggedSeek {
    LoggedSeek {
        step_minutes: cac_core::city::SLOT_MINUTES * (s.steps.len() - s.success as usize) as f64,
        decisions: s.decisions,
    }
}

/// Reads an export's decisions and outcomes into memory (for small logs; the commands stream).
pub fn read_log(
    decisions: &Path,
    outcomes: Option<&PathBuf>,
) -> Result<(Vec<LoggedDecision>, Vec<LoggedOutcome>)> {
    let mut logged = Vec::new();
    each_decision(decisions, |d| {
        logged.push(d);
        Ok(())
    })?;
    let reported = match outcomes {
        Some(p) => read_outcomes(p)?,
        None => Vec::new(),
    };
    Ok((logged, reported))
}

/// `base` with its train trajectories replaced by the log's seeks (or, `with_history`, joined by them).
fn dataset_from_seeks(
    base: &Dataset,
    (seeks, vehicles, mut counts): (Vec<Seek>, Vec<String>, LogCounts),
    with_history: bool,
) -> Result<(Dataset, LogCounts)> {
    let city = &base.city;
    let mut ds = base.clone();
    let keep: Vec<usize> = (0..base.trajectories.len())
        .filter(|&j| with_history || base.trajectories.split[j] != Split::Train.id())
        .collect();
    let mut tr = Transitions::default();
    let mut tj = Trajectories::default();
    let old = &base.trajectories;
    for &j in &keep {
        let (start, len) = (old.start[j] as usize, old.len[j] as usize);
        let id = tj.len() as i64;
        tj.start.push(tr.len() as i64);
        tj.len.push(len as i64);
        for i in start..start + len {
            tr.state.push(base.transitions.state[i]);
            tr.action.push(base.transitions.action[i]);
            tr.reward.push(base.transitions.reward[i]);
            tr.next_state.push(base.transitions.next_state[i]);
            tr.done.push(base.transitions.done[i]);
            tr.traj.push(id);
        }
        tj.split.push(old.split[j]);
        tj.success.push(old.success[j]);
        tj.date.push(old.date[j]);
        tj.driver.push(old.driver[j]);
        tj.seek_minutes.push(old.seek_minutes[j]);
        tj.fare.push(old.fare[j]);
    }
    let first_driver = ds.meta.plates.len() as i64;
    ds.meta
        .plates
        .extend(vehicles.iter().map(|v| format!("log:{v}")));
    let tz: chrono_tz::Tz = city
        .timezone
        .parse()
        .map_err(|_| anyhow::anyhow!("bad time zone"))?;
    let mut clock = LocalClock::new(tz);
    for s in &seeks {
        let id = tj.len() as i64;
        tj.start.push(tr.len() as i64);
        tj.len.push(s.steps.len() as i64);
        for &(state, action, reward, next, done) in &s.steps {
            tr.state.push(state as i64);
            tr.action.push(action as i64);
            tr.reward.push(reward);
            tr.next_state.push(next as i64);
            tr.done.push(done);
            tr.traj.push(id);
        }
        tj.split.push(Split::Train.id());
        tj.date.push(clock.at(s.start_ms.div_euclid(1000)).date);
        tj.driver.push(first_driver + s.vehicle as i64);
        tj.seek_minutes
            .push((s.end_ms - s.start_ms) as f32 / 60_000.0);
        tj.fare.push(s.fare);
        tj.success.push(s.success as u8);
        counts.trajectories += 1;
        counts.successful += s.success as u64;
        counts.transitions += s.steps.len() as u64;
    }
    ds.transitions = tr;
    ds.trajectories = tj;
    let m = &mut ds.meta;
    m.created_at = chrono::Utc::now().to_rfc3339();
    m.source = format!(
        "decision log ({} seeks{}) on the data set {}",
        counts.trajectories,
        if with_history {
            ", with its GPS history"
        } else {
            ""
        },
        &base.meta.dataset_hash[..16.min(base.meta.dataset_hash.len())]
    );
    m.counts.plates = m.plates.len() as u64;
    m.counts.trajectories = ds.trajectories.len() as u64;
    m.counts.successful_trajectories = ds.trajectories.success.iter().map(|&s| s as u64).sum();
    m.counts.transitions = ds.transitions.len() as u64;
    let train = ds.trajectories.of(Split::Train).collect::<Vec<_>>();
    if let Some(sm) = m.splits.get_mut(&Split::Train) {
        sm.trajectories = train.len() as u64;
        sm.successful_trajectories = train
            .iter()
            .map(|&j| ds.trajectories.success[j] as u64)
            .sum();
    }
    Ok((ds, counts))
}

/// `cac-train prepare --decisions`: reads the export, writes the data set, prints what it kept.
pub fn run(
    decisions: &Path,
    outcomes: Option<&PathBuf>,
    base: &Path,
    out: &Path,
    with_history: bool,
) -> Result<LogCounts> {
    let base = Dataset::load(base)
        .with_context(|| format!("loading the base data set {}", base.display()))?;
    let seeks = seeks_of(
        &base.city,
        base.meta.alpha,
        (decisions, outcomes.map(PathBuf::as_path)),
        false,
        None,
    )?;
    let (ds, counts) = dataset_from_seeks(&base, seeks, with_history)?;
    ds.write_atomic(out)
        .with_context(|| format!("writing data set {}", out.display()))?;
    println!(
        "prepare: decision log {} -> {}",
        decisions.display(),
        out.display()
    );
    println!("  {}", serde_json::to_string(&counts)?);
    Ok(counts)
}

#[cfg(test)]
mod tests {
    use super::*;
    use cac_core::action::Action;
    use cac_core::city::fixtures::tiny_city;
    use cac_core::city::{Cell, TimeSlot};
    use cac_core::tables::state_index;

    /// The seeks of in-memory decisions and outcomes (see the module's rules), with what was kept and skipped.
    fn seeks(
        city: &City,
        alpha: f64,
        decisions: &[LoggedDecision],
        outcomes: &[LoggedOutcome],
    ) -> Result<(Vec<Seek>, Vec<String>, LogCounts)> {
        let mut seeker = Seeker::new(city, alpha, in_time_order(outcomes), false);
        decisions.iter().try_for_each(|d| seeker.see(d.clone()))?;
        seeker.finish()
    }

    fn decision(
        city: &City,
        at_min: i64,
        id: &str,
        cell: Cell,
        slot: u32,
        a: Action,
    ) -> LoggedDecision {
        LoggedDecision {
            decided_at_ms: at_min * 60_000,
            request_id: id.into(),
            state_index: 0,
            vehicle_id: Some("v".into()),
            cell: city.cell_id(cell),
            slot,
            day: 0,
            action: a.index() as u32,
            probs: None,
        }
    }

    #[test]
    fn a_seek_ends_where_the_vehicle_did_not_follow_or_waited_too_long() {
        let city = tiny_city();
        let c = |row, col| Cell { row, col };
        let log = [
            // East twice, followed; then told east but found two rows up: no transition for that move.
            decision(&city, 0, "a", c(2, 0), 100, Action::E),
            decision(&city, 5, "b", c(2, 1), 101, Action::E),
            decision(&city, 10, "c", c(2, 2), 102, Action::E),
            decision(&city, 15, "d", c(0, 3), 103, Action::S),
            // Where d's move led, but 20 minutes later: a new seek, which the log then leaves without an end.
            decision(&city, 35, "e", c(1, 3), 107, Action::S),
        ];
        let (seeks, vehicles, counts) = seeks(&city, 0.8, &log, &[]).unwrap();
        assert_eq!(vehicles, ["v"]);
        assert_eq!(seeks.len(), 1);
        let states: Vec<(u32, u8)> = seeks[0].steps.iter().map(|s| (s.0, s.1)).collect();
        let at = |cell, slot| state_index(&city, &cell, TimeSlot { slot, day: 0 });
        assert_eq!(
            states,
            [
                (at(c(2, 0), 100), Action::E.index() as u8),
                (at(c(2, 1), 101), Action::E.index() as u8)
            ]
        );
        assert_eq!(seeks[0].steps[1].3, at(c(2, 2), 102));
        assert_eq!(counts.not_followed, 1);
        assert_eq!(counts.without_vehicle, 0);
    }

    #[test]
    fn a_streamed_log_hands_on_the_seeks_a_kept_one_returns() {
        let city = tiny_city();
        let c = |row, col| Cell { row, col };
        let log: Vec<LoggedDecision> = (0..30)
            .map(|k| {
                let mut d = decision(
                    &city,
                    5 * k,
                    &format!("r{k}"),
                    c(2, k as u32 % 2),
                    100,
                    Action::E,
                );
                if k % 2 == 1 {
                    d.action = Action::W.index() as u32;
                }
                // Two vehicles, one breaking its run of followed moves at r12.
                if k % 3 == 0 {
                    d.vehicle_id = Some("w".into());
                }
                d
            })
            .collect();
        let outs = [ended(17, "r3", 15), ended(103, "r20", 100)];
        let (kept, _, counts) = seeks(&city, 0.8, &log, &outs).unwrap();
        let mut streamed = Vec::new();
        let mut seeker = Seeker::new(&city, 0.8, in_time_order(&outs), false).streaming(|s| {
            streamed.push(s);
            Ok(())
        });
        log.iter().try_for_each(|d| seeker.see(d.clone())).unwrap();
        let (none, _, again) = seeker.finish().unwrap();
        assert!(none.is_empty());
        assert_eq!(again, counts);
        // Kept seeks come vehicle by vehicle; streamed ones as they close.
        let shape = |v: &[Seek]| {
            let mut s: Vec<_> = v.iter().map(|s| (s.start_ms, s.steps.clone())).collect();
            s.sort_by_key(|x| x.0);
            s
        };
        assert_eq!(shape(&streamed), shape(&kept));
    }

    #[test]
    fn a_vehicle_whose_decisions_go_back_in_time_is_refused() {
        let city = tiny_city();
        let c = |row, col| Cell { row, col };
        let log = [
            decision(&city, 5, "a", c(2, 0), 100, Action::E),
            decision(&city, 0, "b", c(2, 1), 101, Action::E),
        ];
        let e = seeks(&city, 0.8, &log, &[]).err().expect("refused");
        assert!(e.to_string().contains("not in time order"), "{e}");
    }

    #[test]
    fn a_sample_of_seeks_is_uniform_bounded_and_the_same_each_time() {
        let city = tiny_city();
        let c = |row, col| Cell { row, col };
        // 40 vehicles, one followed move each: 40 one-step seeks.
        let log: Vec<LoggedDecision> = (0..40)
            .flat_map(|v| {
                let vehicle = Some(format!("v{v:02}"));
                [
                    LoggedDecision {
                        vehicle_id: vehicle.clone(),
                        ..decision(&city, 0, &format!("a{v}"), c(2, 0), 100, Action::E)
                    },
                    LoggedDecision {
                        vehicle_id: vehicle,
                        ..decision(&city, 5, &format!("b{v}"), c(2, 1), 101, Action::E)
                    },
                ]
            })
            .collect();
        let sample = |n| {
            let mut seeker = Seeker::new(&city, 0.8, in_time_order(&[]), false).sampled(n, 0);
            log.iter().try_for_each(|d| seeker.see(d.clone())).unwrap();
            let (seeks, names, counts) = seeker.finish().unwrap();
            let kept: Vec<&str> = seeks.iter().map(|s| names[s.vehicle].as_str()).collect();
            (
                kept.into_iter().map(str::to_string).collect::<Vec<_>>(),
                counts.seeks,
            )
        };
        let (kept, total) = sample(5);
        assert_eq!((kept.len(), total), (5, 40));
        assert_eq!(sample(5).0, kept, "seeded: the same sample each time");
        assert!(
            kept.iter().any(|v| v.as_str() >= "v20"),
            "not just the first seeks: {kept:?}"
        );
        assert_eq!(sample(100).0.len(), 40);
    }

    fn ended(at_min: i64, request: &str, decided_min: i64) -> LoggedOutcome {
        LoggedOutcome {
            occurred_at_ms: at_min * 60_000,
            vehicle_id: "v".into(),
            kind: "abandoned".into(),
            cell: None,
            fare: None,
            decision_request_id: Some(request.into()),
            decision_state_index: Some(0),
            decision_at_ms: Some(decided_min * 60_000),
        }
    }

    #[test]
    fn outcomes_read_along_end_their_decisions_seek_and_must_come_in_time_order() {
        let city = tiny_city();
        let c = |row, col| Cell { row, col };
        let log: Vec<LoggedDecision> = (0..30)
            .map(|k| {
                decision(
                    &city,
                    5 * k,
                    &format!("r{k}"),
                    c(2, k as u32 % 2),
                    100,
                    Action::E,
                )
            })
            .map(|mut d| {
                // East then west, forever: every move followed.
                if d.cell % 2 == 1 {
                    d.action = Action::W.index() as u32;
                }
                d
            })
            .collect();
        // r3 ends a seek; an outcome of a decision the log never had is read, kept for its window and
        // dropped; r20's outcome is read long after r3's.
        let outs = [
            ended(17, "r3", 15),
            ended(30, "nowhere", 29),
            ended(103, "r20", 100),
        ];
        let (seeks, _, counts) = seeks(&city, 0.8, &log, &outs).unwrap();
        let lens: Vec<usize> = seeks.iter().map(|s| s.steps.len()).collect();
        assert_eq!(
            lens,
            [4, 17, 8],
            "r0..r3, r4..r20, r21..r28 (r29 has no next decision)"
        );
        assert_eq!((counts.outcomes, counts.unjoined_outcomes), (3, 0));
        let mut seeker = Seeker::new(
            &city,
            0.8,
            Box::new(vec![Ok(ended(17, "r3", 15)), Ok(ended(9, "r1", 5))].into_iter()),
            false,
        );
        let e = log
            .iter()
            .try_for_each(|d| seeker.see(d.clone()))
            .unwrap_err();
        assert!(e.to_string().contains("not in time order"), "{e}");
    }
}
