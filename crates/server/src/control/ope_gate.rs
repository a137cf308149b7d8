//! The off-policy gate of a deployment (`cac-server deploy --require-ope REPORT`, or an `ope_report` in the
//! admin API's deployment body): a candidate is deployed only
//! when an off-policy report (`cac-train ope`'s `ope.json`) says it seeks less than the live model, on every
//! log, with room to spare: the upper end of the candidate's interval (the chosen estimator's) must lie below
//! the live model's own mean seek on that log (which the log measures exactly, on-policy). Wide intervals
//! refuse: no evidence is not a pass.
use serde_json::Value;

use crate::serving::models::AdminError;
use crate::store::ope::OpeVerdict;
use crate::store::Store;

/// What the gate read for one log.
#[derive(Debug, Clone, PartialEq)]
pub struct LogVerdict {
    pub log_seed: u64,
    pub candidate_estimate: f64,
    pub candidate_high: f64,
    pub live_mean: f64,
}

impl LogVerdict {
    fn passes(&self) -> bool {
        self.candidate_high < self.live_mean
    }
}

/// Every log's reading of `candidate` (`name/version`, as the report labels it) under `estimator` (e.g.
/// `DR`), or why the report cannot be read for it.
fn read_logs(report: &Value, candidate: &str, estimator: &str) -> Result<Vec<LogVerdict>, String> {
    let rows = report["rows"]
        .as_array()
        .ok_or("not an off-policy report: no rows (cac-train ope writes ope.json)")?;
    let live = |seed: u64| {
        rows.iter()
            .find(|r| {
                r["log_seed"] == seed && r["estimates"].is_null() && r["seek_minutes"].is_number()
            })
            .and_then(|r| r["seek_minutes"].as_f64())
    };
    let mut logs = Vec::new();
    for r in rows
        .iter()
        .filter(|r| r["estimates"]["candidate"].as_str() == Some(candidate))
    {
        let seed = r["log_seed"].as_u64().ok_or("a row without its log_seed")?;
        let interval = r["estimates"]["by"]
            .as_array()
            .and_then(|by| by.iter().find(|e| e[0] == estimator))
            .map(|e| &e[1])
            .ok_or(format!(
                "the report has no {estimator} estimate of {candidate}"
            ))?;
        let number = |key: &str| {
            interval[key]
                .as_f64()
                .ok_or(format!("log {seed}: {estimator} has no {key}"))
        };
        logs.push(LogVerdict {
            log_seed: seed,
            candidate_estimate: number("estimate")?,
            candidate_high: number("high")?,
            live_mean: live(seed).ok_or(format!("log {seed}: no mean of the live model"))?,
        });
    }
    if logs.is_empty() {
        return Err(format!(
            "the off-policy report has no estimate of {candidate}"
        ));
    }
    Ok(logs)
}

/// Why `logs` refuse `candidate`: the first log whose interval is not below the live model's mean.
fn refusal(logs: &[LogVerdict], candidate: &str, estimator: &str) -> Option<String> {
    logs.iter().find(|v| !v.passes()).map(|v| {
        format!(
            "on log {} the {estimator} estimate of {candidate}'s mean seek \
             reaches {:.2} min (95 % interval's upper end), not below the live model's {:.2} min",
            v.log_seed, v.candidate_high, v.live_mean
        )
    })
}

/// Checks `candidate` against the report's live model with `estimator`: every log's verdict when the
/// candidate passes on all of them, or why it is refused.
pub fn check(report: &Value, candidate: &str, estimator: &str) -> Result<Vec<LogVerdict>, String> {
    let logs = read_logs(report, candidate, estimator)?;
    refusal(&logs, candidate, estimator).map_or(Ok(logs), Err)
}

