//! In-process controllers for the simulator's own benchmarks: the policy server's
//! baselines (the same code, from `react-controllers`), a linear estimator on all 64 taps,
//! and a privileged law that reads the model's hidden state. Each is a [`Driver`].

use std::collections::BTreeMap;
use std::sync::OnceLock;

use react_controllers::filters::Filter;
use react_controllers::{oppose_about, BaselineConfig, Controller, CopFeedback, FS_HZ};
use react_messages::rig::RigGeometry;
use react_messages::{SensorFrame, N_TAPS};
use react_wake_model::model::{ModalState, WakeModel};
use serde::Serialize;

use crate::probe::COP_REF;
use crate::simulate::Driver;

/// The model under test and what estimators fit to it once (lazily).
#[derive(Debug)]
pub struct Plant {
    pub model: WakeModel,
    estimator: OnceLock<[f64; N_TAPS + 1]>,
}

impl Plant {
    pub fn new(model: WakeModel) -> Self {
        Self { model, estimator: OnceLock::new() }
    }

    /// The regression of y on the taps, fitted on 10 min of the uncontrolled wake at the
    /// model's speed from a seed no benchmark uses.
    pub fn estimator(&self) -> &[f64; N_TAPS + 1] {
        self.estimator.get_or_init(|| regression_weights(&self.model, 9_999, 60_000))
    }
}

/// A controller and its parameters, as a tuning grid or a table row names it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Candidate {
    /// `proportional`, `filtered`, `loop-shaped` (CoP_z, the policy server's baselines),
    /// `estimator` (the filtered law on the 64-tap estimate of y), `privileged` (true state),
    /// `static` (open-loop symmetric offset).
    pub controller: String,
    pub params: BTreeMap<String, f64>,
}

impl Candidate {
    pub fn new(controller: &str, params: &[(&str, f64)]) -> Self {
        Self { controller: controller.into(), params: params.iter().map(|(k, v)| ((*k).into(), *v)).collect() }
    }

    /// `gain=20 offset=0.2`, for tables.
    pub fn describe(&self) -> String {
        let p: Vec<String> = self.params.iter().map(|(k, v)| format!("{k}={}", fmt_param(*v))).collect();
        format!("{} {}", self.controller, p.join(" ")).trim().to_string()
    }

    fn param(&self, key: &str, default: f64) -> f64 {
        self.params.get(key).copied().unwrap_or(default)
    }

    /// The driver for this candidate on the plant's rig.
    pub fn driver(&self, plant: &Plant) -> Result<Box<dyn Driver + Send>, String> {
        let rig = plant.model.rig().clone();
        let cfg = BaselineConfig::default();
        Ok(match self.controller.as_str() {
            "proportional" => Box::new(Baseline(CopFeedback::proportional(rig, &cfg.proportional, &self.params)?)),
            "filtered" => Box::new(Baseline(CopFeedback::filtered(rig, &cfg.filtered, &self.params)?)),
            "loop-shaped" => Box::new(Baseline(CopFeedback::loop_shaped(rig, &cfg.loop_shaped, &self.params)?)),
            "estimator" => Box::new(TapEstimator::new(plant, self)?),
            "privileged" => Box::new(Privileged::from(self)),
            "static" => Box::new(StaticOffset(self.param("offset", 0.0))),
            other => return Err(format!("unknown controller {other:?}")),
        })
    }
}

fn fmt_param(v: f64) -> String {
    if v == v.round() && v.abs() < 1e6 {
        format!("{v:.0}")
    } else {
        format!("{v:.3}")
    }
}

/// A policy-server baseline; a frame without a centre of pressure gets neutral, as the
/// actuator bridge would give after a missing command.
struct Baseline(CopFeedback);

impl Driver for Baseline {
    fn act(&mut self, frame: &SensorFrame, _: &ModalState, _: &RigGeometry) -> [f32; 2] {
        self.0.act(frame).unwrap_or([0.0; 2])
    }
}

/// Both flaps at one symmetric deflection, no feedback.
struct StaticOffset(f64);

impl Driver for StaticOffset {
    fn act(&mut self, _: &SensorFrame, _: &ModalState, _: &RigGeometry) -> [f32; 2] {
        let o = self.0.clamp(-1.0, 1.0) as f32;
        [o, o]
    }
}

/// Linear estimator-based control on all taps: the regression of y on the 64 pressures
/// gives ŷ, then the filtered baseline's structure (Butterworth low-pass, gain, offset) on
/// ŷ·COP_REF, so that it differs from `filtered` only in what it measures.
#[derive(Debug)]
pub struct TapEstimator {
    weights: [f64; N_TAPS + 1],
    filter: Filter,
    gain: f64,
    offset: f64,
}

impl TapEstimator {
    fn new(plant: &Plant, c: &Candidate) -> Result<Self, String> {
        let order = c.param("order", 2.0);
        if order.fract() != 0.0 || !(1.0..=8.0).contains(&order) {
            return Err(format!("estimator: order must be an integer 1 to 8, got {order}"));
        }
        let filter = Filter::butterworth_lowpass(order as usize, c.param("corner_hz", 2.0), FS_HZ)
            .map_err(|e| format!("estimator: {e}"))?;
        Ok(Self { weights: *plant.estimator(), filter, gain: c.param("gain", 10.0), offset: c.param("offset", 0.0) })
    }
}

