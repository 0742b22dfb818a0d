//! The report's standard figures: synchronised time series per controller, CoP_z PDF,
//! premultiplied PSD of CoP_z against St, per-tap maps, and the PIV/POD figures.

use std::fmt::Write as _;

use react_analysis::figures::Series;
use react_analysis::figures::{self, BarSet, FieldMap, Samples, SyncedSeries, TapLayout, TapMap};
use react_analysis::flow::{self, Grid, VectorField};
use react_analysis::phase::{tap_changes, TapStats};
use react_analysis::spectra::{psd_records, segment_length};

use super::{Compared, Group, Report};
use crate::plan::TICKS_PER_S;
use crate::scenario::{PhaseKind, Protocol};

/// File-name form of a label.
pub(crate) fn slug(s: &str) -> String {
    let mut out: String =
        s.chars().map(|c| if c.is_ascii_alphanumeric() || c == '.' { c.to_ascii_lowercase() } else { '-' }).collect();
    while out.contains("--") {
        out = out.replace("--", "-");
    }
    out.trim_matches('-').to_string()
}

pub(crate) fn finite(v: &[f64]) -> Vec<f64> {
    v.iter().copied().filter(|x| x.is_finite()).collect()
}

pub fn standard(r: &mut Report<'_>, compared: &[Compared], groups: &[Group]) {
    if groups.is_empty() {
        return;
    }
    r.md.push_str("## Figures\n\n");
    // The first speed's groups go into the PDF and PSD (the sweep has its own figure).
    let u0 = groups[0].u_inf_mps;
    let first: Vec<&Group> = groups.iter().filter(|g| g.u_inf_mps == u0).collect();
    // A tuning run has dozens of candidates: draw the time series of the best three.
    let mut shown = first.clone();
    if r.data.log.protocol == Protocol::Tune {
        let dd = |g: &Group| g.summary.delta_drag_pct.map_or(f64::INFINITY, |s| s.mean);
        shown.sort_by(|a, b| dd(a).total_cmp(&dd(b)));
        shown.truncate(3);
    }
    for g in shown.iter().take(12) {
        timeseries(r, compared, g);
    }
    cop_pdf_psd(r, compared, &first);
    tap_maps(r, compared, &first);
}

/// Reference then controlled phase of the group's first repeat, control shaded.
fn timeseries(r: &mut Report<'_>, compared: &[Compared], g: &Group) {
    let c = &compared[g.members[0]];
    let (reference, phase) = (r.phase(c.reference), r.phase(c.phase));
    let t0 = reference.outcome.start_seq;
    let mut fig = SyncedSeries {
        title: format!("{} at {} m/s, repeat 1: uncontrolled then controlled", g.label, g.u_inf_mps),
        t_s: Vec::new(),
        command: Vec::new(),
        drag_n: Vec::new(),
        drag_mean_window_s: 0.6,
        base_pressure_pa: Vec::new(),
        cop_z: Vec::new(),
        energy_saved_j: Vec::new(),
        energy_consumed_j: Vec::new(),
        control_on: Vec::new(),
    };
    let measured_from = phase.measured_from();
    for (k, p) in [reference, phase].into_iter().enumerate() {
        for i in 0..p.drag_n.len() {
            fig.t_s.push((p.outcome.start_seq + i as u64 - t0) as f64 / TICKS_PER_S);
            fig.command.push(p.action[i]);
            fig.drag_n.push(p.drag_n[i]);
            fig.base_pressure_pa.push(p.base_pressure_pa[i]);
            fig.cop_z.push(p.cop_z[i]);
            // The energy balance runs over the controlled phase's measured window.
            let e = if k == 1 && i >= measured_from { Some(i - measured_from) } else { None };
            let saved = e.and_then(|j| c.cmp.energy.saved_j.get(j)).copied().unwrap_or(0.0);
            let consumed = e.and_then(|j| c.cmp.energy.consumed_j.get(j)).copied().unwrap_or(0.0);
            fig.energy_saved_j.push(saved);
            fig.energy_consumed_j.push(consumed);
        }
    }
    let on0 = (phase.outcome.start_seq - t0) as f64 / TICKS_PER_S;
    let on1 = (phase.outcome.end_seq - t0) as f64 / TICKS_PER_S;
    fig.control_on.push((on0, on1));
    let file = format!("timeseries-{}-u{}.png", slug(&g.label), g.u_inf_mps);
    let res = figures::synced_timeseries_png(r.path(&file), &fig);
    r.figure(&file, &format!("{}: command, drag (0.6 s mean), base pressure, CoP_z, energy", g.label), res);
}

