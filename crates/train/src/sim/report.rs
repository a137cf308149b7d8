//! Table I as markdown and JSON, the Fig. 4 distributions (KDE of log seeking time and of fare, and the
//! joint scatter), a map of example trajectories (Fig. 5), the mixed world's and the fleet's tables and
//! charts. Each chart is listed as a [`Figure`] for the one-page report (`sim::page`).
use std::path::Path;

use anyhow::Context;

use crate::dataset::{Dataset, Split};
use crate::plot::{self, Axes, Series};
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

/// A chart written beside the tables: its file, what it shows, and its series in colour order (the legend
/// the page draws beside it, in the chart's own colours).
#[derive(Debug, Clone)]
pub struct Figure {
    pub file: String,
    pub caption: String,
    pub legend: Vec<String>,
}

impl Figure {
    fn of(file: &str, caption: &str, series: &[Series]) -> Figure {
        Figure {
            file: file.into(),
            caption: caption.into(),
            legend: series.iter().map(|s| s.name.clone()).collect(),
        }
    }
}

/// The rows a distribution chart draws, at most [`plot::MAX_SERIES`] (one hue each): the reference rows
/// that say least there (the step-clock humans, the random policy, the oracle) go first when there are more.
fn charted(rows: &[Row]) -> Vec<&Row> {
    let mut kept: Vec<&Row> = rows.iter().collect();
    for name in ["Humans (step clock)", "Random", "Oracle"] {
        if kept.len() > plot::MAX_SERIES {
            kept.retain(|r| r.name != name);
        }
    }
    kept.truncate(plot::MAX_SERIES);
    kept
}

pub fn write_all(
    out: &Path,
    ds: &Dataset,
    set: &EvalSet,
    seeds: u64,
    rows: &[Row],
    figures: &mut Vec<Figure>,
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
    let seeded: Vec<(usize, &Row)> = rows
        .iter()
        .enumerate()
        .filter(|(_, r)| !r.per_seed_seek_minutes.is_empty())
        .take(plot::MAX_SERIES)
        .collect();
    if !seeded.is_empty() {
        let per_seed: Vec<Series> = seeded
            .iter()
            .map(|(i, r)| {
                let points = r
                    .per_seed_seek_minutes
                    .iter()
                    .map(|&v| (*i as f64, v))
                    .collect();
                Series::new(r.name.clone(), points)
            })
            .collect();
        let caption = "Average seeking time of each training seed, as served";
        let axes = Axes {
            title: caption,
            x: "row of Table I",
            y: "average seeking time (min)",
        };
        plot::scatter(&out.join("per-seed-seek-time.png"), &axes, &per_seed)?;
        figures.push(Figure::of("per-seed-seek-time.png", caption, &per_seed));
    }
    let success = |r: &Row| {
        r.outcomes
            .iter()
            .filter(|o| o.success())
            .map(|o| (o.seek_minutes.max(1.0).ln(), o.fare))
            .collect::<Vec<_>>()
    };
    let shown = charted(rows);
    let seek: Vec<Series> = shown
        .iter()
        .map(|r| {
            let logs: Vec<f64> = r
                .outcomes
                .iter()
                .map(|o| o.seek_minutes.max(1.0).ln())
                .collect();
            Series::new(r.name.clone(), kde(&logs))
        })
        .collect();
    let caption = "Fig. 4: distribution of log seeking time";
    let axes = Axes {
        title: caption,
        x: "ln(seeking time / 1 min)",
        y: "density (kernel estimate)",
    };
    plot::line_chart(&out.join("fig4-log-seek-time.png"), &axes, &seek)?;
    figures.push(Figure::of("fig4-log-seek-time.png", caption, &seek));
    let fare: Vec<Series> = shown
        .iter()
        .map(|r| {
            let fares: Vec<f64> = success(r).iter().map(|p| p.1).collect();
            Series::new(r.name.clone(), kde(&fares))
        })
        .collect();
    let caption = "Fig. 4: distribution of trip fare, successful seeks";
    let axes = Axes {
        title: caption,
        x: "fare (Yuan)",
        y: "density (kernel estimate)",
    };
    plot::line_chart(&out.join("fig4-fare.png"), &axes, &fare)?;
    figures.push(Figure::of("fig4-fare.png", caption, &fare));
    let human = success(&rows[0]);
    for r in rows.iter().skip(2) {
        let series = [
            Series::new("Humans", human.clone()),
            Series::new(r.name.clone(), success(r)),
        ];
        let file = format!("fig4-joint-{}.png", slug(&r.name));
        let caption = format!("Fig. 4: seeking time and fare, humans and {}", r.name);
        let axes = Axes {
            title: &caption,
            x: "ln(seeking time / 1 min)",
            y: "fare (Yuan)",
        };
        plot::scatter(&out.join(&file), &axes, &series)?;
        figures.push(Figure::of(&file, &caption, &series));
    }
    let paths: Vec<(String, Vec<cac_core::city::Cell>)> = shown
        .iter()
        .flat_map(|r| r.paths.iter().take(3).map(|p| (r.name.clone(), p.clone())))
        .collect();
    let caption = "Fig. 5: example trajectories from the same start states";
    plot::city_paths(
        &out.join("fig5-trajectories.png"),
        &ds.city,
        caption,
        &paths,
    )?;
    let mut legend: Vec<String> = Vec::new();
    for (name, _) in &paths {
        if !legend.contains(name) {
            legend.push(name.clone());
        }
    }
    figures.push(Figure {
        file: "fig5-trajectories.png".into(),
        caption: caption.into(),
        legend,
    });
    Ok(table)
}