impl Driver for TapEstimator {
    fn act(&mut self, frame: &SensorFrame, _: &ModalState, _: &RigGeometry) -> [f32; 2] {
        let y_hat = estimate_y(&self.weights, frame);
        if !y_hat.is_finite() {
            return [0.0; 2];
        }
        oppose_about(self.gain, self.filter.process(y_hat * COP_REF), self.offset)
    }
}

/// Weights of the least-squares regression of the hidden y on the 64 Cp values (and an
/// intercept, the last element), fitted on an uncontrolled run of `model` from `seed`:
/// the best static linear estimate of the asymmetry the tap field allows (a lab fits the
/// same map to its tap data against POD coefficients).
pub fn regression_weights(model: &WakeModel, seed: u64, ticks: u64) -> [f64; N_TAPS + 1] {
    regression_weights_of(model, seed, ticks, |m| m.y)
}

/// [`regression_weights`] for any hidden quantity.
pub fn regression_weights_of(
    model: &WakeModel,
    seed: u64,
    ticks: u64,
    hidden: impl Fn(&ModalState) -> f64,
) -> [f64; N_TAPS + 1] {
    const N: usize = N_TAPS + 1;
    let mut m = model.clone();
    m.reset(seed);
    let u = m.flow().u_inf_mps;
    let q = 0.5 * f64::from(m.flow().air.rho_kgm3) * u * u;
    let mut gram = vec![0.0; N * N];
    let mut rhs = vec![0.0; N];
    let mut x = [0.0; N];
    x[N_TAPS] = 1.0;
    for _ in 0..ticks {
        let f = m.step([0.0; 2]);
        for (xk, p) in x.iter_mut().zip(&f.pressure_pa) {
            *xk = f64::from(*p) / q;
        }
        let y = hidden(&m.modal());
        for i in 0..N {
            rhs[i] += x[i] * y;
            for j in 0..=i {
                gram[i * N + j] += x[i] * x[j];
            }
        }
    }
    for i in 0..N {
        for j in 0..i {
            gram[j * N + i] = gram[i * N + j];
        }
    }
    let ridge = 1e-9 * (0..N).map(|i| gram[i * N + i]).sum::<f64>();
    (0..N).for_each(|i| gram[i * N + i] += ridge);
    solve(&mut gram, &mut rhs, N);
    let mut w = [0.0; N];
    w.copy_from_slice(&rhs);
    w
}

/// The estimate from one frame with [`regression_weights`] (or `_of`).
pub fn estimate_y(w: &[f64; N_TAPS + 1], frame: &SensorFrame) -> f64 {
    let q = 0.5 * f64::from(frame.rho_kgm3) * f64::from(frame.u_inf_mps).powi(2);
    w[N_TAPS] + w.iter().zip(&frame.pressure_pa).map(|(w, p)| w * f64::from(*p) / q).sum::<f64>()
}

fn solve(a: &mut [f64], b: &mut [f64], n: usize) {
    for col in 0..n {
        let piv = (col..n).max_by(|i, j| a[i * n + col].abs().total_cmp(&a[j * n + col].abs())).unwrap_or(col);
        for k in 0..n {
            a.swap(col * n + k, piv * n + k);
        }
        b.swap(col, piv);
        let d = a[col * n + col];
        if d.abs() < 1e-300 {
            continue;
        }
        for row in 0..n {
            if row != col {
                let f = a[row * n + col] / d;
                for k in 0..n {
                    a[row * n + k] -= f * a[col * n + k];
                }
                b[row] -= f * b[col];
            }
        }
    }
    for i in 0..n {
        let d = a[i * n + i];
        b[i] = if d.abs() < 1e-300 { 0.0 } else { b[i] / d };
    }
}

/// The privileged reference: a law of the model's true states, not of measurements.
/// Antisymmetric `u = k_y·y + k_f·f_a/θ_max` (f_a the bubble's lagged forcing), saturated
/// as `sat·tanh(u/sat)`; symmetric `offset + sym_near·max(0, 1 − y²) + sym_follow·|anti|`
/// (inward when the wake is near symmetric, as the paper's policy does; with `sym_follow`
/// 1 and no offset, only the flap that pushes moves: the paper's |θ_sym| ≈ |θ_anti| at
/// large asymmetry, and what inward-only flaps allow). Tuned by direct search.
#[derive(Debug, Clone)]
pub struct Privileged {
    k_y: f64,
    k_f: f64,
    sat: f64,
    offset: f64,
    sym_near: f64,
    sym_follow: f64,
}

impl From<&Candidate> for Privileged {
    fn from(c: &Candidate) -> Self {
        Self {
            k_y: c.param("k_y", 0.5),
            k_f: c.param("k_f", 0.0),
            sat: c.param("sat", 1.0).abs().max(1e-3),
            offset: c.param("offset", 0.0),
            sym_near: c.param("sym_near", 0.0),
            sym_follow: c.param("sym_follow", 0.0),
        }
    }
}

impl Driver for Privileged {
    fn act(&mut self, _: &SensorFrame, m: &ModalState, _: &RigGeometry) -> [f32; 2] {
        let u = self.k_y * m.y + self.k_f * m.forcing_a / 15f64.to_radians();
        let anti = self.sat * (u / self.sat).tanh();
        let sym = self.offset + self.sym_near * (1.0 - m.y * m.y).max(0.0) + self.sym_follow * anti.abs();
        oppose_about(1.0, anti, sym)
    }
}
