//! Drawing helpers shared by the figures: the error mapping, palettes and colour maps,
//! bounds of finite data, envelope thinning and a line/marker/error-bar panel with
//! shaded intervals on a linear or logarithmic x axis.

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::AnalysisError;

pub(crate) type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

const FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");

fn register_font() {
    // Registering twice is harmless; the first registration stays.
    let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
}

/// Which axes are logarithmic (points with a coordinate ≤ 0 on one are dropped).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct Log {
    pub x: bool,
    pub y: bool,
}

impl Log {
    pub const LINEAR: Self = Self { x: false, y: false };

    /// Finite, and positive on a logarithmic axis.
    fn drawable(self, (x, y): (f64, f64)) -> bool {
        x.is_finite() && y.is_finite() && (!self.x || x > 0.0) && (!self.y || y > 0.0)
    }
}

/// Converts any drawing error into a message.
pub(crate) trait Msg<T> {
    fn msg(self) -> Result<T, String>;
}

impl<T, E: std::fmt::Display> Msg<T> for Result<T, E> {
    fn msg(self) -> Result<T, String> {
        self.map_err(|e| e.to_string())
    }
}

/// Draws into a white `width × height` PNG at `path` and writes it.
pub(crate) fn render(
    path: &Path,
    size: (u32, u32),
    f: impl FnOnce(&Area<'_>) -> Result<(), String>,
) -> Result<(), AnalysisError> {
    register_font();
    let err = |message: String| AnalysisError::Plot { path: path.display().to_string(), message };
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).msg().map_err(err)?;
    f(&root).map_err(err)?;
    root.present().msg().map_err(err)
}

/// Tableau-like qualitative palette.
pub(crate) const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

