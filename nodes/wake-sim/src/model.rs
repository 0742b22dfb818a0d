//! The wake model: states, sub-stepped SDE integration, pressure and drag synthesis.

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;
use react_messages::rig::{Air, RigGeometry};
use react_messages::{SensorFrame, N_FLAPS, N_TAPS};

use crate::params::{ModelVersion, ParamError, WakeParams};
use crate::v2;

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

    /// Step sizes and servo gains for this tick's speed.
    fn tick_constants(&self) -> TickConstants {
        let p = &self.p;
        let u = self.flow.u_inf_mps;
        let w = f64::from(self.rig.width_m);
        let dt_star = TICK_S * u / w;
        let n_sub = (dt_star / p.max_dt_star).ceil().max(1.0) as usize;
        let q = 0.5 * f64::from(self.flow.air.rho_kgm3) * u * u;
        // Position loop designed for (ω_n, ζ) at this q: J θ̈ + (c + K_t(K_d + K_e)/R) θ̇ +
        // (K_t K_p/R + k_θ + k_a q) θ = ..., with static feed-forward so a hold is exact.
        let wn = 2.0 * std::f64::consts::PI * p.servo_freq_hz;
        let (j, kt, ke, r, c) =
            (p.flap_inertia_kgm2, p.motor_kt, p.motor_ke, p.motor_r_ohm, p.flap_friction_nms_per_rad);
        let k_load = p.flap_spring_nm_per_rad + p.aero_hinge_m3_per_rad * q;
        let authority = if p.model == ModelVersion::V2 && p.v2.boundary_layer_authority {
            v2::authority_factor(
                u,
                f64::from(self.rig.body_length_m),
                f64::from(self.rig.flap_chord_m),
                f64::from(self.flow.air.nu_m2s),
            )
        } else {
            1.0
        };
        let h = dt_star / n_sub as f64;
        TickConstants {
            dt_star,
            n_sub,
            h,
            h_s: TICK_S / n_sub as f64,
            w_over_u: w / u,
            q,
            k_load,
            kp: (r / kt * (j * wn * wn - k_load)).max(0.0),
            kd: (r / kt * (2.0 * p.servo_damping * wn * j - c) - ke).max(0.0),
            inv_r: 1.0 / r,
            inv_j: 1.0 / j,
            authority,
            sig_y: p.sigma_y * h.sqrt(),
            sig_a: p.sigma_a * (h / 2.0).sqrt(),
            sig_b: (2.0 * p.rate_b * h).sqrt(),
            sig_v: p.sigma_v * (2.0 * p.rate_v * h).sqrt(),
            omega_s: 2.0 * std::f64::consts::PI * p.st_shedding,
        }
    }

    /// One servo sub-step of both flaps (dimensional time); returns the electrical power.
    #[inline]
    fn servo_substep(&mut self, cmd: &[f64; N_FLAPS], t: &TickConstants) -> [f64; N_FLAPS] {
        let p = &self.p;
        let (kt, ke, r, c) = (p.motor_kt, p.motor_ke, p.motor_r_ohm, p.flap_friction_nms_per_rad);
        let v_supply = p.supply_voltage_v;
        let mut power = [0.0; N_FLAPS];
        for i in 0..N_FLAPS {
            let (th, th_dot) = (self.theta[i], self.theta_dot[i]);
            let v_ff = r * t.k_load * cmd[i] / kt;
            let volts = (v_ff + t.kp * (cmd[i] - th) - t.kd * th_dot).clamp(-v_supply, v_supply);
            let amps = (volts - ke * th_dot) * t.inv_r;
            let acc_i = (kt * amps - t.k_load * th - c * th_dot) * t.inv_j;
            self.theta_dot[i] += acc_i * t.h_s;
            self.theta[i] += self.theta_dot[i] * t.h_s;
            power[i] = (volts * amps).abs();
        }
        power
    }

    /// Integrates the modal states over one tick; returns their tick averages and the
    /// summed flap power of the sub-steps.
    fn integrate_tick(&mut self, cmd: &[f64; N_FLAPS], t: &TickConstants) -> (ModalState, [f64; N_FLAPS]) {
        let mut acc = ModalState::default();
        let mut power = [0.0f64; N_FLAPS];
        let v2 = self.p.model == ModelVersion::V2;
        for _ in 0..t.n_sub {
            if !self.flow.no_flaps {
                let pw = self.servo_substep(cmd, t);
                power[0] += pw[0];
                power[1] += pw[1];
            }
            if v2 {
                self.modal_substep_v2(t);
            } else {
                self.modal_substep_v1(t);
            }
            let y2 = self.y * self.y;
            self.lag_y2 += (y2 - self.lag_y2) * t.h / self.p.lag_tau_star;
            acc.y += self.y;
            acc.y2 += y2;
            acc.a_re += self.a_re;
            acc.a_im += self.a_im;
            acc.a2 += self.a_re * self.a_re + self.a_im * self.a_im;
            acc.b += self.b;
            acc.b2 += self.b * self.b;
            acc.v += self.v;
            acc.u_s += 0.5 * (self.theta[0] + self.theta[1]);
        }
        let inv = 1.0 / t.n_sub as f64;
        let m = ModalState {
            y: acc.y * inv,
            y2: acc.y2 * inv,
            a_re: acc.a_re * inv,
            a_im: acc.a_im * inv,
            a2: acc.a2 * inv,
            b: acc.b * inv,
            b2: acc.b2 * inv,
            v: acc.v * inv,
            u_s: acc.u_s * inv,
            forcing_a: self.forcing[0],
            forcing_s: self.forcing[1],
            cb: 0.0,
        };
        (m, power)
    }

    /// v1 (SIMULATOR.md): instantaneous flap authority, additive flap-rate pumping of A.
    #[inline]
    fn modal_substep_v1(&mut self, t: &TickConstants) {
        let p = &self.p;
        let (h, omega_s, sig_a) = (t.h, t.omega_s, t.sig_a);
        let u_a = 0.5 * (self.theta[1] - self.theta[0]);
        let u_a_rate_star = 0.5 * (self.theta_dot[1] - self.theta_dot[0]) * t.w_over_u;
        let n = normals5(&mut self.rng);
        let y = self.y;
        self.y += (p.lambda * (y - y * y * y) + p.beta_a * u_a + p.c_ay * self.a_re) * h + t.sig_y * n[0];
        let (ar, ai) = (self.a_re, self.a_im);
        let a2 = ar * ar + ai * ai;
        self.a_re += (p.sigma_r * ar - omega_s * ai - p.sigma_r * a2 * ar + p.g_a * u_a_rate_star) * h + sig_a * n[1];
        self.a_im += (p.sigma_r * ai + omega_s * ar - p.sigma_r * a2 * ai) * h + sig_a * n[2];
        self.b += -p.rate_b * self.b * h + t.sig_b * n[3];
        self.v += -p.rate_v * (self.v - p.v_offset) * h + t.sig_v * n[4];
    }

    /// v2: saturating, Re-dependent flap authority through the lagged bubble forcing,
    /// wells shrunk by symmetric deflection, shedding growth tied to the asymmetry, pumping
    /// of b by the symmetric flap rate (see [`crate::v2`]).
    #[inline]
    fn modal_substep_v2(&mut self, t: &TickConstants) {
        let p = &self.p;
        let q2 = &p.v2;
        let (h, omega_s, sig_a) = (t.h, t.omega_s, t.sig_a);
        let sat = q2.inward_saturation_rad;
        let (mut e, mut e_rate) = ([0.0; N_FLAPS], [0.0; N_FLAPS]);
        for i in 0..N_FLAPS {
            let th = self.theta[i];
            // v2::effective_deflection and its slope, with one tanh.
            let (eff, slope) = if th > 0.0 {
                let tn = (th / sat).tanh();
                (sat * tn, 1.0 - tn * tn)
            } else {
                (th, 1.0)
            };
            e[i] = t.authority * eff;
            e_rate[i] = t.authority * slope * self.theta_dot[i] * t.w_over_u;
        }
        let (e_a, e_s) = (0.5 * (e[1] - e[0]), 0.5 * (e[0] + e[1]));
        let (e_a_rate, e_s_rate) = (0.5 * (e_rate[1] - e_rate[0]), 0.5 * (e_rate[0] + e_rate[1]));
        let k_lag = h / q2.bubble_lag_star;
        self.forcing[0] += (e_a - self.forcing[0]) * k_lag;
        self.forcing[1] += (e_s - self.forcing[1]) * k_lag;
        let well = 1.0 - q2.well_shrink * self.forcing[1] / p.boat_tail_opt_rad;

        let n = normals5(&mut self.rng);
        let y = self.y;
        self.y +=
            (p.lambda * (well * y - y * y * y) + p.beta_a * self.forcing[0] + p.c_ay * self.a_re) * h + t.sig_y * n[0];
        let growth = p.sigma_r * (1.0 + q2.shedding_asymmetry_coupling * (y * y - 1.0));
        let (ar, ai) = (self.a_re, self.a_im);
        let a2 = ar * ar + ai * ai;
        self.a_re += (growth * ar - omega_s * ai - p.sigma_r * a2 * ar + p.g_a * e_a_rate) * h + sig_a * n[1];
        self.a_im += (growth * ai + omega_s * ar - p.sigma_r * a2 * ai) * h + sig_a * n[2];
        self.b += (-p.rate_b * self.b + q2.g_b * e_s_rate) * h + t.sig_b * n[3];
        self.v += -p.rate_v * (self.v - p.v_offset) * h + t.sig_v * n[4];
    }

    /// Mean base-pressure coefficient of the tick and the load cell's drag, N.
    fn base_and_drag(&mut self, m: &ModalState, t: &TickConstants) -> (f64, f64) {
        let p = &self.p;
        let no_flaps = self.flow.no_flaps;
        let cb0 = if no_flaps { p.cb0_no_flaps } else { p.cb0_flaps };
        let (common, y2_term) = match p.model {
            ModelVersion::V1 => {
                let x = m.u_s / p.boat_tail_opt_rad;
                let boat_tail = p.boat_tail_gain * (2.0 * x - x * x);
                (cb0 + boat_tail - p.alpha_a * (m.a2 - p.a2_ref) + p.c_b * m.b, p.y2_ref)
            }
            ModelVersion::V2 => {
                let q2 = &p.v2;
                let x = m.u_s / p.boat_tail_opt_rad;
                let boat_tail = q2.boat_tail_gain * (2.0 * x - x * x);
                let sym = if no_flaps { q2.cb_sym_no_flaps } else { q2.cb_sym_flaps };
                (sym + boat_tail - p.alpha_a * m.a2 - q2.alpha_b * (m.b2 - 1.0) + p.c_b * m.b, 0.0)
            }
        };
        let cb = common - p.alpha_y * (m.y2 - y2_term);
        let cb_drag = if p.lagged_asymmetry { common - p.alpha_y * (self.lag_y2 - y2_term) } else { cb };
        let area = f64::from(self.rig.frontal_area_m2());
        let cd0 = if no_flaps { p.cd0_no_flaps } else { p.cd0_flaps };
        let d0 = cd0 * t.q * area;
        // Slow drift: exact OU over one tick.
        let rho_drift = (-TICK_S / p.drift_tau_s).exp();
        let drift_noise = normal(&mut self.rng);
        self.drift = rho_drift * self.drift + p.drift_rel * (1.0 - rho_drift * rho_drift).sqrt() * drift_noise;
        let load_noise = normal(&mut self.rng);
        let drag = d0 * (1.0 - p.drag_base_sensitivity * (cb_drag - cb0) / cb0.abs()) * (1.0 + self.drift)
            + p.load_cell_noise_rel * d0 * load_noise;
        (cb, drag)
    }

    /// The 64 tap pressures, Pa: modal shapes, correlated OU noise, scanner noise.
    fn synthesize_taps(&mut self, m: &ModalState, cb: f64, t: &TickConstants, out: &mut SensorFrame) {
        let (q, dt_star) = (t.q, t.dt_star);
        let p = &self.p;
        let rho_eps = (-dt_star / p.eps_tau_star).exp();
        let kick = (1.0 - rho_eps * rho_eps).sqrt();
        for k in 0..N_TAPS {
            let n = normal(&mut self.rng);
            self.eps_raw[k] = rho_eps * self.eps_raw[k] + kick * n;
        }
        let asym_gain = if self.flow.no_flaps { p.no_flaps_asymmetry_gain } else { 1.0 };
        let (g_y, g_s, g_v, eps_std, noise_pa) = (p.g_y * asym_gain, p.g_shedding, p.g_v, p.eps_std, p.sensor_noise_pa);
        // v1: shedding on the asymmetry's shape, no pumping shape (phi_a = phi_z, psi_b = 0).
        let pump = if p.model == ModelVersion::V2 { p.c_b * m.b } else { 0.0 };
        for k in 0..N_TAPS {
            let row = &self.eps_chol[k * N_TAPS..k * N_TAPS + k + 1];
            let eps = dot(row, &self.eps_raw[..=k]);
            // y > 0: the right half (z > 0) in stronger suction, so CoP_z > 0.
            let cp = cb * self.psi0[k] - g_y * m.y * self.phi_z[k] - g_s * m.a_re * self.shapes.shedding[k]
                + g_v * m.v * self.phi_h[k]
                + pump * self.shapes.pumping[k]
                + eps_std * eps;
            let n = normal(&mut self.rng);
            out.pressure_pa[k] = (q * cp + noise_pa * n) as f32;
        }
    }
}

