//! PNG plots (plotters, bitmap backend; the font ships in `assets/fonts`, so no system fonts are needed).

use std::path::Path;
use std::sync::Once;

use anyhow::{Context, Result};
use plotters::prelude::*;

static FONT: Once = Once::new();

fn register_font() {
    FONT.call_once(|| {
        let bytes: &'static [u8] = include_bytes!("../../../assets/fonts/DejaVuSans.ttf");
        // A failure leaves text unrendered; the plot itself is still drawn.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, bytes);
    });
}

/// One panel: a title, an x label, and named samples whose empirical CDFs are drawn.
pub struct EcdfPanel<'a> {
    pub title: &'a str,
    pub xlabel: &'a str,
    pub series: Vec<(String, Vec<f64>)>,
    /// x range; `None` spans the data.
    pub x_range: Option<(f64, f64)>,
}

const COLOURS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

/// Draws panels side by side into a `width × height` PNG.
pub fn ecdf_png(path: &Path, panels: &[EcdfPanel], width: u32, height: u32) -> Result<()> {
    register_font();
    let root = BitMapBackend::new(path, (width, height)).into_drawing_area();
    root.fill(&WHITE)?;
    let areas = root.split_evenly((1, panels.len().max(1)));
    for (area, p) in areas.iter().zip(panels) {
        let all: Vec<f64> = p.series.iter().flat_map(|s| s.1.iter().copied()).filter(|v| v.is_finite()).collect();
        let (lo, hi) = p.x_range.unwrap_or_else(|| {
            let lo = all.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = all.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            if lo.is_finite() && hi > lo { (lo, hi) } else { (0.0, 1.0) }
        });
        let mut chart = ChartBuilder::on(area)
            .caption(p.title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(lo..hi, 0f64..1f64)?;
        chart
            .configure_mesh()
            .x_desc(p.xlabel)
            .y_desc("fraction of pairs ≤ x")
            .label_style(("sans-serif", 14))
            .draw()?;
        for (k, (name, v)) in p.series.iter().enumerate() {
            let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
            s.sort_by(f64::total_cmp);
            let n = s.len().max(1) as f64;
            let pts: Vec<(f64, f64)> =
                s.iter().enumerate().map(|(i, &x)| (x.clamp(lo, hi), (i + 1) as f64 / n)).collect();
            let c = COLOURS[k % COLOURS.len()];
            chart
                .draw_series(LineSeries::new(pts, c.stroke_width(2)))?
                .label(name.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
        }
        draw_legend(&mut chart, 14, SeriesLabelPosition::LowerRight)?;
    }
    root.present().with_context(|| path.display().to_string())?;
    Ok(())
}

/// One panel of named `(x, y)` polylines.
pub struct LinePanel<'a> {
    pub title: &'a str,
    pub xlabel: &'a str,
    pub ylabel: &'a str,
    pub series: Vec<(String, Vec<(f64, f64)>)>,
}

/// Draws line panels side by side into a `width × height` PNG; axes span the finite data.
pub fn line_png(path: &Path, panels: &[LinePanel], width: u32, height: u32) -> Result<()> {
    register_font();
    let root = BitMapBackend::new(path, (width, height)).into_drawing_area();
    root.fill(&WHITE)?;
    let areas = root.split_evenly((1, panels.len().max(1)));
    for (area, p) in areas.iter().zip(panels) {
        let pts: Vec<(f64, f64)> =
            p.series.iter().flat_map(|s| s.1.iter().copied()).filter(|(x, y)| x.is_finite() && y.is_finite()).collect();
        let span = |f: fn(&(f64, f64)) -> f64| {
            let lo = pts.iter().map(f).fold(f64::INFINITY, f64::min);
            let hi = pts.iter().map(f).fold(f64::NEG_INFINITY, f64::max);
            if !lo.is_finite() {
                (0.0, 1.0)
            } else if hi > lo {
                (lo, hi)
            } else {
                (lo - 0.5, lo + 0.5)
            }
        };
        let ((x0, x1), (y0, y1)) = (span(|p| p.0), span(|p| p.1));
        let pad = 0.05 * (y1 - y0);
        let mut chart = ChartBuilder::on(area)
            .caption(p.title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))?;
        chart.configure_mesh().x_desc(p.xlabel).y_desc(p.ylabel).label_style(("sans-serif", 14)).draw()?;
        for (k, (name, v)) in p.series.iter().enumerate() {
            let c = COLOURS[k % COLOURS.len()];
            let v: Vec<(f64, f64)> = v.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite()).collect();
            chart
                .draw_series(LineSeries::new(v.clone(), c.stroke_width(2)))?
                .label(name.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
            if v.len() < 40 {
                chart.draw_series(v.iter().map(|&p| Circle::new(p, 3, c.filled())))?;
            }
        }
        draw_legend(&mut chart, 14, legend_corner(&pts, (x0, x1), (y0 - pad, y1 + pad)).position())?;
    }
    root.present().with_context(|| path.display().to_string())?;
    Ok(())
}

