//! Parquet files of the decision log, one folder per UTC day (`day=YYYY-MM-DD/decisions.parquet`, the
//! Hive layout that DuckDB, Spark and DataFusion read as a partitioned table), written and read row group by
//! row group so that neither side holds more than [`BATCH_ROWS`] rows of a log at once.
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use arrow_array::builder::{
    BooleanBuilder, Float32Builder, Float64Builder, Int32Builder, Int64Builder, StringBuilder,
};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;

use super::{decision_columns, DecisionRow, JoinedOutcome, ShadowRow, JOINED_BY};
use crate::action::NUM_ACTIONS;

/// Rows per Arrow batch and per Parquet row group: what a writer or a reader holds at once.
pub const BATCH_ROWS: usize = 65_536;

const DAY_MS: i64 = 86_400_000;

/// A row kind the log exports as Parquet.
pub trait Record: Sized {
    /// The file name inside each day's folder.
    const FILE: &'static str;
    fn schema() -> SchemaRef;
    /// The time (ms since the epoch, UTC) whose day holds the row.
    fn at_ms(&self) -> i64;
    fn to_batch(rows: &[Self]) -> Result<RecordBatch>;
    fn from_batch(batch: &RecordBatch) -> Result<Vec<Self>>;
}

/// The folder name of the UTC day holding `at_ms`.
pub fn day_folder(at_ms: i64) -> String {
    let day = chrono::DateTime::from_timestamp_millis(at_ms.div_euclid(DAY_MS) * DAY_MS)
        .expect("a representable day")
        .date_naive();
    format!("day={day}")
}

/// Writes rows in time order into one Parquet file per UTC day under `root`.
pub struct DayWriter<T: Record> {
    root: PathBuf,
    open: Option<(i64, ArrowWriter<File>)>,
    buffer: Vec<T>,
    written: u64,
}

impl<T: Record> DayWriter<T> {
    pub fn create(root: &Path) -> Result<Self> {
        std::fs::create_dir_all(root).with_context(|| format!("creating {}", root.display()))?;
        Ok(DayWriter {
            root: root.to_path_buf(),
            open: None,
            buffer: Vec::with_capacity(BATCH_ROWS),
            written: 0,
        })
    }

