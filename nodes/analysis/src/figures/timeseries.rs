//! Time-series figures: the synchronised record of a run (paper Fig. 2c–g: command, drag
//! with its 0.6 s moving mean, base pressure, CoP_z, cumulative energy saved and consumed,
//! control-on intervals shaded) and closed-loop versus open-loop replay side by side with a
//! verdict caption (Fig. 2j, Methods "Closed-loop strategy validation").

use std::path::Path;

use plotters::prelude::*;

use super::draw::{caption, colour, data_bounds, light, panel, render, Curve, Frame, Log, Msg};
use super::Series;
use crate::signal::{hold_gaps, moving_mean, moving_mean_window};
use crate::AnalysisError;

/// The synchronised time series of one run, one value per tick in every series.
#[derive(Debug, Clone, PartialEq)]
pub struct SyncedSeries {
    /// Figure title.
    pub title: String,
    /// Tick times, s (increasing; the moving-mean window is counted in ticks of `t[1] − t[0]`).
    pub t_s: Vec<f64>,
    /// Flap command `[left, right]`, action units.
    pub command: Vec<[f64; 2]>,
    /// Drag, N.
    pub drag_n: Vec<f64>,
    /// Window of the moving mean drawn over the drag, s (the paper's figure: 0.6).
    pub drag_mean_window_s: f64,
    /// Mean base pressure, Pa.
    pub base_pressure_pa: Vec<f64>,
    /// CoP_z, dimensionless.
    pub cop_z: Vec<f64>,
    /// Cumulative energy saved, J (see [`crate::metrics::cumulative_energy`]; 0 while off).
    pub energy_saved_j: Vec<f64>,
    /// Cumulative energy consumed by the flaps, J.
    pub energy_consumed_j: Vec<f64>,
    /// Intervals `(t0, t1)` (s) during which control was on, shaded in every panel.
    pub control_on: Vec<(f64, f64)>,
}

fn zip(t: &[f64], y: &[f64]) -> Vec<(f64, f64)> {
    t.iter().copied().zip(y.iter().copied()).collect()
}

/// The synchronised figure: five stacked panels sharing the time axis. Errors: empty or
/// all-NaN series, series of a length other than `t_s`'s, fewer than two times, a
/// non-positive moving-mean window.
pub fn synced_timeseries_png(path: impl AsRef<Path>, fig: &SyncedSeries) -> Result<(), AnalysisError> {
    AnalysisError::check_some_finite("time axis t_s", &fig.t_s)?;
    let n = fig.t_s.len();
    if n < 2 {
        return Err(AnalysisError::invalid("time axis t_s", "needs at least two times"));
    }
    let left: Vec<f64> = fig.command.iter().map(|c| c[0]).collect();
    let right: Vec<f64> = fig.command.iter().map(|c| c[1]).collect();
    for (what, v) in [
        ("command", &left),
        ("drag_n", &fig.drag_n),
        ("base_pressure_pa", &fig.base_pressure_pa),
        ("cop_z", &fig.cop_z),
        ("energy_saved_j", &fig.energy_saved_j),
        ("energy_consumed_j", &fig.energy_consumed_j),
    ] {
        if v.len() != n {
            return Err(AnalysisError::length(what, v.len(), n));
        }
        AnalysisError::check_some_finite(what, v)?;
    }
    let window = moving_mean_window(fig.drag_mean_window_s, fig.t_s[1] - fig.t_s[0])?;
    // The moving mean of the finite drag (a NaN tick is held at the previous value).
    let held = hold_gaps(&fig.drag_n).ok_or_else(|| AnalysisError::not_finite("drag_n"))?;
    let drag_mean = moving_mean(&held, window);
    let t = &fig.t_s;
    let x_range = super::draw::finite_range(t.iter().copied()).map(|(a, b)| super::draw::pad(a, b, false));
    let rows: Vec<(&str, &str, Vec<Curve>)> = vec![
        (
            "Flap command",
            "action",
            vec![Curve::line("left", zip(t, &left), colour(0), 1), Curve::line("right", zip(t, &right), colour(1), 1)],
        ),
        (
            "Drag",
            "D (N)",
            vec![
                Curve::line("100 Hz", zip(t, &fig.drag_n), light(colour(0)), 1),
                Curve::line(&format!("{} s moving mean", fig.drag_mean_window_s), zip(t, &drag_mean), colour(0), 2),
            ],
        ),
        ("Mean base pressure", "p_b (Pa)", vec![Curve::line("", zip(t, &fig.base_pressure_pa), colour(2), 1)]),
        ("Spanwise centre of pressure", "CoP_z", vec![Curve::line("", zip(t, &fig.cop_z), colour(4), 1)]),
        (
            "Cumulative energy",
            "E (J)",
            vec![
                Curve::line("saved", zip(t, &fig.energy_saved_j), colour(2), 2),
                Curve::line("consumed", zip(t, &fig.energy_consumed_j), colour(1), 2),
            ],
        ),
    ];
    render(path.as_ref(), (1400, 1500), |root| {
        let (top, body) = root.split_vertically(40);
        caption(&top, &fig.title, 22)?;
        for ((title, y_label, curves), area) in rows.iter().zip(body.split_evenly((rows.len(), 1))) {
            let frame = Frame {
                title: title.to_string(),
                x_label: "t (s)".into(),
                y_label: y_label.to_string(),
                x_range,
                shade: fig.control_on.clone(),
                title_size: 16,
                ..Default::default()
            };
            panel(&area, &frame, curves)?;
        }
        Ok(())
    })
}

