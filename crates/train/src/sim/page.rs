//! The evaluation as one page a person reads (`index.html` beside the tables): the protocol in two
//! sentences, the headline mixed-world table and chart, Table I, Fig. 4 / Fig. 5, the per-seed results, the
//! policy's most likely move per cell at a few hours, and the learners' training curves. Self-contained: the
//! charts are inlined as PNG data and the maps as SVG, nothing is fetched, so the file can be mailed, kept
//! beside a checkpoint (`cac-train export --report`) or opened from the operator console.
use std::path::{Path, PathBuf};

use anyhow::Context;
use base64::Engine;
use maud::{html, Markup, PreEscaped, DOCTYPE};

use crate::plot::css_color;
use crate::sim::planner::Planner;
use crate::sim::policies::{inputs, Model};
use crate::sim::report::Figure;
use crate::sim::table::{FleetRow, MixedRow, Row};
use cac_core::action::{Action, NUM_ACTIONS};
use cac_core::city::{Cell, City, TimeSlot, SLOTS_PER_DAY};
use cac_core::features::TrafficLookup;

/// The page's file name in the evaluation's folder.
pub const PAGE_FILE: &str = "index.html";

/// Hours of a Monday the policy maps show.
pub const MAP_HOURS: [u32; 4] = [8, 13, 18, 23];

/// What the page shows; the charts are files in `dir`, read and inlined.
pub struct Page<'a> {
    pub dir: &'a Path,
    pub protocol: &'a serde_json::Value,
    pub table1: &'a [Row],
    pub mixed: &'a [MixedRow],
    pub fleet: &'a [FleetRow],
    /// Whether the mixed world's robotaxis took hails (a passenger met in their cell).
    pub hail: bool,
    pub figures: &'a [Figure],
    /// Policy maps: (heading, SVG).
    pub maps: Vec<(String, Markup)>,
    /// Training curves found beside the evaluated checkpoints: (row name, chart file).
    pub curves: Vec<(String, PathBuf)>,
}

