//! The processed data set (DESIGN.md §4): one folder that the trainer, the evaluator and the server read.
//!
//! Everything is keyed by the state index `time_index * num_cells + cell_id` with
//! `time_index = day * 288 + slot`, so a table of states is a dense array and features are gathered, never copied.
//! Tensors are safetensors files written and read here without tch; the loaded data are plain vectors.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::city::{Cell, City, TimeSlot, DAYS_PER_WEEK, SLOTS_PER_DAY};
use crate::features::{Traffic, TrafficLookup, TRAFFIC_CHANNELS};

/// 2: a temporal split with traffic and goal tables per split, and each trajectory's local date.
pub const FORMAT_VERSION: u32 = 2;
/// (slot, day) combinations per cell: 288 x 7.
pub const TIMES_PER_WEEK: u32 = SLOTS_PER_DAY * DAYS_PER_WEEK;

/// Which days a trajectory, a traffic observation or a pickup belongs to. The split is by calendar day, so
/// nothing of a test day reaches a table that training or the policy's features read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    Train,
    Validation,
    Test,
}

impl Split {
    pub const ALL: [Split; 3] = [Split::Train, Split::Validation, Split::Test];

    /// The label stored in `trajectories.split`.
    pub fn id(self) -> u8 {
        self as u8
    }

    pub fn from_id(id: u8) -> Option<Split> {
        Split::ALL.get(id as usize).copied()
    }

    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Validation => "validation",
            Split::Test => "test",
        }
    }
}

/// `trajectories.split` of a trajectory that starts on one split's day and ends on another's: in no split.
pub const SPLIT_NONE: u8 = u8::MAX;

const CITY_FILE: &str = "city.json";
const TRANSITIONS_FILE: &str = "transitions.safetensors";
const TRAJECTORIES_FILE: &str = "trajectories.safetensors";

/// Each split's traffic table, built from its own days only.
pub fn traffic_file(split: Split) -> String {
    format!("traffic-{}.safetensors", split.name())
}

/// Each split's goal table, built from its own days' pickups only.
pub fn goals_file(split: Split) -> String {
    format!("goals-{}.safetensors", split.name())
}
const META_FILE: &str = "dataset.json";

pub fn num_states(city: &City) -> usize {
    city.num_cells() as usize * TIMES_PER_WEEK as usize
}

pub fn state_index(city: &City, cell: &Cell, t: TimeSlot) -> u32 {
    t.index() as u32 * city.num_cells() + city.cell_id(*cell)
}

pub fn decode_state(city: &City, state: u32) -> (Cell, TimeSlot) {
    let n = city.num_cells();
    let time = state / n;
    (
        city.cell_of_id(state % n),
        TimeSlot {
            slot: time % SLOTS_PER_DAY,
            day: time / SLOTS_PER_DAY,
        },
    )
}

/// The traffic features of every state: `traffic[state * 4 + channel]` in `features::TRAFFIC_NAMES` order.
#[derive(Debug, Clone, PartialEq)]
pub struct TrafficTable {
    pub num_cells: u32,
    pub cols: u32,
    pub traffic: Vec<f32>,
    /// 1 where the state had any GPS observation.
    pub observed: Vec<u8>,
}

impl TrafficTable {
    pub fn zeros(city: &City) -> TrafficTable {
        let n = num_states(city);
        TrafficTable {
            num_cells: city.num_cells(),
            cols: city.cols,
            traffic: vec![0.0; n * TRAFFIC_CHANNELS],
            observed: vec![0; n],
        }
    }

    /// Reads one split's traffic table from `dir` for `city`, checking dtypes and shapes (not the data set's
    /// hashes).
    pub fn load(dir: &Path, city: &City, split: Split) -> Result<TrafficTable> {
        let file = traffic_file(split);
        let bytes = std::fs::read(dir.join(&file)).with_context(|| format!("reading {file}"))?;
        let st = SafeTensors::deserialize(&bytes).context("traffic: not safetensors")?;
        let (traffic, shape) = r_f32(&st, &file, "traffic")?;
        let n = num_states(city);
        ensure!(
            shape == [n, TRAFFIC_CHANNELS],
            "{file}: traffic shape {shape:?}, expected [{n}, {TRAFFIC_CHANNELS}]"
        );
        let observed = r_u8(&st, &file, "observed")?;
        ensure!(
            observed.len() == n,
            "{file}: observed has {} states",
            observed.len()
        );
        Ok(TrafficTable {
            num_cells: city.num_cells(),
            cols: city.cols,
            traffic,
            observed,
        })
    }

    /// Every observed state index with its values.
    pub fn observed_states(&self) -> impl Iterator<Item = (u32, Traffic)> + '_ {
        (0..self.observed.len() as u32).filter_map(|s| self.get(s).map(|v| (s, v)))
    }

    pub fn get(&self, state: u32) -> Option<Traffic> {
        let s = state as usize;
        if self.observed.get(s).copied().unwrap_or(0) == 0 {
            return None;
        }
        let v = &self.traffic[s * TRAFFIC_CHANNELS..(s + 1) * TRAFFIC_CHANNELS];
        Some([v[0], v[1], v[2], v[3]])
    }
}