pub(crate) fn colour(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

/// A lighter version of a colour (for raw series under their moving mean).
pub(crate) fn light(c: RGBColor) -> RGBColor {
    let m = |v: u8| (v as f64 + 0.6 * (255.0 - v as f64)) as u8;
    RGBColor(m(c.0), m(c.1), m(c.2))
}

fn interpolate(anchors: &[(u8, u8, u8)], t: f64) -> RGBColor {
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.5 };
    let x = t * (anchors.len() - 1) as f64;
    let i = (x.floor() as usize).min(anchors.len() - 2);
    let f = x - i as f64;
    let (a, b) = (anchors[i], anchors[i + 1]);
    let mix = |p: u8, q: u8| (p as f64 + f * (q as f64 - p as f64)).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// Diverging blue–white–red map (RdBu reversed) of `t ∈ [0, 1]`, white at ½.
pub(crate) fn diverging(t: f64) -> RGBColor {
    interpolate(&[(5, 48, 97), (67, 147, 195), (247, 247, 247), (214, 96, 77), (103, 0, 31)], t)
}

/// Sequential map (viridis anchors) of `t ∈ [0, 1]`.
pub(crate) fn sequential(t: f64) -> RGBColor {
    interpolate(&[(68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (253, 231, 37)], t)
}

/// Colour for values with a given range: diverging (centred on 0) or sequential.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ColourScale {
    pub lo: f64,
    pub hi: f64,
    pub diverging: bool,
}

impl ColourScale {
    /// Symmetric ±max|v| when the values straddle zero (or `force_diverging`), else min..max.
    pub fn for_values(values: &[f64], force_diverging: bool) -> Option<Self> {
        let (lo, hi) = finite_range(values.iter().copied())?;
        if force_diverging || (lo < 0.0 && hi > 0.0) {
            let m = lo.abs().max(hi.abs());
            let m = if m > 0.0 { m } else { 1.0 };
            Some(Self { lo: -m, hi: m, diverging: true })
        } else if hi > lo {
            Some(Self { lo, hi, diverging: false })
        } else {
            Some(Self { lo: lo - 0.5 * lo.abs().max(1e-12), hi: hi + 0.5 * hi.abs().max(1e-12), diverging: false })
        }
    }

    pub fn colour(&self, v: f64) -> RGBColor {
        if !v.is_finite() {
            return RGBColor(160, 160, 160);
        }
        let t = (v - self.lo) / (self.hi - self.lo);
        if self.diverging {
            diverging(t)
        } else {
            sequential(t)
        }
    }
}

/// (min, max) of the finite values; `None` when there are none.
pub(crate) fn finite_range(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    values.filter(|v| v.is_finite()).fold(None, |acc, v| match acc {
        None => Some((v, v)),
        Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
    })
}

/// Widens a degenerate range and pads a linear one by 5 %.
pub(crate) fn pad(lo: f64, hi: f64, log: bool) -> (f64, f64) {
    if log {
        return if hi > lo { (lo, hi) } else { (lo / 2.0, hi * 2.0) };
    }
    if hi > lo {
        let p = 0.05 * (hi - lo);
        (lo - p, hi + p)
    } else {
        let d = if lo == 0.0 { 1.0 } else { 0.1 * lo.abs() };
        (lo - d, hi + d)
    }
}

/// Keeps the drawable points ([`Log`]), thinned to at most about `max_points`: per
/// bucket of consecutive points, the minimum and maximum y in order.
pub(crate) fn thin(points: &[(f64, f64)], max_points: usize, log: Log) -> Vec<(f64, f64)> {
    let pts: Vec<(f64, f64)> = points.iter().copied().filter(|p| log.drawable(*p)).collect();
    let buckets = (max_points / 2).max(1);
    if pts.len() <= max_points {
        return pts;
    }
    let size = pts.len().div_ceil(buckets);
    let mut out = Vec::with_capacity(2 * buckets);
    for b in pts.chunks(size) {
        let (mut lo, mut hi) = (0, 0);
        for (i, p) in b.iter().enumerate() {
            if p.1 < b[lo].1 {
                lo = i;
            }
            if p.1 > b[hi].1 {
                hi = i;
            }
        }
        let (a, c) = if lo <= hi { (lo, hi) } else { (hi, lo) };
        out.push(b[a]);
        if c != a {
            out.push(b[c]);
        }
    }
    out
}

/// How a curve is drawn.
#[derive(Debug, Clone)]
pub(crate) struct Curve {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    pub colour: RGBColor,
    pub width: u32,
    pub line: bool,
    pub markers: bool,
    /// Half-length of a vertical error bar per point (same length as `points`).
    pub y_err: Option<Vec<f64>>,
}

impl Curve {
    pub fn line(label: &str, points: Vec<(f64, f64)>, colour: RGBColor, width: u32) -> Self {
        Self { label: label.into(), points, colour, width, line: true, markers: false, y_err: None }
    }
}

/// The frame of a panel.
#[derive(Debug, Clone, Default)]
pub(crate) struct Frame {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub log: Log,
    /// Fixed ranges; `None`: from the data.
    pub x_range: Option<(f64, f64)>,
    pub y_range: Option<(f64, f64)>,
    /// Shaded x intervals (control on).
    pub shade: Vec<(f64, f64)>,
    pub title_size: u32,
}

/// Bounds of the drawable data of `curves` (including error bars), padded.
pub(crate) fn data_bounds(curves: &[Curve], log: Log) -> Option<((f64, f64), (f64, f64))> {
    let points = || curves.iter().flat_map(|c| c.points.iter().copied()).filter(move |p| log.drawable(*p));
    let xs = finite_range(points().map(|p| p.0))?;
    let ys = finite_range(curves.iter().flat_map(|c| {
        c.points.iter().enumerate().filter(move |(_, p)| log.drawable(**p)).flat_map(move |(i, p)| {
            let e = c.y_err.as_ref().and_then(|e| e.get(i)).copied().filter(|e| e.is_finite()).unwrap_or(0.0);
            [p.1 - e, p.1 + e]
        })
    }))?;
    let ys = if log.y { (ys.0.max(finite_range(points().map(|p| p.1))?.0), ys.1) } else { ys };
    Some((pad(xs.0, xs.1, log.x), pad(ys.0, ys.1, log.y)))
}

/// Draws one panel of curves into `area`. The caller has checked there is finite data.
pub(crate) fn panel(area: &Area<'_>, frame: &Frame, curves: &[Curve]) -> Result<(), String> {
    let (bx, by) = data_bounds(curves, frame.log).ok_or("no finite data to draw")?;
    let (x0, x1) = frame.x_range.unwrap_or(bx);
    let (y0, y1) = frame.y_range.unwrap_or(by);
    let mut builder = ChartBuilder::on(area);
    builder
        .caption(&frame.title, ("sans-serif", if frame.title_size == 0 { 18 } else { frame.title_size }))
        .margin(10)
        .x_label_area_size(38)
        .y_label_area_size(70);
    let thin_to = (area.dim_in_pixel().0 as usize * 2).max(200);
    macro_rules! body {
        ($chart:expr) => {{
            let mut chart = $chart.msg()?;
            chart
                .configure_mesh()
                .x_desc(frame.x_label.as_str())
                .y_desc(frame.y_label.as_str())
                .label_style(("sans-serif", 13))
                .axis_desc_style(("sans-serif", 14))
                .light_line_style(RGBColor(235, 235, 235))
                .draw()
                .msg()?;
            let shade_colour = RGBColor(255, 200, 60).mix(0.22);
            chart
                .draw_series(
                    frame
                        .shade
                        .iter()
                        .filter(|(a, b)| b > a)
                        .map(|(a, b)| Rectangle::new([(a.max(x0), y0), (b.min(x1), y1)], shade_colour.filled())),
                )
                .msg()?;
            let mut labelled = false;
            for c in curves {
                let col = c.colour;
                let style = col.stroke_width(c.width.max(1));
                let legend = move |(x, y): (i32, i32)| PathElement::new(vec![(x, y), (x + 18, y)], col.stroke_width(2));
                if let Some(err) = &c.y_err {
                    let cap = 0.006 * (x1 - x0);
                    let bars =
                        c.points.iter().zip(err).filter(|((x, y), e)| x.is_finite() && y.is_finite() && e.is_finite());
                    for ((x, y), e) in bars {
                        let segs = [
                            vec![(*x, y - e), (*x, y + e)],
                            vec![(x - cap, y - e), (x + cap, y - e)],
                            vec![(x - cap, y + e), (x + cap, y + e)],
                        ];
                        chart.draw_series(segs.into_iter().map(|s| PathElement::new(s, col.stroke_width(1)))).msg()?;
                    }
                }
                let pts = thin(&c.points, thin_to, frame.log);
                if c.line {
                    let s = chart.draw_series(LineSeries::new(pts.iter().copied(), style)).msg()?;
                    if !c.label.is_empty() {
                        s.label(c.label.as_str()).legend(legend);
                        labelled = true;
                    }
                }
                if c.markers {
                    let s = chart.draw_series(pts.iter().map(|p| Circle::new(*p, 4, col.filled()))).msg()?;
                    if !c.line && !c.label.is_empty() {
                        s.label(c.label.as_str()).legend(move |(x, y)| Circle::new((x + 9, y), 4, col.filled()));
                        labelled = true;
                    }
                }
            }
            if labelled {
                chart
                    .configure_series_labels()
                    .position(SeriesLabelPosition::UpperRight)
                    .background_style(WHITE.mix(0.85))
                    .border_style(RGBColor(150, 150, 150))
                    .label_font(("sans-serif", 13))
                    .draw()
                    .msg()?;
            }
        }};
    }
    match (frame.log.x, frame.log.y) {
        (true, true) => body!(builder.build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale())),
        (true, false) => body!(builder.build_cartesian_2d((x0..x1).log_scale(), y0..y1)),
        (false, true) => body!(builder.build_cartesian_2d(x0..x1, (y0..y1).log_scale())),
        (false, false) => body!(builder.build_cartesian_2d(x0..x1, y0..y1)),
    }
    Ok(())
}

