//! The model's contract: determinism, robustness, scaling, and every SIMULATOR.md target.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use react_wake_model::{FlowSetting, WakeModel, WakeParams};
use react_wake_sim::calibrate::{calibrate, CalibrateOptions};

#[test]
fn same_seed_same_frames_other_seed_other_frames() {
    let run = |seed| {
        let mut m = WakeModel::paper(seed);
        (0..500).map(|i| m.step([0.1 * (i % 3) as f32, -0.2]).pressure_pa[7]).collect::<Vec<_>>()
    };
    assert_eq!(run(3), run(3));
    assert_ne!(run(3), run(4));
}

#[test]
fn non_finite_actions_never_reach_the_state() {
    let mut m = WakeModel::paper(1);
    for i in 0..2_000 {
        let a = match i % 4 {
            0 => [f32::NAN, 0.5],
            1 => [f32::INFINITY, f32::NEG_INFINITY],
            2 => [7.0, -9.0],
            _ => [0.2, -0.2],
        };
        let f = m.step(a);
        assert!(f.pressure_pa.iter().all(|p| p.is_finite()) && f.drag_n.is_finite());
        let th = f.flap_angle_rad.unwrap();
        assert!(th.iter().all(|t| t.is_finite() && t.abs() <= 15f32.to_radians() * 1.1), "{th:?}");
    }
    assert_eq!(m.rejected_actions(), 1500, "three non-finite values every four ticks, counted per value");
}

#[test]
fn pressures_and_drag_scale_with_q_and_frames_carry_the_flow() {
    let mean_drag = |u: f64| {
        let mut m = WakeModel::new(
            WakeParams::default(),
            Default::default(),
            FlowSetting { u_inf_mps: u, ..Default::default() },
            5,
        )
        .unwrap();
        let f = m.step([0.0; 2]);
        assert_eq!(f.u_inf_mps, u as f32);
        assert_eq!(f.seq, 1);
        (0..20_000).map(|_| f64::from(m.step([0.0; 2]).drag_n)).sum::<f64>() / 20_000.0
    };
    let (d15, d30) = (mean_drag(15.0), mean_drag(30.0));
    assert!((d30 / d15 - 4.0).abs() < 0.1, "drag ∝ U²: {d15} {d30}");
}

#[test]
fn invalid_parameters_name_the_field() {
    let p = WakeParams { lambda: -1.0, ..Default::default() };
    let e = WakeModel::new(p, Default::default(), FlowSetting::default(), 1).unwrap_err();
    assert_eq!(e.field, "lambda");
    let e = WakeModel::new(
        WakeParams::default(),
        Default::default(),
        FlowSetting { u_inf_mps: 0.0, ..Default::default() },
        1,
    )
    .unwrap_err();
    assert_eq!(e.field, "u_inf_mps");
}

/// Every acceptance target of SIMULATOR.md at 6, 15 and 36 m/s, seeded: the same
/// statistics `react-wake-sim calibrate` prints (20 min of rig time per speed).
#[test]
fn every_simulator_target_holds_at_6_15_and_36_mps() {
    let checks = calibrate(&WakeParams::default(), &CalibrateOptions::default()).unwrap();
    assert!(checks.len() >= 30, "all targets measured");
    let failed: Vec<String> = checks
        .iter()
        .filter(|c| !c.pass)
        .map(|c| format!("{} at {:?} m/s: {} (expected {})", c.target, c.u_mps, c.value, c.expected))
        .collect();
    assert!(failed.is_empty(), "failed targets:\n{}", failed.join("\n"));
}

#[test]
fn the_readme_figure_renders() {
    let dir = std::env::temp_dir().join(format!("react-fig-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("fig.png");
    react_wake_sim::figure::plot(&WakeParams::v2(), out.to_str().unwrap(), &[6.0, 36.0], 120.0, 1).unwrap();
    let bytes = std::fs::read(&out).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
    assert!(bytes.len() > 20_000, "a real figure: {} bytes", bytes.len());
    let shapes = dir.join("shapes.png");
    react_wake_sim::figure::tap_shapes(shapes.to_str().unwrap()).unwrap();
    let bytes = std::fs::read(&shapes).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
    assert!(bytes.len() > 10_000, "a real figure: {} bytes", bytes.len());
    std::fs::remove_dir_all(&dir).ok();
}
