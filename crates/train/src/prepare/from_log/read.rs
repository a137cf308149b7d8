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
    /// When its decision was made (absent in an export that lacks it: then only "at or before the outcome").
    #[serde(default)]
    pub decision_at_ms: Option<i64>,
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
            decision_at_ms: o.decision_at_ms,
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

/// An export's outcomes as they are read, in the file's (time) order.
pub type Outcomes = Box<dyn Iterator<Item = Result<LoggedOutcome>>>;

/// The outcomes of an export (none without one), read as they are pulled.
pub fn outcomes(path: Option<&Path>) -> Result<Outcomes> {
    let Some(path) = path else {
        return Ok(Box::new(std::iter::empty()));
    };
    if is_parquet(path) {
        let rows = parquet::rows::<JoinedOutcome>(path)?;
        return Ok(Box::new(rows.map(|o| o.map(LoggedOutcome::from))));
    }
    let shown = path.display().to_string();
    let file = std::fs::File::open(path).with_context(|| format!("reading {shown}"))?;
    Ok(Box::new(
        std::io::BufReader::new(file)
            .lines()
            .enumerate()
            .filter(|(_, l)| l.as_ref().map_or(true, |l| !l.trim().is_empty()))
            .map(move |(i, l)| {
                serde_json::from_str(&l?).with_context(|| format!("{shown} line {}", i + 1))
            }),
    ))
}

/// Every outcome of an export, in memory.
pub fn read_outcomes(path: &Path) -> Result<Vec<LoggedOutcome>> {
    outcomes(Some(path))?.collect()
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
