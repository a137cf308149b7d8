//! `cac-train prepare --decisions`: the fleet's own experience as training data. The decision log and the
//! outcomes that `cac-server decisions export --outcomes` writes (JSON lines) become seeking trajectories in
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
use std::collections::HashMap;
use std::io::BufRead;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use crate::dataset::{Dataset, Split, Trajectories, Transitions};
use crate::prepare::clock::LocalClock;
use cac_core::action::{Action, NUM_ACTIONS};
use cac_core::city::{Cell, City, TimeSlot};
use cac_core::mdp;
use cac_core::tables::state_index;

/// `prepare --decisions EXPORT --base DATASET [--outcomes FILE] [--with-history] --out DIR`.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct LogArgs {
    /// A decision log export (`cac-server decisions export`, JSON lines): prepare the fleet's own
    /// experience instead of GPS.
    #[arg(long, requires = "base")]
    pub decisions: Option<PathBuf>,
    /// Its outcomes (`decisions export --outcomes`, JSON lines, joined to the decisions).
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

/// The fields of an exported decision this reads (the export's other fields are ignored).
#[derive(Debug, Clone, serde::Deserialize)]
pub struct LoggedDecision {
    pub decided_at_ms: i64,
    pub request_id: String,
    pub state_index: u32,
    pub vehicle_id: Option<String>,
    pub cell: u32,
    pub slot: u32,
    pub day: u32,
    pub action: u32,
    /// The served distribution (absent in an export that lacks it).
    #[serde(default)]
    pub probs: Option<[f32; NUM_ACTIONS]>,
}

/// The fields of an exported, joined outcome this reads.
#[derive(Debug, Clone, serde::Deserialize)]
pub struct LoggedOutcome {
    pub occurred_at_ms: i64,
    pub vehicle_id: String,
    pub kind: String,
    pub cell: Option<u32>,
    pub fare: Option<f64>,
    pub decision_request_id: Option<String>,
    pub decision_state_index: Option<u32>,
}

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
}

fn read_jsonl<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Vec<T>> {
    let file = std::fs::File::open(path).with_context(|| format!("reading {}", path.display()))?;
    let mut out = Vec::new();
    for (i, line) in std::io::BufReader::new(file).lines().enumerate() {
        let line = line?;
        if line.trim().is_empty() {
            continue;
        }
        out.push(
            serde_json::from_str(&line)
                .with_context(|| format!("{} line {}", path.display(), i + 1))?,
        );
    }
    Ok(out)
}

/// One logged seek, built step by step.
struct Seek {
    steps: Vec<(u32, u8, f32, u32, f32)>,
    /// The logged decisions the steps come from (a pickup's PICKUP step after a move comes from none).
    decisions: Vec<LoggedDecision>,
    start_ms: i64,
    end_ms: i64,
    success: bool,
    fare: f32,
    vehicle: usize,
}

fn state_of(city: &City, d: &LoggedDecision) -> Result<(Cell, TimeSlot)> {
    anyhow::ensure!(
        d.cell < city.num_cells() && d.slot < 288 && d.day < 7 && (d.action as usize) < NUM_ACTIONS,
        "decision {}/{} is not a state of the base data set's city {} (cell {}, slot {}, day {}, action {})",
        d.request_id,
        d.state_index,
        city.name,
        d.cell,
        d.slot,
        d.day,
        d.action
    );
    Ok((
        city.cell_of_id(d.cell),
        TimeSlot {
            slot: d.slot,
            day: d.day,
        },
    ))
}