/// Writes `dir/index.html`; its path.
pub fn write(page: &Page) -> anyhow::Result<PathBuf> {
    let path = page.dir.join(PAGE_FILE);
    let html = render(page)?;
    std::fs::write(&path, html.into_string())
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

const CSS: &str = "body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}\
table{border-collapse:collapse;margin:1em 0;font-size:0.9em}th,td{border:1px solid #ccc;padding:0.3em 0.6em;\
text-align:right}th:first-child,td:first-child{text-align:left}figure{margin:1.5em 0}img{max-width:100%}\
ul.legend{list-style:none;padding:0;display:flex;flex-wrap:wrap;gap:0.4em 1.2em;font-size:0.9em}\
.swatch{display:inline-block;width:1.6em;height:0.5em;margin-right:0.4em;vertical-align:middle}\
.maps{display:flex;flex-wrap:wrap;gap:1em}.maps figure{margin:0}svg .blocked{fill:#bbb}svg .cell{fill:#fff}\
svg .arrow{stroke:#332288;stroke-width:1.2}svg .pickup{fill:#cc6677}svg .stay{fill:#117733}\
.protocol{background:#f4f4f4;padding:0.8em 1em}";

fn render(page: &Page) -> anyhow::Result<Markup> {
    let p = page.protocol;
    let split = p["split"].as_str().unwrap_or("test");
    let days = p["days"].as_array().map(|d| d.len()).unwrap_or(0);
    let first_day = p["days"][0].as_str().unwrap_or("?");
    let last_day = p["days"]
        .as_array()
        .and_then(|d| d.last())
        .and_then(|d| d.as_str())
        .unwrap_or("?");
    let by_file = |file: &str| page.figures.iter().find(|f| f.file == file);
    let figure = |f: &Figure| chart(&page.dir.join(&f.file), &f.caption, &f.legend);
    let headline = by_file("mixed.png").map(figure).transpose()?;
    // Of the joint distributions, CAC's (the paper's Fig. 4): the others stay files beside the page.
    let on_page = |f: &&Figure| {
        f.file != "mixed.png"
            && (!f.file.starts_with("fig4-joint-") || f.file.starts_with("fig4-joint-cac"))
    };
    let others: Vec<Markup> = page
        .figures
        .iter()
        .filter(on_page)
        .map(figure)
        .collect::<anyhow::Result<_>>()?;
    let curves: Vec<Markup> = page
        .curves
        .iter()
        .map(|(name, file)| {
            let stem = file.file_stem().and_then(|s| s.to_str()).unwrap_or("curve");
            let what = stem.trim_start_matches("training-");
            chart(
                file,
                &format!("{name}: {what} over gradient steps"),
                std::slice::from_ref(name),
            )
        })
        .collect::<anyhow::Result<_>>()?;
    Ok(html! {
        (DOCTYPE)
        html lang="en" {
            head {
                meta charset="utf-8";
                title { "Evaluation report: " (split) " days" }
                style { (PreEscaped(CSS)) }
            }
            body {
                h1 { "Evaluation report: the " (split) " days" }
                p.protocol id="protocol" {
                    "Every policy was scored once on the " (split) " split (" (days)
                    @if days == 1 { " day, " } @else { " days, " } (first_day) " to "
                    (last_day) "), which no training step, feature or choice of settings saw: in the "
                    "DataEnv, " (p["starts"]) " starts drawn from that split's trajectories with its own "
                    "pickups as goals, and, where a world was given, in the mixed world, where the synthetic "
                    "city's human drivers and the robotaxis seek side by side for the same passengers"
                    @if page.hail { " (a robotaxi takes a passenger it meets in its cell)" }
                    @else { " (without hails: a robotaxi takes only the passengers it seeks out)" }
                    ". Features come from the train days' traffic profile only, moves into inaccessible cells "
                    "are masked as the server masks them, and a learner's row is the mean ± standard deviation "
                    "over its training seeds."
                }
                h2 id="headline" { "Headline: robotaxis beside the humans of the same runs" }
                @if page.mixed.is_empty() {
                    p { "No mixed world was run (eval without --world)." }
                } @else {
                    (mixed_table(page.mixed))
                    @if let Some(h) = headline { (h) }
                }
                h2 id="dataenv" { "Table I: the DataEnv" }
                (table1(page.table1))
                @if !page.fleet.is_empty() {
                    h2 { "WorldEnv: robotaxis only, by fleet size" }
                    (fleet_table(page.fleet))
                }
                h2 id="figures" { "Figures" }
                @for f in &others { (f) }
                @if !page.maps.is_empty() {
                    h2 id="maps" { "The policy's most likely move per cell, beside the planner's" }
                    p { "Arrow: the most likely move (length = its probability) · pink dot: PICKUP · green "
                        "square: STAY · grey: inaccessible. Features from the train days' profile, Monday. "
                        "The planner's move (exact dynamic programming on the train profile's pickup chances) "
                        "follows each of the policy's maps; the policy's caption gives the share of cells where "
                        "the two agree (PICKUP and STAY both count as waiting)." }
                    div.maps {
                        @for (heading, svg) in &page.maps {
                            figure.map {
                                (svg)
                                figcaption { (heading) }
                                ul.legend {
                                    li { span.swatch style="background:#332288" {} "move" }
                                    li { span.swatch style="background:#cc6677" {} "PICKUP" }
                                    li { span.swatch style="background:#117733" {} "STAY" }
                                }
                            }
                        }
                    }
                }
                @if !curves.is_empty() {
                    h2 id="curves" { "Training curves" }
                    @for c in &curves { (c) }
                }
            }
        }
    })
}

/// A chart inlined as PNG data, its caption and its legend in the chart's colours.
fn chart(path: &Path, caption: &str, legend: &[String]) -> anyhow::Result<Markup> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let data = base64::engine::general_purpose::STANDARD.encode(bytes);
    let file = path
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or_default();
    Ok(html! {
        figure.chart data-file=(file) {
            img src={ "data:image/png;base64," (data) } alt=(caption);
            figcaption { (caption) }
            ul.legend {
                @for (i, name) in legend.iter().enumerate() {
                    li { span.swatch style={ "background:" (css_color(i)) } {} (name) }
                }
            }
        }
    })
}