fn cop_pdf_psd(r: &mut Report<'_>, compared: &[Compared], groups: &[&Group]) {
    let fs = TICKS_PER_S;
    let rig_w = f64::from(r.data.rig.width_m);
    // Uncontrolled: every reference phase of these groups, pooled.
    let mut refs: Vec<usize> = groups.iter().flat_map(|g| g.members.iter().map(|&k| compared[k].reference)).collect();
    refs.sort_unstable();
    refs.dedup();
    let mut sets: Vec<(String, Vec<usize>)> = vec![(reference_label(r, &refs), refs)];
    for g in groups {
        sets.push((g.label.clone(), g.members.iter().map(|&k| compared[k].phase).collect()));
    }
    let mut samples = Vec::new();
    let mut spectra = Vec::new();
    for (label, phases) in &sets {
        let records: Vec<Vec<f64>> = phases.iter().map(|&i| finite(r.phase(i).measured(&r.phase(i).cop_z))).collect();
        let pooled: Vec<f64> = records.iter().flatten().copied().collect();
        let u = phases.first().map_or(15.0, |&i| r.phase(i).u_inf_mps);
        samples.push(Samples { label: label.clone(), values: pooled });
        let shortest = records.iter().map(Vec::len).min().unwrap_or(0);
        if shortest >= 64 {
            let refs: Vec<&[f64]> = records.iter().map(Vec::as_slice).collect();
            if let Ok(s) = psd_records(&refs, fs, segment_length(shortest, 4096)) {
                if let Ok(points) = s.premultiplied_vs_strouhal(rig_w, u) {
                    spectra.push(Series { label: label.clone(), points });
                }
            }
        }
    }
    let res = figures::pdf_png(r.path("cop-pdf.png"), "PDF of CoP_z", "CoP_z", &samples, 60, Some((-0.1, 0.1)));
    r.figure("cop-pdf.png", "PDF of CoP_z: uncontrolled and each controller", res);
    let res = figures::premultiplied_psd_png(r.path("cop-psd.png"), "Premultiplied PSD of CoP_z", "f·S(f)", &spectra);
    r.figure("cop-psd.png", "Premultiplied PSD of CoP_z against St = f·W/U", res);
}

fn reference_label(r: &Report<'_>, refs: &[usize]) -> String {
    if refs.iter().any(|&i| r.phase(i).outcome.phase.no_flaps) {
        "no flaps".into()
    } else {
        "uncontrolled".into()
    }
}

fn merged(r: &Report<'_>, phases: impl Iterator<Item = usize>) -> Option<TapStats> {
    let mut acc: Option<TapStats> = None;
    for i in phases {
        let t = &r.phase(i).taps;
        match &mut acc {
            None => acc = Some(t.clone()),
            Some(a) => a.merge(t).ok()?,
        }
    }
    acc
}

