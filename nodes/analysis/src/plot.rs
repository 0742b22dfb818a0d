//! Generic line-plot panels in a grid ([`panels_png`]), the simulator's figures; the report's
//! figures are in [`crate::figures`]. PNG with an embedded font (no system font libraries).

use plotters::prelude::*;

const FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

/// Why a figure could not be drawn.
#[derive(Debug, thiserror::Error)]
#[error("plot {path}: {message}")]
pub struct PlotError {
    /// The file being drawn.
    pub path: String,
    /// What the backend reported.
    pub message: String,
}

impl From<PlotError> for crate::AnalysisError {
    fn from(e: PlotError) -> Self {
        crate::AnalysisError::Plot { path: e.path, message: e.message }
    }
}

pub(crate) fn register_font() {
    // Registering twice is harmless; the first registration stays.
    let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
}

/// One named curve.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend text (empty: no legend entry in [`crate::figures`]).
    pub label: String,
    /// `(x, y)` points in drawing order, units of the axes.
    pub points: Vec<(f64, f64)>,
}

/// A panel: title, axis labels, curves, optional log axes.
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    /// Caption above the panel.
    pub title: String,
    /// x-axis description (with units).
    pub x_label: String,
    /// y-axis description (with units).
    pub y_label: String,
    /// The curves.
    pub series: Vec<Series>,
    /// Logarithmic x axis (points with x ≤ 0 are dropped).
    pub log_x: bool,
    /// Logarithmic y axis (points with y ≤ 0 are dropped).
    pub log_y: bool,
}

const COLOURS: [RGBColor; 4] =
    [RGBColor(31, 119, 180), RGBColor(214, 39, 40), RGBColor(44, 160, 44), RGBColor(148, 103, 189)];

fn bounds(p: &Panel) -> ((f64, f64), (f64, f64)) {
    let pts = p
        .series
        .iter()
        .flat_map(|s| s.points.iter())
        .filter(|(x, y)| x.is_finite() && y.is_finite() && (!p.log_x || *x > 0.0) && (!p.log_y || *y > 0.0));
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (x, y) in pts {
        x0 = x0.min(*x);
        x1 = x1.max(*x);
        y0 = y0.min(*y);
        y1 = y1.max(*y);
    }
    if x0 >= x1 {
        (x0, x1) = (0.0, 1.0);
    }
    if y0 >= y1 {
        (y0, y1) = (y0 - 1.0, y0 + 1.0);
    }
    if !p.log_y {
        let pad = 0.05 * (y1 - y0);
        (y0, y1) = (y0 - pad, y1 + pad);
    }
    ((x0, x1), (y0, y1))
}

/// Draws panels in a grid of `cols` columns into a PNG of `width × height` pixels.
pub fn panels_png(path: &str, width: u32, height: u32, cols: usize, panels: &[Panel]) -> Result<(), PlotError> {
    register_font();
    let err = |e: String| PlotError { path: path.to_string(), message: e };
    let root = BitMapBackend::new(path, (width, height)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let rows = panels.len().div_ceil(cols.max(1));
    let areas = root.split_evenly((rows, cols.max(1)));
    for (panel, area) in panels.iter().zip(areas.iter()) {
        let ((x0, x1), (y0, y1)) = bounds(panel);
        let mut builder = ChartBuilder::on(area);
        builder.caption(&panel.title, ("sans-serif", 18)).margin(12).x_label_area_size(40).y_label_area_size(64);
        macro_rules! draw {
            ($chart:expr) => {{
                let mut chart = $chart.map_err(|e| err(e.to_string()))?;
                chart
                    .configure_mesh()
                    .x_desc(panel.x_label.as_str())
                    .y_desc(panel.y_label.as_str())
                    .label_style(("sans-serif", 13))
                    .draw()
                    .map_err(|e| err(e.to_string()))?;
                for (i, s) in panel.series.iter().enumerate() {
                    let c = COLOURS[i % COLOURS.len()];
                    let pts: Vec<(f64, f64)> = s
                        .points
                        .iter()
                        .copied()
                        .filter(|(x, y)| (!panel.log_x || *x > 0.0) && (!panel.log_y || *y > 0.0))
                        .collect();
                    chart
                        .draw_series(LineSeries::new(pts, c.stroke_width(1)))
                        .map_err(|e| err(e.to_string()))?
                        .label(s.label.as_str())
                        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
                }
                chart
                    .configure_series_labels()
                    .background_style(WHITE.mix(0.8))
                    .border_style(BLACK)
                    .label_font(("sans-serif", 13))
                    .draw()
                    .map_err(|e| err(e.to_string()))?;
            }};
        }
        match (panel.log_x, panel.log_y) {
            (true, true) => {
                draw!(builder.build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale()))
            }
            (false, true) => draw!(builder.build_cartesian_2d(x0..x1, (y0..y1).log_scale())),
            (true, false) => draw!(builder.build_cartesian_2d((x0..x1).log_scale(), y0..y1)),
            (false, false) => draw!(builder.build_cartesian_2d(x0..x1, y0..y1)),
        }
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}
