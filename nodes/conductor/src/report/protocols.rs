//! What each protocol adds to the report: the paper's ordering of the model-based
//! baselines, the tuning ranking and `tuned.toml`, the open-loop replay verdict, ΔD and ΔP
//! against U for a speed sweep, and the learning curve of an online-training run.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use anyhow::Context;
use react_analysis::figures::Series;
use react_analysis::figures::{self, ErrorPanel, ErrorSeries, LearningCurve, TracePanel};
use react_analysis::{moving_mean, table::render_table, table::TableRow};
use react_messages::reward::{PowerReward, RewardConfig, RewardInput};

use super::figures::{finite, slug};
use super::{Compared, Group, Report};
use crate::plan::TICKS_PER_S;
use crate::scenario::{Objective, PhaseKind, Protocol};

pub fn extras(r: &mut Report<'_>, compared: &[Compared], groups: &[Group]) -> anyhow::Result<()> {
    ordering(r, groups);
    match r.data.log.protocol {
        Protocol::Tune => tune(r, compared, groups)?,
        Protocol::Replay => replay(r, compared, groups),
        Protocol::Episodes => learning_curve(r),
        _ => {}
    }
    let mut speeds: Vec<u64> = groups.iter().map(|g| (g.u_inf_mps * 1000.0) as u64).collect();
    speeds.sort_unstable();
    speeds.dedup();
    if speeds.len() > 1 {
        sweep(r, groups);
    }
    Ok(())
}

fn mean_dd(g: &Group) -> f64 {
    g.summary.delta_drag_pct.map_or(f64::NAN, |s| s.mean)
}

/// The paper's ordering of the model-based baselines (loop-shaped > filtered > proportional).
fn ordering(r: &mut Report<'_>, groups: &[Group]) {
    let u0 = match groups.first() {
        Some(g) => g.u_inf_mps,
        None => return,
    };
    let find =
        |c: &str| groups.iter().find(|g| g.u_inf_mps == u0 && (g.label == c || g.label.starts_with(&format!("{c} "))));
    let (Some(p), Some(f), Some(l)) = (find("proportional"), find("filtered"), find("loop-shaped")) else { return };
    let (dp, df, dl) = (mean_dd(p), mean_dd(f), mean_dd(l));
    let matches = dl < df && df < dp;
    let _ = writeln!(
        r.md,
        "**Ordering of the model-based baselines by drag reduction** at {u0} m/s: loop-shaped {dl:+.2} %, filtered {df:+.2} %, proportional {dp:+.2} % — {}.\n",
        if matches {
            "the paper's ordering (loop-shaped > filtered > proportional)".to_string()
        } else {
            "NOT the paper's ordering (loop-shaped > filtered > proportional); see the README on what the simulator would need".to_string()
        }
    );
}

fn objective_value(g: &Group, o: Objective) -> f64 {
    match o {
        // Most negative ΔD is best: rank by its negation.
        Objective::Drag => -mean_dd(g),
        Objective::NetEnergy => g.summary.e_net_10min_j.map_or(f64::NAN, |s| s.mean),
    }
}