/// The legend box every chart here uses, at `at`.
fn draw_legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    font: u32,
    at: SeriesLabelPosition,
) -> Result<()> {
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", font))
        .position(at)
        .draw()
        .map_err(|e| anyhow::anyhow!("legend: {e}"))?; // a generic backend's error is not 'static
    Ok(())
}

/// A corner of a chart, where its legend goes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Corner {
    UpperRight,
    UpperLeft,
    LowerRight,
    LowerLeft,
}

impl Corner {
    fn position(self) -> SeriesLabelPosition {
        match self {
            Corner::UpperRight => SeriesLabelPosition::UpperRight,
            Corner::UpperLeft => SeriesLabelPosition::UpperLeft,
            Corner::LowerRight => SeriesLabelPosition::LowerRight,
            Corner::LowerLeft => SeriesLabelPosition::LowerLeft,
        }
    }
}

/// The corner whose box (the outer 45 % of each axis) holds the fewest data points, so the legend
/// hides as little data as possible; ties keep the first in the order upper right, upper left, lower
/// right, lower left.
fn legend_corner(pts: &[(f64, f64)], (x0, x1): (f64, f64), (y0, y1): (f64, f64)) -> Corner {
    let (w, h) = ((x1 - x0).max(f64::MIN_POSITIVE), (y1 - y0).max(f64::MIN_POSITIVE));
    let count = |right: bool, upper: bool| {
        pts.iter()
            .filter(|(x, y)| {
                let (u, v) = ((x - x0) / w, (y - y0) / h);
                (if right { u >= 0.55 } else { u <= 0.45 }) && (if upper { v >= 0.55 } else { v <= 0.45 })
            })
            .count()
    };
    [
        (Corner::UpperRight, count(true, true)),
        (Corner::UpperLeft, count(false, true)),
        (Corner::LowerRight, count(true, false)),
        (Corner::LowerLeft, count(false, false)),
    ]
    .into_iter()
    .min_by_key(|c| c.1)
    .map_or(Corner::UpperRight, |c| c.0)
}

/// A bird's-eye (x–y) view of named clouds.
pub struct ScatterPanel {
    pub title: String,
    pub clouds: Vec<(String, Vec<[f32; 3]>)>,
}