/// The seeks of the log (see the module's rules), with what was kept and skipped.
fn seeks(
    city: &City,
    alpha: f64,
    decisions: &[LoggedDecision],
    outcomes: &[LoggedOutcome],
) -> Result<(Vec<Seek>, Vec<String>, LogCounts)> {
    let mut counts = LogCounts {
        decisions: decisions.len() as u64,
        outcomes: outcomes.len() as u64,
        ..Default::default()
    };
    let mut ending: HashMap<(&str, u32), &LoggedOutcome> = HashMap::new();
    for o in outcomes {
        match (&o.decision_request_id, o.decision_state_index) {
            (Some(r), Some(i)) => {
                ending.insert((r.as_str(), i), o);
            }
            _ => counts.unjoined_outcomes += 1,
        }
    }
    let mut vehicles: Vec<String> = Vec::new();
    let mut by_vehicle: HashMap<&str, Vec<&LoggedDecision>> = HashMap::new();
    for d in decisions {
        match d.vehicle_id.as_deref() {
            Some(v) => by_vehicle.entry(v).or_default().push(d),
            None => counts.without_vehicle += 1,
        }
    }
    let mut names: Vec<&str> = by_vehicle.keys().copied().collect();
    names.sort_unstable();
    let penalty = mdp::reward(None, alpha);
    let mut out = Vec::new();
    for name in names {
        let mut ds = by_vehicle.remove(name).expect("listed");
        ds.sort_by_key(|d| (d.decided_at_ms, d.state_index));
        let vehicle = vehicles.len();
        vehicles.push(name.to_string());
        let mut seek: Option<Seek> = None;
        for (k, d) in ds.iter().enumerate() {
            let (cell, t) = state_of(city, d)?;
            let s = state_index(city, &cell, t);
            let action = Action::ALL[d.action as usize];
            let led = mdp::transition(city, cell, t, action);
            let current = seek.get_or_insert_with(|| Seek {
                steps: Vec::new(),
                decisions: Vec::new(),
                start_ms: d.decided_at_ms,
                end_ms: d.decided_at_ms,
                success: false,
                fare: 0.0,
                vehicle,
            });
            if let Some(o) = ending.get(&(d.request_id.as_str(), d.state_index)) {
                current.end_ms = o.occurred_at_ms.max(d.decided_at_ms);
                let before = current.steps.len();
                if o.kind == "pickup" {
                    let fare = o.fare.unwrap_or(0.0);
                    let pickup = |at: u32| {
                        (
                            at,
                            Action::Pickup.index() as u8,
                            mdp::reward(Some(fare), alpha),
                            at,
                            1.0,
                        )
                    };
                    match (o.cell, led) {
                        (Some(c), _) if c == d.cell => current.steps.push(pickup(s)),
                        (Some(c), Some((to, t2))) if c == city.cell_id(to) => {
                            let s2 = state_index(city, &to, t2);
                            current.steps.push((s, d.action as u8, penalty, s2, 0.0));
                            current.steps.push(pickup(s2));
                        }
                        _ => counts.pickups_elsewhere += 1,
                    }
                    if current.steps.last().is_some_and(|st| st.4 == 1.0) {
                        current.success = true;
                        current.fare = fare as f32;
                    }
                } else if let Some((to, t2)) = led {
                    current.steps.push((
                        s,
                        d.action as u8,
                        penalty,
                        state_index(city, &to, t2),
                        0.0,
                    ));
                }
                if current.steps.len() > before {
                    current.decisions.push((*d).clone());
                }
                out.extend(seek.take());
                continue;
            }
            // No outcome here: the next decision of the vehicle says where the move led, if it followed.
            let next = ds
                .get(k + 1)
                .filter(|n| n.decided_at_ms - d.decided_at_ms <= MAX_GAP_MS);
            let followed = match (next, led) {
                (Some(n), Some((to, _))) => n.cell == city.cell_id(to),
                _ => false,
            };
            if followed {
                let n = next.expect("followed");
                let (nc, nt) = state_of(city, n)?;
                current
                    .steps
                    .push((s, d.action as u8, penalty, state_index(city, &nc, nt), 0.0));
                current.decisions.push((*d).clone());
                current.end_ms = n.decided_at_ms;
            } else {
                if next.is_some() {
                    counts.not_followed += 1;
                }
                out.extend(seek.take());
            }
        }
        out.extend(seek.take());
    }
    out.retain(|s| !s.steps.is_empty());
    Ok((out, vehicles, counts))
}

/// One seek of the log as off-policy evaluation reads it: the decisions it is made of (each with the
/// distribution that was served) and its minutes on the step clock (5 per decision after which it went on, and
/// 5 for a last move that led where its pickup or abandonment was reported).
#[derive(Debug, Clone)]
pub struct LoggedSeek {
    pub decisions: Vec<LoggedDecision>,
    pub step_minutes: f64,
}

/// The log's seeks (by the same rules as the training data) for off-policy evaluation.
pub fn logged_seeks(
    city: &City,
    decisions: &[LoggedDecision],
    outcomes: &[LoggedOutcome],
) -> Result<(Vec<LoggedSeek>, LogCounts)> {
    // The reward's alpha does not matter here: only the steps and their ends are read.
    let (seeks, _, counts) = seeks(city, 0.8, decisions, outcomes)?;
    Ok((
        seeks
            .into_iter()
            .map(|s| LoggedSeek {
                step_minutes: cac_core::city::SLOT_MINUTES
                    * (s.steps.len() - s.success as usize) as f64,
                decisions: s.decisions,
            })
            .collect(),
        counts,
    ))
}

/// Reads an export's decisions and outcomes (JSON lines).
pub fn read_log(
    decisions: &Path,
    outcomes: Option<&PathBuf>,
) -> Result<(Vec<LoggedDecision>, Vec<LoggedOutcome>)> {
    let logged = read_jsonl(decisions)?;
    let reported = match outcomes {
        Some(p) => read_jsonl(p)?,
        None => Vec::new(),
    };
    Ok((logged, reported))
}

/// `base` with its train trajectories replaced by the log's seeks (or, `with_history`, joined by them).
pub fn dataset_from_log(
    base: &Dataset,
    decisions: &[LoggedDecision],
    outcomes: &[LoggedOutcome],
    with_history: bool,
) -> Result<(Dataset, LogCounts)> {
    let city = &base.city;
    let (seeks, vehicles, mut counts) = seeks(city, base.meta.alpha, decisions, outcomes)?;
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
    let (logged, reported) = read_log(decisions, outcomes)?;
    let (ds, counts) = dataset_from_log(&base, &logged, &reported, with_history)?;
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
    use cac_core::city::fixtures::tiny_city;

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
}
