//! The state-indexed tables that the trainer writes and the server imports, and the safetensors helpers
//! that read and write them without tch.
//!
//! A state is `time_index * num_cells + cell_id` with `time_index = day * 288 + slot`, so a table of states is
//! a dense array and features are gathered, never copied. Each split (by calendar day) has its own tables, so
//! nothing of a test day reaches what training or the policy's features read.
use std::path::Path;

use anyhow::{ensure, Context, Result};
use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};

use crate::city::{Cell, City, TimeSlot, DAYS_PER_WEEK, SLOTS_PER_DAY};
use crate::features::{weekday_stand_ins, Traffic, TrafficLookup, TRAFFIC_CHANNELS};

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

/// Each split's traffic table, built from its own days only.
pub fn traffic_file(split: Split) -> String {
    format!("traffic-{}.safetensors", split.name())
}

/// Each split's goal table, built from its own days' pickups only.
pub fn goals_file(split: Split) -> String {
    format!("goals-{}.safetensors", split.name())
}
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
    /// The weekday whose rows answer for each weekday ([`weekday_stand_ins`] of the observed days), fixed
    /// when the table is made.
    stand_in: [u32; DAYS_PER_WEEK as usize],
}

impl TrafficTable {
    /// A table of `traffic` (4 values per state) and `observed` flags over `num_cells` cells in rows of
    /// `cols`; a weekday without any observation reads its stand-in's rows.
    pub fn new(num_cells: u32, cols: u32, traffic: Vec<f32>, observed: Vec<u8>) -> TrafficTable {
        let mut table = TrafficTable {
            num_cells,
            cols,
            traffic,
            observed,
            stand_in: std::array::from_fn(|d| d as u32),
        };
        table.stand_in = weekday_stand_ins(table.seen_weekdays());
        table
    }

    /// An empty table: nothing observed, every weekday standing for itself. (A test that marks states
    /// observed afterwards gets no stand-ins.)
    pub fn zeros(city: &City) -> TrafficTable {
        let n = num_states(city);
        TrafficTable::new(
            city.num_cells(),
            city.cols,
            vec![0.0; n * TRAFFIC_CHANNELS],
            vec![0; n],
        )
    }

    /// Reads one split's traffic table from `dir` for `city`, checking dtypes and shapes (not the data set's
    /// hashes).
    pub fn load(dir: &Path, city: &City, split: Split) -> Result<TrafficTable> {
        let file = traffic_file(split);
        let bytes = std::fs::read(dir.join(&file)).with_context(|| format!("reading {file}"))?;
        TrafficTable::from_bytes(&bytes, city, &file)
    }

    /// Parses a traffic table's safetensors bytes (a split's file, or a checkpoint's bundled profile) for
    /// `city`, checking dtypes and shapes; `file` names it in errors.
    pub fn from_bytes(bytes: &[u8], city: &City, file: &str) -> Result<TrafficTable> {
        let st = SafeTensors::deserialize(bytes).context("traffic: not safetensors")?;
        let (traffic, shape) = r_f32(&st, file, "traffic")?;
        let n = num_states(city);
        ensure!(
            shape == [n, TRAFFIC_CHANNELS],
            "{file}: traffic shape {shape:?}, expected [{n}, {TRAFFIC_CHANNELS}]"
        );
        let observed = r_u8(&st, file, "observed")?;
        ensure!(
            observed.len() == n,
            "{file}: observed has {} states",
            observed.len()
        );
        Ok(TrafficTable::new(
            city.num_cells(),
            city.cols,
            traffic,
            observed,
        ))
    }

    /// The weekdays with any observed state.
    pub fn seen_weekdays(&self) -> [bool; DAYS_PER_WEEK as usize] {
        let per_day = self.num_cells as usize * SLOTS_PER_DAY as usize;
        std::array::from_fn(|d| {
            self.observed
                .get(d * per_day..(d + 1) * per_day)
                .is_some_and(|day| day.iter().any(|&o| o > 0))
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
        let t = TimeSlot {
            slot: t.slot,
            day: self.stand_in[t.day as usize % DAYS_PER_WEEK as usize],
        };
        self.get(t.index() as u32 * self.num_cells + id)
    }
}

/// A named tensor ready for safetensors: dtype, shape and little-endian bytes.
pub struct Tensor {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub bytes: Vec<u8>,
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

pub fn t_i64(v: &[i64]) -> Tensor {
    Tensor {
        dtype: Dtype::I64,
        shape: vec![v.len()],
        bytes: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    }
}
pub fn t_f32(v: &[f32], shape: Vec<usize>) -> Tensor {
    Tensor {
        dtype: Dtype::F32,
        shape,
        bytes: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    }
}
pub fn t_u8(v: &[u8]) -> Tensor {
    Tensor {
        dtype: Dtype::U8,
        shape: vec![v.len()],
        bytes: v.to_vec(),
    }
}

pub fn write_tensors(path: &Path, tensors: Vec<(&str, Tensor)>) -> Result<()> {
    let views: Vec<(&str, &Tensor)> = tensors.iter().map(|(n, t)| (*n, t)).collect();
    safetensors::serialize_to_file(views, None, path)
        .with_context(|| format!("writing {}", path.display()))
}

/// Reads one tensor with the expected dtype and returns its raw bytes and shape.
pub fn tensor<'a>(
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

pub fn r_i64(st: &SafeTensors, file: &str, name: &str) -> Result<Vec<i64>> {
    let (b, _) = tensor(st, file, name, Dtype::I64)?;
    Ok(b.chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
        .collect())
}
pub fn r_f32(st: &SafeTensors, file: &str, name: &str) -> Result<(Vec<f32>, Vec<usize>)> {
    let (b, shape) = tensor(st, file, name, Dtype::F32)?;
    let v = b
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    Ok((v, shape))
}
pub fn r_u8(st: &SafeTensors, file: &str, name: &str) -> Result<Vec<u8>> {
    Ok(tensor(st, file, name, Dtype::U8)?.0.to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::city::fixtures::tiny_city;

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
}
