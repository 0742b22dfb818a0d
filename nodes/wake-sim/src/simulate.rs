//! Running the model in-process for a while ([`probed`]: against a probe controller;
//! [`driven`]: against a baseline law) and summarising what a tunnel run measures.

use react_messages::aero::{cop_z, mean_base_pressure};
use react_messages::N_TAPS;

use react_messages::rig::RigGeometry;
use react_messages::SensorFrame;
use react_wake_model::model::{FlowSetting, ModalState, WakeModel};

use crate::probe::Probe;

/// Everything a calibration check needs from one run.
#[derive(Debug, Clone, Default)]
pub struct RunRecord {
    pub u: f64,
    pub cop_z: Vec<f64>,
    /// Left-half minus right-half mean Cp (the antisymmetric tap combination).
    pub antisym_cp: Vec<f64>,
    pub drag_n: Vec<f64>,
    pub base_pa: Vec<f64>,
    pub power_w: Vec<f64>,
    pub actions: Vec<[f32; 2]>,
    pub y2: f64,
    pub a2: f64,
    pub cp_mean: Vec<f64>,
    pub cp_std: Vec<f64>,
}

impl RunRecord {
    pub fn mean_drag(&self) -> f64 {
        react_analysis::mean(&self.drag_n)
    }
    pub fn mean_base(&self) -> f64 {
        react_analysis::mean(&self.base_pa)
    }
    pub fn mean_power(&self) -> f64 {
        react_analysis::mean(&self.power_w)
    }
}

/// Anything that answers a frame with an action in an in-process run. A driver may read
/// the model's modal state: only privileged reference controllers do.
pub trait Driver {
    fn act(&mut self, frame: &SensorFrame, modal: &ModalState, rig: &RigGeometry) -> [f32; 2];
}

impl Driver for Probe {
    fn act(&mut self, frame: &SensorFrame, _: &ModalState, rig: &RigGeometry) -> [f32; 2] {
        self.next(frame, rig)
    }
}

/// Runs a copy of `proto` at `flow` from `seed` for `ticks` ticks (after `warmup`
/// discarded ones) under `probe`.
pub fn probed(proto: &WakeModel, flow: FlowSetting, seed: u64, warmup: u64, ticks: u64, mut probe: Probe) -> RunRecord {
    // A replay starts with the first recorded action after the warm-up.
    let warmup_neutral = matches!(probe, Probe::Replay { .. });
    driven(proto, flow, seed, Warmup { ticks: warmup, neutral: warmup_neutral }, ticks, &mut probe)
}

/// The discarded start of a run: its length, and whether the flaps rest during it (else
/// the driver already runs, and its state carries on into the recorded ticks).
#[derive(Debug, Clone, Copy)]
pub struct Warmup {
    pub ticks: u64,
    pub neutral: bool,
}

/// [`run`] with any driver.
pub fn driven(
    proto: &WakeModel,
    flow: FlowSetting,
    seed: u64,
    warmup: Warmup,
    ticks: u64,
    driver: &mut dyn Driver,
) -> RunRecord {
    let mut m = proto.clone();
    m.set_flow(flow);
    m.reset(seed);
    let rig = m.rig().clone();
    let q = 0.5 * f64::from(flow.air.rho_kgm3) * flow.u_inf_mps.powi(2);
    let mut action = [0.0f32; 2];
    let mut frame = m.step(action);
    for _ in 0..warmup.ticks {
        if !warmup.neutral {
            action = driver.act(&frame, &m.modal(), &rig);
        }
        m.step_into(action, &mut frame);
    }
    let n = ticks as usize;
    let mut r = RunRecord { u: flow.u_inf_mps, ..Default::default() };
    r.cop_z.reserve(n);
    let (mut s1, mut s2) = (vec![0.0; N_TAPS], vec![0.0; N_TAPS]);
    let (mut y2, mut a2) = (0.0, 0.0);
    let right: Vec<bool> = rig.taps.iter().map(|t| t.z_m > 0.0).collect();
    for _ in 0..ticks {
        action = driver.act(&frame, &m.modal(), &rig);
        m.step_into(action, &mut frame);
        r.actions.push(action);
        r.cop_z.push(cop_z(&frame.pressure_pa, &rig).map(f64::from).unwrap_or(0.0));
        let (mut left_sum, mut right_sum) = (0.0, 0.0);
        for k in 0..N_TAPS {
            let cp = f64::from(frame.pressure_pa[k]) / q;
            s1[k] += cp;
            s2[k] += cp * cp;
            if right[k] {
                right_sum += cp;
            } else {
                left_sum += cp;
            }
        }
        r.antisym_cp.push((left_sum - right_sum) / (N_TAPS as f64 / 2.0));
        r.drag_n.push(f64::from(frame.drag_n));
        r.base_pa.push(mean_base_pressure(&frame.pressure_pa, &rig).map(f64::from).unwrap_or(f64::NAN));
        r.power_w.push(f64::from(frame.total_flap_power_w()));
        let md = m.modal();
        y2 += md.y2;
        a2 += md.a2;
    }
    let nf = n.max(1) as f64;
    r.y2 = y2 / nf;
    r.a2 = a2 / nf;
    r.cp_mean = s1.iter().map(|s| s / nf).collect();
    r.cp_std = s1.iter().zip(&s2).map(|(a, b)| (b / nf - (a / nf).powi(2)).max(0.0).sqrt()).collect();
    r
}
