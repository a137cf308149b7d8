//! Table I as markdown and JSON, the Fig. 4 distributions (KDE of log seeking time and of fare, and the
//! joint scatter) and a map of example trajectories (Fig. 5).
use std::path::Path;

use anyhow::Context;

use crate::dataset::{Dataset, Split};
use crate::plot::{self, Series};
use crate::sim::eval_set::EvalSet;
use crate::sim::metrics::{MetricSpread, Metrics};
pub use crate::sim::table::MAP_PATHS;
use crate::sim::table::{FleetRow, MixedRow, Row};

/// `mean ± std` when there is a spread, else the value.
fn pm(spread: &MetricSpread, get: impl Fn(&Metrics) -> f64, p: usize) -> String {
    let (v, e) = (get(&spread.mean), get(&spread.std));
    if spread.seeds > 1 {
        format!("{v:.p$} ± {e:.p$}")
    } else {
        format!("{v:.p$}")
    }
}

pub fn markdown(rows: &[Row]) -> String {
    let mut s = String::from("| Policy | Ave. seek time (min) | EE (Yuan/hour) | Success rate | Mean fare (Yuan) | Failed: inaccessible | Failed: timeout | Seek, unmasked | EE, unmasked | Training seeds |\n|---|---|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        let m = &r.metrics;
        let unmasked = |get: fn(&Metrics) -> f64, p| {
            r.unmasked
                .as_ref()
                .map_or("-".to_string(), |u| pm(u, get, p))
        };
        let seeds = match r.per_seed_seek_minutes.len() {
            0 => "-".to_string(),
            n => n.to_string(),
        };
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.name,
            pm(m, |m| m.avg_seek_minutes, 2),
            pm(m, |m| m.earning_efficiency, 2),
            pm(m, |m| m.success_rate, 3),
            pm(m, |m| m.mean_fare, 2),
            pm(m, |m| m.failed_inaccessible, 3),
            pm(m, |m| m.failed_timeout, 3),
            unmasked(|m| m.avg_seek_minutes, 2),
            unmasked(|m| m.earning_efficiency, 2),
            seeds,
        );
    }
    s
}

/// What the table was scored on, in words and numbers.
pub fn protocol(ds: &Dataset, set: &EvalSet, seeds: u64) -> serde_json::Value {
    let days = ds
        .meta
        .splits
        .get(&set.split)
        .map(|m| m.days.clone())
        .unwrap_or_default();
    let train_days = ds
        .meta
        .splits
        .get(&Split::Train)
        .map(|m| m.days.len())
        .unwrap_or_default();
    serde_json::json!({
        "env": "DataEnv, 60 steps",
        "split": set.split.name(),
        "days": days,
        "goals": format!("the {} days' pickups only", set.split.name()),
        "features": format!("the train days' traffic profile ({train_days} days)"),
        "starts": set.starts.len(),
        "trajectories_in_split": set.trajectories,
        "starts_at_goal": set.starts_at_goal,
        "goals_also_in_train": set.goals_also_in_train,
        "goal_starts_with_train_demand": set.goal_starts_with_train_demand,
        "evaluation_seeds": seeds,
        "policies": "as served (impossible moves masked); the unmasked columns are the paper's protocol",
        "spread": "checkpoint rows: mean ± std over training seeds (over evaluation seeds when one seed)",
    })
}

fn protocol_line(p: &serde_json::Value) -> String {
    let days = p["days"].as_array().cloned().unwrap_or_default();
    let span = match (days.first(), days.last()) {
        (Some(a), Some(b)) => format!(
            "{} to {}",
            a.as_str().unwrap_or(""),
            b.as_str().unwrap_or("")
        ),
        _ => "-".into(),
    };
    format!(
        "DataEnv on the {} split ({span}): {} starts sampled from {} trajectories, {:.1} % of them already at a goal (the train profile shows pickups at {:.1} % of those); goals from those days only ({:.1} % of them are train goals too), features from {}.\n\n",
        p["split"].as_str().unwrap_or(""),
        p["starts"],
        p["trajectories_in_split"],
        100.0 * p["starts_at_goal"].as_f64().unwrap_or(0.0),
        100.0 * p["goal_starts_with_train_demand"].as_f64().unwrap_or(0.0),
        100.0 * p["goals_also_in_train"].as_f64().unwrap_or(0.0),
        p["features"].as_str().unwrap_or(""),
    )
}