fn tune(r: &mut Report<'_>, compared: &[Compared], groups: &[Group]) -> anyhow::Result<()> {
    let o = r.data.log.objective;
    let mut best: BTreeMap<String, (f64, &Group, usize)> = BTreeMap::new();
    for g in groups {
        let Some(&k) = g.members.first() else { continue };
        let controller = r.phase(compared[k].phase).outcome.phase.controller.clone();
        let v = objective_value(g, o);
        if !v.is_finite() {
            continue;
        }
        if best.get(&controller).is_none_or(|(b, _, _)| v > *b) {
            best.insert(controller, (v, g, k));
        }
    }
    r.md.push_str("## Tuning\n\n");
    let _ = writeln!(r.md, "Objective: {o:?}. Best candidate of each controller (written to `tuned.toml`):\n");
    let rows: Vec<TableRow> =
        best.values().map(|(_, g, _)| TableRow { controller: g.label.clone(), summary: g.summary }).collect();
    r.md.push_str(&render_table(&rows));
    r.md.push('\n');
    let mut toml = format!(
        "# Best parameters per controller from the tuning run {} (objective {o:?}).\n# Use: --set baselines_file=<this file>\n",
        r.dir.display()
    );
    for (controller, (_, g, k)) in &best {
        let _ = writeln!(toml, "\n[params.{controller}]\n# {}: ΔD {:+.2} %", g.label, mean_dd(g));
        for (name, v) in &r.phase(compared[*k].phase).outcome.phase.params {
            let _ = writeln!(toml, "{name} = {v:?}");
        }
    }
    let path = r.path("tuned.toml");
    std::fs::write(&path, toml).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn replay(r: &mut Report<'_>, compared: &[Compared], groups: &[Group]) {
    let Some(rp) = groups.iter().find(|g| g.label.starts_with("replay of ")) else { return };
    let closed_label = rp.label.trim_start_matches("replay of ");
    let Some(cl) = groups.iter().find(|g| g.label == closed_label) else { return };
    let (dc, dr) = (mean_dd(cl), mean_dd(rp));
    r.md.push_str("## Closed loop against open-loop replay\n\n");
    let verdict = if dc.is_nan() || dc >= 0.0 {
        format!("Verdict: the closed loop did not reduce drag (ΔD {dc:+.2} %), so the replay cannot validate it.")
    } else {
        let kept = 100.0 * dr / dc;
        if kept < 50.0 {
            format!(
                "Verdict: closed loop validated. The replay keeps {kept:.0} % of the closed-loop drag reduction (ΔD {dr:+.2} % vs {dc:+.2} %): the feedback, not the command sequence, is what works."
            )
        } else {
            format!(
                "Verdict: NOT validated. The replay keeps {kept:.0} % of the closed-loop drag reduction (ΔD {dr:+.2} % vs {dc:+.2} %): the effect is largely open-loop forcing."
            )
        }
    };
    let _ = writeln!(r.md, "{verdict}\n");
    let (Some(&kc), Some(&kr)) = (cl.members.first(), rp.members.first()) else { return };
    let panels = |k: usize| -> Vec<TracePanel> {
        let p = r.phase(compared[k].phase);
        let t: Vec<f64> = (0..p.drag_n.len()).map(|i| i as f64 / TICKS_PER_S).collect();
        let zip =
            |y: &[f64]| Series { label: String::new(), points: t.iter().copied().zip(y.iter().copied()).collect() };
        let anti: Vec<f64> = p.action.iter().map(|a| 0.5 * (a[1] - a[0])).collect();
        let mut drag = zip(&moving_mean(&p.drag_n, 60));
        drag.label = "drag, 0.6 s mean".into();
        let mut cop = zip(&p.cop_z);
        cop.label = "CoP_z".into();
        let mut cmd = zip(&anti);
        cmd.label = "antisymmetric command".into();
        let title = p.outcome.phase.name.clone();
        vec![
            TracePanel {
                title: format!("{title}: drag"),
                x_label: "t (s)".into(),
                y_label: "N".into(),
                series: vec![drag],
                shade: vec![],
            },
            TracePanel {
                title: format!("{title}: CoP_z"),
                x_label: "t (s)".into(),
                y_label: "-".into(),
                series: vec![cop],
                shade: vec![],
            },
            TracePanel {
                title: format!("{title}: command"),
                x_label: "t (s)".into(),
                y_label: "-".into(),
                series: vec![cmd],
                shade: vec![],
            },
        ]
    };
    let res = figures::closed_vs_open_png(r.path("replay.png"), &panels(kc), &panels(kr), &verdict);
    r.figure("replay.png", "Closed loop (left) against the open-loop replay of its commands (right)", res);
}

fn sweep(r: &mut Report<'_>, groups: &[Group]) {
    r.md.push_str("## ΔD and ΔP against U\n\n");
    let mut by_label: Vec<(String, Vec<&Group>)> = Vec::new();
    for g in groups {
        match by_label.iter_mut().find(|(l, _)| *l == g.label) {
            Some((_, v)) => v.push(g),
            None => by_label.push((g.label.clone(), vec![g])),
        }
    }
    let series = |pick: &dyn Fn(&Group) -> Option<react_analysis::metrics::Stat>| -> Vec<ErrorSeries> {
        by_label
            .iter()
            .map(|(l, gs)| ErrorSeries {
                label: l.clone(),
                points: gs.iter().filter_map(|g| pick(g).map(|s| (g.u_inf_mps, s.mean, s.std))).collect(),
            })
            .collect()
    };
    let panels = vec![
        ErrorPanel {
            title: "ΔD against U".into(),
            x_label: "U (m/s)".into(),
            y_label: "ΔD (%)".into(),
            series: series(&|g| g.summary.delta_drag_pct),
        },
        ErrorPanel {
            title: "ΔP against U".into(),
            x_label: "U (m/s)".into(),
            y_label: "ΔP (%)".into(),
            series: series(&|g| g.summary.delta_pressure_pct),
        },
    ];
    let res = figures::error_bars_png(r.path("re-sweep.png"), &panels, 2);
    r.figure("re-sweep.png", "ΔD and ΔP against U, mean ± std over the runs at each speed", res);
}

/// Per episode: the return and drag change of the interaction phase against the episode's
/// own baseline (the reward of LEARNING.md, recomputed from the recording).
fn learning_curve(r: &mut Report<'_>) {
    let area = r.data.rig.frontal_area_m2();
    let mut rows = Vec::new();
    let phases = &r.data.phases;
    for (i, p) in phases.iter().enumerate() {
        if p.outcome.phase.kind != PhaseKind::Interaction || i == 0 {
            continue;
        }
        let b = &phases[i - 1];
        if b.outcome.phase.kind != PhaseKind::Baseline {
            continue;
        }
        let q = 0.5 * b.rho_kgm3 * b.u_inf_mps * b.u_inf_mps;
        let base_abs_cd: Vec<f64> = finite(&b.drag_n).iter().map(|d| d.abs() / (q * f64::from(area))).collect();
        let base_drag = finite(&b.drag_n);
        if base_abs_cd.is_empty() {
            continue;
        }
        let mut reward = PowerReward::new(react_analysis::mean(&base_abs_cd), area, RewardConfig::default());
        let mut ret = 0.0;
        for k in 0..p.drag_n.len() {
            let x = RewardInput {
                drag_n: p.drag_n[k] as f32,
                flap_power_w: p.flap_power_w[k] as f32,
                u_inf_mps: p.u_inf_mps as f32,
                rho_kgm3: p.rho_kgm3 as f32,
            };
            if let Some(v) = reward.push(x) {
                ret += f64::from(v);
            }
        }
        let dd = 100.0 * (react_analysis::mean(&finite(&p.drag_n)) / react_analysis::mean(&base_drag) - 1.0);
        rows.push((p.outcome.phase.episode, p.outcome.policy_version, ret, dd));
    }
    if rows.is_empty() {
        return;
    }
    r.md.push_str("## Learning curve\n\n| episode | policy version | return | ΔD (%) |\n|---:|---:|---:|---:|\n");
    for (e, v, ret, dd) in &rows {
        let _ = writeln!(r.md, "| {e} | {v} | {ret:.3} | {dd:+.2} |");
    }
    r.md.push('\n');
    let curve = LearningCurve {
        title: format!("{}: return and drag change per episode", r.data.log.scenario),
        x_label: "episode".into(),
        y_label: "return (Σ r̃ over the interaction)".into(),
        primary: Series {
            label: "return".into(),
            points: rows.iter().map(|(e, _, ret, _)| (*e as f64, *ret)).collect(),
        },
        secondary_y_label: "ΔD (%)".into(),
        secondary: Some(Series {
            label: "ΔD".into(),
            points: rows.iter().map(|(e, _, _, dd)| (*e as f64, *dd)).collect(),
        }),
    };
    let file = format!("learning-curve-{}.png", slug(&r.data.log.scenario));
    let res = figures::learning_curve_png(r.path(&file), &curve);
    r.figure(&file, "Learning curve", res);
}
