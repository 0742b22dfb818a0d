//! The wake model: its states and the tick (`step`); the sub-stepped SDE integration is
//! in `dynamics`, the pressure and drag synthesis in `output`.

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;
use react_messages::rig::{Air, RigGeometry};
use react_messages::{SensorFrame, N_FLAPS, N_TAPS};

use crate::params::{ModelVersion, ParamError, WakeParams};

mod dynamics;
mod output;

use output::{spatial_cholesky, TapShapes};

/// Operating point of the simulated tunnel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlowSetting {
    pub u_inf_mps: f64,
    pub air: Air,
    /// The body without its flaps: actions are ignored, levels are the no-flap ones.
    pub no_flaps: bool,
}

impl Default for FlowSetting {
    fn default() -> Self {
        Self { u_inf_mps: 15.0, air: Air::default(), no_flaps: false }
    }
}

/// Tick-averaged modal state, for diagnostics, PIV and calibration (not on the wire).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ModalState {
    pub y: f64,
    pub y2: f64,
    pub a_re: f64,
    pub a_im: f64,
    pub a2: f64,
    pub b: f64,
    pub b2: f64,
    pub v: f64,
    /// Symmetric flap angle (θ_L + θ_R)/2, rad.
    pub u_s: f64,
    /// The bubble's lagged flap forcing (antisymmetric, symmetric) at the end of the tick,
    /// rad of effective deflection (v2; zero in v1).
    pub forcing_a: f64,
    pub forcing_s: f64,
    /// Mean base-pressure coefficient C̄b of the tick.
    pub cb: f64,
}

/// Tick period of the clock source, s.
pub const TICK_S: f64 = 0.01;

/// The simulator: `step(action)` advances one 10 ms tick and returns its frame.
#[derive(Debug, Clone)]
pub struct WakeModel {
    p: WakeParams,
    rig: RigGeometry,
    flow: FlowSetting,
    seed: u64,
    rng: Xoshiro256PlusPlus,
    seq: u64,
    // states
    y: f64,
    a_re: f64,
    a_im: f64,
    b: f64,
    v: f64,
    theta: [f64; N_FLAPS],
    theta_dot: [f64; N_FLAPS],
    lag_y2: f64,
    /// v2 bubble forcing states f_a, f_s.
    forcing: [f64; 2],
    drift: f64,
    eps_raw: [f64; N_TAPS],
    // precomputed tap shapes
    phi_z: [f64; N_TAPS],
    phi_h: [f64; N_TAPS],
    psi0: [f64; N_TAPS],
    shapes: TapShapes,
    /// Lower-triangular Cholesky factor of the spatial correlation of ε, row-major.
    eps_chol: Vec<f64>,
    last: ModalState,
    /// Non-finite actions replaced by neutral (the model never integrates NaN).
    rejected_actions: u64,
}