fn mixed_table(rows: &[MixedRow]) -> Markup {
    let pm = |m: f64, s: f64| format!("{m:.2} ± {s:.2}");
    html! {
        table id="headline-table" {
            caption { "± over training seeds where a row has several, else over evaluation seeds. A dash: no robotaxi "
                      "seek ended in the runs (a share too small for the world's size)." }
            tr { th { "Policy" } th { "Robotaxi share" } th { "Robotaxi seek (min)" } th { "Human seek, same runs (min)" }
                 th { "Robotaxi / human seek" } th { "Robotaxi EE (Yuan/h)" } th { "Seeks scored (robotaxi / human)" }
                 th { "Training seeds" } }
            @for r in rows {
                @let (rm, rs, hm, hs) = (&r.robotaxis.mean, &r.robotaxis.std, &r.humans.mean, &r.humans.std);
                @let scored = r.robotaxi_seeks > 0;
                tr {
                    td { (r.name) }
                    td { (format!("{:.0} %", 100.0 * r.robotaxi_share)) }
                    td { @if scored { (pm(rm.avg_seek_minutes, rs.avg_seek_minutes)) } @else { "-" } }
                    td { (pm(hm.avg_seek_minutes, hs.avg_seek_minutes)) }
                    td { @if scored { (format!("{:.2}", rm.avg_seek_minutes / hm.avg_seek_minutes.max(1e-9))) } @else { "-" } }
                    td { @if scored { (pm(rm.earning_efficiency, rs.earning_efficiency)) } @else { "-" } }
                    td { (r.robotaxi_seeks) " / " (r.human_seeks) }
                    td { @if r.training_seeds > 1 { (r.training_seeds) } @else { "-" } }
                }
            }
        }
    }
}

fn table1(rows: &[Row]) -> Markup {
    let cell = |m: f64, s: f64, seeds: usize, p: usize| {
        if seeds > 1 {
            format!("{m:.p$} ± {s:.p$}")
        } else {
            format!("{m:.p$}")
        }
    };
    html! {
        table id="table1" {
            tr { th { "Policy" } th { "Ave. seek time (min)" } th { "EE (Yuan/h)" } th { "Success rate" }
                 th { "Seek, unmasked" } th { "Training seeds" } th { "Per-seed seek (min)" } }
            @for r in rows {
                @let (m, s, n) = (&r.metrics.mean, &r.metrics.std, r.metrics.seeds);
                tr {
                    td { (r.name) }
                    td { (cell(m.avg_seek_minutes, s.avg_seek_minutes, n, 2)) }
                    td { (cell(m.earning_efficiency, s.earning_efficiency, n, 2)) }
                    td { (cell(m.success_rate, s.success_rate, n, 3)) }
                    td { @match &r.unmasked {
                        Some(u) => (cell(u.mean.avg_seek_minutes, u.std.avg_seek_minutes, u.seeds, 2)),
                        None => "-",
                    } }
                    td { @if r.per_seed_seek_minutes.is_empty() { "-" } @else { (r.per_seed_seek_minutes.len()) } }
                    td { (r.per_seed_seek_minutes.iter().map(|v| format!("{v:.2}")).collect::<Vec<_>>().join(", ")) }
                }
            }
        }
    }
}

fn fleet_table(rows: &[FleetRow]) -> Markup {
    html! {
        table id="fleet-table" {
            tr { th { "Policy" } th { "Fleet" } th { "Ave. seek time (min)" } th { "Success rate" } }
            @for r in rows {
                tr {
                    td { (r.name) }
                    td { (r.fleet) }
                    td { (format!("{:.2} ± {:.2}", r.metrics.mean.avg_seek_minutes, r.metrics.std.avg_seek_minutes)) }
                    td { (format!("{:.3}", r.metrics.mean.success_rate)) }
                }
            }
        }
    }
}

/// The Monday slot at `hour` the maps show, and the accessible cells they draw.
fn map_states(city: &City, hour: u32) -> Vec<(Cell, TimeSlot)> {
    let t = TimeSlot {
        slot: hour * (SLOTS_PER_DAY / 24),
        day: 0,
    };
    city.accessible_cells().map(|c| (c, t)).collect()
}

