//! The processed data set (docs/design.md): one folder that the trainer and the evaluator read, and whose
//! train-split traffic table the server imports (the table format is `cac_core::tables`).
//!
//! Everything is keyed by the state index `time_index * num_cells + cell_id` with
//! `time_index = day * 288 + slot`, so a table of states is a dense array and features are gathered, never copied.
//! Tensors are safetensors files written and read here without tch; the loaded data are plain vectors.
use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, ensure, Context, Result};
use safetensors::SafeTensors;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use cac_core::city::City;
use cac_core::features::TRAFFIC_CHANNELS;
use cac_core::files::sha256_file;
pub use cac_core::files::write_dir_atomic;
pub use cac_core::tables::{
    decode_state, goals_file, num_states, state_index, traffic_file, Split, TrafficTable,
    SPLIT_NONE, TIMES_PER_WEEK,
};
use cac_core::tables::{r_f32, r_i64, r_u8, t_f32, t_i64, t_u8, write_tensors};

/// 2: a temporal split with traffic and goal tables per split, and each trajectory's local date.
pub const FORMAT_VERSION: u32 = 2;
const CITY_FILE: &str = "city.json";
const TRANSITIONS_FILE: &str = "transitions.safetensors";
const TRAJECTORIES_FILE: &str = "trajectories.safetensors";

const META_FILE: &str = "dataset.json";

/// All steps of all trajectories; a trajectory's steps are contiguous and in order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Transitions {
    pub state: Vec<i64>,
    pub action: Vec<i64>,
    pub reward: Vec<f32>,
    pub next_state: Vec<i64>,
    /// 1 on the final PICKUP step.
    pub done: Vec<f32>,
    pub traj: Vec<i64>,
}

impl Transitions {
    pub fn len(&self) -> usize {
        self.state.len()
    }
    pub fn is_empty(&self) -> bool {
        self.state.is_empty()
    }
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct Trajectories {
    /// First transition of the trajectory.
    pub start: Vec<i64>,
    pub len: Vec<i64>,
    /// [`Split::id`], or [`SPLIT_NONE`] for a trajectory that crosses from one split's days into another's.
    pub split: Vec<u8>,
    /// Local calendar date of the first fix, as days since 1970-01-01.
    pub date: Vec<i64>,
    /// Index into `DatasetMeta::plates`.
    pub driver: Vec<i64>,
    /// Real (GPS clock) seeking time.
    pub seek_minutes: Vec<f32>,
    /// Fare of the pickup; 0 when unsuccessful.
    pub fare: Vec<f32>,
    /// 1 when the trajectory ends with a pickup.
    pub success: Vec<u8>,
}

impl Trajectories {
    pub fn len(&self) -> usize {
        self.start.len()
    }
    /// The indices of the trajectories in `split`.
    pub fn of(&self, split: Split) -> impl Iterator<Item = usize> + '_ {
        (0..self.len()).filter(move |&j| self.split[j] == split.id())
    }
    pub fn is_empty(&self) -> bool {
        self.start.is_empty()
    }
}

/// Goal states (the real (cell, slot, weekday) of a pickup: where a passenger was found), sorted by state.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Goals {
    pub state: Vec<i64>,
    pub count: Vec<f32>,
    pub mean_fare: Vec<f32>,
}

impl Goals {
    pub fn fare_at(&self, state: i64) -> Option<f32> {
        self.pickups_at(state).map(|(_, fare)| fare)
    }

    /// How many pickups `state` had and their mean fare (`None` where it had none).
    pub fn pickups_at(&self, state: i64) -> Option<(f32, f32)> {
        let i = self.state.binary_search(&state).ok()?;
        Some((self.count[i], self.mean_fare[i]))
    }

    /// The mean fare of a pickup, over every pickup of the split (each goal state weighed by its count).
    pub fn fare_per_pickup(&self) -> f64 {
        let n: f64 = self.count.iter().map(|&c| c as f64).sum();
        let total: f64 = self
            .count
            .iter()
            .zip(&self.mean_fare)
            .map(|(&c, &f)| c as f64 * f as f64)
            .sum();
        if n > 0.0 {
            total / n
        } else {
            0.0
        }
    }
}

