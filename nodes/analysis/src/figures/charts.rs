//! Statistical charts: PDFs of CoP_z (paper Fig. 2f and S-figures), premultiplied spectra
//! against St on a log axis (Fig. 3/S), x–y plots with error bars (ΔD, ΔP against U), the
//! bar chart of POD mode energy fractions (Fig. 4g) and the learning curve.

use std::path::Path;

use plotters::prelude::*;

use super::draw::{caption, colour, finite_range, grid_cells, pad, panel, render, Curve, Frame, Log, Msg};
use super::Series;
use crate::signal::density;
use crate::AnalysisError;

/// A labelled sample of values (one curve of a PDF).
#[derive(Debug, Clone, PartialEq)]
pub struct Samples {
    /// Legend text.
    pub label: String,
    /// The values (NaN ignored), units of the x axis.
    pub values: Vec<f64>,
}

/// Probability density functions of several samples on `bins` equal bins over `range`
/// (`None`: the finite range of all samples). Errors: no samples, a sample with no finite
/// value, `bins < 2`.
pub fn pdf_png(
    path: impl AsRef<Path>,
    title: &str,
    x_label: &str,
    samples: &[Samples],
    bins: usize,
    range: Option<(f64, f64)>,
) -> Result<(), AnalysisError> {
    if samples.is_empty() {
        return Err(AnalysisError::empty("PDF samples"));
    }
    if bins < 2 {
        return Err(AnalysisError::invalid("bins", format!("need at least 2, got {bins}")));
    }
    for s in samples {
        AnalysisError::check_some_finite(&format!("PDF sample {:?}", s.label), &s.values)?;
    }
    let (lo, hi) = match range {
        Some((lo, hi)) if lo.is_finite() && hi.is_finite() && hi > lo => (lo, hi),
        Some(r) => return Err(AnalysisError::invalid("PDF range", format!("{r:?} is not an increasing finite pair"))),
        None => {
            let (lo, hi) = finite_range(samples.iter().flat_map(|s| s.values.iter().copied()))
                .ok_or_else(|| AnalysisError::not_finite("PDF samples"))?;
            let (lo, hi) = pad(lo, hi, false);
            (lo, hi)
        }
    };
    let w = (hi - lo) / bins as f64;
    let curves: Vec<Curve> = samples
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let d = density(&s.values, lo, hi + 1e-12 * w, bins);
            Curve::line(
                &s.label,
                d.iter().enumerate().map(|(k, v)| (lo + (k as f64 + 0.5) * w, *v)).collect(),
                colour(i),
                2,
            )
        })
        .collect();
    render(path.as_ref(), (900, 600), |root| {
        let frame = Frame { title: title.into(), x_label: x_label.into(), y_label: "PDF".into(), ..Default::default() };
        panel(root, &frame, &curves)
    })
}

/// Premultiplied spectra f·S(f) against St on a logarithmic St axis, one curve per
/// series (points `(St, f·S)`, e.g. from [`crate::spectra::Spectrum::premultiplied_vs_strouhal`]);
/// points with St ≤ 0 are dropped. Errors: no series, a series with no finite point at St > 0.
pub fn premultiplied_psd_png(
    path: impl AsRef<Path>,
    title: &str,
    y_label: &str,
    series: &[Series],
) -> Result<(), AnalysisError> {
    if series.is_empty() {
        return Err(AnalysisError::empty("spectra"));
    }
    for s in series {
        if !s.points.iter().any(|(x, y)| *x > 0.0 && x.is_finite() && y.is_finite()) {
            return Err(AnalysisError::not_finite(format!("spectrum {:?} (at St > 0)", s.label)));
        }
    }
    let curves: Vec<Curve> =
        series.iter().enumerate().map(|(i, s)| Curve::line(&s.label, s.points.clone(), colour(i), 2)).collect();
    render(path.as_ref(), (900, 600), |root| {
        let frame = Frame {
            title: title.into(),
            x_label: "St = f·W/U".into(),
            y_label: y_label.into(),
            log: Log { x: true, y: false },
            ..Default::default()
        };
        panel(root, &frame, &curves)
    })
}