/// Gaussian kernel density on 200 points spanning the data, Silverman's bandwidth.
pub fn kde(values: &[f64]) -> Vec<(f64, f64)> {
    let v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.len() < 2 {
        return Vec::new();
    }
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0))
        .sqrt()
        .max(1e-3);
    let h = 1.06 * sd * n.powf(-0.2);
    let (lo, hi) = v
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
            (a.min(x), b.max(x))
        });
    let (lo, hi) = (lo - 3.0 * h, hi + 3.0 * h);
    // Subsample for speed: the curve of 2,000 points is indistinguishable from 10,000.
    let step = (v.len() / 2000).max(1);
    let sample: Vec<f64> = v.iter().step_by(step).copied().collect();
    let norm = 1.0 / (sample.len() as f64 * h * (2.0 * std::f64::consts::PI).sqrt());
    (0..200)
        .map(|i| {
            let x = lo + (hi - lo) * i as f64 / 199.0;
            (
                x,
                norm * sample
                    .iter()
                    .map(|s| (-0.5 * ((x - s) / h).powi(2)).exp())
                    .sum::<f64>(),
            )
        })
        .collect()
}

pub fn write_all(
    out: &Path,
    ds: &Dataset,
    set: &EvalSet,
    seeds: u64,
    rows: &[Row],
) -> anyhow::Result<String> {
    let protocol = protocol(ds, set, seeds);
    let table = protocol_line(&protocol) + &markdown(rows);
    std::fs::write(out.join("table1.md"), &table).context("writing table1.md")?;
    let json = serde_json::json!({ "protocol": protocol, "rows": rows });
    std::fs::write(
        out.join("table1.json"),
        serde_json::to_string_pretty(&json)?,
    )
    .context("writing table1.json")?;
    let per_seed: Vec<Series> = rows
        .iter()
        .enumerate()
        .filter(|(_, r)| !r.per_seed_seek_minutes.is_empty())
        .map(|(i, r)| Series {
            name: r.name.clone(),
            points: r
                .per_seed_seek_minutes
                .iter()
                .map(|&v| (i as f64, v))
                .collect(),
        })
        .collect();
    if !per_seed.is_empty() {
        plot::scatter(
            &out.join("per-seed-seek-time.png"),
            "Average seeking minutes of each training seed (as served), by policy",
            &per_seed,
        )?;
    }
    let success = |r: &Row| {
        r.outcomes
            .iter()
            .filter(|o| o.success())
            .map(|o| (o.seek_minutes.max(1.0).ln(), o.fare))
            .collect::<Vec<_>>()
    };
    let seek: Vec<Series> = rows
        .iter()
        .map(|r| Series {
            name: r.name.clone(),
            points: kde(&r
                .outcomes
                .iter()
                .map(|o| o.seek_minutes.max(1.0).ln())
                .collect::<Vec<_>>()),
        })
        .collect();
    plot::line_chart(
        &out.join("fig4-log-seek-time.png"),
        "KDE of log seeking time (minutes)",
        &seek,
    )?;
    let fare: Vec<Series> = rows
        .iter()
        .map(|r| Series {
            name: r.name.clone(),
            points: kde(&success(r).iter().map(|p| p.1).collect::<Vec<_>>()),
        })
        .collect();
    plot::line_chart(
        &out.join("fig4-fare.png"),
        "KDE of trip fare (Yuan), successful episodes",
        &fare,
    )?;
    let human = success(&rows[0]);
    for r in rows.iter().skip(2) {
        let series = [
            Series {
                name: "Humans".into(),
                points: human.clone(),
            },
            Series {
                name: r.name.clone(),
                points: success(r),
            },
        ];
        plot::scatter(
            &out.join(format!("fig4-joint-{}.png", slug(&r.name))),
            &format!("log seeking time vs fare: humans and {}", r.name),
            &series,
        )?;
    }
    let paths: Vec<(String, Vec<cac_core::city::Cell>)> = rows
        .iter()
        .flat_map(|r| r.paths.iter().take(3).map(|p| (r.name.clone(), p.clone())))
        .collect();
    plot::city_paths(
        &out.join("fig5-trajectories.png"),
        &ds.city,
        "Example trajectories from the same start states",
        &paths,
    )?;
    Ok(table)
}

