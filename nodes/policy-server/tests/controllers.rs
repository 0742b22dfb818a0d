//! Controllers on the simulator and on synthetic frames: sign convention, DC behaviour of
//! the filtered baselines, exact replay, parameter errors. No bus.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;

use react_messages::rig::RigGeometry;
use react_messages::{aero, SensorFrame};
use react_policy_server::controllers::*;
use react_wake_model::WakeModel;

fn rig() -> RigGeometry {
    RigGeometry::default()
}

/// A base in suction with its pressure centre at `+z` by `skew`.
fn skewed_frame(skew: f32) -> SensorFrame {
    let mut f = SensorFrame::zeroed(1, 0, 15.0, 1.225, 1.5e-5);
    let r = rig();
    for (p, t) in f.pressure_pa.iter_mut().zip(&r.taps) {
        *p = -40.0 * (1.0 + skew * t.z_m / r.width_m);
    }
    f
}

#[test]
fn a_positive_asymmetry_gets_the_opposing_antisymmetric_command() {
    let f = skewed_frame(0.5);
    let cop = aero::cop_z(&f.pressure_pa, &rig()).unwrap();
    assert!(cop > 0.0);
    let mut p =
        CopFeedback::proportional(rig(), &ProportionalConfig { gain: 10.0, offset: 0.0 }, &BTreeMap::new()).unwrap();
    let a = p.act(&f).unwrap();
    assert!((a[0] - 10.0 * cop).abs() < 1e-5 && a[1] == -a[0], "{a:?} for CoP_z {cop}");
    // Saturates instead of exceeding the range.
    let mut big =
        CopFeedback::proportional(rig(), &ProportionalConfig { gain: 1e4, offset: 0.0 }, &BTreeMap::new()).unwrap();
    assert_eq!(big.act(&f).unwrap(), [1.0, -1.0]);
}

/// Mean |CoP_z| (the wake's asymmetry) over 300 s of the simulator at 15 m/s under `c`.
fn mean_asymmetry(c: &mut dyn Controller) -> f64 {
    let mut m = WakeModel::paper(11);
    let r = rig();
    let mut a = [0.0f32; 2];
    let mut s = 0.0;
    let ticks = 30_000;
    for _ in 0..ticks {
        let f = m.step(a);
        s += f64::from(aero::cop_z(&f.pressure_pa, &r).unwrap_or(0.0)).abs();
        a = c.act(&f).unwrap_or([0.0; 2]);
    }
    s / ticks as f64
}

#[test]
fn on_the_simulator_the_command_opposes_the_asymmetry() {
    // Same seed, same noise: opposing feedback shrinks |CoP_z|, the reversed sign grows it.
    let p =
        |gain| CopFeedback::proportional(rig(), &ProportionalConfig { gain, offset: 0.0 }, &BTreeMap::new()).unwrap();
    let opposing = mean_asymmetry(&mut p(30.0));
    let neutral = mean_asymmetry(&mut Neutral);
    let reinforcing = mean_asymmetry(&mut p(-30.0));
    assert!(
        opposing < 0.9 * neutral && neutral < reinforcing,
        "mean |CoP_z|: opposing {opposing:.5}, neutral {neutral:.5}, reinforcing {reinforcing:.5}"
    );
}

#[test]
fn filtered_baselines_reach_the_proportional_command_at_dc() {
    let f = skewed_frame(0.3);
    let none = BTreeMap::new();
    let mut p = CopFeedback::proportional(rig(), &ProportionalConfig { gain: 5.0, offset: 0.0 }, &none).unwrap();
    let target = p.act(&f).unwrap();
    let mut lp =
        CopFeedback::filtered(rig(), &FilteredConfig { gain: 5.0, corner_hz: 2.0, order: 3, offset: 0.0 }, &none)
            .unwrap();
    let mut ls = CopFeedback::loop_shaped(rig(), &LoopShapedConfig { gain: 5.0, ..Default::default() }, &none).unwrap();
    let first = lp.act(&f).unwrap();
    assert!(first[0].abs() < target[0].abs() * 0.2, "a low-pass does not jump: {first:?}");
    for _ in 0..2000 {
        lp.act(&f).unwrap();
        ls.act(&f).unwrap();
    }
    for a in [lp.act(&f).unwrap(), ls.act(&f).unwrap()] {
        assert!((a[0] - target[0]).abs() < 1e-4 && (a[1] - target[1]).abs() < 1e-4, "{a:?} vs {target:?}");
    }
    // Reset clears the filter state.
    lp.reset();
    assert_eq!(lp.act(&f).unwrap(), first);
}