/// Per-tick constants of the integration.
#[derive(Debug, Clone, Copy)]
struct TickConstants {
    dt_star: f64,
    n_sub: usize,
    h: f64,
    h_s: f64,
    w_over_u: f64,
    q: f64,
    k_load: f64,
    kp: f64,
    kd: f64,
    /// 1/R and 1/J: the servo sub-step multiplies (two divisions on its dependency chain
    /// were a visible part of a 36 m/s tick).
    inv_r: f64,
    inv_j: f64,
    /// Flap authority relative to 15 m/s (v2 boundary layer; 1 otherwise).
    authority: f64,
    /// Per-sub-step noise amplitudes of y, A, b, v and the shedding frequency.
    sig_y: f64,
    sig_a: f64,
    sig_b: f64,
    sig_v: f64,
    omega_s: f64,
}

/// Tap shapes that differ between the models.
#[derive(Debug, Clone)]
pub struct TapShapes {
    /// Shedding (Re A): φ_z in v1, edge- and top-weighted in v2 (same projection on φ_z).
    pub shedding: [f64; N_TAPS],
    /// Pumping b beyond the uniform part: zero in v1, centre minus edge in v2.
    pub pumping: [f64; N_TAPS],
}

impl TapShapes {
    fn new(p: &WakeParams, phi_z: &[f64; N_TAPS], phi_h: &[f64; N_TAPS]) -> Self {
        let mut shedding = *phi_z;
        let mut pumping = [0.0; N_TAPS];
        if p.model == ModelVersion::V2 {
            let q2 = &p.v2;
            for k in 0..N_TAPS {
                shedding[k] = phi_z[k]
                    * phi_z[k].abs().powf(q2.shedding_edge_exponent)
                    * (1.0 + q2.shedding_upper_weight * phi_h[k]);
            }
            // Same least-squares projection on φ_z as v1's shape, so G_A keeps its meaning.
            let num: f64 = shedding.iter().zip(phi_z).map(|(a, z)| a * z).sum();
            let den: f64 = phi_z.iter().map(|z| z * z).sum();
            let scale = if num.abs() > 1e-12 { den / num } else { 1.0 };
            shedding.iter_mut().for_each(|s| *s *= scale);
            if q2.pumping_shape {
                for k in 0..N_TAPS {
                    pumping[k] = 1.0 - (phi_z[k].powi(2) + phi_h[k].powi(2));
                }
                let mean = pumping.iter().sum::<f64>() / N_TAPS as f64;
                pumping.iter_mut().for_each(|v| *v -= mean);
            }
        }
        Self { shedding, pumping }
    }
}

