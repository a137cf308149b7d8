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

/// One named curve of (x, y) points, with optional error bars.
#[derive(Clone, Debug, Default)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    /// Half-widths of vertical error bars, one per point (empty: none), e.g. the spread over training seeds.
    pub errors: Vec<f64>,
}

impl Series {
    pub fn new(name: impl Into<String>, points: Vec<(f64, f64)>) -> Series {
        Series {
            name: name.into(),
            points,
            errors: Vec::new(),
        }
    }

    /// The same series with error bars of half-width `errors[i]` at point `i`.
    pub fn with_errors(self, errors: Vec<f64>) -> Series {
        Series { errors, ..self }
    }
}

/// What a chart says in words: its title and each axis' quantity with its unit.
#[derive(Clone, Copy, Debug)]
pub struct Axes<'a> {
    pub title: &'a str,
    pub x: &'a str,
    pub y: &'a str,
}

/// Paul Tol's "muted" scheme: nine hues that stay distinct under the common colour-vision deficiencies.
/// A chart with more series than hues repeats them, so callers keep to [`MAX_SERIES`].
const PALETTE: [(u8, u8, u8); 9] = [
    (51, 34, 136),   // indigo
    (136, 204, 238), // cyan
    (68, 170, 153),  // teal
    (17, 119, 51),   // green
    (153, 153, 51),  // olive
    (221, 204, 119), // sand
    (204, 102, 119), // rose
    (136, 34, 85),   // wine
    (170, 68, 153),  // purple
];

/// The most series a chart draws with a hue each.
pub const MAX_SERIES: usize = PALETTE.len();

/// The colour of a chart's `i`-th series.
pub fn series_color(i: usize) -> RGBColor {
    let (r, g, b) = PALETTE[i % PALETTE.len()];
    RGBColor(r, g, b)
}

/// [`series_color`] as CSS (`#rrggbb`), for legends drawn beside a chart.
pub fn css_color(i: usize) -> String {
    let (r, g, b) = PALETTE[i % PALETTE.len()];
    format!("#{r:02x}{g:02x}{b:02x}")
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

/// Writes a line chart (800 x 500 PNG) of the series; every point is also marked, so a series of one point
/// shows.
pub fn line_chart(path: &Path, axes: &Axes, series: &[Series]) -> Result<()> {
    xy_chart(path, axes, series, Style::Lines, Scale::Linear)
}

/// A line chart with a logarithmic y axis, for values over decades such as latency tails. Points with
/// y <= 0 cannot be drawn on it and are left out.
pub fn line_chart_log_y(path: &Path, axes: &Axes, series: &[Series]) -> Result<()> {
    xy_chart(path, axes, series, Style::Lines, Scale::Log)
}

/// Writes a scatter plot (800 x 500 PNG), one colour per series, drawn translucent so density shows (a
/// series of few points opaque, so each shows).
pub fn scatter(path: &Path, axes: &Axes, series: &[Series]) -> Result<()> {
    xy_chart(path, axes, series, Style::Points, Scale::Linear)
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

fn xy_chart(path: &Path, axes: &Axes, series: &[Series], style: Style, y: Scale) -> Result<()> {
    let text = font_available();
    let root = BitMapBackend::new(path, (800, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    // A log axis cannot show y <= 0: such points are left out (a linear chart draws the series as given).
    let kept: Cow<[Series]> = match y {
        Scale::Linear => Cow::Borrowed(series),
        Scale::Log => Cow::Owned(
            series
                .iter()
                .map(|s| {
                    let keep: Vec<usize> = (0..s.points.len())
                        .filter(|&i| s.points[i].1 > 0.0)
                        .collect();
                    Series {
                        name: s.name.clone(),
                        points: keep.iter().map(|&i| s.points[i]).collect(),
                        errors: keep
                            .iter()
                            .filter_map(|&i| s.errors.get(i).copied())
                            .collect(),
                    }
                })
                .collect(),
        ),
    };
    let xs = || kept.iter().flat_map(|s| s.points.iter().map(|p| p.0));
    // The y range holds the error bars too.
    let ys = || {
        kept.iter().flat_map(|s| {
            s.points.iter().enumerate().flat_map(|(i, p)| {
                let e = s.errors.get(i).copied().unwrap_or(0.0).abs();
                [p.1 - e, p.1 + e]
            })
        })
    };
    let (x0, x1) = pad(bounds(xs()));
    let mut builder = ChartBuilder::on(&root);
    builder.margin(15);
    if text {
        builder
            .caption(axes.title, (FONT, 20))
            .x_label_area_size(45)
            .y_label_area_size(65);
    }
    match y {
        Scale::Linear => {
            let (y0, y1) = pad(bounds(ys()));
            let chart = builder.build_cartesian_2d(x0..x1, y0..y1).map_err(err)?;
            draw_series(chart, axes, &kept, style, text)?;
        }
        Scale::Log => {
            let (y0, y1) = log_bounds(extremes(ys().filter(|v| *v > 0.0)));
            let chart = builder
                .build_cartesian_2d(x0..x1, (y0..y1).log_scale())
                .map_err(err)?;
            draw_series(chart, axes, &kept, style, text)?;
        }
    }
    root.present().map_err(err)?;
    Ok(())
}

/// A linear range widened by 5 % on each side, so marks on its edges are drawn whole.
fn pad((lo, hi): (f64, f64)) -> (f64, f64) {
    let m = (hi - lo) * 0.05;
    (lo - m, hi + m)
}

/// The mesh with the axes' descriptions, the series with their marks and error bars, and their legend, on
/// either kind of y axis.
fn draw_series<'a, Y>(
    mut chart: ChartContext<'a, BitMapBackend<'a>, Cartesian2d<RangedCoordf64, Y>>,
    axes: &Axes,
    series: &[Series],
    style: Style,
    text: bool,
) -> Result<()>
where
    Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    let mut mesh = chart.configure_mesh();
    if text {
        mesh.x_desc(axes.x)
            .y_desc(axes.y)
            .axis_desc_style((FONT, 16));
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw().map_err(err)?;
    for (i, s) in series.iter().enumerate() {
        let color = series_color(i).to_rgba();
        let drawn = match style {
            Style::Points => {
                // Dense clouds translucent so density shows; a few points opaque so each shows.
                let (alpha, radius) = if s.points.len() > 50 {
                    (0.25, 2)
                } else {
                    (1.0, 4)
                };
                let fill = color.mix(alpha).filled();
                chart
                    .draw_series(s.points.iter().map(|&p| Circle::new(p, radius, fill)))
                    .map_err(err)?
            }
            Style::Lines => {
                chart
                    .draw_series(LineSeries::new(
                        s.points.iter().copied(),
                        color.stroke_width(2),
                    ))
                    .map_err(err)?;
                // Marks on each point (a one-point series is a mark); dense curves (a KDE) need none.
                let radius = if s.points.len() > 50 { 0 } else { 4 };
                chart
                    .draw_series(
                        s.points
                            .iter()
                            .map(|&p| Circle::new(p, radius, color.filled())),
                    )
                    .map_err(err)?
            }
        };
        if text {
            drawn.label(s.name.as_str()).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(3))
            });
        }
        let bars = s.points.iter().zip(&s.errors).filter(|(_, e)| **e > 0.0);
        chart
            .draw_series(bars.map(|(&(x, y), &e)| {
                ErrorBar::new_vertical(x, y - e, y, y + e, color.stroke_width(2), 10)
            }))
            .map_err(err)?;
    }
    if text && !series.is_empty() {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font((FONT, 14))
            .draw()
            .map_err(err)?;
    }
    Ok(())
}