/// One panel of [`closed_vs_open_png`]: curves over time with shaded intervals.
#[derive(Debug, Clone, PartialEq)]
pub struct TracePanel {
    /// Caption above the panel.
    pub title: String,
    /// x-axis description (e.g. "t (s)").
    pub x_label: String,
    /// y-axis description with units.
    pub y_label: String,
    /// The curves (labelled ones get a legend entry).
    pub series: Vec<Series>,
    /// Intervals `(x0, x1)` to shade (control on).
    pub shade: Vec<(f64, f64)>,
}

fn curves_of(p: &TracePanel) -> Vec<Curve> {
    p.series.iter().enumerate().map(|(i, s)| Curve::line(&s.label, s.points.clone(), colour(i), 2)).collect()
}

/// Closed loop (left column) against open-loop replay (right column), row by row with a
/// shared y range per row so the two can be read against each other, and the verdict as a
/// caption under them. Errors: no rows, left and right row counts differ, a panel with no
/// finite point.
pub fn closed_vs_open_png(
    path: impl AsRef<Path>,
    closed_loop: &[TracePanel],
    open_loop: &[TracePanel],
    verdict: &str,
) -> Result<(), AnalysisError> {
    if closed_loop.is_empty() {
        return Err(AnalysisError::empty("closed-loop panels"));
    }
    if open_loop.len() != closed_loop.len() {
        return Err(AnalysisError::length("open-loop panels", open_loop.len(), closed_loop.len()));
    }
    let mut rows = Vec::new();
    for (c, o) in closed_loop.iter().zip(open_loop) {
        let (cc, oc) = (curves_of(c), curves_of(o));
        let bc = data_bounds(&cc, Log::LINEAR)
            .ok_or_else(|| AnalysisError::not_finite(format!("closed-loop panel {:?}", c.title)))?;
        let bo = data_bounds(&oc, Log::LINEAR)
            .ok_or_else(|| AnalysisError::not_finite(format!("open-loop panel {:?}", o.title)))?;
        let y = (bc.1 .0.min(bo.1 .0), bc.1 .1.max(bo.1 .1));
        rows.push(((c, cc), (o, oc), y));
    }
    let height = 60 + 380 * rows.len() as u32;
    render(path.as_ref(), (1600, height), |root| {
        let (body, foot) = root.split_vertically(height - 60);
        foot.fill(&RGBColor(245, 245, 245)).msg()?;
        caption(&foot, verdict, 20)?;
        for (((c, cc), (o, oc), y), row) in rows.iter().zip(body.split_evenly((rows.len(), 1))) {
            let (l, r) = row.split_horizontally(800);
            for (p, curves, area) in [(c, cc, l), (o, oc, r)] {
                let frame = Frame {
                    title: p.title.clone(),
                    x_label: p.x_label.clone(),
                    y_label: p.y_label.clone(),
                    y_range: Some(*y),
                    shade: p.shade.clone(),
                    ..Default::default()
                };
                panel(&area, &frame, curves)?;
            }
        }
        Ok(())
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::figures::testing::assert_png;

    fn synced(n: usize) -> SyncedSeries {
        let t: Vec<f64> = (0..n).map(|i| i as f64 * 0.01).collect();
        let on = |t: f64| t >= 100.0;
        let mut saved = 0.0;
        let mut consumed = 0.0;
        let mut es = Vec::new();
        let mut ec = Vec::new();
        for ti in &t {
            if on(*ti) {
                saved += 0.75 * 0.01;
                consumed += 0.12 * 0.01;
            }
            es.push(saved);
            ec.push(consumed);
        }
        SyncedSeries {
            title: "REACT at 15 m/s".into(),
            command: t
                .iter()
                .map(|t| if on(*t) { [-(0.9 * t).sin() * 0.3, (0.9 * t).sin() * 0.3] } else { [0.0, 0.0] })
                .collect(),
            drag_n: t.iter().map(|t| 1.45 - if on(*t) { 0.05 } else { 0.0 } + 0.03 * (40.0 * t).sin()).collect(),
            drag_mean_window_s: 0.6,
            base_pressure_pa: t
                .iter()
                .map(|t| -16.0 + if on(*t) { 1.1 } else { 0.0 } + 0.4 * (31.0 * t).cos())
                .collect(),
            cop_z: t.iter().map(|t| 0.02 * (0.3 * t).sin().signum() + 0.004 * (40.0 * t).sin()).collect(),
            energy_saved_j: es,
            energy_consumed_j: ec,
            control_on: vec![(100.0, 200.0)],
            t_s: t,
        }
    }

    #[test]
    fn synced_time_series_figure() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("synced.png");
        synced_timeseries_png(&path, &synced(20_000)).expect("drawn");
        assert_png(&path);
        let mut bad = synced(100);
        bad.cop_z = vec![f64::NAN; 100];
        assert!(matches!(synced_timeseries_png(dir.path().join("x.png"), &bad), Err(AnalysisError::NotFinite { .. })));
        let mut short = synced(100);
        short.drag_n.pop();
        assert!(matches!(synced_timeseries_png(dir.path().join("x.png"), &short), Err(AnalysisError::Length { .. })));
        let empty = SyncedSeries { t_s: vec![], ..synced(10) };
        assert!(synced_timeseries_png(dir.path().join("x.png"), &empty).is_err());
        let unwritable = synced_timeseries_png(dir.path().join("no/such/dir.png"), &synced(100));
        assert!(matches!(unwritable, Err(AnalysisError::Plot { .. })), "{unwritable:?}");
    }

    #[test]
    fn closed_versus_open_loop_figure() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("replay.png");
        let trace = |title: &str, slope: f64| TracePanel {
            title: title.into(),
            x_label: "t (s)".into(),
            y_label: "E_net (J)".into(),
            series: vec![Series {
                label: "net energy".into(),
                points: (0..3000)
                    .map(|i| (i as f64 * 0.01, slope * i as f64 * 0.01 + (i as f64 * 0.05).sin()))
                    .collect(),
            }],
            shade: vec![(5.0, 30.0)],
        };
        closed_vs_open_png(
            &path,
            &[trace("Closed loop", 0.6)],
            &[trace("Open-loop replay", -0.2)],
            "Replay does worse: closed loop confirmed",
        )
        .expect("drawn");
        assert_png(&path);
        assert!(closed_vs_open_png(&path, &[], &[], "x").is_err());
        assert!(closed_vs_open_png(&path, &[trace("a", 1.0)], &[], "x").is_err());
        let empty = TracePanel { series: vec![], ..trace("a", 1.0) };
        assert!(closed_vs_open_png(&path, &[empty], &[trace("b", 1.0)], "x").is_err());
    }
}