#[test]
fn mode_parameters_override_the_config_and_unknown_ones_are_refused() {
    let f = skewed_frame(0.3);
    let mut params = BTreeMap::new();
    params.insert("gain".to_string(), 2.0);
    let mut a = CopFeedback::proportional(rig(), &ProportionalConfig { gain: 50.0, offset: 0.0 }, &params).unwrap();
    let mut b =
        CopFeedback::proportional(rig(), &ProportionalConfig { gain: 2.0, offset: 0.0 }, &BTreeMap::new()).unwrap();
    assert_eq!(a.act(&f).unwrap(), b.act(&f).unwrap());
    params.insert("gian".to_string(), 1.0);
    let e = CopFeedback::proportional(rig(), &ProportionalConfig::default(), &params).unwrap_err();
    assert!(e.contains("gian"), "{e}");
    let mut bad = BTreeMap::new();
    bad.insert("corner_hz".to_string(), 80.0);
    let e = CopFeedback::filtered(rig(), &FilteredConfig::default(), &bad).unwrap_err();
    assert!(e.contains("corner_hz"), "{e}");
    let mut lead = BTreeMap::new();
    lead.insert("zero1_hz".to_string(), 1.0);
    lead.insert("pole1_hz".to_string(), 4.0);
    lead.insert("pole2_hz".to_string(), 20.0);
    assert!(CopFeedback::loop_shaped(rig(), &LoopShapedConfig::default(), &lead).is_ok());
    lead.insert("zero2_hz".to_string(), 2.0);
    lead.insert("zero3_hz".to_string(), 3.0);
    let e = CopFeedback::loop_shaped(rig(), &LoopShapedConfig::default(), &lead).unwrap_err();
    assert!(e.contains("zeros"), "{e}");
}

#[test]
fn no_centre_of_pressure_is_an_error_not_a_command() {
    let mut f = skewed_frame(0.0);
    f.pressure_pa[3] = f32::NAN;
    let mut p = CopFeedback::proportional(rig(), &ProportionalConfig::default(), &BTreeMap::new()).unwrap();
    assert_eq!(p.act(&f), Err(ControlError::NoCop));
}

#[test]
fn replay_reproduces_the_recorded_sequence_exactly_then_rests() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cmds.csv");
    let seq: Vec<[f32; 2]> =
        (0..500).map(|i| [(i as f32 * 0.1).sin() * 0.7, (i as f32 * 0.013).cos() * -0.4]).collect();
    write_replay(&path, 1000, &seq).unwrap();
    let loaded = load_replay(&path).unwrap();
    assert_eq!(loaded, seq, "bit-exact through the file");
    let mut r = Replay::new(loaded, false);
    // Regardless of the state: feed very different frames.
    let out: Vec<[f32; 2]> = (0..500).map(|i| r.act(&skewed_frame(i as f32 * 0.01 - 2.0)).unwrap()).collect();
    assert_eq!(out, seq);
    assert_eq!(r.act(&skewed_frame(0.0)).unwrap(), [0.0, 0.0], "neutral after the end");
    r.reset();
    assert_eq!(r.act(&skewed_frame(0.0)).unwrap(), seq[0]);
}

#[test]
fn bad_replay_files_name_the_line() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.csv");
    for (text, line, needle) in [
        ("tick,left,right\n0,0.1,0.2\n2,0.1,0.2\n", 3, "does not follow"),
        ("0,0.1\n", 1, "3 columns"),
        ("0,0.1,NaN\n", 1, "finite"),
        ("0,0.1,1.5\n", 1, "[-1, 1]"),
        ("# nothing\n", 0, "no commands"),
    ] {
        std::fs::write(&p, text).unwrap();
        let e = load_replay(&p).unwrap_err();
        assert_eq!(e.line, line, "{text:?}: {e}");
        assert!(e.to_string().contains(needle), "{e}");
    }
    assert!(load_replay(std::path::Path::new("/nonexistent.csv")).unwrap_err().to_string().contains("cannot read"));
}