#[inline]
fn normals5(rng: &mut Xoshiro256PlusPlus) -> [f64; 5] {
    [normal(rng), normal(rng), normal(rng), normal(rng), normal(rng)]
}

/// Dot product with eight independent partial sums, which the compiler keeps in vector
/// registers: one running sum is a chain of dependent adds, and the tap field's 2 080
/// multiply-adds per tick were most of a tick's time.
#[inline]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let (chunks_a, chunks_b) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f64 = chunks_a.remainder().iter().zip(chunks_b.remainder()).map(|(x, y)| x * y).sum();
    let mut acc = [0.0f64; 8];
    for (x, y) in chunks_a.zip(chunks_b) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f64>() + tail
}

#[inline]
fn normal(rng: &mut Xoshiro256PlusPlus) -> f64 {
    StandardNormal.sample(rng)
}

/// Cholesky factor of exp(−d²/2ℓ²) over the taps (with a small nugget for definiteness).
fn spatial_cholesky(rig: &RigGeometry, length_m: f64) -> Vec<f64> {
    let n = N_TAPS;
    let mut c = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            let dz = f64::from(rig.taps[i].z_m - rig.taps[j].z_m);
            let dh = f64::from(rig.taps[i].h_m - rig.taps[j].h_m);
            c[i * n + j] = (-(dz * dz + dh * dh) / (2.0 * length_m * length_m)).exp();
        }
        c[i * n + i] += 1e-3;
    }
    let mut l = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..=i {
            let s: f64 = (0..j).map(|k| l[i * n + k] * l[j * n + k]).sum();
            if i == j {
                l[i * n + i] = (c[i * n + i] - s).max(1e-12).sqrt();
            } else {
                l[i * n + j] = (c[i * n + j] - s) / l[j * n + j];
            }
        }
    }
    // Normalise rows so every tap's ε has unit variance (the nugget added a little).
    for i in 0..n {
        let norm: f64 = (0..=i).map(|k| l[i * n + k] * l[i * n + k]).sum::<f64>().sqrt();
        for k in 0..=i {
            l[i * n + k] /= norm;
        }
    }
    l
}
