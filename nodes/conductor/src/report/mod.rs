//! `react report <run>`: the paper's benchmark table and figures from a run folder (the
//! MCAP recording and the conductor's phase log), written as `report.md` with PNGs beside
//! it. Every controlled phase is compared with its paired uncontrolled phase (same seed,
//! same speed); repeats give mean ± std. The numbers come from `react-analysis`; this
//! module only decides what to compare and lays it out.

mod extract;
mod figures;
mod protocols;

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;
use react_analysis::actuation::{render_actuation_table, ActuationSummary};
use react_analysis::metrics::{self, Comparison, Summary};
use react_analysis::table::{render_table, TableRow};

use crate::plan::TICKS_PER_S;
use crate::scenario::PhaseKind;
use extract::{PhaseData, RunData};

/// One controlled (or replay) phase against its reference.
#[derive(Debug)]
pub(crate) struct Compared {
    pub phase: usize,
    pub reference: usize,
    pub cmp: Comparison,
}

/// Repeats of one group (controller and parameters) at one speed.
#[derive(Debug)]
pub(crate) struct Group {
    pub label: String,
    pub u_inf_mps: f64,
    pub members: Vec<usize>,
    pub summary: Summary,
    pub actuation: ActuationSummary,
}

/// The report under construction.
pub(crate) struct Report<'a> {
    pub dir: &'a Path,
    pub data: &'a RunData,
    pub md: String,
    pub notes: Vec<String>,
}

impl<'a> Report<'a> {
    pub fn figure(&mut self, file: &str, caption: &str, result: Result<(), react_analysis::AnalysisError>) {
        match result {
            Ok(()) => {
                let _ = writeln!(self.md, "![{caption}]({file})\n");
            }
            Err(e) => self.notes.push(format!("figure {file} not drawn: {e}")),
        }
    }

    pub fn path(&self, file: &str) -> PathBuf {
        self.dir.join(file)
    }

    pub fn phase(&self, i: usize) -> &'a PhaseData {
        &self.data.phases[i]
    }
}

/// Writes `<run>/report.md` and its figures; returns the report's path.
pub fn write_report(run_dir: &Path) -> anyhow::Result<PathBuf> {
    let data = extract::load(run_dir)?;
    let mut r = Report { dir: run_dir, data: &data, md: String::new(), notes: Vec::new() };
    header(&mut r);
    let compared = compare_all(&mut r);
    let groups = group(&compared, &data);
    tables(&mut r, &groups);
    protocols::extras(&mut r, &compared, &groups)?;
    figures::standard(&mut r, &compared, &groups);
    figures::piv(&mut r);
    phase_table(&mut r);
    if !r.notes.is_empty() {
        r.md.push_str("## Notes\n\n");
        for n in &r.notes {
            let _ = writeln!(r.md, "- {n}");
        }
        r.md.push('\n');
    }
    let path = run_dir.join("report.md");
    std::fs::write(&path, &r.md).with_context(|| format!("writing {}", path.display()))?;
    write_json(run_dir, &data, &groups)?;
    Ok(path)
}

/// The benchmark groups, machine-readable (`report.json`): what `react reproduce` and
/// other tools read instead of parsing the Markdown.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
pub struct ReportJson {
    pub scenario: String,
    pub protocol: String,
    pub complete: bool,
    pub groups: Vec<GroupJson>,
}

/// One row of the benchmark table.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
pub struct GroupJson {
    pub label: String,
    pub u_inf_mps: f64,
    pub summary: Summary,
    pub actuation: ActuationSummary,
}

fn write_json(run_dir: &Path, data: &RunData, groups: &[Group]) -> anyhow::Result<()> {
    let j = ReportJson {
        scenario: data.log.scenario.clone(),
        protocol: format!("{:?}", data.log.protocol).to_lowercase(),
        complete: data.log.complete,
        groups: groups
            .iter()
            .map(|g| GroupJson {
                label: g.label.clone(),
                u_inf_mps: g.u_inf_mps,
                summary: g.summary,
                actuation: g.actuation,
            })
            .collect(),
    };
    let path = run_dir.join("report.json");
    std::fs::write(&path, serde_json::to_vec_pretty(&j)?).with_context(|| format!("writing {}", path.display()))
}

