//! `react-learner evaluate`: policies and tuned baselines on the same seeds, in-process.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;

use react_learner::evaluate::{evaluate, markdown, EvaluateOptions};
use react_wake_model::ModelVersion;

fn options(dir: &std::path::Path) -> EvaluateOptions {
    let ck = dir.join("policy.safetensors");
    react_policy_server::policy::init_checkpoint("small", 3, 0, &ck).unwrap();
    let tuned = dir.join("tuned.toml");
    std::fs::write(
        &tuned,
        "[params.filtered]\ngain = 20.0\ncorner_hz = 4.0\noffset = 0.4\n\n[in_process.static]\ncontroller = \"static\"\noffset = 0.5\n",
    )
    .unwrap();
    EvaluateOptions {
        policies: vec![("init".into(), ck)],
        baselines: Some(tuned),
        model: ModelVersion::V1,
        speeds: vec![15.0, 36.0],
        seconds: 3.0,
        repeats: 2,
        seed: 111,
        threads: 2,
    }
}

#[test]
fn every_controller_runs_at_every_speed_on_the_same_seeds() {
    let dir = tempfile::tempdir().unwrap();
    let o = options(dir.path());
    let e = evaluate(&o).unwrap();
    assert_eq!(e.rows.len(), 2 * 3, "speeds × (policy + two baselines)");
    for r in &e.rows {
        assert_eq!(r.summary.n, 2, "{}", r.role);
        let dd = r.summary.delta_drag_pct.unwrap();
        assert!(dd.mean.is_finite() && dd.n == 2, "{}: {dd:?}", r.role);
        assert!(r.state_action.is_some(), "{}", r.role);
    }
    let at = |role: &str, u: f64| e.rows.iter().find(|r| r.role == role && r.u_mps == u).unwrap();
    // The baselines run with the file's parameters.
    let st = at("static", 15.0).actuation;
    assert!((st.sym_mean.unwrap().mean - 0.5).abs() < 1e-6 && st.anti_std.unwrap().mean == 0.0, "{st:?}");
    let f = at("filtered", 15.0).actuation;
    assert!((f.sym_mean.unwrap().mean - 0.4).abs() < 0.15, "offset 0.4 about which it feeds back: {f:?}");
    assert!(f.anti_cop_corr.unwrap().mean > 0.3, "opposition feedback on CoP_z: {f:?}");
    // The policy ran every tick.
    let p = at("init", 36.0);
    assert_eq!(p.neutral_ticks, 0);
    assert_eq!(p.source, o.policies[0].1.display().to_string());
    // Same seeds, same numbers: the evaluation is reproducible.
    let again = evaluate(&o).unwrap();
    for (a, b) in e.rows.iter().zip(&again.rows) {
        assert_eq!(a.summary, b.summary, "{} at {}", a.role, a.u_mps);
    }
    let md = markdown(&e);
    assert!(md.contains("### U = 15 m/s") && md.contains("### U = 36 m/s") && md.contains("| init |"), "{md}");
}

#[test]
fn a_bad_checkpoint_or_option_is_named_before_anything_runs() {
    let dir = tempfile::tempdir().unwrap();
    let mut o = options(dir.path());
    o.policies.push(("missing".into(), PathBuf::from("/nonexistent/policy.safetensors")));
    let e = evaluate(&o).unwrap_err().to_string();
    assert!(e.contains("--policy missing=/nonexistent/policy.safetensors"), "{e}");
    let mut o = options(dir.path());
    o.speeds = vec![0.0];
    assert!(evaluate(&o).unwrap_err().to_string().contains("--speeds"));
    let mut o = options(dir.path());
    o.seconds = 0.5;
    assert!(evaluate(&o).unwrap_err().to_string().contains("--seconds"));
    o.seconds = 3.0;
    o.baselines = Some(dir.path().join("none.toml"));
    assert!(evaluate(&o).unwrap_err().to_string().contains("none.toml"));
}
