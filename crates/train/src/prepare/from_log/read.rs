//! Reading an export of the decision log (`cac-server decisions export`): a JSON lines file or Parquet (one
//! file, or a folder of day partitions), decision by decision, so a log of any size streams through.
use std::io::BufRead;
use std::path::Path;

use anyhow::{Context, Result};

use cac_core::action::NUM_ACTIONS;
use cac_core::decision_log::parquet;
use cac_core::decision_log::{DecisionRow, JoinedOutcome};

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

impl From<DecisionRow> for LoggedDecision {
    fn from(d: DecisionRow) -> Self {
        LoggedDecision {
            decided_at_ms: d.decided_at_ms,
            request_id: d.request_id,
            state_index: d.state_index,
            vehicle_id: d.vehicle_id,
            cell: d.cell,
            slot: d.slot,
            day: d.day,
            action: d.action,
            probs: Some(d.probs),
        }
    }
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

impl From<JoinedOutcome> for LoggedOutcome {
    fn from(o: JoinedOutcome) -> Self {
        LoggedOutcome {
            occurred_at_ms: o.occurred_at_ms,
            vehicle_id: o.vehicle_id,
            kind: o.kind,
            cell: o.cell,
            fare: o.fare,
            decision_request_id: o.decision_request_id,
            decision_state_index: o.decision_state_index,
        }
    }
}

/// Whether `path` is Parquet: a folder (of day partitions) or a `.parquet` file.
fn is_parquet(path: &Path) -> bool {
    path.is_dir() || path.extension().is_some_and(|e| e == "parquet")
}

/// Hands `each` every decision of an export in file order; returns how many.
pub fn each_decision(path: &Path, each: impl FnMut(LoggedDecision) -> Result<()>) -> Result<u64> {
    if is_parquet(path) {
        let mut each = each;
        parquet::read::<DecisionRow>(path, |d| each(d.into()))
    } else {
        each_jsonl(path, each)
    }
}

/// Every outcome of an export (they are few next to the decisions: held in memory).
pub fn read_outcomes(path: &Path) -> Result<Vec<LoggedOutcome>> {
    let mut out = Vec::new();
    if is_parquet(path) {
        parquet::read::<JoinedOutcome>(path, |o| {
            out.push(o.into());
            Ok(())
        })?;
    } else {
        each_jsonl(path, |o| {
            out.push(o);
            Ok(())
        })?;
    }
    Ok(out)
}

fn each_jsonl<T: serde::de::DeserializeOwned>(
    path: &Path,
    mut each: impl FnMut(T) -> Result<()>,
) -> Result<u64> {
    let file = std::fs::File::open(path).with_context(|| format!("reading {}", path.display()))?;
    let mut n = 0;
    for (i, line) in std::io::BufReader::new(file).lines().enumerate() {
        let line = line?;
        if line.trim().is_empty() {
            continue;
        }
        each(
            serde_json::from_str(&line)
                .with_context(|| format!("{} line {}", path.display(), i + 1))?,
        )?;
        n += 1;
    }
    Ok(n)
}