/// The gate's verdict on `name`/`version` as the store keeps it: passed or refused with the reason, and the
/// numbers it read (means over the logs; the highest upper end), so an operator sees the candidate's
/// estimate beside the live model's mean.
pub fn verdict(
    report: &Value,
    (name, version): (&str, &str),
    estimator: &str,
    (checked_by, checked_at_ms): (&str, i64),
) -> OpeVerdict {
    let candidate = cac_core::checkpoint::label(name, version);
    let (logs, refused) = match read_logs(report, &candidate, estimator) {
        Ok(logs) => {
            let why = refusal(&logs, &candidate, estimator);
            (logs, why)
        }
        Err(why) => (Vec::new(), Some(why)),
    };
    let mean = |f: fn(&LogVerdict) -> f64| {
        (!logs.is_empty()).then(|| logs.iter().map(f).sum::<f64>() / logs.len() as f64)
    };
    let (passed, reason) = match refused {
        None => (
            true,
            format!(
                "passed: the {estimator} interval lies below the live model's mean seek on all {} logs",
                logs.len()
            ),
        ),
        Some(why) => (false, why),
    };
    OpeVerdict {
        name: name.to_string(),
        version: version.to_string(),
        estimator: estimator.to_string(),
        passed,
        reason,
        logs: logs.len() as i64,
        candidate_estimate: mean(|v| v.candidate_estimate),
        candidate_high: logs.iter().map(|v| v.candidate_high).reduce(f64::max),
        live_mean: mean(|v| v.live_mean),
        checked_by: checked_by.to_string(),
        checked_at_ms,
    }
}

/// The gate in front of a deployment, for every path that deploys (the CLI and the admin API): judges the
/// candidate, keeps the verdict in the store (a refusal too, for the fleet view and the console) and
/// refuses the deployment unless it passed.
pub async fn gate(
    store: &Store,
    report: &Value,
    candidate: (&str, &str),
    estimator: &str,
    by: &str,
) -> Result<OpeVerdict, AdminError> {
    let v = verdict(
        report,
        candidate,
        estimator,
        (by, chrono::Utc::now().timestamp_millis()),
    );
    store
        .record_ope_verdict(&v)
        .await
        .map_err(crate::control::fleet::store_err)?;
    if v.passed {
        Ok(v)
    } else {
        Err(AdminError::Gated(v.reason.clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn report(high: f64) -> Value {
        let est = |h: f64| {
            json!({ "candidate": "cac/v2", "by": [["IS", {"estimate": 1.0, "low": 0.5, "high": 9.0}],
            ["DR", {"estimate": h - 1.0, "low": h - 2.0, "high": h}]] })
        };
        json!({ "rows": [
            { "log_seed": 0, "name": "cac/v2", "estimates": est(high) },
            { "log_seed": 0, "name": "behaviour (the log's own mean)", "seek_minutes": 12.0, "seeks": 300 },
            { "log_seed": 1, "name": "cac/v2", "estimates": est(high - 1.0) },
            { "log_seed": 1, "name": "behaviour (the log's own mean)", "seek_minutes": 12.5, "seeks": 310 },
        ] })
    }

    #[test]
    fn a_candidate_passes_only_when_every_log_bounds_it_below_the_live_model() {
        let ok = check(&report(11.0), "cac/v2", "DR").unwrap();
        assert_eq!(ok.len(), 2);
        assert_eq!(ok[1].live_mean, 12.5);
        let wide = check(&report(12.0), "cac/v2", "DR").unwrap_err();
        assert!(wide.contains("log 0") && wide.contains("12.00"), "{wide}");
        assert!(check(&report(11.0), "cac/v3", "DR")
            .unwrap_err()
            .contains("no estimate"));
        assert!(check(&report(11.0), "cac/v2", "WDR")
            .unwrap_err()
            .contains("no WDR"));
        assert!(check(&json!({}), "cac/v2", "DR").is_err());
    }

    #[test]
    fn a_verdict_keeps_the_numbers_it_read_and_the_reason() {
        let passed = verdict(&report(11.0), ("cac", "v2"), "DR", ("ci", 7));
        assert!(passed.passed, "{}", passed.reason);
        assert_eq!((passed.logs, passed.checked_at_ms), (2, 7));
        assert_eq!(passed.candidate_estimate, Some(9.5));
        assert_eq!(passed.candidate_high, Some(11.0));
        assert_eq!(passed.live_mean, Some(12.25));
        let refused = verdict(&report(12.0), ("cac", "v2"), "DR", ("ci", 8));
        assert!(
            !refused.passed && refused.reason.contains("log 0"),
            "{}",
            refused.reason
        );
        assert_eq!(
            refused.candidate_high,
            Some(12.0),
            "a refusal shows what it read"
        );
        let unknown = verdict(&json!({}), ("cac", "v2"), "DR", ("ci", 9));
        assert!(!unknown.passed && unknown.logs == 0 && unknown.live_mean.is_none());
    }
}
