//! The off-policy gate of a deployment (`cac-server deploy --require-ope REPORT`): a candidate is deployed only
//! when an off-policy report (`cac-train ope`'s `ope.json`) says it seeks less than the live model, on every
//! log, with room to spare: the upper end of the candidate's interval (the chosen estimator's) must lie below
//! the live model's own mean seek on that log (which the log measures exactly, on-policy). Wide intervals
//! refuse: no evidence is not a pass.
use serde_json::Value;

/// What the gate read for one log.
#[derive(Debug, Clone, PartialEq)]
pub struct LogVerdict {
    pub log_seed: u64,
    pub candidate_high: f64,
    pub live_mean: f64,
}

/// Checks `candidate` (`name/version`, as the report labels it) against the report's live model with
/// `estimator` (e.g. `DR`): every log's verdict, or why the candidate is refused.
pub fn check(report: &Value, candidate: &str, estimator: &str) -> Result<Vec<LogVerdict>, String> {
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
    let mut verdicts = Vec::new();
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
        let high = interval["high"]
            .as_f64()
            .ok_or(format!("log {seed}: {estimator} has no upper bound"))?;
        let live_mean = live(seed).ok_or(format!("log {seed}: no mean of the live model"))?;
        if high >= live_mean {
            return Err(format!(
                "refused by the off-policy gate: on log {seed} the {estimator} estimate of {candidate}'s mean seek \
                 reaches {high:.2} min (95 % interval's upper end), not below the live model's {live_mean:.2} min"
            ));
        }
        verdicts.push(LogVerdict {
            log_seed: seed,
            candidate_high: high,
            live_mean,
        });
    }
    if verdicts.is_empty() {
        return Err(format!(
            "the off-policy report has no estimate of {candidate}"
        ));
    }
    Ok(verdicts)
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
}