fn header(r: &mut Report<'_>) {
    let log = &r.data.log;
    let rig_s: f64 = log.phases.iter().map(|p| (p.end_seq - p.start_seq) as f64).sum::<f64>() / TICKS_PER_S;
    let wall_s: f64 = log.phases.iter().map(|p| p.wall_s).sum();
    let _ = writeln!(r.md, "# Report: {} ({:?})\n", log.scenario, log.protocol);
    let _ = writeln!(
        r.md,
        "Run folder `{}`; rig `{}`; clock {}; {} phases{}; {:.0} s of rig time in {:.1} s of wall time ({:.1}× real time).\n",
        r.dir.display(),
        log.rig,
        log.clock,
        log.phases.len(),
        if log.complete { "" } else { " (**stopped early**)" },
        rig_s,
        wall_s,
        log.speedup
    );
    r.md.push_str(
        "ΔD: change of mean drag (negative = reduction). ΔP: change of mean base pressure relative to \
         the uncontrolled |mean| (positive = recovery). St_max: dominant Strouhal number (f·W/U) of \
         the antisymmetric flap command. P_act/P_saved: actuation power as a share of the \
         aerodynamic power saved. E_net: drag power saved minus actuation power, integrated over the \
         phase and scaled to 10 minutes. Mean ± std over repeats; each controlled phase against the \
         uncontrolled phase from the same initial condition, the first settle seconds of every phase \
         left out.\n\n",
    );
    for w in &r.data.warnings {
        r.notes.push(format!("recording: {w}"));
    }
    if r.data.undecodable > 0 {
        r.notes.push(format!("{} recorded messages could not be decoded and were skipped", r.data.undecodable));
    }
}

/// The reference of a phase: `of` for control, the nearest earlier reference for a replay.
fn reference_of(data: &RunData, i: usize) -> Option<usize> {
    let p = &data.phases[i].outcome.phase;
    match p.kind {
        PhaseKind::Control => p.of.and_then(|o| data.phases.iter().position(|q| q.outcome.phase.index == o)),
        PhaseKind::Replay => (0..i).rev().find(|&j| data.phases[j].outcome.phase.kind == PhaseKind::Reference),
        _ => None,
    }
}

fn compare_all(r: &mut Report<'_>) -> Vec<Compared> {
    let mut out = Vec::new();
    for i in 0..r.data.phases.len() {
        let Some(j) = reference_of(r.data, i) else { continue };
        let (p, q) = (&r.data.phases[i], &r.data.phases[j]);
        if p.outcome.switched_seq.is_none() {
            r.notes.push(format!(
                "phase {}: the requested controller {} never answered; left out",
                p.outcome.phase.name, p.outcome.phase.controller
            ));
            continue;
        }
        match metrics::compare(&q.series(&r.data.rig), &p.series(&r.data.rig)) {
            Ok(cmp) => out.push(Compared { phase: i, reference: j, cmp }),
            Err(e) => r.notes.push(format!("phase {} against {}: {e}", p.outcome.phase.name, q.outcome.phase.name)),
        }
    }
    out
}

/// Table label of a phase's group (a no-flaps reference is named in it).
pub(crate) fn label(data: &RunData, c: &Compared) -> String {
    let p = &data.phases[c.phase].outcome.phase;
    if data.phases[c.reference].outcome.phase.no_flaps {
        format!("{} vs no flaps", if p.controller == "neutral" { "flaps at rest" } else { &p.group })
    } else {
        p.group.clone()
    }
}