/// One split's tables: what a learner (train), a model selection (validation) or the final score (test) reads.
#[derive(Debug, Clone, PartialEq)]
pub struct SplitTables {
    pub traffic: TrafficTable,
    pub goals: Goals,
}

/// What `dataset.json` says of one split.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SplitMeta {
    /// The local calendar dates the split holds (YYYY-MM-DD), ascending.
    pub days: Vec<String>,
    pub trajectories: u64,
    pub successful_trajectories: u64,
    pub goals: u64,
    /// The humans' outcomes on this split's days (real GPS clock).
    pub human: HumanSummary,
    /// Per plate (same order as `DatasetMeta::plates`), on this split's days: total fare / total seeking
    /// hours; 0 without pickups.
    pub driver_earnings_per_hour: Vec<f64>,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Counts {
    pub rows_read: u64,
    /// Dropped rows by reason (missing_field, unparsable, nan, outside_bbox, inaccessible, duplicate_timestamp,
    /// teleport).
    pub rows_dropped: BTreeMap<String, u64>,
    /// Rows that arrived out of time order and were re-sorted (kept).
    pub rows_reordered: u64,
    pub plates: u64,
    pub trajectories: u64,
    pub successful_trajectories: u64,
    pub transitions: u64,
    pub goals: u64,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct HumanSummary {
    /// Over successful trajectories.
    pub mean_seek_minutes: f64,
    pub mean_fare: f64,
    /// Total fare / total seeking hours (paper Table I).
    pub earning_efficiency_yuan_per_hour: f64,
    pub success_rate: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    pub format_version: u32,
    pub created_at: String,
    pub source: String,
    pub alpha: f64,
    /// Train, validation and test, by name.
    pub splits: BTreeMap<Split, SplitMeta>,
    /// Trajectories that start on one split's day and end on another's, left out of every split.
    pub boundary_trajectories: u64,
    pub plates: Vec<String>,
    pub counts: Counts,
    /// All days together (real GPS clock).
    pub human: HumanSummary,
    /// sha256 of every other file in the folder; filled by `write_atomic`.
    #[serde(default)]
    pub files: BTreeMap<String, String>,
    /// sha256 over the sorted `name:hash` lines of `files`.
    #[serde(default)]
    pub dataset_hash: String,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    pub city: City,
    pub transitions: Transitions,
    pub trajectories: Trajectories,
    /// Indexed by [`Split::id`].
    pub splits: [SplitTables; 3],
    pub meta: DatasetMeta,
}

impl Dataset {
    pub fn tables(&self, split: Split) -> &SplitTables {
        &self.splits[split.id() as usize]
    }

    /// The indices of the transitions whose trajectory lies in `split`, in data-set order (a trajectory that
    /// crosses a split boundary is in none).
    pub fn transitions_of(&self, split: Split) -> impl Iterator<Item = usize> + '_ {
        let tr = &self.transitions;
        (0..tr.len())
            .filter(move |&i| self.trajectories.split.get(tr.traj[i] as usize) == Some(&split.id()))
    }

    /// The historical traffic profile a policy sees, in training and evaluation alike: the train days'
    /// (what a server would have imported before the validation and test days happened).
    pub fn profile(&self) -> &TrafficTable {
        &self.tables(Split::Train).traffic
    }
}

fn dataset_hash(files: &BTreeMap<String, String>) -> String {
    let mut h = Sha256::new();
    for (name, hash) in files {
        h.update(format!("{name}:{hash}\n").as_bytes());
    }
    hex::encode(h.finalize())
}