impl WakeModel {
    pub fn new(p: WakeParams, rig: RigGeometry, flow: FlowSetting, seed: u64) -> Result<Self, ParamError> {
        p.validate()?;
        if !(flow.u_inf_mps.is_finite() && flow.u_inf_mps > 0.0) {
            return Err(ParamError { field: "u_inf_mps", problem: format!("must be > 0, got {}", flow.u_inf_mps) });
        }
        let rig = rig.validated().map_err(|e| ParamError { field: "rig", problem: e.to_string() })?;
        let (w, h) = (f64::from(rig.width_m), f64::from(rig.height_m));
        let mut phi_z = [0.0; N_TAPS];
        let mut phi_h = [0.0; N_TAPS];
        let mut psi0 = [0.0; N_TAPS];
        for (k, t) in rig.taps.iter().enumerate() {
            phi_z[k] = 2.0 * f64::from(t.z_m) / w;
            phi_h[k] = 2.0 * f64::from(t.h_m) / h;
            psi0[k] = 1.0 - p.psi_edge * (phi_z[k].powi(2) + phi_h[k].powi(2)) / 2.0;
        }
        let mean_psi = psi0.iter().sum::<f64>() / N_TAPS as f64;
        psi0.iter_mut().for_each(|v| *v /= mean_psi);
        let eps_chol = spatial_cholesky(&rig, p.eps_length_w * w);
        let shapes = TapShapes::new(&p, &phi_z, &phi_h);
        let mut m = Self {
            rng: Xoshiro256PlusPlus::seed_from_u64(seed),
            p,
            rig,
            flow,
            seed,
            seq: 0,
            y: 1.0,
            a_re: 1.0,
            a_im: 0.0,
            b: 0.0,
            v: 0.0,
            theta: [0.0; N_FLAPS],
            theta_dot: [0.0; N_FLAPS],
            lag_y2: 0.868,
            forcing: [0.0; 2],
            drift: 0.0,
            eps_raw: [0.0; N_TAPS],
            phi_z,
            phi_h,
            psi0,
            shapes,
            eps_chol,
            last: ModalState::default(),
            rejected_actions: 0,
        };
        m.reset(seed);
        Ok(m)
    }

    /// The paper's body at 15 m/s with flaps.
    pub fn paper(seed: u64) -> Self {
        #[allow(clippy::expect_used)]
        Self::new(WakeParams::default(), RigGeometry::default(), FlowSetting::default(), seed)
            .expect("defaults are valid")
    }

    /// Re-initialises every state from `seed` (random well, random shedding phase).
    pub fn reset(&mut self, seed: u64) {
        self.seed = seed;
        self.rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        self.seq = 0;
        let well = if normal(&mut self.rng) >= 0.0 { 1.0 } else { -1.0 };
        self.y = well;
        let phase = normal(&mut self.rng) * std::f64::consts::PI;
        self.a_re = phase.cos();
        self.a_im = phase.sin();
        self.b = normal(&mut self.rng);
        self.v = self.p.v_offset + self.p.sigma_v * normal(&mut self.rng);
        self.theta = [0.0; N_FLAPS];
        self.theta_dot = [0.0; N_FLAPS];
        self.lag_y2 = self.p.y2_ref;
        self.forcing = [0.0; 2];
        self.drift = self.p.drift_rel * normal(&mut self.rng);
        for k in 0..N_TAPS {
            self.eps_raw[k] = normal(&mut self.rng);
        }
    }

    pub fn params(&self) -> &WakeParams {
        &self.p
    }
    pub fn rig(&self) -> &RigGeometry {
        &self.rig
    }
    pub fn flow(&self) -> FlowSetting {
        self.flow
    }
    pub fn seed(&self) -> u64 {
        self.seed
    }
    pub fn seq(&self) -> u64 {
        self.seq
    }
    /// The modal state averaged over the last tick.
    pub fn modal(&self) -> ModalState {
        self.last
    }
    /// Continues the tick count from `seq` (a reset within a run keeps seq increasing).
    pub fn set_seq(&mut self, seq: u64) {
        self.seq = seq;
    }
    pub fn rejected_actions(&self) -> u64 {
        self.rejected_actions
    }
    /// Current flap angles, rad.
    pub fn flap_angles(&self) -> [f64; N_FLAPS] {
        self.theta
    }

    /// Changes the freestream speed (the state carries over, as in a tunnel).
    pub fn set_speed(&mut self, u_inf_mps: f64) -> Result<(), ParamError> {
        if !(u_inf_mps.is_finite() && u_inf_mps > 0.0) {
            return Err(ParamError { field: "u_inf_mps", problem: format!("must be > 0, got {u_inf_mps}") });
        }
        self.flow.u_inf_mps = u_inf_mps;
        Ok(())
    }