fn group(compared: &[Compared], data: &RunData) -> Vec<Group> {
    let mut order: Vec<(String, u64)> = Vec::new();
    let mut members: BTreeMap<(String, u64), Vec<usize>> = BTreeMap::new();
    for (k, c) in compared.iter().enumerate() {
        let u = data.phases[c.phase].outcome.phase.u_inf_mps;
        let key = (label(data, c), (u * 1000.0).round() as u64);
        if !members.contains_key(&key) {
            order.push(key.clone());
        }
        members.entry(key).or_default().push(k);
    }
    order
        .into_iter()
        .filter_map(|key| {
            let m = members.remove(&key)?;
            let cmps: Vec<Comparison> = m.iter().map(|&k| compared[k].cmp.clone()).collect();
            let summary = metrics::summarise(&cmps).ok()?;
            let actuation = ActuationSummary::of(&cmps.iter().map(|c| c.actuation).collect::<Vec<_>>()).ok()?;
            Some(Group { label: key.0, u_inf_mps: key.1 as f64 / 1000.0, members: m, summary, actuation })
        })
        .collect()
}

fn tables(r: &mut Report<'_>, groups: &[Group]) {
    if groups.is_empty() {
        return;
    }
    r.md.push_str("## Benchmark\n\n");
    let mut speeds: Vec<f64> = groups.iter().map(|g| g.u_inf_mps).collect();
    speeds.dedup();
    speeds.sort_by(f64::total_cmp);
    speeds.dedup();
    for u in speeds {
        let mut rows: Vec<TableRow> = groups
            .iter()
            .filter(|g| g.u_inf_mps == u)
            .map(|g| TableRow { controller: g.label.clone(), summary: g.summary })
            .collect();
        if r.data.log.protocol == crate::scenario::Protocol::Tune {
            // Candidates ranked, largest drag reduction first.
            let dd = |t: &TableRow| t.summary.delta_drag_pct.map_or(f64::INFINITY, |s| s.mean);
            rows.sort_by(|a, b| dd(a).total_cmp(&dd(b)));
        }
        let _ = writeln!(r.md, "### U = {u} m/s\n");
        r.md.push_str(&render_table(&rows));
        r.md.push('\n');
        let actuation: Vec<(String, ActuationSummary)> = rows
            .iter()
            .filter_map(|t| groups.iter().find(|g| g.u_inf_mps == u && g.label == t.controller))
            .map(|g| (g.label.clone(), g.actuation))
            .collect();
        r.md.push_str(ACTUATION_NOTE);
        r.md.push_str(&render_actuation_table(&actuation));
        r.md.push('\n');
    }
}

/// What the actuation table's columns mean.
const ACTUATION_NOTE: &str = "Actuation (normalised commands, 1 = the flap limit): u_s = (left + right)/2, the \
     symmetric deflection; u_a = (left − right)/2, the antisymmetric one; their means and stds over each \
     controlled phase; corr(u_a, CoP_z) and the least-squares gain du_a/dCoP_z at lag 0 (feedback on \
     CoP_z shows as a strong correlation; a held deflection with a dither as ≈ 0).\n\n";

fn phase_table(r: &mut Report<'_>) {
    r.md.push_str("## Phases\n\n| # | phase | kind | controller | U (m/s) | seed | ticks | stats from tick | switched at | wall (s) |\n|---:|---|---|---|---:|---:|---:|---:|---:|---:|\n");
    for p in &r.data.log.phases {
        let _ = writeln!(
            r.md,
            "| {} | {} | {:?} | {} | {} | {} | {} | {} | {} | {:.2} |",
            p.phase.index,
            p.phase.name,
            p.phase.kind,
            p.phase.group,
            p.phase.u_inf_mps,
            p.phase.reset_seed.map_or("-".into(), |s| s.to_string()),
            p.end_seq - p.start_seq,
            p.measured_from_seq - p.start_seq,
            p.switched_seq.map_or("never".into(), |s| (s - p.start_seq).to_string()),
            p.wall_s
        );
    }
    r.md.push('\n');
}