impl Dataset {
    /// Writes the folder atomically and returns the metadata with its file hashes filled in.
    pub fn write_atomic(&self, dir: &Path) -> Result<DatasetMeta> {
        let mut meta = self.meta.clone();
        write_dir_atomic(dir, |tmp| {
            std::fs::write(tmp.join(CITY_FILE), self.city.to_json())?;
            let t = &self.transitions;
            write_tensors(
                &tmp.join(TRANSITIONS_FILE),
                vec![
                    ("state", t_i64(&t.state)),
                    ("action", t_i64(&t.action)),
                    ("reward", t_f32(&t.reward, vec![t.reward.len()])),
                    ("next_state", t_i64(&t.next_state)),
                    ("done", t_f32(&t.done, vec![t.done.len()])),
                    ("traj", t_i64(&t.traj)),
                ],
            )?;
            let j = &self.trajectories;
            write_tensors(
                &tmp.join(TRAJECTORIES_FILE),
                vec![
                    ("start", t_i64(&j.start)),
                    ("len", t_i64(&j.len)),
                    ("split", t_u8(&j.split)),
                    ("date", t_i64(&j.date)),
                    ("driver", t_i64(&j.driver)),
                    (
                        "seek_minutes",
                        t_f32(&j.seek_minutes, vec![j.seek_minutes.len()]),
                    ),
                    ("fare", t_f32(&j.fare, vec![j.fare.len()])),
                    ("success", t_u8(&j.success)),
                ],
            )?;
            let mut files = vec![
                CITY_FILE.to_string(),
                TRANSITIONS_FILE.to_string(),
                TRAJECTORIES_FILE.to_string(),
            ];
            for split in Split::ALL {
                let tables = self.tables(split);
                let tr = &tables.traffic;
                let states = tr.observed.len();
                write_tensors(
                    &tmp.join(traffic_file(split)),
                    vec![
                        (
                            "traffic",
                            t_f32(&tr.traffic, vec![states, TRAFFIC_CHANNELS]),
                        ),
                        ("observed", t_u8(&tr.observed)),
                    ],
                )?;
                let g = &tables.goals;
                write_tensors(
                    &tmp.join(goals_file(split)),
                    vec![
                        ("state", t_i64(&g.state)),
                        ("count", t_f32(&g.count, vec![g.count.len()])),
                        ("mean_fare", t_f32(&g.mean_fare, vec![g.mean_fare.len()])),
                    ],
                )?;
                files.push(traffic_file(split));
                files.push(goals_file(split));
            }
            meta.files.clear();
            for f in files {
                let hash = sha256_file(&tmp.join(&f)).with_context(|| format!("hashing {f}"))?;
                meta.files.insert(f, hash);
            }
            meta.dataset_hash = dataset_hash(&meta.files);
            std::fs::write(tmp.join(META_FILE), serde_json::to_string_pretty(&meta)?)?;
            Ok(())
        })?;
        Ok(meta)
    }

    /// Loads and validates a data set folder: file hashes, dtypes and shapes.
    pub fn load(dir: &Path) -> Result<Dataset> {
        let meta = read_verified_meta(dir)?;
        let city = City::load(&dir.join(CITY_FILE))?;
        let read = |file: &str| -> Result<Vec<u8>> {
            std::fs::read(dir.join(file)).with_context(|| format!("reading {file}"))
        };

        let bytes = read(TRANSITIONS_FILE)?;
        let st = SafeTensors::deserialize(&bytes).context("transitions: not safetensors")?;
        let f = TRANSITIONS_FILE;
        let transitions = Transitions {
            state: r_i64(&st, f, "state")?,
            action: r_i64(&st, f, "action")?,
            reward: r_f32(&st, f, "reward")?.0,
            next_state: r_i64(&st, f, "next_state")?,
            done: r_f32(&st, f, "done")?.0,
            traj: r_i64(&st, f, "traj")?,
        };
        let t = transitions.len();
        ensure!(
            [
                transitions.action.len(),
                transitions.reward.len(),
                transitions.next_state.len(),
                transitions.done.len(),
                transitions.traj.len()
            ]
            .iter()
            .all(|&l| l == t),
            "{f}: tensors differ in length"
        );

        let bytes = read(TRAJECTORIES_FILE)?;
        let st = SafeTensors::deserialize(&bytes).context("trajectories: not safetensors")?;
        let f = TRAJECTORIES_FILE;
        let trajectories = Trajectories {
            start: r_i64(&st, f, "start")?,
            len: r_i64(&st, f, "len")?,
            split: r_u8(&st, f, "split")?,
            date: r_i64(&st, f, "date")?,
            driver: r_i64(&st, f, "driver")?,
            seek_minutes: r_f32(&st, f, "seek_minutes")?.0,
            fare: r_f32(&st, f, "fare")?.0,
            success: r_u8(&st, f, "success")?,
        };
        let m = trajectories.len();
        ensure!(
            [
                trajectories.len.len(),
                trajectories.split.len(),
                trajectories.date.len(),
                trajectories.driver.len(),
                trajectories.seek_minutes.len(),
                trajectories.fare.len(),
                trajectories.success.len()
            ]
            .iter()
            .all(|&l| l == m),
            "{f}: tensors differ in length"
        );
        for (s, l) in trajectories.start.iter().zip(&trajectories.len) {
            if *s < 0 || *l < 1 || (s + l) as usize > t {
                bail!("{f}: trajectory [{s}, +{l}) outside the {t} transitions");
            }
        }

        let load_split = |split: Split| -> Result<SplitTables> {
            let traffic = TrafficTable::load(dir, &city, split)?;
            let f = goals_file(split);
            let bytes = read(&f)?;
            let st = SafeTensors::deserialize(&bytes).context("goals: not safetensors")?;
            let goals = Goals {
                state: r_i64(&st, &f, "state")?,
                count: r_f32(&st, &f, "count")?.0,
                mean_fare: r_f32(&st, &f, "mean_fare")?.0,
            };
            ensure!(
                goals.count.len() == goals.state.len()
                    && goals.mean_fare.len() == goals.state.len(),
                "{f}: tensors differ in length"
            );
            ensure!(
                goals.state.windows(2).all(|w| w[0] < w[1]),
                "{f}: states not strictly ascending"
            );
            Ok(SplitTables { traffic, goals })
        };
        let splits = [
            load_split(Split::Train)?,
            load_split(Split::Validation)?,
            load_split(Split::Test)?,
        ];
        ensure!(
            trajectories
                .split
                .iter()
                .all(|&s| s == SPLIT_NONE || Split::from_id(s).is_some()),
            "{TRAJECTORIES_FILE}: unknown split label"
        );
        Ok(Dataset {
            city,
            transitions,
            trajectories,
            splits,
            meta,
        })
    }
}