    /// Sets speed, air and flaps at once (`u_inf_mps` must be finite and > 0; a bad one is
    /// ignored, as `FlowSetting` values come from validated configs).
    pub fn set_flow(&mut self, flow: FlowSetting) {
        if self.set_speed(flow.u_inf_mps).is_ok() {
            self.flow.air = flow.air;
        }
        self.set_no_flaps(flow.no_flaps);
    }

    pub fn set_no_flaps(&mut self, no_flaps: bool) {
        self.flow.no_flaps = no_flaps;
        if no_flaps {
            self.theta = [0.0; N_FLAPS];
            self.theta_dot = [0.0; N_FLAPS];
            self.forcing = [0.0; 2];
        }
    }

    /// The model's tap shapes, for estimators allowed to know them: mean ψ0, asymmetry
    /// φ_z, shedding, vertical φ_h, pumping (all zero in v1).
    pub fn tap_basis(&self) -> Vec<[f64; N_TAPS]> {
        vec![self.psi0, self.phi_z, self.shapes.shedding, self.phi_h, self.shapes.pumping]
    }

    /// Advances one tick with `action` (normalised, left/right, in [-1, 1]) applied during
    /// it, and returns the tick's frame. `t_ns` is rig time (seq × 10 ms); nodes restamp
    /// it with their clock. Non-finite actions are replaced by neutral and counted.
    pub fn step(&mut self, action: [f32; N_FLAPS]) -> SensorFrame {
        let mut frame = SensorFrame::zeroed(0, 0, 0.0, 0.0, 0.0);
        self.step_into(action, &mut frame);
        frame
    }

    /// [`WakeModel::step`] writing into an existing frame (no allocation per tick).
    pub fn step_into(&mut self, action: [f32; N_FLAPS], out: &mut SensorFrame) {
        let cmd = self.command(action);
        let tick = self.tick_constants();
        let (m, power) = self.integrate_tick(&cmd, &tick);
        let (cb, drag) = self.base_and_drag(&m, &tick);
        self.synthesize_taps(&m, cb, &tick, out);
        let inv = 1.0 / tick.n_sub as f64;
        for (i, p) in power.iter().enumerate() {
            out.flap_power_w[i] = (p * inv) as f32;
            let vn = normal(&mut self.rng);
            out.flap_voltage_v[i] = (self.p.supply_voltage_v + 0.01 * vn) as f32;
        }
        self.last = ModalState { cb, ..m };
        self.seq += 1;
        out.seq = self.seq;
        out.t_ns = self.seq * (TICK_S * 1e9) as u64;
        out.drag_n = drag as f32;
        out.flap_angle_rad = Some([self.theta[0] as f32, self.theta[1] as f32]);
        out.u_inf_mps = self.flow.u_inf_mps as f32;
        out.rho_kgm3 = self.flow.air.rho_kgm3;
        out.nu_m2s = self.flow.air.nu_m2s;
    }

    /// The flap angles commanded for this tick, rad (non-finite values neutral, counted).
    fn command(&mut self, action: [f32; N_FLAPS]) -> [f64; N_FLAPS] {
        let mut cmd = [0.0f64; N_FLAPS];
        for i in 0..N_FLAPS {
            let a = action[i];
            if a.is_finite() {
                cmd[i] = f64::from(a).clamp(-1.0, 1.0) * self.p.flap_limit_rad;
            } else {
                self.rejected_actions += 1;
            }
        }
        if self.flow.no_flaps {
            cmd = [0.0; N_FLAPS];
        }
        if self.p.model == ModelVersion::V2 && self.p.v2.inward_only {
            cmd = cmd.map(|c| c.max(0.0));
        }
        cmd
    }
}

#[inline]
fn normals5(rng: &mut Xoshiro256PlusPlus) -> [f64; 5] {
    [normal(rng), normal(rng), normal(rng), normal(rng), normal(rng)]
}

#[inline]
fn normal(rng: &mut Xoshiro256PlusPlus) -> f64 {
    StandardNormal.sample(rng)
}