/// A checkpoint's most likely move per accessible cell on a Monday at `hour` (features from `traffic`, moves
/// masked as served) with its probability, in [`map_states`] order; None for a history-conditioned policy.
pub fn policy_moves(
    model: &Model,
    traffic: &dyn TrafficLookup,
    hour: u32,
) -> Option<Vec<(Action, f32)>> {
    let Model::Stateless(policy) = model else {
        return None;
    };
    let city: &City = &policy.manifest.city;
    let states = map_states(city, hour);
    let no_feed = (
        &cac_core::live::NoFeed as &dyn cac_core::live::LiveLookup,
        &vec![0; states.len()][..],
    );
    let (feats, mask) = inputs(city, policy.schema(), traffic, no_feed, &states, true);
    let probs = policy.distribution_raw(&feats, mask.as_deref());
    Some(
        probs
            .chunks(NUM_ACTIONS)
            .map(|p| {
                let best = (0..NUM_ACTIONS)
                    .max_by(|&a, &b| p[a].total_cmp(&p[b]))
                    .unwrap_or(0);
                (Action::ALL[best], p[best])
            })
            .collect(),
    )
}

/// The planner's move per accessible cell on a Monday at `hour` (probability 1), in [`map_states`] order.
pub fn planner_moves(planner: &Planner, city: &City, hour: u32) -> Vec<(Action, f32)> {
    map_states(city, hour)
        .into_iter()
        .map(|(c, t)| (planner.action(c, t), 1.0))
        .collect()
}

/// The map of one set of moves (from [`policy_moves`] or [`planner_moves`]) on the city's grid.
pub fn moves_map(city: &City, hour: u32, moves: &[(Action, f32)]) -> Markup {
    const PX: f64 = 10.0;
    let cells: Vec<Cell> = map_states(city, hour).into_iter().map(|(c, _)| c).collect();
    let (w, h) = (city.cols as f64 * PX, city.rows as f64 * PX);
    let x = |col: u32| col as f64 * PX;
    let y = |row: u32| (city.rows - 1 - row) as f64 * PX;
    html! {
        svg xmlns="http://www.w3.org/2000/svg" width=(w) height=(h) viewBox={ "0 0 " (w) " " (h) } {
            @for id in &city.inaccessible {
                @let c = city.cell_of_id(*id);
                rect.blocked x=(x(c.col)) y=(y(c.row)) width=(PX) height=(PX) {}
            }
            @for (c, &(best, p)) in cells.iter().zip(moves) {
                @let (cx, cy) = (x(c.col) + PX / 2.0, y(c.row) + PX / 2.0);
                @match best {
                    Action::Pickup => { circle.pickup cx=(cx) cy=(cy) r=(1.0 + 3.0 * p as f64) {} }
                    Action::Stay => { rect.stay x=(cx - 1.5) y=(cy - 1.5) width="3" height="3" {} }
                    a => {
                        @let (dr, dc) = a.delta();
                        @let len = PX * p as f64 / ((dr * dr + dc * dc) as f64).sqrt();
                        line.arrow x1=(cx) y1=(cy) x2=(cx + dc as f64 * len) y2=(cy - dr as f64 * len) {}
                    }
                }
            }
        }
    }
}

/// The share of cells where two sets of moves agree (PICKUP and STAY count as one: both wait in the cell).
pub fn agreement(a: &[(Action, f32)], b: &[(Action, f32)]) -> f64 {
    let wait = |m: Action| if m == Action::Stay { Action::Pickup } else { m };
    let same = a
        .iter()
        .zip(b)
        .filter(|(x, y)| wait(x.0) == wait(y.0))
        .count();
    same as f64 / a.len().max(1) as f64
}

/// The training-curve charts `cac-train fit` wrote beside a checkpoint (in its folder or a parent's).
pub fn curves_beside(checkpoint: &Path) -> Vec<PathBuf> {
    let mut dir = Some(checkpoint);
    for _ in 0..3 {
        let Some(d) = dir else { break };
        if d.join(crate::rl::trainer::CURVES_FILE).is_file() {
            let mut files: Vec<PathBuf> = std::fs::read_dir(d)
                .into_iter()
                .flatten()
                .flatten()
                .map(|e| e.path())
                .filter(|p| {
                    p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with("training-") && n.ends_with(".png"))
                })
                .collect();
            files.sort();
            return files;
        }
        dir = d.parent();
    }
    Vec::new()
}