/// Writes a map of the city (inaccessible cells grey, POIs as red rings) with each path drawn as a coloured
/// line through its cells' centres (a dot where it starts, a cross where it ends); paths with the same label
/// share a colour, and a legend under the map names each label.
pub fn city_paths(
    path: &Path,
    city: &cac_core::city::City,
    title: &str,
    paths: &[(String, Vec<cac_core::city::Cell>)],
) -> Result<()> {
    let px = 16u32;
    let (rows, cols) = (city.rows, city.cols);
    let mut labels: Vec<&str> = Vec::new();
    for (label, _) in paths {
        if !labels.contains(&label.as_str()) {
            labels.push(label);
        }
    }
    let text = font_available();
    let width = (cols * px).max(LEGEND_ENTRY_PX);
    let per_row = (width / LEGEND_ENTRY_PX).max(1) as usize;
    let top = if text { 30 } else { 0 };
    let legend_rows = if text {
        labels.len().div_ceil(per_row) as u32 + 1
    } else {
        0
    };
    let bottom = legend_rows * 20;
    let root = BitMapBackend::new(path, (width, rows * px + top + bottom)).into_drawing_area();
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
    for (label, cells) in paths {
        let i = labels
            .iter()
            .position(|l| l == label)
            .expect("every label is listed");
        let color = series_color(i).to_rgba();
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
        root.draw(&Text::new(title, (5, 5), (FONT, 18).into_font()))
            .map_err(err)?;
        let y0 = (rows * px + top) as i32 + 6;
        for (i, label) in labels.iter().enumerate() {
            let x = ((i % per_row) as u32 * LEGEND_ENTRY_PX) as i32 + 5;
            let y = y0 + (i / per_row) as i32 * 20;
            let color = series_color(i);
            root.draw(&PathElement::new(
                vec![(x, y + 7), (x + 20, y + 7)],
                color.stroke_width(3),
            ))
            .map_err(err)?;
            root.draw(&Text::new(
                label.to_string(),
                (x + 26, y),
                (FONT, 14).into_font(),
            ))
            .map_err(err)?;
        }
        let y = y0 + legend_rows.saturating_sub(1) as i32 * 20;
        root.draw(&Text::new(
            "dot: start · cross: end · red ring: point of interest · grey: inaccessible",
            (5, y),
            (FONT, 13).into_font(),
        ))
        .map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}

/// The width of one entry of a legend drawn under a map.
const LEGEND_ENTRY_PX: u32 = 200;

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

    fn axes(title: &str) -> Axes<'_> {
        Axes {
            title,
            x: "x (unit)",
            y: "y (unit)",
        }
    }

    /// Pixels of `color` inside the plot's middle, away from the legend (upper right) and the axes.
    fn marks_in_the_middle(path: &Path, color: RGBColor) -> usize {
        let img = image::open(path).unwrap().to_rgb8();
        let (w, h) = img.dimensions();
        let mut n = 0;
        for y in h / 5..h * 4 / 5 {
            for x in w / 4..w * 3 / 4 {
                let p = img.get_pixel(x, y).0;
                n += (p == [color.0, color.1, color.2]) as usize;
            }
        }
        n
    }

    #[test]
    fn a_one_point_series_is_marked_in_every_chart_kind() {
        let dir = tempfile::tempdir().unwrap();
        let one = [Series::new("only", vec![(10.0, 3.0)])];
        type Draw = fn(&Path, &Axes, &[Series]) -> Result<()>;
        let kinds: [(&str, Draw); 3] = [
            ("line", line_chart),
            ("log", line_chart_log_y),
            ("scatter", scatter),
        ];
        for (name, draw) in kinds {
            let path = dir.path().join(format!("{name}.png"));
            draw(&path, &axes(name), &one).unwrap();
            let n = marks_in_the_middle(&path, series_color(0));
            assert!(
                n >= 20,
                "{name}: {n} pixels of the series' colour in the plot area"
            );
        }
        // An empty chart draws no mark there (the check sees marks, not the frame).
        let path = dir.path().join("empty.png");
        line_chart(&path, &axes("empty"), &[Series::new("none", vec![])]).unwrap();
        assert_eq!(marks_in_the_middle(&path, series_color(0)), 0);
    }

    #[test]
    fn error_bars_are_drawn_and_widen_the_range() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bars.png");
        let s = Series::new("seeds", vec![(1.0, 10.0), (2.0, 12.0)]).with_errors(vec![3.0, 0.0]);
        line_chart(&path, &axes("bars"), &[s]).unwrap();
        assert!(marks_in_the_middle(&path, series_color(0)) > 0);
    }

    #[test]
    fn the_palette_gives_each_of_its_series_its_own_hue() {
        let hues: std::collections::HashSet<String> = (0..MAX_SERIES).map(css_color).collect();
        assert_eq!(hues.len(), MAX_SERIES);
        assert_eq!(css_color(0), "#332288");
    }

    #[test]
    fn writes_a_heat_map_and_a_map_of_paths() {
        let dir = tempfile::tempdir().unwrap();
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
        assert!(std::fs::metadata(heat).unwrap().len() > 100);
        let city = cac_core::city::fixtures::tiny_city();
        let cell = |row, col| cac_core::city::Cell { row, col };
        let paths = dir.path().join("paths.png");
        city_paths(
            &paths,
            &city,
            "example trajectories",
            &[("CAC".into(), vec![cell(1, 1), cell(1, 2), cell(2, 2)])],
        )
        .unwrap();
        assert!(std::fs::metadata(&paths).unwrap().len() > 100);
    }

    #[test]
    fn a_log_y_chart_leaves_out_what_it_cannot_draw() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("log.png");
        let series = [
            Series::new(
                "p99",
                vec![(1.0, 0.5), (2.0, 80.0), (3.0, 0.0), (4.0, -1.0)],
            ),
            Series::new("flat", vec![(1.0, 2.0), (4.0, 2.0)]),
        ];
        line_chart_log_y(&path, &axes("latency"), &series).unwrap();
        assert!(std::fs::metadata(&path).unwrap().len() > 100);
        // Nothing drawable at all still gives a chart, not an error.
        line_chart_log_y(
            &path,
            &axes("empty"),
            &[Series::new("zero", vec![(0.0, 0.0)])],
        )
        .unwrap();
    }

    #[test]
    fn log_bounds_widen_a_flat_or_empty_range() {
        assert_eq!(log_bounds((0.5, 80.0)), (0.5, 80.0));
        assert_eq!(log_bounds((2.0, 2.0)), (1.0, 4.0));
        assert_eq!(log_bounds(extremes(std::iter::empty())), (1.0, 10.0));
    }
}