    /// Appends a row; rows must come in time order (a day is written once).
    pub fn write(&mut self, row: T) -> Result<()> {
        let day = row.at_ms().div_euclid(DAY_MS);
        match &self.open {
            Some((open, _)) if *open == day => {}
            Some((open, _)) if day < *open => bail!(
                "rows out of time order: {} after {}",
                day_folder(row.at_ms()),
                day_folder(open * DAY_MS)
            ),
            _ => {
                self.close_day()?;
                let dir = self.root.join(day_folder(row.at_ms()));
                std::fs::create_dir_all(&dir)?;
                let path = dir.join(T::FILE);
                let file = File::create_new(&path).with_context(|| {
                    format!("creating {} (a day written twice?)", path.display())
                })?;
                let props = WriterProperties::builder()
                    .set_compression(Compression::SNAPPY)
                    .set_max_row_group_row_count(Some(BATCH_ROWS))
                    .build();
                self.open = Some((day, ArrowWriter::try_new(file, T::schema(), Some(props))?));
            }
        }
        self.buffer.push(row);
        if self.buffer.len() == BATCH_ROWS {
            self.flush()?;
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<()> {
        if let Some((_, w)) = &mut self.open {
            if !self.buffer.is_empty() {
                w.write(&T::to_batch(&self.buffer)?)?;
                // A full row group goes to the file now, not when the day ends.
                w.flush()?;
                self.written += self.buffer.len() as u64;
                self.buffer.clear();
            }
        }
        Ok(())
    }

    fn close_day(&mut self) -> Result<()> {
        self.flush()?;
        if let Some((_, w)) = self.open.take() {
            w.close()?;
        }
        Ok(())
    }

    /// Closes the last day's file; returns how many rows were written.
    pub fn finish(mut self) -> Result<u64> {
        self.close_day()?;
        Ok(self.written)
    }
}

/// The Parquet files of `path`: the file itself, or every `.parquet` file below a folder in path order
/// (day folders sort by time).
pub fn files(path: &Path) -> Result<Vec<PathBuf>> {
    if !path.is_dir() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut out = Vec::new();
    let mut dirs = vec![path.to_path_buf()];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).with_context(|| format!("reading {}", d.display()))? {
            let p = e?.path();
            if p.is_dir() {
                dirs.push(p);
            } else if p.extension().is_some_and(|x| x == "parquet") {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Reads every row of `path` (a Parquet file or a day-partitioned folder) in file order, a batch at a time;
/// returns how many.
pub fn read<T: Record>(path: &Path, mut each: impl FnMut(T) -> Result<()>) -> Result<u64> {
    let mut n = 0;
    for row in rows::<T>(path)? {
        each(row?)?;
        n += 1;
    }
    Ok(n)
}

/// The rows of `path` in file order as an iterator that reads a batch at a time (for a reader that pulls,
/// such as a merge of two logs).
pub fn rows<T: Record>(path: &Path) -> Result<Rows<T>> {
    Ok(Rows {
        files: files(path)?.into_iter(),
        file: None,
        reader: None,
        batch: Vec::new().into_iter(),
    })
}

/// See [`rows`].
pub struct Rows<T: Record> {
    files: std::vec::IntoIter<PathBuf>,
    file: Option<PathBuf>,
    reader: Option<parquet::arrow::arrow_reader::ParquetRecordBatchReader>,
    batch: std::vec::IntoIter<T>,
}

impl<T: Record> Rows<T> {
    /// The next batch's rows, or `None` when every file is read.
    fn refill(&mut self) -> Result<Option<()>> {
        loop {
            if let Some(reader) = &mut self.reader {
                let file = self.file.as_deref().unwrap_or(Path::new("?"));
                match reader.next() {
                    Some(batch) => {
                        let rows = T::from_batch(&batch?)
                            .with_context(|| format!("reading {}", file.display()))?;
                        self.batch = rows.into_iter();
                        return Ok(Some(()));
                    }
                    None => self.reader = None,
                }
            }
            let Some(file) = self.files.next() else {
                return Ok(None);
            };
            let f = File::open(&file).with_context(|| format!("reading {}", file.display()))?;
            self.reader = Some(
                ParquetRecordBatchReaderBuilder::try_new(f)
                    .with_context(|| format!("{} is not a Parquet file", file.display()))?
                    .with_batch_size(BATCH_ROWS)
                    .build()?,
            );
            self.file = Some(file);
        }
    }
}

impl<T: Record> Iterator for Rows<T> {
    type Item = Result<T>;

    fn next(&mut self) -> Option<Result<T>> {
        loop {
            if let Some(row) = self.batch.next() {
                return Some(Ok(row));
            }
            match self.refill() {
                Ok(Some(())) => continue,
                Ok(None) => return None,
                Err(e) => {
                    // An error ends the rows.
                    self.files = Vec::new().into_iter();
                    self.reader = None;
                    return Some(Err(e));
                }
            }
        }
    }
}

fn column<'a>(batch: &'a RecordBatch, name: &str) -> Result<&'a ArrayRef> {
    batch
        .column_by_name(name)
        .with_context(|| format!("no column {name}"))
}

fn ints(batch: &RecordBatch, name: &str) -> Result<Vec<Option<i64>>> {
    let c = column(batch, name)?;
    Ok(match c.data_type() {
        DataType::Int64 => c.as_primitive::<Int64Type>().iter().collect(),
        DataType::Int32 => c
            .as_primitive::<Int32Type>()
            .iter()
            .map(|v| v.map(i64::from))
            .collect(),
        t => bail!("column {name} is {t}, not an integer"),
    })
}

fn u32s(batch: &RecordBatch, name: &str) -> Result<Vec<Option<u32>>> {
    ints(batch, name)?
        .into_iter()
        .map(|v| {
            v.map(|x| u32::try_from(x).with_context(|| format!("{name} {x} is out of range")))
                .transpose()
        })
        .collect()
}

fn f32s(batch: &RecordBatch, name: &str) -> Result<Vec<Option<f32>>> {
    let c = column(batch, name)?;
    Ok(c.as_primitive_opt::<Float32Type>()
        .with_context(|| format!("column {name} is not float32"))?
        .iter()
        .collect())
}

fn f64s(batch: &RecordBatch, name: &str) -> Result<Vec<Option<f64>>> {
    let c = column(batch, name)?;
    Ok(c.as_primitive_opt::<Float64Type>()
        .with_context(|| format!("column {name} is not float64"))?
        .iter()
        .collect())
}

fn strings(batch: &RecordBatch, name: &str) -> Result<Vec<Option<String>>> {
    let c = column(batch, name)?;
    Ok(c.as_string_opt::<i32>()
        .with_context(|| format!("column {name} is not a string"))?
        .iter()
        .map(|s| s.map(str::to_string))
        .collect())
}

fn required<T>(v: Option<T>, name: &str) -> Result<T> {
    v.with_context(|| format!("a null {name}"))
}

impl Record for DecisionRow {
    const FILE: &'static str = "decisions.parquet";

    fn schema() -> SchemaRef {
        let field = |name: &str| {
            let (t, nullable) = match name {
                "decided_at_ms" => (DataType::Int64, false),
                "vehicle_id" | "shadow_model_version" => (DataType::Utf8, true),
                "request_id" | "feature_source" | "model_name" | "model_version" => {
                    (DataType::Utf8, false)
                }
                "sampled" => (DataType::Boolean, false),
                "propensity" => (DataType::Float32, false),
                p if p.starts_with('p') => (DataType::Float32, false),
                s if s.starts_with('s') && s[1..].parse::<usize>().is_ok() => {
                    (DataType::Float32, true)
                }
                _ => (DataType::Int32, false),
            };
            Field::new(name, t, nullable)
        };
        Arc::new(Schema::new(
            decision_columns()
                .iter()
                .map(|c| field(c))
                .collect::<Vec<_>>(),
        ))
    }

    fn at_ms(&self) -> i64 {
        self.decided_at_ms
    }

    fn to_batch(rows: &[Self]) -> Result<RecordBatch> {
        let n = rows.len();
        let int = |f: &dyn Fn(&DecisionRow) -> u32| -> ArrayRef {
            let mut b = Int32Builder::with_capacity(n);
            rows.iter().for_each(|r| b.append_value(f(r) as i32));
            Arc::new(b.finish())
        };
        let text = |f: &dyn Fn(&DecisionRow) -> Option<&str>| -> ArrayRef {
            let mut b = StringBuilder::with_capacity(n, n * 16);
            rows.iter().for_each(|r| b.append_option(f(r)));
            Arc::new(b.finish())
        };
        let real = |f: &dyn Fn(&DecisionRow) -> Option<f32>| -> ArrayRef {
            let mut b = Float32Builder::with_capacity(n);
            rows.iter().for_each(|r| b.append_option(f(r)));
            Arc::new(b.finish())
        };
        let mut at = Int64Builder::with_capacity(n);
        rows.iter().for_each(|r| at.append_value(r.decided_at_ms));
        let mut sampled = BooleanBuilder::with_capacity(n);
        rows.iter().for_each(|r| sampled.append_value(r.sampled));
        let mut cols: Vec<ArrayRef> = vec![
            Arc::new(at.finish()),
            text(&|r| Some(&r.request_id)),
            int(&|r| r.state_index),
            text(&|r| r.vehicle_id.as_deref()),
            int(&|r| r.cell),
            int(&|r| r.slot),
            int(&|r| r.day),
            text(&|r| Some(&r.feature_source)),
            int(&|r| r.features_missing),
            int(&|r| r.features_stale),
            text(&|r| Some(&r.model_name)),
            text(&|r| Some(&r.model_version)),
        ];
        cols.extend((0..NUM_ACTIONS).map(|i| real(&|r| Some(r.probs[i]))));
        cols.push(int(&|r| r.action));
        cols.push(Arc::new(sampled.finish()));
        cols.push(real(&|r| Some(r.propensity)));
        cols.push(text(&|r| {
            r.shadow.as_ref().map(|s| s.model_version.as_str())
        }));
        cols.extend((0..NUM_ACTIONS).map(|i| real(&|r| r.shadow.as_ref().map(|s| s.probs[i]))));
        Ok(RecordBatch::try_new(Self::schema(), cols)?)
    }

    fn from_batch(b: &RecordBatch) -> Result<Vec<Self>> {
        let at = ints(b, "decided_at_ms")?;
        let request = strings(b, "request_id")?;
        let index = u32s(b, "state_index")?;
        let vehicle = strings(b, "vehicle_id")?;
        let (cell, slot, day) = (u32s(b, "cell")?, u32s(b, "slot")?, u32s(b, "day")?);
        let source = strings(b, "feature_source")?;
        let (missing, stale) = (u32s(b, "features_missing")?, u32s(b, "features_stale")?);
        let (name, version) = (strings(b, "model_name")?, strings(b, "model_version")?);
        let probs = (0..NUM_ACTIONS)
            .map(|i| f32s(b, &format!("p{i}")))
            .collect::<Result<Vec<_>>>()?;
        let action = u32s(b, "action")?;
        let sampled = column(b, "sampled")?
            .as_boolean_opt()
            .context("column sampled is not boolean")?;
        let propensity = f32s(b, "propensity")?;
        let shadow = strings(b, "shadow_model_version")?;
        let shadow_probs = (0..NUM_ACTIONS)
            .map(|i| f32s(b, &format!("s{i}")))
            .collect::<Result<Vec<_>>>()?;
        (0..b.num_rows())
            .map(|k| {
                let mut p = [0f32; NUM_ACTIONS];
                for (i, v) in p.iter_mut().enumerate() {
                    *v = required(probs[i][k], "probability")?;
                }
                Ok(DecisionRow {
                    decided_at_ms: required(at[k], "decided_at_ms")?,
                    request_id: required(request[k].clone(), "request_id")?,
                    state_index: required(index[k], "state_index")?,
                    vehicle_id: vehicle[k].clone(),
                    cell: required(cell[k], "cell")?,
                    slot: required(slot[k], "slot")?,
                    day: required(day[k], "day")?,
                    feature_source: required(source[k].clone(), "feature_source")?,
                    features_missing: required(missing[k], "features_missing")?,
                    features_stale: required(stale[k], "features_stale")?,
                    model_name: required(name[k].clone(), "model_name")?,
                    model_version: required(version[k].clone(), "model_version")?,
                    probs: p,
                    action: required(action[k], "action")?,
                    sampled: sampled.is_valid(k) && sampled.value(k),
                    propensity: required(propensity[k], "propensity")?,
                    shadow: match &shadow[k] {
                        None => None,
                        Some(v) => {
                            let mut s = [0f32; NUM_ACTIONS];
                            for (i, x) in s.iter_mut().enumerate() {
                                *x = required(shadow_probs[i][k], "shadow probability")?;
                            }
                            Some(ShadowRow {
                                model_version: v.clone(),
                                probs: s,
                            })
                        }
                    },
                })
            })
            .collect()
    }
}

/// The outcome export's columns, [`JoinedOutcome`]'s fields in order.
const OUTCOME_COLUMNS: [(&str, DataType, bool); 12] = [
    ("occurred_at_ms", DataType::Int64, false),
    ("reported_at_ms", DataType::Int64, false),
    ("vehicle_id", DataType::Utf8, false),
    ("kind", DataType::Utf8, false),
    ("cell", DataType::Int32, true),
    ("fare", DataType::Float64, true),
    ("request_id", DataType::Utf8, true),
    ("joined_by", DataType::Utf8, false),
    ("decision_request_id", DataType::Utf8, true),
    ("decision_state_index", DataType::Int32, true),
    ("decision_at_ms", DataType::Int64, true),
    ("minutes_after_decision", DataType::Float64, true),
];

impl Record for JoinedOutcome {
    const FILE: &'static str = "outcomes.parquet";

    fn schema() -> SchemaRef {
        Arc::new(Schema::new(
            OUTCOME_COLUMNS
                .iter()
                .map(|(n, t, null)| Field::new(*n, t.clone(), *null))
                .collect::<Vec<_>>(),
        ))
    }

    fn at_ms(&self) -> i64 {
        self.occurred_at_ms
    }

    fn to_batch(rows: &[Self]) -> Result<RecordBatch> {
        let n = rows.len();
        let long = |f: &dyn Fn(&JoinedOutcome) -> Option<i64>| -> ArrayRef {
            let mut b = Int64Builder::with_capacity(n);
            rows.iter().for_each(|r| b.append_option(f(r)));
            Arc::new(b.finish())
        };
        let int = |f: &dyn Fn(&JoinedOutcome) -> Option<u32>| -> ArrayRef {
            let mut b = Int32Builder::with_capacity(n);
            rows.iter()
                .for_each(|r| b.append_option(f(r).map(|v| v as i32)));
            Arc::new(b.finish())
        };
        let real = |f: &dyn Fn(&JoinedOutcome) -> Option<f64>| -> ArrayRef {
            let mut b = Float64Builder::with_capacity(n);
            rows.iter().for_each(|r| b.append_option(f(r)));
            Arc::new(b.finish())
        };
        let text = |f: &dyn Fn(&JoinedOutcome) -> Option<&str>| -> ArrayRef {
            let mut b = StringBuilder::with_capacity(n, n * 16);
            rows.iter().for_each(|r| b.append_option(f(r)));
            Arc::new(b.finish())
        };
        let cols: Vec<ArrayRef> = vec![
            long(&|r| Some(r.occurred_at_ms)),
            long(&|r| Some(r.reported_at_ms)),
            text(&|r| Some(&r.vehicle_id)),
            text(&|r| Some(&r.kind)),
            int(&|r| r.cell),
            real(&|r| r.fare),
            text(&|r| r.request_id.as_deref()),
            text(&|r| Some(r.joined_by)),
            text(&|r| r.decision_request_id.as_deref()),
            int(&|r| r.decision_state_index),
            long(&|r| r.decision_at_ms),
            real(&|r| r.minutes_after_decision),
        ];
        Ok(RecordBatch::try_new(Self::schema(), cols)?)
    }

    fn from_batch(b: &RecordBatch) -> Result<Vec<Self>> {
        let (occurred, reported) = (ints(b, "occurred_at_ms")?, ints(b, "reported_at_ms")?);
        let (vehicle, kind) = (strings(b, "vehicle_id")?, strings(b, "kind")?);
        let (cell, fare) = (u32s(b, "cell")?, f64s(b, "fare")?);
        let (request, joined_by) = (strings(b, "request_id")?, strings(b, "joined_by")?);
        let decision_request = strings(b, "decision_request_id")?;
        let decision_index = u32s(b, "decision_state_index")?;
        let decision_at = ints(b, "decision_at_ms")?;
        let minutes = f64s(b, "minutes_after_decision")?;
        (0..b.num_rows())
            .map(|k| {
                let by = required(joined_by[k].as_deref(), "joined_by")?;
                Ok(JoinedOutcome {
                    occurred_at_ms: required(occurred[k], "occurred_at_ms")?,
                    reported_at_ms: required(reported[k], "reported_at_ms")?,
                    vehicle_id: required(vehicle[k].clone(), "vehicle_id")?,
                    kind: required(kind[k].clone(), "kind")?,
                    cell: cell[k],
                    fare: fare[k],
                    request_id: request[k].clone(),
                    joined_by: JOINED_BY
                        .into_iter()
                        .find(|j| *j == by)
                        .with_context(|| format!("joined_by {by:?} is none of {JOINED_BY:?}"))?,
                    decision_request_id: decision_request[k].clone(),
                    decision_state_index: decision_index[k],
                    decision_at_ms: decision_at[k],
                    minutes_after_decision: minutes[k],
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decision(at: i64, i: u32) -> DecisionRow {
        DecisionRow {
            decided_at_ms: at,
            request_id: format!("r{i}"),
            state_index: i % 3,
            vehicle_id: (i % 2 == 0).then(|| format!("taxi {i}")),
            cell: 17 + i,
            slot: 96,
            day: 3,
            feature_source: "mixed".into(),
            features_missing: 3,
            features_stale: 1,
            model_name: "m".into(),
            model_version: "v1".into(),
            probs: [0.1, 0.2, 0.0, 0.05, 0.05, 0.1, 0.1, 0.1, 0.2, 0.1],
            action: 1,
            sampled: i % 3 == 0,
            propensity: 0.2,
            shadow: (i % 4 == 1).then(|| ShadowRow {
                model_version: "v2".into(),
                probs: [0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.25, 1e-7],
            }),
        }
    }

    #[test]
    fn rows_come_back_as_written_one_file_per_utc_day_in_time_order() {
        let dir = tempfile::tempdir().unwrap();
        // Three days, the middle one longer than a row group; one row before the epoch.
        let mut rows = vec![decision(-1, 0)];
        rows.extend((0..BATCH_ROWS as u32 + 10).map(|i| decision(DAY_MS + i as i64, i)));
        rows.extend((0..5).map(|i| decision(3 * DAY_MS + 7, i)));
        let mut w = DayWriter::create(dir.path()).unwrap();
        for r in rows.iter().cloned() {
            w.write(r).unwrap();
        }
        assert_eq!(w.finish().unwrap(), rows.len() as u64);
        let names: Vec<String> = files(dir.path())
            .unwrap()
            .iter()
            .map(|p| p.strip_prefix(dir.path()).unwrap().display().to_string())
            .collect();
        assert_eq!(
            names,
            [
                "day=1969-12-31/decisions.parquet",
                "day=1970-01-02/decisions.parquet",
                "day=1970-01-04/decisions.parquet"
            ]
        );
        let mut back = Vec::new();
        read::<DecisionRow>(dir.path(), |r| {
            back.push(r);
            Ok(())
        })
        .unwrap();
        // Bit-exact by promise: the file keeps every f32 as written.
        assert_eq!(back, rows);
    }

    #[test]
    fn a_row_of_an_earlier_day_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = DayWriter::create(dir.path()).unwrap();
        w.write(decision(2 * DAY_MS, 0)).unwrap();
        let e = w.write(decision(DAY_MS, 1)).unwrap_err();
        assert!(e.to_string().contains("out of time order"), "{e}");
    }

    #[test]
    fn outcomes_round_trip_with_their_join() {
        let dir = tempfile::tempdir().unwrap();
        let rows: Vec<JoinedOutcome> = JOINED_BY
            .iter()
            .enumerate()
            .map(|(i, by)| JoinedOutcome {
                occurred_at_ms: 1_000 * i as i64,
                reported_at_ms: 2_000,
                vehicle_id: "v".into(),
                kind: "pickup".into(),
                cell: (i > 0).then_some(4),
                fare: (i == 1).then_some(23.5),
                request_id: None,
                joined_by: by,
                decision_request_id: (i < 2).then(|| "r".into()),
                decision_state_index: (i < 2).then_some(0),
                decision_at_ms: (i < 2).then_some(500),
                minutes_after_decision: (i < 2).then_some(0.25),
            })
            .collect();
        let mut w = DayWriter::create(dir.path()).unwrap();
        rows.iter().cloned().try_for_each(|r| w.write(r)).unwrap();
        w.finish().unwrap();
        let mut back = Vec::new();
        read::<JoinedOutcome>(dir.path(), |r| {
            back.push(r);
            Ok(())
        })
        .unwrap();
        assert_eq!(back, rows);
    }
}
