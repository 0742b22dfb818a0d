//! The v2 mechanisms one at a time (each test fails when its mechanism is switched off),
//! and every v2 target at 6, 15 and 36 m/s, seeded.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use react_wake_model::v2::effective_deflection;
use react_wake_model::{FlowSetting, ModelVersion, WakeModel, WakeParams};
use react_wake_sim::calibrate::{calibrate, CalibrateOptions};
use react_wake_sim::probe::Probe;
use react_wake_sim::simulate::probed;

fn model(p: WakeParams) -> WakeModel {
    WakeModel::new(p, Default::default(), FlowSetting::default(), 1).unwrap()
}

fn flow(u: f64) -> FlowSetting {
    FlowSetting { u_inf_mps: u, ..Default::default() }
}

/// The bubble follows a flap step with its lag: it reaches 1 − 1/e of the step about τ_f
/// convective times after the flap itself does.
#[test]
fn the_bubble_forcing_lags_a_flap_step_by_its_time_constant() {
    let p = WakeParams::v2();
    let tau = p.v2.bubble_lag_star;
    let mut m = model(p);
    let tick_star = 0.01 * 15.0 / 0.216;
    // Left 6° outward (linear), right 6° inward (saturating): the effective u_a.
    let six = 0.4 * 15f64.to_radians();
    let target = 0.5 * (six + effective_deflection(six, 10f64.to_radians()));
    let e63 = 1.0 - (-1.0f64).exp();
    let (mut flap, mut bubble) = (None, None);
    for i in 1..2_000u32 {
        let f = m.step([-0.4, 0.4]);
        let t = f64::from(i) * tick_star;
        if flap.is_none() && f64::from(f.flap_angle_rad.unwrap()[1]) >= e63 * six {
            flap = Some(t);
        }
        if bubble.is_none() && m.modal().forcing_a >= e63 * target * 0.999 {
            bubble = Some(t);
        }
    }
    let lag = bubble.expect("the forcing follows the flaps") - flap.expect("the flap moves");
    assert!((lag - tau).abs() < 0.25 * tau, "the bubble lags the flap by {lag:.2} W/U, τ_f = {tau}");
}

/// A constant inward symmetric deflection shrinks the wells: the asymmetry energy falls.
#[test]
fn symmetric_inward_deflection_weakens_the_bistability() {
    let m = model(WakeParams::v2());
    let rest = probed(&m, flow(15.0), 3, 2_000, 30_000, Probe::Neutral);
    let inward = probed(&m, flow(15.0), 3, 2_000, 30_000, Probe::Static { sym: 0.67, anti: 0.0 });
    assert!(inward.y2 < 0.85 * rest.y2, "⟨y²⟩ {} inward vs {} at rest", inward.y2, rest.y2);
    // v1 has no such mechanism (its boat tail only changes the level).
    let v1 = model(WakeParams::default());
    let (r1, i1) = (
        probed(&v1, flow(15.0), 3, 2_000, 30_000, Probe::Neutral),
        probed(&v1, flow(15.0), 3, 2_000, 30_000, Probe::Static { sym: 0.67, anti: 0.0 }),
    );
    assert!((i1.y2 / r1.y2 - 1.0).abs() < 0.1, "v1: {} vs {}", i1.y2, r1.y2);
}

/// Clapping the flaps (±13.5°) at the shedding frequency pumps the bubble mode b in v2.
#[test]
fn symmetric_flap_motion_pumps_the_bubble() {
    let b2 = |p: WakeParams| {
        let mut m = model(p);
        let mut acc = 0.0;
        let n = 30_000;
        for i in 0..n {
            let t_star = f64::from(i) * 0.01 * 15.0 / 0.216;
            let a = (0.9 * (2.0 * std::f64::consts::PI * 0.1 * t_star).sin()) as f32;
            m.step([a, a]);
            acc += m.modal().b2;
        }
        acc / f64::from(n)
    };
    let pumped = b2(WakeParams::v2());
    let unpumped = b2(WakeParams {
        v2: react_wake_model::params::V2Params { g_b: 0.0, ..Default::default() },
        ..WakeParams::v2()
    });
    assert!(pumped > 1.1 * unpumped, "⟨b²⟩ {pumped} pumped vs {unpumped}");
}

