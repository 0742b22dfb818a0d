//! A headroom study's files: the tuning grids of a scenario, `tuned.toml` (written by the
//! study, read by the bus scenarios and `react-learner evaluate`) and the Markdown table.

use std::collections::BTreeMap;

use super::Headroom;
use crate::bench_controllers::Candidate;

/// Tuning grids, `controller → parameter → values`, as a scenario's `[grid.*]` tables.
pub type Grids = BTreeMap<String, BTreeMap<String, Vec<f64>>>;

/// The `[grid.*]` tables of a scenario file (the tune-baselines scenario is the one
/// grid: the bus and the in-process study search the same candidates).
pub fn grids_from_scenario(path: &std::path::Path) -> Result<Grids, String> {
    #[derive(serde::Deserialize)]
    struct Tune {
        #[serde(default)]
        grid: Grids,
    }
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let t: Tune = toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    if t.grid.is_empty() {
        return Err(format!("{}: no [grid.<controller>] tables", path.display()));
    }
    for (c, g) in &t.grid {
        if let Some((k, _)) = g.iter().find(|(_, v)| v.is_empty() || v.iter().any(|x| !x.is_finite())) {
            return Err(format!("{}: grid.{c}.{k}: list finite values", path.display()));
        }
    }
    Ok(t.grid)
}

/// Controllers the policy server runs, which a bus scenario's `baselines_file` may name.
const BUS_CONTROLLERS: [&str; 3] = ["proportional", "filtered", "loop-shaped"];

/// The tuned rows as a `tuned.toml`: the policy server's baselines under `[params.<c>]`
/// (what a scenario's `baselines_file` reads), the in-process-only rows (static offset,
/// estimator, privileged law) under `[in_process.<role>]`, each with its controller.
pub fn tuned_toml(h: &Headroom) -> Result<String, String> {
    let mut params = toml::Table::new();
    let mut in_process = toml::Table::new();
    for row in h.rows.iter().filter(|r| r.role != "privileged-replay") {
        let mut t: toml::Table =
            row.candidate.params.iter().map(|(k, v)| (k.clone(), toml::Value::Float(*v))).collect();
        if BUS_CONTROLLERS.contains(&row.role.as_str()) && row.role == row.candidate.controller {
            params.insert(row.role.clone(), toml::Value::Table(t));
        } else {
            t.insert("controller".into(), toml::Value::String(row.candidate.controller.clone()));
            in_process.insert(row.role.clone(), toml::Value::Table(t));
        }
    }
    let mut doc = toml::Table::new();
    doc.insert("params".into(), toml::Value::Table(params));
    doc.insert("in_process".into(), toml::Value::Table(in_process));
    let body = toml::to_string(&doc).map_err(|e| format!("tuned.toml: {e}"))?;
    Ok(format!(
        "# Tuned by `react-wake-sim headroom` ({:?} objective, {} × {} s per candidate at {} m/s, seeds {}..).\n{body}",
        h.options.objective, h.options.tune_repeats, h.options.tune_seconds, h.options.u_mps, h.options.seed
    ))
}

/// The rows of a [`tuned_toml`] file as (role, candidate), `[params]` first.
pub fn candidates_from_tuned(text: &str) -> Result<Vec<(String, Candidate)>, String> {
    #[derive(serde::Deserialize)]
    struct Tuned {
        #[serde(default)]
        params: BTreeMap<String, BTreeMap<String, f64>>,
        #[serde(default)]
        in_process: BTreeMap<String, BTreeMap<String, toml::Value>>,
    }
    let t: Tuned = toml::from_str(text).map_err(|e| e.to_string())?;
    let mut out: Vec<(String, Candidate)> =
        t.params.into_iter().map(|(c, p)| (c.clone(), Candidate { controller: c, params: p })).collect();
    for (role, table) in t.in_process {
        let mut controller = None;
        let mut params = BTreeMap::new();
        for (k, v) in table {
            match (k.as_str(), v) {
                ("controller", toml::Value::String(c)) => controller = Some(c),
                (_, toml::Value::Float(x)) => drop(params.insert(k, x)),
                (_, toml::Value::Integer(x)) => drop(params.insert(k, x as f64)),
                (_, other) => return Err(format!("in_process.{role}.{k}: expected a number, got {other}")),
            }
        }
        let controller = controller.ok_or_else(|| format!("in_process.{role}: no `controller`"))?;
        out.push((role, Candidate { controller, params }));
    }
    if out.is_empty() {
        return Err("no [params.<controller>] or [in_process.<role>] tables".into());
    }
    Ok(out)
}

/// The table as Markdown (mean ± std over the evaluation seeds).
pub fn markdown(h: &Headroom) -> String {
    let mut s = String::from(
        "| role | controller | n | St_max | ΔD (%) | ΔP (%) | P_act/P_saved (%) | E_net (J/10 min) |\n|---|---|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in &h.rows {
        let pm = |(m, sd): (f64, f64), d: usize| format!("{m:.d$} ± {sd:.d$}");
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.role,
            r.candidate.describe(),
            r.runs.len(),
            pm(r.stat(|p| p.st_max), 3),
            pm(r.dd(), 2),
            pm(r.stat(|p| p.dp), 2),
            pm(r.power_share(), 1),
            pm(r.e_net(), 1),
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::headroom::{HeadroomOptions, Row};

    /// Every tuned row comes back from its tuned.toml with its controller and parameters;
    /// a bus scenario reads the policy server's baselines from the same file.
    #[test]
    fn tuned_toml_round_trips_every_row() {
        let row =
            |role: &str, c: Candidate| Row { role: role.into(), candidate: c, tuned_score: 1.0, runs: Vec::new() };
        let h = Headroom {
            options: HeadroomOptions::default(),
            rows: vec![
                row("filtered", Candidate::new("filtered", &[("gain", 20.0), ("corner_hz", 4.0), ("offset", 0.4)])),
                row("static", Candidate::new("static", &[("offset", 0.6)])),
                row("estimator", Candidate::new("estimator", &[("gain", 10.0)])),
                row("privileged-replay", Candidate::new("replay", &[])),
            ],
        };
        let text = tuned_toml(&h).unwrap();
        let back = candidates_from_tuned(&text).unwrap();
        assert_eq!(back.len(), 3, "the replay row is not a controller: {text}");
        for r in h.rows.iter().take(3) {
            let (_, c) = back.iter().find(|(role, _)| *role == r.role).unwrap();
            assert_eq!(c, &r.candidate, "{}", r.role);
        }
        let bus: toml::Table = toml::from_str(&text).unwrap();
        let params = bus["params"].as_table().unwrap();
        assert_eq!(params.keys().collect::<Vec<_>>(), vec!["filtered"], "only the policy server's laws: {text}");
        assert!(candidates_from_tuned("[in_process.x]\ngain = 1.0\n").unwrap_err().contains("no `controller`"));
        assert!(candidates_from_tuned("").is_err());
    }
}