/// A data set folder's `dataset.json`, with every listed file's sha256 and the data set hash checked.
pub fn read_verified_meta(dir: &Path) -> Result<DatasetMeta> {
    let meta_path = dir.join(META_FILE);
    let meta: DatasetMeta = serde_json::from_str(
        &std::fs::read_to_string(&meta_path)
            .with_context(|| format!("reading {}", meta_path.display()))?,
    )
    .with_context(|| format!("parsing {}", meta_path.display()))?;
    ensure!(
        meta.format_version == FORMAT_VERSION,
        "data set format {} is not the supported {FORMAT_VERSION}",
        meta.format_version
    );
    for (file, want) in &meta.files {
        let got = sha256_file(&dir.join(file)).with_context(|| format!("hashing {file}"))?;
        ensure!(
            &got == want,
            "{file}: sha256 {got} does not match dataset.json"
        );
    }
    ensure!(
        dataset_hash(&meta.files) == meta.dataset_hash,
        "dataset_hash does not match the file hashes"
    );
    Ok(meta)
}

/// The train-days traffic table of the data set `data` that the checkpoint `checkpoint` was trained on: its
/// path, for bundling beside the checkpoint's weights; refused when the data set is another one.
pub fn profile_table_for(data: &Path, checkpoint: &Path) -> Result<std::path::PathBuf> {
    let meta = read_verified_meta(data)?;
    let version = cac_core::checkpoint::resolve(checkpoint)?;
    let manifest = cac_core::checkpoint::read_verified(&version)?;
    ensure!(
        manifest.dataset_hash.as_deref() == Some(meta.dataset_hash.as_str()),
        "{} was trained on data set {}, not {} ({})",
        version.display(),
        manifest
            .dataset_hash
            .as_deref()
            .unwrap_or("(none recorded)"),
        meta.dataset_hash,
        data.display()
    );
    Ok(data.join(cac_core::tables::traffic_file(Split::Train)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn goals_binary_search() {
        let g = Goals {
            state: vec![3, 10, 42],
            count: vec![1.0, 2.0, 1.0],
            mean_fare: vec![10.0, 20.0, 30.0],
        };
        assert_eq!(g.fare_at(10), Some(20.0));
        assert_eq!(g.fare_at(11), None);
    }
}