fn tap_maps(r: &mut Report<'_>, compared: &[Compared], groups: &[&Group]) {
    let layout = TapLayout {
        z_m: r.data.rig.taps.iter().map(|t| f64::from(t.z_m)).collect(),
        h_m: r.data.rig.taps.iter().map(|t| f64::from(t.h_m)).collect(),
    };
    let mut maps = Vec::new();
    for g in groups.iter().take(4) {
        let unc = merged(r, g.members.iter().map(|&k| compared[k].reference));
        let ctl = merged(r, g.members.iter().map(|&k| compared[k].phase));
        let (Some(unc), Some(ctl)) = (unc, ctl) else { continue };
        match tap_changes(&unc, &ctl) {
            Ok(ch) => {
                maps.push(TapMap {
                    title: format!("{}: Δ mean Cp", g.label),
                    unit: "%".into(),
                    values: ch.mean_change_pct,
                });
                maps.push(TapMap {
                    title: format!("{}: Δ std Cp", g.label),
                    unit: "%".into(),
                    values: ch.std_change_pct,
                });
            }
            Err(e) => r.notes.push(format!("tap maps of {}: {e}", g.label)),
        }
    }
    if maps.is_empty() {
        return;
    }
    let res = figures::tap_maps_png(r.path("tap-maps.png"), &layout, &maps, 2);
    r.figure("tap-maps.png", "Per-tap change of mean Cp and of its std against the uncontrolled phases", res);
}

/// POD and turbulence statistics of the PIV bursts, per phase kind and controller.
pub fn piv(r: &mut Report<'_>) {
    let sets = piv_sets(r);
    if sets.is_empty() {
        return;
    }
    r.md.push_str("## PIV: POD and turbulence statistics\n\n");
    let mut figs = PivFigures::default();
    for (label, phases) in &sets {
        if let Err(note) = figs.add(r, label, phases) {
            r.notes.push(format!("PIV {label}: {note}"));
        }
    }
    r.md.push('\n');
    figs.write(r);
}

/// The phases with PIV frames, grouped: the uncontrolled ones together, the others by
/// their controller group, in order of first appearance.
fn piv_sets(r: &Report<'_>) -> Vec<(String, Vec<usize>)> {
    let mut sets: Vec<(String, Vec<usize>)> = Vec::new();
    for (i, p) in r.data.phases.iter().enumerate() {
        if p.piv.is_empty() {
            continue;
        }
        let label = match p.outcome.phase.kind {
            PhaseKind::Reference => "uncontrolled".to_string(),
            _ => p.outcome.phase.group.clone(),
        };
        match sets.iter_mut().find(|(l, _)| *l == label) {
            Some((_, v)) => v.push(i),
            None => sets.push((label, vec![i])),
        }
    }
    sets
}

/// What the PIV figures collect over the sets.
#[derive(Default)]
struct PivFigures {
    bars: Vec<BarSet>,
    spectra: Vec<Series>,
    maps: Vec<FieldMap>,
    grid: Option<Grid>,
}