/// Draws bird's-eye panels in a grid of `columns`, each `size × size` pixels; axes are equal and span
/// the first cloud (the target), so the views before and after share a frame.
pub fn scatter_png(path: &Path, panels: &[ScatterPanel], columns: usize, size: u32) -> Result<()> {
    register_font();
    let columns = columns.max(1);
    let rows = panels.len().div_ceil(columns).max(1);
    let root = BitMapBackend::new(path, (size * columns as u32, size * rows as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    let areas = root.split_evenly((rows, columns));
    for (area, p) in areas.iter().zip(panels) {
        let frame = p.clouds.first().map(|c| c.1.as_slice()).unwrap_or(&[]);
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for q in frame {
            for a in 0..2 {
                lo[a] = lo[a].min(f64::from(q[a]));
                hi[a] = hi[a].max(f64::from(q[a]));
            }
        }
        if !lo[0].is_finite() {
            (lo, hi) = ([-1.0, -1.0], [1.0, 1.0]);
        }
        let c = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
        let half = ((hi[0] - lo[0]).max(hi[1] - lo[1]) / 2.0).max(1.0);
        let mut chart = ChartBuilder::on(area)
            .caption(&p.title, ("sans-serif", 18))
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(40)
            .build_cartesian_2d((c[0] - half)..(c[0] + half), (c[1] - half)..(c[1] + half))?;
        chart.configure_mesh().label_style(("sans-serif", 12)).draw()?;
        for (k, (name, pts)) in p.clouds.iter().enumerate() {
            let col = COLOURS[k % COLOURS.len()];
            // at most ~20k points per cloud keep the PNG readable and small
            let step = (pts.len() / 20_000).max(1);
            chart
                .draw_series(
                    pts.iter().step_by(step).map(|q| Pixel::new((f64::from(q[0]), f64::from(q[1])), col.mix(0.6))),
                )?
                .label(name.clone())
                .legend(move |(x, y)| Rectangle::new([(x, y - 4), (x + 12, y + 4)], col.filled()));
        }
        draw_legend(&mut chart, 13, SeriesLabelPosition::UpperRight)?;
    }
    root.present().with_context(|| path.display().to_string())?;
    Ok(())
}

/// One trajectory of a [`MapPanel`]: a line, or dots.
pub struct Trajectory {
    /// An unnamed trajectory is not drawn (it keeps its place in the colour order).
    pub name: String,
    pub line: bool,
    pub points: Vec<(f64, f64)>,
}

/// A bird's-eye map: a grey cloud under trajectories, the k-th pair of them in the k-th colour.
pub struct MapPanel {
    pub title: String,
    pub cloud: Vec<[f32; 3]>,
    pub series: Vec<Trajectory>,
}

/// Draws a [`MapPanel`] into a `size × size` PNG; equal axes span the trajectories and the cloud.
pub fn map_png(path: &Path, p: &MapPanel, size: u32) -> Result<()> {
    register_font();
    let root = BitMapBackend::new(path, (size, size)).into_drawing_area();
    root.fill(&WHITE)?;
    let pts = p
        .series
        .iter()
        .flat_map(|s| s.points.iter().copied())
        .chain(p.cloud.iter().map(|q| (f64::from(q[0]), f64::from(q[1]))))
        .filter(|(x, y)| x.is_finite() && y.is_finite());
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for (x, y) in pts {
        (lo[0], hi[0]) = (lo[0].min(x), hi[0].max(x));
        (lo[1], hi[1]) = (lo[1].min(y), hi[1].max(y));
    }
    if !lo[0].is_finite() {
        (lo, hi) = ([-1.0, -1.0], [1.0, 1.0]);
    }
    let c = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let half = ((hi[0] - lo[0]).max(hi[1] - lo[1]) / 2.0).max(1.0) * 1.02;
    let mut chart = ChartBuilder::on(&root)
        .caption(&p.title, ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(40)
        .build_cartesian_2d((c[0] - half)..(c[0] + half), (c[1] - half)..(c[1] + half))?;
    chart.configure_mesh().x_desc("x m").y_desc("y m").label_style(("sans-serif", 12)).draw()?;
    let step = (p.cloud.len() / 40_000).max(1);
    chart.draw_series(
        p.cloud.iter().step_by(step).map(|q| Pixel::new((f64::from(q[0]), f64::from(q[1])), BLACK.mix(0.25))),
    )?;
    for (k, t) in p.series.iter().enumerate() {
        let (col, name) = (COLOURS[(k / 2) % COLOURS.len()], &t.name);
        let v: Vec<(f64, f64)> = t.points.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite()).collect();
        if name.is_empty() {
            continue;
        }
        if t.line {
            chart
                .draw_series(LineSeries::new(v, col.stroke_width(2)))?
                .label(name.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], col.stroke_width(2)));
        } else {
            chart
                .draw_series(v.into_iter().map(|q| Circle::new(q, 3, col.filled())))?
                .label(name.clone())
                .legend(move |(x, y)| Circle::new((x + 10, y), 3, col.filled()));
        }
    }
    draw_legend(&mut chart, 13, SeriesLabelPosition::UpperRight)?;
    root.present().with_context(|| path.display().to_string())?;
    Ok(())
}