/// One curve of an error-bar plot.
#[derive(Debug, Clone, PartialEq)]
pub struct ErrorSeries {
    /// Legend text.
    pub label: String,
    /// `(x, mean, std)` points; the bar spans mean ± std.
    pub points: Vec<(f64, f64, f64)>,
}

/// One panel of an error-bar plot.
#[derive(Debug, Clone, PartialEq)]
pub struct ErrorPanel {
    /// Caption.
    pub title: String,
    /// x-axis description with units (e.g. "U (m/s)").
    pub x_label: String,
    /// y-axis description with units (e.g. "ΔD (%)").
    pub y_label: String,
    /// The curves.
    pub series: Vec<ErrorSeries>,
}

/// Panels of markers joined by lines with ±std error bars (ΔD and ΔP against U for a speed
/// sweep), in `cols` columns. Errors: no panel, a panel with no finite point.
pub fn error_bars_png(path: impl AsRef<Path>, panels: &[ErrorPanel], cols: usize) -> Result<(), AnalysisError> {
    if panels.is_empty() {
        return Err(AnalysisError::empty("error-bar panels"));
    }
    let mut all = Vec::new();
    for p in panels {
        let curves: Vec<Curve> = p
            .series
            .iter()
            .enumerate()
            .map(|(i, s)| Curve {
                markers: true,
                y_err: Some(s.points.iter().map(|p| p.2).collect()),
                ..Curve::line(&s.label, s.points.iter().map(|p| (p.0, p.1)).collect(), colour(i), 2)
            })
            .collect();
        if super::draw::data_bounds(&curves, Log::LINEAR).is_none() {
            return Err(AnalysisError::not_finite(format!("error-bar panel {:?}", p.title)));
        }
        all.push(curves);
    }
    let cols = cols.clamp(1, panels.len());
    let rows = panels.len().div_ceil(cols) as u32;
    render(path.as_ref(), (700 * cols as u32, 500 * rows), |root| {
        for ((p, curves), area) in panels.iter().zip(&all).zip(grid_cells(root, panels.len(), cols)) {
            let frame = Frame {
                title: p.title.clone(),
                x_label: p.x_label.clone(),
                y_label: p.y_label.clone(),
                ..Default::default()
            };
            panel(&area, &frame, curves)?;
        }
        Ok(())
    })
}

/// One group of bars: a label and one value per mode.
#[derive(Debug, Clone, PartialEq)]
pub struct BarSet {
    /// Legend text (e.g. "uncontrolled", "REACT").
    pub label: String,
    /// Energy fraction of each mode, 0–1 (drawn in %).
    pub values: Vec<f64>,
}

/// Grouped bars of the POD mode energy fractions (in %) of the first `n_modes` modes, one
/// colour per set. Errors: no set, `n_modes = 0`, a set with no finite value among them.
pub fn mode_energy_bars_png(
    path: impl AsRef<Path>,
    title: &str,
    sets: &[BarSet],
    n_modes: usize,
) -> Result<(), AnalysisError> {
    if sets.is_empty() {
        return Err(AnalysisError::empty("bar sets"));
    }
    if n_modes == 0 {
        return Err(AnalysisError::invalid("n_modes", "must be at least 1"));
    }
    for s in sets {
        let shown = &s.values[..s.values.len().min(n_modes)];
        AnalysisError::check_some_finite(&format!("bar set {:?}", s.label), shown)?;
    }
    let top = sets
        .iter()
        .flat_map(|s| s.values.iter().take(n_modes))
        .filter(|v| v.is_finite())
        .fold(0.0f64, |m, v| m.max(*v * 100.0));
    let top = if top > 0.0 { top * 1.1 } else { 1.0 };
    let k = sets.len() as f64;
    render(path.as_ref(), (900, 550), |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(64)
            .build_cartesian_2d(0.5f64..n_modes as f64 + 0.5, 0.0f64..top)
            .msg()?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(n_modes.min(20))
            .x_label_formatter(&|x| format!("M{}", x.round() as i64))
            .x_desc("POD mode")
            .y_desc("energy (%)")
            .label_style(("sans-serif", 13))
            .draw()
            .msg()?;
        for (j, s) in sets.iter().enumerate() {
            let c = colour(j);
            let width = 0.8 / k;
            let bars = s.values.iter().take(n_modes).enumerate().filter(|(_, v)| v.is_finite()).map(|(i, v)| {
                let x0 = i as f64 + 1.0 - 0.4 + j as f64 * width;
                Rectangle::new([(x0, 0.0), (x0 + width * 0.95, v * 100.0)], c.filled())
            });
            chart
                .draw_series(bars)
                .msg()?
                .label(s.label.as_str())
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 14, y + 5)], c.filled()));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(150, 150, 150))
            .label_font(("sans-serif", 13))
            .draw()
            .msg()
    })
}