impl PivFigures {
    /// One set's POD line in the report and its bars, spectra and maps; why not, as a
    /// note.
    fn add(&mut self, r: &mut Report<'_>, label: &str, phases: &[usize]) -> Result<(), String> {
        let first = &r.phase(phases[0]).piv[0];
        let grid = Grid::new(
            first.x_m.iter().map(|v| f64::from(*v)).collect(),
            first.z_m.iter().map(|v| f64::from(*v)).collect(),
        )
        .map_err(|e| e.to_string())?;
        let frames: Vec<_> = phases.iter().flat_map(|&i| r.phase(i).piv.iter()).collect();
        let snaps: Vec<VectorField> = frames
            .iter()
            .filter(|f| f.u_mps.len() == grid.cells() && f.w_mps.len() == grid.cells())
            .map(|f| VectorField {
                u_mps: f.u_mps.iter().map(|v| f64::from(*v)).collect(),
                w_mps: f.w_mps.iter().map(|v| f64::from(*v)).collect(),
            })
            .collect();
        if snaps.len() < 8 {
            return Err(format!("only {} frames; no POD", snaps.len()));
        }
        let pod = react_analysis::pod::pod(&grid, &snaps).map_err(|e| format!("POD: {e}"))?;
        let fractions = pod.energy_fractions();
        let _ = writeln!(
            r.md,
            "- {label}: {} snapshots; modes 1–3 hold {:.1} %, {:.1} %, {:.1} % of the fluctuation energy; {} modes hold 90 %.",
            snaps.len(),
            100.0 * fractions.first().copied().unwrap_or(f64::NAN),
            100.0 * fractions.get(1).copied().unwrap_or(f64::NAN),
            100.0 * fractions.get(2).copied().unwrap_or(f64::NAN),
            pod.modes_for_energy(0.9)
        );
        self.bars.push(BarSet { label: label.to_string(), values: fractions });
        let rate = frames.first().map_or(0.0, |_| burst_rate(r, phases[0]));
        let burst_frames = frames.iter().filter(|f| f.burst == frames[0].burst).count();
        let u = r.phase(phases[0]).u_inf_mps;
        if rate > 0.0 {
            if let Ok(s) = pod.coefficient_spectra(2, rate, burst_frames, 4096) {
                for (m, sp) in s.iter().enumerate() {
                    if let Ok(points) = sp.premultiplied_vs_strouhal(grid_w(r), u) {
                        self.spectra.push(Series { label: format!("{label}, a{}", m + 1), points });
                    }
                }
            }
        }
        if let Ok(stats) = flow::flow_stats(&grid, &snaps) {
            if self.maps.len() < 12 {
                self.add_maps(label, &stats, pod.modes.first());
            }
        }
        self.grid.get_or_insert(grid);
        Ok(())
    }

    fn add_maps(&mut self, label: &str, stats: &flow::FlowStats, mode1: Option<&VectorField>) {
        let map = |title: &str, unit: &str, values: &[f64]| FieldMap {
            title: format!("{label}: {title}"),
            unit: unit.into(),
            values: values.to_vec(),
        };
        self.maps.push(map("mean u", "m/s", &stats.mean.u_mps));
        self.maps.push(map("TKE", "m²/s²", &stats.tke));
        self.maps.push(map("production", "m²/s³", &stats.production));
        if let Some(m1) = mode1 {
            self.maps.push(map("POD mode 1 (w)", "-", &m1.w_mps));
        }
    }

    fn write(self, r: &mut Report<'_>) {
        if let Some(grid) = &self.grid {
            let res = figures::field_maps_png(r.path("piv-fields.png"), grid, &self.maps, 4);
            r.figure("piv-fields.png", "PIV: mean streamwise velocity, TKE, production and the leading POD mode", res);
        }
        if !self.bars.is_empty() {
            let res = figures::mode_energy_bars_png(r.path("pod-energy.png"), "POD mode energy", &self.bars, 10);
            r.figure("pod-energy.png", "POD mode energy fractions", res);
        }
        if !self.spectra.is_empty() {
            let res = figures::premultiplied_psd_png(
                r.path("pod-psd.png"),
                "Premultiplied spectra of POD coefficients",
                "f·S(f)",
                &self.spectra,
            );
            r.figure("pod-psd.png", "Premultiplied spectra of the two leading POD coefficients against St", res);
        }
    }
}

fn grid_w(r: &Report<'_>) -> f64 {
    f64::from(r.data.rig.width_m)
}

/// The burst's frame rate, from the spacing of its frames' ticks (frames within one tick
/// share the tick's seq, so the rate is frames per tick span).
fn burst_rate(r: &Report<'_>, phase: usize) -> f64 {
    let frames = &r.phase(phase).piv;
    let b = frames[0].burst;
    let of_burst: Vec<_> = frames.iter().filter(|f| f.burst == b).collect();
    let (Some(first), Some(last)) = (of_burst.first(), of_burst.last()) else { return 0.0 };
    let span_s = (last.seq - first.seq) as f64 / TICKS_PER_S;
    if span_s <= 0.0 || of_burst.len() < 2 {
        return 0.0;
    }
    (of_burst.len() - 1) as f64 / span_s
}