/// The WorldEnv fleet table (`fleet.md`, `fleet.json`) and seeking time against fleet size (`fleet.png`).
pub fn write_fleet(
    out: &Path,
    rows: &[FleetRow],
    figures: &mut Vec<Figure>,
) -> anyhow::Result<String> {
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
    let series = by_policy(rows.iter().map(|r| {
        let (m, d) = (&r.metrics.mean, &r.metrics.std);
        (
            &r.name,
            (r.fleet as f64).log10(),
            m.avg_seek_minutes,
            d.avg_seek_minutes,
        )
    }));
    let caption = "WorldEnv: seeking time per robotaxi against fleet size";
    let axes = Axes {
        title: caption,
        x: "log10(fleet size, robotaxis)",
        y: "average seeking time (min)",
    };
    plot::line_chart(&out.join("fleet.png"), &axes, &series)?;
    figures.push(Figure::of("fleet.png", caption, &series));
    Ok(s)
}

/// One series per policy (in first-seen order, at most [`plot::MAX_SERIES`]) of (x, y) points with error
/// bars, from `(policy, x, y, error)` items.
fn by_policy<'a>(items: impl Iterator<Item = (&'a String, f64, f64, f64)>) -> Vec<Series> {
    let mut series: Vec<Series> = Vec::new();
    for (name, x, y, e) in items {
        match series.iter_mut().find(|s| &s.name == name) {
            Some(s) => {
                s.points.push((x, y));
                s.errors.push(e);
            }
            None => series.push(Series::new(name.clone(), vec![(x, y)]).with_errors(vec![e])),
        }
    }
    series.truncate(plot::MAX_SERIES);
    series
}

/// The mixed world's rows as JSON, beside `table1.json`: `{"hail": bool, "rows": [MixedRow]}`.
pub const MIXED_JSON: &str = "mixed.json";

/// The mixed-world table (`mixed.md`, `mixed.json`): robotaxis and the humans of the same runs.
pub fn write_mixed(
    out: &Path,
    rows: &[MixedRow],
    hail: bool,
    figures: &mut Vec<Figure>,
) -> anyhow::Result<String> {
    let mut s = String::from("| Policy | Robotaxi share | Robotaxi seek (min) | Robotaxi EE (Yuan/hour) | Robotaxi success | Human seek, same runs (min) | Human EE | Robotaxi / human seek | Seeks scored (robotaxi / human) | Training seeds |\n|---|---|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        let (rm, hm) = (&r.robotaxis.mean, &r.humans.mean);
        s += &format!(
            "| {} | {:.0} % | {} | {} | {} | {} | {} | {:.2} | {} / {} | {} |\n",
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
            if r.training_seeds > 1 {
                r.training_seeds.to_string()
            } else {
                "-".into()
            },
        );
    }
    std::fs::write(out.join("mixed.md"), &s).context("writing mixed.md")?;
    let json = serde_json::json!({ "hail": hail, "rows": rows });
    std::fs::write(out.join(MIXED_JSON), serde_json::to_string_pretty(&json)?)
        .context("writing mixed.json")?;
    // The headline: robotaxi seek over the seek of the humans of the same runs (1 = as good as the humans),
    // the bars the robotaxis' spread over training seeds on the same scale; a share where no robotaxi seek
    // ended has no point.
    let mut series = by_policy(rows.iter().filter(|r| r.robotaxi_seeks > 0).map(|r| {
        let human = r.humans.mean.avg_seek_minutes.max(1e-9);
        (
            &r.name,
            100.0 * r.robotaxi_share,
            r.robotaxis.mean.avg_seek_minutes / human,
            r.robotaxis.std.avg_seek_minutes / human,
        )
    }));
    if let Some(shares) = series
        .first()
        .map(|s| s.points.iter().map(|p| p.0).collect::<Vec<_>>())
    {
        if series.len() < plot::MAX_SERIES {
            series.push(Series::new(
                "Humans (= 1)",
                shares.iter().map(|&x| (x, 1.0)).collect(),
            ));
        }
    }
    let caption = "Mixed world: robotaxi seeking time relative to the humans of the same runs";
    let axes = Axes {
        title: caption,
        x: "robotaxi share of the fleet (%)",
        y: "robotaxi seek / human seek",
    };
    plot::line_chart(&out.join("mixed.png"), &axes, &series)?;
    figures.push(Figure::of("mixed.png", caption, &series));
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
