//! `cac-server decisions export`: the decision log of a window, and the outcomes joined to it, as JSON lines,
//! CSV or Parquet folders partitioned by day (`cac_core::decision_log::parquet`). The log is streamed from
//! the store row by row into the writer and the join ([`crate::serving::outcomes::Joiner`]), a chunk of
//! time at a time, so an export holds one chunk's outcomes, the join's window and one row group, not the
//! range's rows. Each output appears whole or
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

/// How much of the range one pass reads the outcomes of: what an export holds of them at once.
const CHUNK_MS: i64 = 15 * 60 * 1000;

/// Exports the decisions made in `[since_ms, until_ms)` to `out` and, with `outcomes`, the outcomes that
/// occurred in it, each joined to its decision (the join also sees the [`JOIN_WINDOW`] of decisions before
/// `since_ms`, without exporting them). The range is read a chunk of [`CHUNK_MS`] at a time, skipping
/// stretches without rows, so an export holds one chunk's outcomes and the join's window, whatever its length.
pub async fn export(
    store: &Store,
    (since_ms, until_ms): (i64, i64),
    out: &Path,
    outcomes: Option<&Path>,
    format: ExportFormat,
) -> Result<ExportCounts> {
    let mut joiner = Joiner::default();
    let mut sink = Sink::<DecisionRow>::create(out, format)?;
    let mut joined = outcomes
        .map(|p| Sink::<JoinedOutcome>::create(p, format))
        .transpose()?;
    let mut done = ExportCounts::default();
    let mut write_settled = |joiner: &mut Joiner, joined: &mut Option<Sink<JoinedOutcome>>| {
        let Some(sink) = joined else {
            return Ok::<_, anyhow::Error>(());
        };
        for j in joiner.settled() {
            done.unjoined += (j.joined_by == "none") as u64;
            sink.write(j)?;
        }
        Ok(())
    };
    if joined.is_some() {
        let before = since_ms - JOIN_WINDOW.as_millis() as i64;
        store
            .each_decision(before, since_ms, |d| -> Result<()> {
                joiner.see(&d);
                Ok(())
            })
            .await?;
    }
    let mut at = since_ms;
    loop {
        // The next stretch with rows: the earlier of the next decision and the next outcome.
        let next_decision = store
            .first_at_or_after("decisions", "decided_at_ms", at)
            .await?;
        let next_outcome = match joined {
            Some(_) => {
                store
                    .first_at_or_after("outcomes", "occurred_at_ms", at)
                    .await?
            }
            None => None,
        };
        let Some(start) = next_decision.into_iter().chain(next_outcome).min() else {
            break;
        };
        if start >= until_ms {
            break;
        }
        let end = until_ms.min(start.saturating_add(CHUNK_MS));
        if joined.is_some() {
            joiner.push_outcomes(store.outcomes_between(start, end).await?);
        }
        store
            .each_decision(start, end, |d| -> Result<()> {
                joiner.see(&d);
                sink.write(d)?;
                write_settled(&mut joiner, &mut joined)
            })
            .await?;
        write_settled(&mut joiner, &mut joined)?;
        at = end;
    }
    done.decisions = sink.commit()?;
    if let Some(mut sink) = joined {
        for j in joiner.finish() {
            done.unjoined += (j.joined_by == "none") as u64;
            sink.write(j)?;
        }
        done.outcomes = sink.commit()?;
    }
    Ok(done)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::serving::outcomes::join;
    use crate::store::decisions::tests::row;
    use crate::store::outcomes::OutcomeRow;

    fn outcome(at: i64, vehicle: &str, request: Option<&str>) -> OutcomeRow {
        OutcomeRow {
            reported_at_ms: at,
            occurred_at_ms: at,
            vehicle_id: vehicle.into(),
            kind: "abandoned".into(),
            request_id: request.map(str::to_string),
            cell: None,
            fare: None,
        }
    }

    #[tokio::test]
    async fn an_export_read_chunk_by_chunk_joins_as_the_whole_log_in_memory_does() {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}", dir.path().join("d.sqlite").display());
        let store = Store::connect(&url).await.unwrap();
        let min = 60_000;
        // Two vehicles asking every 5 minutes for 3 hours (12 chunks), then a gap of a day and one more.
        let mut decisions: Vec<DecisionRow> = (0..36)
            .flat_map(|k| {
                let at = 1_000_000 + k * 5 * min;
                [
                    row(at, &format!("a{k}"), Some("a")),
                    row(at + 7, &format!("b{k}"), Some("b")),
                ]
            })
            .collect();
        decisions.push(row(1_000_000 + 26 * 60 * min, "late", Some("a")));
        // On a chunk's edge, at a decision's own time, named from an earlier chunk, too old, unknown.
        let chunk_edge = 1_000_000 + CHUNK_MS;
        let outcomes = vec![
            outcome(1_000_000 + 2 * min, "a", None),
            outcome(chunk_edge, "b", None),
            outcome(chunk_edge + 3 * min, "a", Some("a2")),
            outcome(1_000_000 + 40 * min + 7, "b", None),
            outcome(1_000_000 + 90 * min, "b", Some("b2")),
            outcome(1_000_000 + 100 * min, "a", Some("gone")),
            outcome(1_000_000 + 26 * 60 * min + min, "a", None),
        ];
        store.append_decisions(&decisions).await.unwrap();
        store.insert_outcomes(&outcomes).await.unwrap();
        let (d_out, o_out) = (dir.path().join("d.jsonl"), dir.path().join("o.jsonl"));
        let n = export(
            &store,
            (1_000_000, i64::MAX),
            &d_out,
            Some(&o_out),
            ExportFormat::Jsonl,
        )
        .await
        .unwrap();
        assert_eq!((n.decisions, n.outcomes), (73, 7));
        let lines = |p: &Path| -> Vec<serde_json::Value> {
            std::fs::read_to_string(p)
                .unwrap()
                .lines()
                .map(|l| serde_json::from_str(l).unwrap())
                .collect()
        };
        let expected: Vec<serde_json::Value> = join(&decisions, &outcomes)
            .iter()
            .map(|j| serde_json::to_value(j).unwrap())
            .collect();
        assert_eq!(lines(&o_out), expected);
        let by: Vec<&str> = expected
            .iter()
            .map(|j| j["joined_by"].as_str().unwrap())
            .collect();
        assert_eq!(
            by,
            [
                "vehicle_time",
                "vehicle_time",
                "request_id",
                "vehicle_time",
                "none",
                "none",
                "vehicle_time"
            ]
        );
        assert_eq!(n.unjoined, 2);
        assert_eq!(lines(&d_out).len(), 73);
    }
}