/// Splits `area` into a grid of `n` cells in `cols` columns.
pub(crate) fn grid_cells<'a>(area: &Area<'a>, n: usize, cols: usize) -> Vec<Area<'a>> {
    let cols = cols.clamp(1, n.max(1));
    area.split_evenly((n.div_ceil(cols).max(1), cols))
}

/// A caption line of text in an area, centred.
pub(crate) fn caption(area: &Area<'_>, text: &str, size: u32) -> Result<(), String> {
    let (w, h) = area.dim_in_pixel();
    let style = TextStyle::from(("sans-serif", size).into_font()).pos(Pos::new(HPos::Center, VPos::Center));
    area.draw(&Text::new(text.to_string(), (w as i32 / 2, h as i32 / 2), style)).msg()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thinning_keeps_the_envelope_and_colour_scales_centre_on_zero() {
        let pts: Vec<(f64, f64)> =
            (0..10_000).map(|i| (i as f64, if i == 5_003 { 9.0 } else { (i % 7) as f64 })).collect();
        let t = thin(&pts, 400, Log::LINEAR);
        assert!(t.len() <= 400 && t.iter().any(|p| p.1 == 9.0) && t.windows(2).all(|w| w[1].0 > w[0].0));
        assert_eq!(thin(&[(0.0, f64::NAN), (1.0, 1.0)], 10, Log::LINEAR), vec![(1.0, 1.0)]);
        assert_eq!(thin(&[(1.0, -1.0), (2.0, 1.0)], 10, Log { x: false, y: true }), vec![(2.0, 1.0)]);
        // A log y axis bounds the positive data only, error bars below zero included.
        let mut c = Curve::line("", vec![(1.0, 1e-3), (2.0, 10.0), (3.0, -5.0)], colour(0), 1);
        c.y_err = Some(vec![0.5, 0.0, 0.0]);
        let (_, (y0, y1)) = data_bounds(&[c], Log { x: true, y: true }).expect("drawable");
        assert_eq!((y0, y1), (1e-3, 10.0));
        let s = ColourScale::for_values(&[-1.0, 3.0], false).expect("finite");
        assert!(s.diverging && s.lo == -3.0 && s.hi == 3.0);
        assert_eq!(s.colour(0.0), RGBColor(247, 247, 247));
        assert!(!ColourScale::for_values(&[1.0, 3.0], false).expect("finite").diverging);
        assert!(ColourScale::for_values(&[f64::NAN], false).is_none());
        assert_eq!(pad(2.0, 2.0, false), (1.8, 2.2));
    }
}