/// A learning curve: a primary series (e.g. episode return) on the left axis and an
/// optional second series (e.g. ΔD or actor loss) on its own right axis.
#[derive(Debug, Clone, PartialEq)]
pub struct LearningCurve {
    /// Figure title.
    pub title: String,
    /// x-axis description (e.g. "episode").
    pub x_label: String,
    /// Left axis description (e.g. "return").
    pub y_label: String,
    /// The primary series.
    pub primary: Series,
    /// Right axis description.
    pub secondary_y_label: String,
    /// The second series (`None`: none).
    pub secondary: Option<Series>,
}

/// The learning-curve figure. Errors: the primary series (or a given secondary series) has
/// no finite point.
pub fn learning_curve_png(path: impl AsRef<Path>, curve: &LearningCurve) -> Result<(), AnalysisError> {
    let bounds = |s: &Series, what: &str| {
        let c = [Curve::line("", s.points.clone(), colour(0), 1)];
        super::draw::data_bounds(&c, Log::LINEAR)
            .ok_or_else(|| AnalysisError::not_finite(format!("{what} series {:?}", s.label)))
    };
    let (bx, by) = bounds(&curve.primary, "learning-curve primary")?;
    let second = curve.secondary.as_ref().map(|s| bounds(s, "learning-curve secondary").map(|b| (s, b))).transpose()?;
    let x = match &second {
        Some((_, (sx, _))) => (bx.0.min(sx.0), bx.1.max(sx.1)),
        None => bx,
    };
    let thin_to = 2000;
    render(path.as_ref(), (1000, 560), |root| {
        let (top, body) = root.split_vertically(36);
        caption(&top, &curve.title, 20)?;
        let mut chart = ChartBuilder::on(&body)
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .right_y_label_area_size(if second.is_some() { 70 } else { 0 })
            .build_cartesian_2d(x.0..x.1, by.0..by.1)
            .msg()?
            .set_secondary_coord(x.0..x.1, second.as_ref().map_or(0.0..1.0, |(_, (_, y))| y.0..y.1));
        chart
            .configure_mesh()
            .x_desc(curve.x_label.as_str())
            .y_desc(curve.y_label.as_str())
            .label_style(("sans-serif", 13))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .msg()?;
        let c0 = colour(0);
        chart
            .draw_series(LineSeries::new(
                super::draw::thin(&curve.primary.points, thin_to, Log::LINEAR),
                c0.stroke_width(2),
            ))
            .msg()?
            .label(curve.primary.label.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c0.stroke_width(2)));
        if let Some((s, _)) = &second {
            let c1 = colour(1);
            chart
                .configure_secondary_axes()
                .y_desc(curve.secondary_y_label.as_str())
                .label_style(("sans-serif", 13))
                .draw()
                .msg()?;
            chart
                .draw_secondary_series(LineSeries::new(
                    super::draw::thin(&s.points, thin_to, Log::LINEAR),
                    c1.stroke_width(2),
                ))
                .msg()?
                .label(s.label.as_str())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c1.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(150, 150, 150))
            .label_font(("sans-serif", 13))
            .draw()
            .msg()
    })
}

