//! `cac-server decisions export`: the decision log of a window, and the outcomes joined to it, as JSON lines,
//! CSV or Parquet folders partitioned by day (`cac_core::decision_log::parquet`). The log is streamed from
//! the store row by row into the writer and the join ([`crate::serving::outcomes::Joiner`]), so an export
//! holds the window's outcomes and one row group, not the window's decisions. Each output appears whole or
//! not at all (written beside its place, then renamed).
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use crate::serving::outcomes::{Joiner, JOIN_WINDOW};
use crate::store::Store;
use cac_core::decision_log::parquet::{DayWriter, Record};
use cac_core::decision_log::{decision_columns, DecisionRow, JoinedOutcome};
use cac_core::files::StagedDir;

/// What an export writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ExportFormat {
    /// One JSON object per line, the fields of [`DecisionRow`] (`probs` an array in action order).
    Jsonl,
    /// A header row, then one row per decision, `probs` as columns `p0` .. `p9` (a shadow's as `s0` .. `s9`).
    Csv,
    /// A folder with one `day=YYYY-MM-DD/decisions.parquet` (or `outcomes.parquet`) per UTC day, the
    /// CSV's columns typed (Snappy-compressed row groups of 65,536 rows).
    Parquet,
}

impl ExportFormat {
    /// The format `out` names: a `.csv` file CSV, a path without an extension a Parquet folder, else JSON lines.
    pub fn of_path(out: &Path) -> ExportFormat {
        match out.extension().and_then(|e| e.to_str()) {
            Some("csv") => ExportFormat::Csv,
            None => ExportFormat::Parquet,
            Some(_) => ExportFormat::Jsonl,
        }
    }
}

/// A row kind an export writes in every format.
pub trait Exported: serde::Serialize + Record {
    /// The CSV header, when the row is not written by serde's field names.
    fn csv_header() -> Option<Vec<String>>;
    fn write_csv(&self, w: &mut csv::Writer<BufWriter<File>>) -> Result<()>;
}

impl Exported for DecisionRow {
    fn csv_header() -> Option<Vec<String>> {
        Some(decision_columns())
    }

    fn write_csv(&self, w: &mut csv::Writer<BufWriter<File>>) -> Result<()> {
        let r = self;
        let mut rec = vec![
            r.decided_at_ms.to_string(),
            r.request_id.clone(),
            r.state_index.to_string(),
            r.vehicle_id.clone().unwrap_or_default(),
            r.cell.to_string(),
            r.slot.to_string(),
            r.day.to_string(),
            r.feature_source.clone(),
            r.features_missing.to_string(),
            r.features_stale.to_string(),
            r.model_name.clone(),
            r.model_version.clone(),
        ];
        // `{:?}` is the shortest decimal that parses back to the same f32.
        rec.extend(r.probs.iter().map(|p| format!("{p:?}")));
        rec.extend([
            r.action.to_string(),
            r.sampled.to_string(),
            format!("{:?}", r.propensity),
        ]);
        match &r.shadow {
            Some(s) => {
                rec.push(s.model_version.clone());
                rec.extend(s.probs.iter().map(|p| format!("{p:?}")));
            }
            None => rec.extend(std::iter::repeat_n(
                String::new(),
                1 + cac_core::action::NUM_ACTIONS,
            )),
        }
        w.write_record(rec)?;
        Ok(())
    }
}

impl Exported for JoinedOutcome {
    fn csv_header() -> Option<Vec<String>> {
        None
    }

    fn write_csv(&self, w: &mut csv::Writer<BufWriter<File>>) -> Result<()> {
        w.serialize(self)?;
        Ok(())
    }
}

/// Where an export's rows go, until [`Sink::commit`] puts the output in its place.
pub struct Sink<T: Exported> {
    kind: SinkKind<T>,
    rows: u64,
}

enum SinkKind<T: Exported> {
    Jsonl(BufWriter<File>, tempfile::TempPath, PathBuf),
    Csv(csv::Writer<BufWriter<File>>, tempfile::TempPath, PathBuf),
    Parquet(DayWriter<T>, StagedDir),
}