/// One heat map: `values[row][column]` in [0, 1] (NaN: no pairs), rows and columns named.
pub struct HeatPanel<'a> {
    pub title: &'a str,
    pub rows: &'a [String],
    pub columns: &'a [String],
    pub row_label: &'a str,
    pub column_label: &'a str,
    pub values: Vec<Vec<f64>>,
}

/// Red at `lo` and below to green at 1, each cell printed with its value.
fn heat_colour(v: f64, lo: f64) -> RGBColor {
    if !v.is_finite() {
        return RGBColor(220, 220, 220);
    }
    let x = ((v - lo) / (1.0 - lo)).clamp(0.0, 1.0);
    let mix = |a: f64, b: f64| (a + (b - a) * x) as u8;
    RGBColor(mix(215.0, 60.0), mix(48.0, 170.0), mix(39.0, 80.0))
}

/// Draws heat maps side by side into a `width × height` PNG; colours span [`lo`, 1].
pub fn heatmap_png(path: &Path, panels: &[HeatPanel], lo: f64, width: u32, height: u32) -> Result<()> {
    register_font();
    let root = BitMapBackend::new(path, (width, height)).into_drawing_area();
    root.fill(&WHITE)?;
    for (area, p) in root.split_evenly((1, panels.len().max(1))).iter().zip(panels) {
        let (w, h) = area.dim_in_pixel();
        let (left, top, right, bottom) = (110i32, 50i32, 20i32, 60i32);
        let (nr, nc) = (p.rows.len().max(1) as i32, p.columns.len().max(1) as i32);
        let (cw, ch) = ((w as i32 - left - right) / nc, (h as i32 - top - bottom) / nr);
        area.draw(&Text::new(p.title, (left, 12), ("sans-serif", 20)))?;
        for (i, row) in p.values.iter().enumerate() {
            for (j, &v) in row.iter().enumerate() {
                let (x, y) = (left + j as i32 * cw, top + i as i32 * ch);
                area.draw(&Rectangle::new([(x, y), (x + cw - 2, y + ch - 2)], heat_colour(v, lo).filled()))?;
                let label = if v.is_finite() { format!("{v:.3}") } else { "-".into() };
                area.draw(&Text::new(label, (x + cw / 2 - 22, y + ch / 2 - 8), ("sans-serif", 17).into_font()))?;
            }
        }
        for (i, name) in p.rows.iter().enumerate() {
            area.draw(&Text::new(name.as_str(), (8, top + i as i32 * ch + ch / 2 - 8), ("sans-serif", 15)))?;
        }
        for (j, name) in p.columns.iter().enumerate() {
            let at = (left + j as i32 * cw + cw / 2 - 25, top + nr * ch + 6);
            area.draw(&Text::new(name.as_str(), at, ("sans-serif", 15)))?;
        }
        let desc = format!("rows: {}, columns: {}", p.row_label, p.column_label);
        area.draw(&Text::new(desc, (left, h as i32 - 24), ("sans-serif", 14)))?;
    }
    root.present().with_context(|| path.display().to_string())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn legend_avoids_the_data() {
        // a rising curve fills the lower left and upper right: the legend goes upper left
        let rising: Vec<(f64, f64)> = (0..100).map(|i| (f64::from(i), f64::from(i))).collect();
        assert_eq!(legend_corner(&rising, (0.0, 99.0), (0.0, 99.0)), Corner::UpperLeft);
        // a falling loss curve fills the upper left and lower right: the legend goes upper right
        let falling: Vec<(f64, f64)> = rising.iter().map(|&(x, y)| (x, 99.0 - y)).collect();
        assert_eq!(legend_corner(&falling, (0.0, 99.0), (0.0, 99.0)), Corner::UpperRight);
        // points in every corner but the lower right
        let three = [(1.0, 1.0), (9.0, 9.0), (1.0, 9.0)];
        assert_eq!(legend_corner(&three, (0.0, 10.0), (0.0, 10.0)), Corner::LowerRight);
        assert_eq!(legend_corner(&[], (0.0, 1.0), (0.0, 1.0)), Corner::UpperRight);
    }
}