/// The WorldEnv fleet table (`fleet.md`, `fleet.json`) and seeking time against fleet size (`fleet.png`).
pub fn write_fleet(out: &Path, rows: &[FleetRow]) -> anyhow::Result<String> {
    let mut s = String::from("| Policy | Fleet | Ave. seek time (min) | EE (Yuan/hour) | Success rate | Failed: inaccessible |\n|---|---|---|---|---|---|\n");
    for r in rows {
        let (m, d) = (&r.metrics.mean, &r.metrics.std);
        s += &format!(
            "| {} | {} | {:.2} ± {:.2} | {:.2} ± {:.2} | {:.3} ± {:.3} | {:.3} |\n",
            r.name,
            r.fleet,
            m.avg_seek_minutes,
            d.avg_seek_minutes,
            m.earning_efficiency,
            d.earning_efficiency,
            m.success_rate,
            d.success_rate,
            m.failed_inaccessible
        );
    }
    std::fs::write(out.join("fleet.md"), &s).context("writing fleet.md")?;
    std::fs::write(out.join("fleet.json"), serde_json::to_string_pretty(rows)?)
        .context("writing fleet.json")?;
    let mut names: Vec<&str> = rows.iter().map(|r| r.name.as_str()).collect();
    names.dedup();
    let series: Vec<Series> = names
        .iter()
        .map(|n| Series {
            name: n.to_string(),
            points: rows
                .iter()
                .filter(|r| r.name == *n)
                .map(|r| ((r.fleet as f64).log10(), r.metrics.mean.avg_seek_minutes))
                .collect(),
        })
        .collect();
    plot::line_chart(
        &out.join("fleet.png"),
        "WorldEnv: seeking minutes per robotaxi vs log10(fleet size)",
        &series,
    )?;
    Ok(s)
}

/// The mixed-world table (`mixed.md`, `mixed.json`): robotaxis and the humans of the same runs.
pub fn write_mixed(out: &Path, rows: &[MixedRow]) -> anyhow::Result<String> {
    let mut s = String::from("| Policy | Robotaxi share | Robotaxi seek (min) | Robotaxi EE (Yuan/hour) | Robotaxi success | Human seek, same runs (min) | Human EE | Robotaxi / human seek | Seeks scored (robotaxi / human) |\n|---|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        let (rm, hm) = (&r.robotaxis.mean, &r.humans.mean);
        s += &format!(
            "| {} | {:.0} % | {} | {} | {} | {} | {} | {:.2} | {} / {} |\n",
            r.name,
            100.0 * r.robotaxi_share,
            pm(&r.robotaxis, |m| m.avg_seek_minutes, 2),
            pm(&r.robotaxis, |m| m.earning_efficiency, 2),
            pm(&r.robotaxis, |m| m.success_rate, 3),
            pm(&r.humans, |m| m.avg_seek_minutes, 2),
            pm(&r.humans, |m| m.earning_efficiency, 2),
            rm.avg_seek_minutes / hm.avg_seek_minutes.max(1e-9),
            r.robotaxi_seeks,
            r.human_seeks,
        );
    }
    std::fs::write(out.join("mixed.md"), &s).context("writing mixed.md")?;
    std::fs::write(out.join("mixed.json"), serde_json::to_string_pretty(rows)?)
        .context("writing mixed.json")?;
    Ok(s)
}

/// A file-name-safe lower-case form of a row name.
fn slug(name: &str) -> String {
    let s: String = name
        .to_lowercase()
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .collect();
    s.split('-')
        .filter(|p| !p.is_empty())
        .collect::<Vec<_>>()
        .join("-")
}