impl<T: Exported> Sink<T> {
    pub fn create(out: &Path, format: ExportFormat) -> Result<Sink<T>> {
        let staged_file = || -> Result<(File, tempfile::TempPath)> {
            let dir = out.parent().filter(|p| !p.as_os_str().is_empty());
            let tmp = tempfile::NamedTempFile::new_in(dir.unwrap_or(Path::new(".")))
                .with_context(|| format!("writing beside {}", out.display()))?;
            let (file, path) = tmp.into_parts();
            Ok((file, path))
        };
        let kind = match format {
            ExportFormat::Jsonl => {
                let (f, p) = staged_file()?;
                SinkKind::Jsonl(BufWriter::new(f), p, out.to_path_buf())
            }
            ExportFormat::Csv => {
                let (f, p) = staged_file()?;
                let mut w = csv::Writer::from_writer(BufWriter::new(f));
                if let Some(h) = T::csv_header() {
                    w.write_record(h)?;
                }
                SinkKind::Csv(w, p, out.to_path_buf())
            }
            ExportFormat::Parquet => {
                let staged = StagedDir::new(out)?;
                SinkKind::Parquet(DayWriter::create(staged.path())?, staged)
            }
        };
        Ok(Sink { kind, rows: 0 })
    }

    pub fn write(&mut self, row: T) -> Result<()> {
        match &mut self.kind {
            SinkKind::Jsonl(w, ..) => {
                serde_json::to_writer(&mut *w, &row)?;
                w.write_all(b"\n")?;
            }
            SinkKind::Csv(w, ..) => row.write_csv(w)?,
            SinkKind::Parquet(w, _) => w.write(row)?,
        }
        self.rows += 1;
        Ok(())
    }

    /// Finishes the output and renames it into place; returns how many rows it has.
    pub fn commit(self) -> Result<u64> {
        match self.kind {
            SinkKind::Jsonl(w, tmp, out) => persist(w, tmp, &out)?,
            SinkKind::Csv(w, tmp, out) => {
                let w = w.into_inner().map_err(|e| e.into_error())?;
                persist(w, tmp, &out)?
            }
            SinkKind::Parquet(w, staged) => {
                w.finish()?;
                staged.commit()?
            }
        }
        Ok(self.rows)
    }
}

fn persist(w: BufWriter<File>, tmp: tempfile::TempPath, out: &Path) -> Result<()> {
    let f = w.into_inner().map_err(|e| e.into_error())?;
    f.sync_all()?;
    tmp.persist(out)
        .with_context(|| format!("renaming into {}", out.display()))?;
    Ok(())
}

/// What an export wrote.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ExportCounts {
    pub decisions: u64,
    pub outcomes: u64,
    /// Outcomes no decision of the log could be joined to.
    pub unjoined: u64,
}

/// Exports the decisions made in `[since_ms, until_ms)` to `out` and, with `outcomes`, the outcomes that
/// occurred in it, each joined to its decision (the join reads [`JOIN_WINDOW`] of decisions before `since_ms`
/// too, without exporting them).
pub async fn export(
    store: &Store,
    (since_ms, until_ms): (i64, i64),
    out: &Path,
    outcomes: Option<&Path>,
    format: ExportFormat,
) -> Result<ExportCounts> {
    let reported = match outcomes {
        Some(_) => store.outcomes_between(since_ms, until_ms).await?,
        None => Vec::new(),
    };
    let from = match outcomes {
        Some(_) => since_ms - JOIN_WINDOW.as_millis() as i64,
        None => since_ms,
    };
    let mut joiner = Joiner::new(&reported);
    let mut sink = Sink::<DecisionRow>::create(out, format)?;
    store
        .each_decision(from, until_ms, |d| -> Result<()> {
            joiner.see(&d);
            if d.decided_at_ms >= since_ms {
                sink.write(d)?;
            }
            Ok(())
        })
        .await?;
    let mut done = ExportCounts {
        decisions: sink.commit()?,
        ..Default::default()
    };
    if let Some(path) = outcomes {
        let joined = joiner.finish();
        done.unjoined = joined.iter().filter(|j| j.joined_by == "none").count() as u64;
        let mut sink = Sink::<JoinedOutcome>::create(path, format)?;
        joined.into_iter().try_for_each(|j| sink.write(j))?;
        done.outcomes = sink.commit()?;
    }
    Ok(done)
}