/// One panel of [`panels_png`]: title, axis labels, one line per series, log axes.
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    /// Caption above the panel.
    pub title: String,
    /// x-axis description (with units).
    pub x_label: String,
    /// y-axis description (with units).
    pub y_label: String,
    /// The curves, one line each in the palette's order.
    pub series: Vec<Series>,
    /// Logarithmic x axis (points with x ≤ 0 are dropped).
    pub log_x: bool,
    /// Logarithmic y axis (points with y ≤ 0 are dropped).
    pub log_y: bool,
}

/// Draws `panels` in a grid of `cols` columns into a `size` PNG at `path` (the
/// simulator's figures). Errors: no panels, or a panel with nothing drawable (named).
pub fn panels_png(path: &Path, size: (u32, u32), cols: usize, panels: &[Panel]) -> Result<(), AnalysisError> {
    if panels.is_empty() {
        return Err(AnalysisError::empty("panels"));
    }
    render(path, size, |root| {
        for (p, cell) in panels.iter().zip(grid_cells(root, panels.len(), cols)) {
            let curves: Vec<Curve> = p
                .series
                .iter()
                .enumerate()
                .map(|(i, s)| Curve::line(&s.label, s.points.clone(), colour(i), 1))
                .collect();
            let frame = Frame {
                title: p.title.clone(),
                x_label: p.x_label.clone(),
                y_label: p.y_label.clone(),
                log: Log { x: p.log_x, y: p.log_y },
                ..Default::default()
            };
            panel(&cell, &frame, &curves).map_err(|e| format!("panel {:?}: {e}", p.title))?;
        }
        Ok(())
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::figures::testing::assert_png;
    use crate::spectra::tests::normal;

    #[test]
    fn pdf_figure() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("pdf.png");
        let noise = normal(20_000, 5);
        let bimodal: Vec<f64> =
            noise.iter().enumerate().map(|(i, v)| if (i / 500) % 2 == 0 { 0.02 } else { -0.02 } + 0.006 * v).collect();
        let centred: Vec<f64> = noise.iter().map(|v| 0.005 * v).collect();
        let samples = [
            Samples { label: "uncontrolled".into(), values: bimodal },
            Samples { label: "REACT".into(), values: centred },
        ];
        pdf_png(&path, "PDF of CoP_z", "CoP_z", &samples, 80, None).expect("drawn");
        assert_png(&path);
        assert!(pdf_png(&path, "t", "x", &[], 80, None).is_err());
        let nan = [Samples { label: "nan".into(), values: vec![f64::NAN; 10] }];
        assert!(matches!(pdf_png(&path, "t", "x", &nan, 80, None), Err(AnalysisError::NotFinite { .. })));
        assert!(pdf_png(&path, "t", "x", &samples, 80, Some((1.0, 0.0))).is_err());
    }

    #[test]
    fn panels_figure_with_log_axes() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("panels.png");
        let line = |label: &str, f: fn(f64) -> f64| Series {
            label: label.into(),
            points: (0..2000).map(|i| (i as f64 * 0.01, f(i as f64 * 0.01))).collect(),
        };
        let panel = |title: &str, series: Vec<Series>, log: bool| Panel {
            title: title.into(),
            x_label: "x".into(),
            y_label: "y".into(),
            series,
            log_x: log,
            log_y: log,
        };
        let panels = [
            panel("sine", vec![line("a", f64::sin), line("b", f64::cos)], false),
            // x = 0 and y ≤ 0 are dropped on the log axes.
            panel("power law", vec![line("x⁻²", |x| x.powi(-2)), line("x − 1", |x| x - 1.0)], true),
        ];
        panels_png(&path, (900, 400), 2, &panels).expect("drawn");
        assert_png(&path);
        assert!(panels_png(&path, (900, 400), 2, &[]).is_err());
        let blank = [panels[0].clone(), panel("blank", vec![line("negative", |x| -1.0 - x)], true)];
        let e = panels_png(&path, (900, 400), 2, &blank).expect_err("nothing drawable in the second");
        assert!(e.to_string().contains("\"blank\""), "{e}");
    }

    #[test]
    fn premultiplied_psd_figure() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("psd.png");
        let curve = |label: &str, st0: f64| Series {
            label: label.into(),
            points: (1..2000)
                .map(|k| {
                    let st = k as f64 * 3.5e-4;
                    (st, st / st0 * (-(st / st0 - 1.0).powi(2) * 4.0).exp() + 0.1 * st)
                })
                .collect(),
        };
        premultiplied_psd_png(
            &path,
            "Premultiplied PSD of CoP_z",
            "f·S (1)",
            &[curve("uncontrolled", 0.1), curve("REACT", 0.02)],
        )
        .expect("drawn");
        assert_png(&path);
        assert!(premultiplied_psd_png(&path, "t", "y", &[]).is_err());
        let zero_st = Series { label: "dc".into(), points: vec![(0.0, 1.0)] };
        assert!(premultiplied_psd_png(&path, "t", "y", &[zero_st]).is_err());
    }

    #[test]
    fn error_bar_figure() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("sweep.png");
        let series = |scale: f64| ErrorSeries {
            label: "REACT".into(),
            points: [6.0, 10.0, 15.0, 20.0, 30.0, 36.0]
                .iter()
                .map(|u| (*u, -scale * (1.0 + u / 20.0), 0.1 * scale))
                .collect(),
        };
        let panels = [
            ErrorPanel {
                title: "Drag change".into(),
                x_label: "U (m/s)".into(),
                y_label: "ΔD (%)".into(),
                series: vec![series(3.0)],
            },
            ErrorPanel {
                title: "Base-pressure change".into(),
                x_label: "U (m/s)".into(),
                y_label: "ΔP (%)".into(),
                series: vec![series(-6.0)],
            },
        ];
        error_bars_png(&path, &panels, 2).expect("drawn");
        assert_png(&path);
        assert!(error_bars_png(&path, &[], 2).is_err());
        let empty = ErrorPanel { series: vec![], ..panels[0].clone() };
        assert!(error_bars_png(&path, &[empty], 1).is_err());
    }

    #[test]
    fn mode_energy_bar_figure() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("bars.png");
        let sets = [
            BarSet { label: "uncontrolled".into(), values: vec![0.3, 0.15, 0.1, 0.08, 0.05, 0.04] },
            BarSet { label: "REACT".into(), values: vec![0.2, 0.16, 0.07, 0.08, 0.06, 0.04] },
        ];
        mode_energy_bars_png(&path, "POD mode energy", &sets, 6).expect("drawn");
        assert_png(&path);
        assert!(mode_energy_bars_png(&path, "t", &[], 6).is_err());
        assert!(mode_energy_bars_png(&path, "t", &sets, 0).is_err());
        let nan = [BarSet { label: "nan".into(), values: vec![f64::NAN; 3] }];
        assert!(mode_energy_bars_png(&path, "t", &nan, 3).is_err());
    }

    #[test]
    fn learning_curve_figure() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("learning.png");
        let noise = normal(300, 9);
        let curve = LearningCurve {
            title: "Online learning".into(),
            x_label: "episode".into(),
            y_label: "return".into(),
            primary: Series {
                label: "return".into(),
                points: (0..300).map(|e| (e as f64, -50.0 * (-(e as f64) / 80.0).exp() + 3.0 * noise[e])).collect(),
            },
            secondary_y_label: "ΔD (%)".into(),
            secondary: Some(Series {
                label: "ΔD".into(),
                points: (0..300).map(|e| (e as f64, -3.6 * (1.0 - (-(e as f64) / 100.0).exp()))).collect(),
            }),
        };
        learning_curve_png(&path, &curve).expect("drawn");
        assert_png(&path);
        learning_curve_png(&path, &LearningCurve { secondary: None, ..curve.clone() }).expect("drawn");
        let bad = LearningCurve { primary: Series { label: "r".into(), points: vec![] }, ..curve };
        assert!(matches!(learning_curve_png(&path, &bad), Err(AnalysisError::NotFinite { .. })));
    }
}
