//! Table I as markdown and JSON, the Fig. 4 distributions (KDE of log seeking time and of fare, and the
//! joint scatter) and a map of example trajectories (Fig. 5).
use std::path::Path;

use anyhow::Context;

use crate::dataset::Dataset;
use crate::plot::{self, Series};
use crate::sim::eval::Row;

/// Trajectories drawn per policy on the map.
pub const MAP_PATHS: usize = 12;

pub fn markdown(rows: &[Row]) -> String {
    let mut s = String::from("| Policy | Ave. seek time (min) | EE (Yuan/hour) | Success rate | Mean fare (Yuan) | Failed: inaccessible | Failed: timeout |\n|---|---|---|---|---|---|---|\n");
    for r in rows {
        let (m, d) = (&r.metrics.mean, &r.metrics.std);
        let pm = |v: f64, e: f64, p: usize| {
            if r.metrics.seeds > 1 {
                format!("{v:.p$} ± {e:.p$}")
            } else {
                format!("{v:.p$}")
            }
        };
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {} |\n",
            r.name,
            pm(m.avg_seek_minutes, d.avg_seek_minutes, 2),
            pm(m.earning_efficiency, d.earning_efficiency, 2),
            pm(m.success_rate, d.success_rate, 3),
            pm(m.mean_fare, d.mean_fare, 2),
            pm(m.failed_inaccessible, d.failed_inaccessible, 3),
            pm(m.failed_timeout, d.failed_timeout, 3),
        );
    }
    s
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

pub fn write_all(out: &Path, ds: &Dataset, rows: &[Row]) -> anyhow::Result<String> {
    let table = markdown(rows);
    std::fs::write(out.join("table1.md"), &table).context("writing table1.md")?;
    std::fs::write(out.join("table1.json"), serde_json::to_string_pretty(rows)?)
        .context("writing table1.json")?;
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
    for r in rows.iter().skip(1) {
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
    let paths: Vec<(String, Vec<crate::city::Cell>)> = rows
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
pub fn write_fleet(out: &Path, rows: &[crate::sim::eval::FleetRow]) -> anyhow::Result<String> {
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
