//! The headroom study end to end at a smoke budget, and the tuning grid read from the
//! repository's tune-baselines scenario (the one grid the bus and the study share).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::path::Path;

use react_wake_model::{FlowSetting, WakeModel, WakeParams};
use react_wake_sim::bench_controllers::Plant;
use react_wake_sim::calibrate::headroom_checks;
use react_wake_sim::headroom::{grids_from_scenario, study, Grids, HeadroomOptions, Objective};

/// `(controller, [(parameter, values)])` as the scenario's `[grid.*]` tables give them.
type GridSpec<'a> = [(&'a str, &'a [(&'a str, &'a [f64])])];

fn grid(pairs: &GridSpec<'_>) -> Grids {
    pairs
        .iter()
        .map(|(c, params)| {
            let p: BTreeMap<String, Vec<f64>> = params.iter().map(|(k, v)| ((*k).to_string(), v.to_vec())).collect();
            ((*c).to_string(), p)
        })
        .collect()
}

#[test]
fn a_small_study_tunes_every_row_and_feedback_beats_its_replay() {
    let model = WakeModel::new(WakeParams::v2(), Default::default(), FlowSetting::default(), 1).unwrap();
    let plant = Plant::new(model);
    let o = HeadroomOptions {
        tune_repeats: 1,
        tune_seconds: 30.0,
        eval_repeats: 2,
        eval_seconds: 90.0,
        search_evaluations: 14,
        objective: Objective::Drag,
        ..Default::default()
    };
    let grids = grid(&[
        ("proportional", &[("gain", &[2.5, 10.0]), ("offset", &[0.0, 0.4])]),
        ("filtered", &[("gain", &[20.0]), ("corner_hz", &[4.0]), ("offset", &[0.0, 0.4])]),
        ("loop-shaped", &[("gain", &[20.0]), ("zero1_hz", &[4.0]), ("pole1_hz", &[1.0]), ("offset", &[0.4])]),
    ]);
    let h = study(&plant, &o, &grids).unwrap();
    let roles: Vec<&str> = h.rows.iter().map(|r| r.role.as_str()).collect();
    for role in ["proportional", "filtered", "loop-shaped", "static", "estimator", "privileged", "privileged-replay"] {
        let row = h.row(role).unwrap_or_else(|| panic!("no {role} row in {roles:?}"));
        assert_eq!(row.runs.len(), 2, "{role}: one run per evaluation seed");
    }
    // The tuned filtered baseline uses the offset its grid offered when it pays.
    let filtered = h.row("filtered").unwrap();
    assert_eq!(filtered.candidate.params["offset"], 0.4, "{:?}", filtered.candidate);
    let closed = h.row("privileged").unwrap().dd().0;
    let replay = h.row("privileged-replay").unwrap().dd().0;
    assert!(closed > 1.0 && replay < 0.5 * closed, "privileged {closed} %, its replay {replay} %");
    let checks = headroom_checks(&h);
    let groups: Vec<&str> = checks.iter().map(|c| c.group).collect();
    for g in ["ordering", "power-share", "headroom", "replay"] {
        assert!(groups.contains(&g), "{g} in {groups:?}");
    }
    assert!(checks.iter().all(|c| c.value.is_finite()), "{checks:?}");
}

#[test]
fn the_study_searches_the_tune_baselines_grid_with_offsets() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let grids = grids_from_scenario(&root.join("scenarios/tune-baselines.toml")).unwrap();
    for c in ["proportional", "filtered", "loop-shaped"] {
        let offsets = &grids[c]["offset"];
        assert!(offsets.len() >= 3 && offsets.contains(&0.0), "{c}: {offsets:?}");
    }
    let e = grids_from_scenario(&root.join("scenarios/paired-benchmark.toml")).unwrap_err();
    assert!(e.contains("paired-benchmark.toml") && e.contains("grid"), "{e}");
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[grid.filtered]\ngain = []\n").unwrap();
    let e = grids_from_scenario(&bad).unwrap_err();
    assert!(e.contains("grid.filtered.gain"), "{e}");
}