impl TrafficLookup for TrafficTable {
    fn traffic(&self, cell: Cell, t: TimeSlot) -> Option<Traffic> {
        if cell.col >= self.cols {
            return None;
        }
        let id = cell.row * self.cols + cell.col;
        if id >= self.num_cells {
            return None;
        }
        self.get(t.index() as u32 * self.num_cells + id)
    }
}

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
        self.state
            .binary_search(&state)
            .ok()
            .map(|i| self.mean_fare[i])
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

    /// The historical traffic profile a policy sees, in training and evaluation alike: the train days'
    /// (what a server would have imported before the validation and test days happened).
    pub fn profile(&self) -> &TrafficTable {
        &self.tables(Split::Train).traffic
    }
}

/// A named tensor ready for safetensors: dtype, shape and little-endian bytes.
struct Tensor {
    dtype: Dtype,
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

impl safetensors::View for &Tensor {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        std::borrow::Cow::Borrowed(&self.bytes)
    }
    fn data_len(&self) -> usize {
        self.bytes.len()
    }
}

fn t_i64(v: &[i64]) -> Tensor {
    Tensor {
        dtype: Dtype::I64,
        shape: vec![v.len()],
        bytes: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    }
}
fn t_f32(v: &[f32], shape: Vec<usize>) -> Tensor {
    Tensor {
        dtype: Dtype::F32,
        shape,
        bytes: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    }
}
fn t_u8(v: &[u8]) -> Tensor {
    Tensor {
        dtype: Dtype::U8,
        shape: vec![v.len()],
        bytes: v.to_vec(),
    }
}

fn write_tensors(path: &Path, tensors: Vec<(&str, Tensor)>) -> Result<()> {
    let views: Vec<(&str, &Tensor)> = tensors.iter().map(|(n, t)| (*n, t)).collect();
    safetensors::serialize_to_file(views, None, path)
        .with_context(|| format!("writing {}", path.display()))
}

/// Reads one tensor with the expected dtype and returns its raw bytes and shape.
fn tensor<'a>(
    st: &SafeTensors<'a>,
    file: &str,
    name: &str,
    dtype: Dtype,
) -> Result<(&'a [u8], Vec<usize>)> {
    let t = st
        .tensor(name)
        .with_context(|| format!("{file}: tensor {name:?} missing"))?;
    ensure!(
        t.dtype() == dtype,
        "{file}: tensor {name:?} has dtype {:?}, expected {dtype:?}",
        t.dtype()
    );
    Ok((t.data(), t.shape().to_vec()))
}

fn r_i64(st: &SafeTensors, file: &str, name: &str) -> Result<Vec<i64>> {
    let (b, _) = tensor(st, file, name, Dtype::I64)?;
    Ok(b.chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
        .collect())
}
fn r_f32(st: &SafeTensors, file: &str, name: &str) -> Result<(Vec<f32>, Vec<usize>)> {
    let (b, shape) = tensor(st, file, name, Dtype::F32)?;
    let v = b
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    Ok((v, shape))
}
fn r_u8(st: &SafeTensors, file: &str, name: &str) -> Result<Vec<u8>> {
    Ok(tensor(st, file, name, Dtype::U8)?.0.to_vec())
}

fn sha256_file(path: &Path) -> Result<String> {
    let mut f = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut h = Sha256::new();
    std::io::copy(&mut f, &mut h)?;
    Ok(hex::encode(h.finalize()))
}

fn dataset_hash(files: &BTreeMap<String, String>) -> String {
    let mut h = Sha256::new();
    for (name, hash) in files {
        h.update(format!("{name}:{hash}\n").as_bytes());
    }
    hex::encode(h.finalize())
}

/// Writes `dir` through a temporary sibling folder that is renamed into place, so a failure leaves no partial
/// folder; an existing `dir` is replaced only after the new one is complete.
pub fn write_dir_atomic(dir: &Path, fill: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let parent = match dir.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&parent).with_context(|| format!("creating {}", parent.display()))?;
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_else(|| "out".into());
    let tmp = tempfile::Builder::new()
        .prefix(&format!(".{name}.tmp-"))
        .tempdir_in(&parent)?;
    fill(tmp.path())?;
    let tmp = tmp.keep();
    if dir.exists() {
        let old = parent.join(format!(".{name}.old-{}", std::process::id()));
        std::fs::rename(dir, &old).with_context(|| format!("moving away old {}", dir.display()))?;
        std::fs::rename(&tmp, dir)?;
        std::fs::remove_dir_all(&old).ok();
    } else {
        std::fs::rename(&tmp, dir).with_context(|| format!("renaming into {}", dir.display()))?;
    }
    Ok(())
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
                let hash = sha256_file(&tmp.join(&f))?;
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
            let got = sha256_file(&dir.join(file))?;
            ensure!(
                &got == want,
                "{file}: sha256 {got} does not match dataset.json"
            );
        }
        ensure!(
            dataset_hash(&meta.files) == meta.dataset_hash,
            "dataset_hash does not match the file hashes"
        );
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::city::tests::tiny_city;

    #[test]
    fn state_index_round_trips() {
        let city = tiny_city();
        let cell = Cell { row: 3, col: 4 };
        let t = TimeSlot { slot: 287, day: 6 };
        let s = state_index(&city, &cell, t);
        assert_eq!(s as usize, num_states(&city) - 1);
        assert_eq!(decode_state(&city, s), (cell, t));
        assert_eq!(
            state_index(
                &city,
                &Cell { row: 0, col: 1 },
                TimeSlot { slot: 1, day: 0 }
            ),
            21
        );
    }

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