/// Inward deflection beyond the boat-tail optimum buys little more forcing; outward stays
/// linear.
#[test]
fn inward_authority_saturates_and_outward_does_not() {
    let forcing = |action: [f32; 2]| {
        let mut m = model(WakeParams::v2());
        for _ in 0..1_000 {
            m.step(action);
        }
        m.modal().forcing_s
    };
    let (half, full) = (forcing([0.5, 0.5]), forcing([1.0, 1.0]));
    let (half_out, full_out) = (forcing([-0.5, -0.5]), forcing([-1.0, -1.0]));
    assert!(full < 1.6 * half, "inward 15° {full} vs 7.5° {half}");
    assert!((full_out / half_out - 2.0).abs() < 0.05, "outward {full_out} vs {half_out}");
}

/// The same flap moves the wake more at 36 m/s than at 6 m/s (thinner boundary layer).
#[test]
fn flap_authority_depends_on_the_speed() {
    let forcing = |u: f64| {
        let mut m = WakeModel::new(WakeParams::v2(), Default::default(), flow(u), 1).unwrap();
        for _ in 0..3_000 {
            m.step([-0.3, 0.3]);
        }
        m.modal().forcing_a
    };
    let (f6, f36) = (forcing(6.0), forcing(36.0));
    assert!(f36 / f6 > 1.05 && f36 / f6 < 1.12, "authority 36/6 m/s: {}", f36 / f6);
}

#[test]
fn the_model_is_chosen_by_name_and_bad_v2_coefficients_name_the_field() {
    let p: WakeParams = serde_json::from_str(r#"{"model": "v2", "v2": {"bubble_lag_star": 4.0}}"#).unwrap();
    assert_eq!(p.model, ModelVersion::V2);
    assert_eq!(p.v2.bubble_lag_star, 4.0);
    assert!(serde_json::from_str::<WakeParams>(r#"{"model": "v3"}"#).is_err());
    assert!(serde_json::from_str::<WakeParams>(r#"{"v2": {"bubble_lag": 4.0}}"#).is_err(), "unknown key refused");
    let bad = WakeParams {
        v2: react_wake_model::params::V2Params { well_shrink: f64::NAN, ..Default::default() },
        ..WakeParams::v2()
    };
    let e = WakeModel::new(bad, Default::default(), FlowSetting::default(), 1).unwrap_err();
    assert_eq!(e.field, "v2.well_shrink");
}

#[test]
fn v2_never_integrates_non_finite_actions() {
    let mut m = model(WakeParams::v2());
    for i in 0..2_000 {
        let a = if i % 2 == 0 { [f32::NAN, f32::INFINITY] } else { [0.9, -0.9] };
        let f = m.step(a);
        assert!(f.pressure_pa.iter().all(|p| p.is_finite()) && f.drag_n.is_finite());
    }
    assert_eq!(m.rejected_actions(), 2_000);
}

/// Every v2 target at 6, 15 and 36 m/s, seeded: what `react-wake-sim calibrate --model v2`
/// prints.
#[test]
fn every_v2_target_holds_at_6_15_and_36_mps() {
    let checks = calibrate(&WakeParams::v2(), &CalibrateOptions::default()).unwrap();
    let groups: std::collections::BTreeSet<&str> = checks.iter().map(|c| c.group).collect();
    for g in [
        "switching",
        "taps-beat-cop",
        "symmetrising-suppresses-shedding",
        "static-symmetric-optimum",
        "holding-power-vs-u",
    ] {
        assert!(groups.contains(g), "check {g} measured");
    }
    let failed: Vec<String> = checks
        .iter()
        .filter(|c| !c.pass)
        .map(|c| format!("{} / {} at {:?} m/s: {} (expected {})", c.group, c.target, c.u_mps, c.value, c.expected))
        .collect();
    assert!(failed.is_empty(), "failed targets:\n{}", failed.join("\n"));
}

/// Inward-only flaps (`v2.inward_only`): an outward command leaves a flap at rest while
/// the other deflects inward; without the option the same command moves it outward.
#[test]
fn inward_only_flaps_rest_on_an_outward_command() {
    let angles = |inward_only: bool| {
        let mut p = WakeParams::v2();
        p.v2.inward_only = inward_only;
        let mut m = model(p);
        let mut last = [0.0f32; 2];
        for _ in 0..300 {
            last = m.step([-0.6, 0.6]).flap_angle_rad.unwrap();
        }
        last.map(f32::to_degrees)
    };
    let [out, inward] = angles(true);
    assert!(out.abs() < 0.05, "the outward-commanded flap rests: {out}°");
    assert!((inward - 9.0).abs() < 0.3, "the other goes 0.6 × 15° inward: {inward}°");
    let [free, _] = angles(false);
    assert!((free + 9.0).abs() < 0.3, "without the option it goes outward: {free}°");
}
