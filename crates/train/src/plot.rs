//! Small PNG charts shared by the data tools and the trainer: `line_chart` for curves, `heatmap` for grids.
//!
//! Text needs a TrueType font, and this build ships none (no system-font feature). A font is registered at run
//! time from `CAC_PLOT_FONT` or the common DejaVu path when present; without one the charts are drawn without
//! text, never failing for lack of a font.
use std::borrow::Cow;
use std::path::Path;
use std::sync::OnceLock;

use anyhow::{anyhow, Result};
use plotters::coord::ranged1d::ValueFormatter;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

const FONT: &str = "sans-serif";

/// Registers a font once; true when text can be drawn.
fn font_available() -> bool {
    static OK: OnceLock<bool> = OnceLock::new();
    *OK.get_or_init(|| {
        let candidates = std::env::var("CAC_PLOT_FONT")
            .ok()
            .into_iter()
            .chain(["/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf".to_string()]);
        for path in candidates {
            if let Ok(bytes) = std::fs::read(&path) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font(FONT, FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

fn err<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow!("plot: {e}")
}

/// One named curve of (x, y) points.
#[derive(Clone)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

/// The smallest and largest finite value; (inf, -inf) when there is none.
fn extremes(values: impl Iterator<Item = f64>) -> (f64, f64) {
    values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        })
}

/// A linear axis' range: the extremes, padded where they coincide.
fn bounds(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = extremes(values);
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-12 {
        (lo - 0.5, hi + 0.5)
    } else {
        (lo, hi)
    }
}

/// A log axis' range from the extremes of its (positive) values: a flat or empty series gets a range
/// around it instead of a zero-width one.
fn log_bounds((lo, hi): (f64, f64)) -> (f64, f64) {
    if !(lo > 0.0 && hi.is_finite()) {
        (1.0, 10.0)
    } else if hi / lo < 1.01 {
        (lo / 2.0, hi * 2.0)
    } else {
        (lo, hi)
    }
}

/// Writes a line chart (800 x 500 PNG) of the series.
pub fn line_chart(path: &Path, title: &str, series: &[Series]) -> Result<()> {
    xy_chart(path, title, series, Style::Lines, Scale::Linear)
}

/// A line chart with a logarithmic y axis, for values over decades such as latency tails. Points with
/// y <= 0 cannot be drawn on it and are left out.
pub fn line_chart_log_y(path: &Path, title: &str, series: &[Series]) -> Result<()> {
    xy_chart(path, title, series, Style::Lines, Scale::Log)
}

/// Writes a scatter plot (800 x 500 PNG), one colour per series, drawn translucent so density shows.
pub fn scatter(path: &Path, title: &str, series: &[Series]) -> Result<()> {
    xy_chart(path, title, series, Style::Points, Scale::Linear)
}

#[derive(Clone, Copy)]
enum Style {
    Lines,
    Points,
}

#[derive(Clone, Copy)]
enum Scale {
    Linear,
    Log,
}

fn xy_chart(path: &Path, title: &str, series: &[Series], style: Style, y: Scale) -> Result<()> {
    let text = font_available();
    let root = BitMapBackend::new(path, (800, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    // A log axis cannot show y <= 0: such points are left out (a linear chart draws the series as given).
    let kept: Cow<[Series]> = match y {
        Scale::Linear => Cow::Borrowed(series),
        Scale::Log => Cow::Owned(
            series
                .iter()
                .map(|s| Series {
                    name: s.name.clone(),
                    points: s.points.iter().copied().filter(|p| p.1 > 0.0).collect(),
                })
                .collect(),
        ),
    };
    let xs = || kept.iter().flat_map(|s| s.points.iter().map(|p| p.0));
    let ys = || kept.iter().flat_map(|s| s.points.iter().map(|p| p.1));
    let (x0, x1) = bounds(xs());
    let mut builder = ChartBuilder::on(&root);
    builder.margin(15);
    if text {
        builder
            .caption(title, (FONT, 22))
            .x_label_area_size(35)
            .y_label_area_size(55);
    }
    match y {
        Scale::Linear => {
            let (y0, y1) = bounds(ys());
            let chart = builder.build_cartesian_2d(x0..x1, y0..y1).map_err(err)?;
            draw_series(chart, &kept, style, text)?;
        }
        Scale::Log => {
            let (y0, y1) = log_bounds(extremes(ys()));
            let chart = builder
                .build_cartesian_2d(x0..x1, (y0..y1).log_scale())
                .map_err(err)?;
            draw_series(chart, &kept, style, text)?;
        }
    }
    root.present().map_err(err)?;
    Ok(())
}

/// The mesh, the series and their legend, on either kind of y axis.
fn draw_series<'a, Y>(
    mut chart: ChartContext<'a, BitMapBackend<'a>, Cartesian2d<RangedCoordf64, Y>>,
    series: &[Series],
    style: Style,
    text: bool,
) -> Result<()>
where
    Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    let mut mesh = chart.configure_mesh();
    if !text {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw().map_err(err)?;
    for (i, s) in series.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        let drawn = match style {
            Style::Points => {
                let fill = color.mix(0.25).filled();
                chart
                    .draw_series(s.points.iter().map(|&p| Circle::new(p, 2, fill)))
                    .map_err(err)?
            }
            Style::Lines => chart
                .draw_series(LineSeries::new(
                    s.points.iter().copied(),
                    color.stroke_width(2),
                ))
                .map_err(err)?,
        };
        if text {
            drawn
                .label(s.name.as_str())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
        }
    }
    if text && !series.is_empty() {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font((FONT, 14))
            .draw()
            .map_err(err)?;
    }
    Ok(())
}

/// Writes a map of the city (inaccessible cells grey, POIs as red rings) with each path drawn as a coloured
/// line through its cells' centres; paths with the same label share a colour.
pub fn city_paths(
    path: &Path,
    city: &cac_core::city::City,
    title: &str,
    paths: &[(String, Vec<cac_core::city::Cell>)],
) -> Result<()> {
    let px = 16u32;
    let (rows, cols) = (city.rows, city.cols);
    let text = font_available();
    let top = if text { 30 } else { 0 };
    let root = BitMapBackend::new(path, (cols * px, rows * px + top)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let centre = |r: u32, c: u32| {
        (
            (c * px + px / 2) as i32,
            ((rows - 1 - r) * px + top + px / 2) as i32,
        )
    };
    for &id in &city.inaccessible {
        let cell = city.cell_of_id(id);
        let (x, y) = centre(cell.row, cell.col);
        let h = px as i32 / 2;
        root.draw(&Rectangle::new(
            [(x - h, y - h), (x + h, y + h)],
            RGBColor(170, 170, 170).filled(),
        ))
        .map_err(err)?;
    }
    for poi in &city.pois {
        if let Some(c) = city.cell_at(poi.lat, poi.lng) {
            root.draw(&Circle::new(centre(c.row, c.col), 5, RED.stroke_width(2)))
                .map_err(err)?;
        }
    }
    let mut labels: Vec<&str> = Vec::new();
    for (label, cells) in paths {
        let i = labels.iter().position(|l| l == label).unwrap_or_else(|| {
            labels.push(label);
            labels.len() - 1
        });
        let color = Palette99::pick(i + 1).to_rgba();
        let pts: Vec<(i32, i32)> = cells.iter().map(|c| centre(c.row, c.col)).collect();
        root.draw(&PathElement::new(pts.clone(), color.stroke_width(2)))
            .map_err(err)?;
        if let (Some(first), Some(last)) = (pts.first(), pts.last()) {
            root.draw(&Circle::new(*first, 4, color.filled()))
                .map_err(err)?;
            root.draw(&Cross::new(*last, 5, color.stroke_width(2)))
                .map_err(err)?;
        }
    }
    if text {
        let legend: Vec<String> = labels.iter().map(|l| l.to_string()).collect();
        root.draw(&Text::new(
            format!("{title}: {} (dot = start, cross = end)", legend.join(", ")),
            (5, 5),
            (FONT, 16).into_font(),
        ))
        .map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}

/// A grid to draw as a heat map: `values[row][col]`, row 0 at the bottom (north up).
pub struct Heatmap<'a> {
    pub title: &'a str,
    pub values: &'a [Vec<f64>],
    /// Cells drawn in a distinct colour instead of their value (e.g. inaccessible ones).
    pub masked: &'a [(u32, u32)],
    /// Cells marked with a ring (e.g. points of interest).
    pub markers: &'a [(u32, u32)],
    /// Pixels per cell.
    pub cell_px: u32,
}

/// Colour of a value in [0, 1]: dark blue through green to yellow, a perceptually ordered ramp.
fn ramp(t: f64) -> RGBColor {
    let t = t.clamp(0.0, 1.0);
    let stops = [
        (68.0, 1.0, 84.0),
        (59.0, 82.0, 139.0),
        (33.0, 145.0, 140.0),
        (94.0, 201.0, 98.0),
        (253.0, 231.0, 37.0),
    ];
    let x = t * (stops.len() - 1) as f64;
    let i = (x.floor() as usize).min(stops.len() - 2);
    let f = x - i as f64;
    let (a, b) = (stops[i], stops[i + 1]);
    let mix = |p: f64, q: f64| (p + (q - p) * f).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// Writes a heat map PNG; values are scaled by the square root of their maximum so hot spots and background
/// both stay visible.
pub fn heatmap(path: &Path, h: &Heatmap) -> Result<()> {
    let rows = h.values.len() as u32;
    let cols = h.values.first().map_or(0, |r| r.len()) as u32;
    if rows == 0 || cols == 0 {
        return Err(anyhow!("plot: empty heat map"));
    }
    let text = font_available();
    let top = if text { 30 } else { 0 };
    let px = h.cell_px.max(2);
    let root = BitMapBackend::new(path, (cols * px, rows * px + top)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    if text {
        root.draw(&Text::new(h.title, (5, 5), (FONT, 18).into_font()))
            .map_err(err)?;
    }
    let max = h
        .values
        .iter()
        .flatten()
        .copied()
        .filter(|v| v.is_finite())
        .fold(0.0f64, f64::max)
        .max(1e-12);
    let masked: std::collections::HashSet<_> = h.masked.iter().copied().collect();
    let corner = |r: u32, c: u32| ((c * px) as i32, ((rows - 1 - r) * px + top) as i32);
    for (r, row) in h.values.iter().enumerate() {
        for (c, v) in row.iter().enumerate() {
            let (r, c) = (r as u32, c as u32);
            let color = if masked.contains(&(r, c)) {
                RGBColor(150, 150, 150)
            } else {
                ramp((v.max(0.0) / max).sqrt())
            };
            let (x, y) = corner(r, c);
            root.draw(&Rectangle::new(
                [(x, y), (x + px as i32, y + px as i32)],
                color.filled(),
            ))
            .map_err(err)?;
        }
    }
    for &(r, c) in h.markers {
        let (x, y) = corner(r, c);
        let centre = (x + px as i32 / 2, y + px as i32 / 2);
        root.draw(&Circle::new(
            centre,
            (px as i32 / 2).max(2),
            RED.stroke_width(2),
        ))
        .map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_both_chart_kinds() {
        let dir = tempfile::tempdir().unwrap();
        let line = dir.path().join("line.png");
        line_chart(
            &line,
            "loss",
            &[Series {
                name: "train".into(),
                points: (0..10).map(|i| (i as f64, (i * i) as f64)).collect(),
            }],
        )
        .unwrap();
        let heat = dir.path().join("heat.png");
        let values = vec![vec![0.0, 1.0, 2.0], vec![3.0, 4.0, 5.0]];
        heatmap(
            &heat,
            &Heatmap {
                title: "demand",
                values: &values,
                masked: &[(0, 0)],
                markers: &[(1, 2)],
                cell_px: 10,
            },
        )
        .unwrap();
        assert!(std::fs::metadata(line).unwrap().len() > 100);
        assert!(std::fs::metadata(heat).unwrap().len() > 100);
    }

    #[test]
    fn a_log_y_chart_leaves_out_what_it_cannot_draw() {
        let dir = tempfile::tempdir().unwrap();
        let tail = |name: &str, points: Vec<(f64, f64)>| Series {
            name: name.into(),
            points,
        };
        let path = dir.path().join("log.png");
        let series = [
            tail(
                "p99",
                vec![(1.0, 0.5), (2.0, 80.0), (3.0, 0.0), (4.0, -1.0)],
            ),
            tail("flat", vec![(1.0, 2.0), (4.0, 2.0)]),
        ];
        line_chart_log_y(&path, "latency", &series).unwrap();
        assert!(std::fs::metadata(&path).unwrap().len() > 100);
        // Nothing drawable at all still gives a chart, not an error.
        line_chart_log_y(&path, "empty", &[tail("zero", vec![(0.0, 0.0)])]).unwrap();
    }

    #[test]
    fn log_bounds_widen_a_flat_or_empty_range() {
        assert_eq!(log_bounds((0.5, 80.0)), (0.5, 80.0));
        assert_eq!(log_bounds((2.0, 2.0)), (1.0, 4.0));
        assert_eq!(log_bounds(extremes(std::iter::empty())), (1.0, 10.0));
    }
}
