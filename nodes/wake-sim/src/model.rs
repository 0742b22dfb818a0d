//! The wake model: states, sub-stepped SDE integration, pressure and drag synthesis.

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;
use react_messages::rig::{Air, RigGeometry};
use react_messages::{SensorFrame, N_FLAPS, N_TAPS};

use crate::params::{ParamError, WakeParams};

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
    pub v: f64,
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
    drift: f64,
    eps_raw: [f64; N_TAPS],
    // precomputed tap shapes
    phi_z: [f64; N_TAPS],
    phi_h: [f64; N_TAPS],
    psi0: [f64; N_TAPS],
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
            drift: 0.0,
            eps_raw: [0.0; N_TAPS],
            phi_z,
            phi_h,
            psi0,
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
        }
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
        let p = &self.p;
        let u = self.flow.u_inf_mps;
        let w = f64::from(self.rig.width_m);
        let no_flaps = self.flow.no_flaps;
        let mut cmd = [0.0f64; N_FLAPS];
        for i in 0..N_FLAPS {
            let a = action[i];
            if a.is_finite() {
                cmd[i] = f64::from(a).clamp(-1.0, 1.0) * p.flap_limit_rad;
            } else {
                self.rejected_actions += 1;
            }
        }
        if no_flaps {
            cmd = [0.0; N_FLAPS];
        }

        let dt_star_tick = TICK_S * u / w;
        let n_sub = (dt_star_tick / p.max_dt_star).ceil().max(1.0) as usize;
        let h = dt_star_tick / n_sub as f64;
        let h_s = TICK_S / n_sub as f64;
        let sqrt_h = h.sqrt();
        let omega_s = 2.0 * std::f64::consts::PI * p.st_shedding;
        // Position loop designed for (ω_n, ζ) at this q: J θ̈ + (c + K_t(K_d + K_e)/R) θ̇ +
        // (K_t K_p/R + k_θ + k_a q) θ = ..., with static feed-forward so a hold is exact.
        let q_now = 0.5 * f64::from(self.flow.air.rho_kgm3) * u * u;
        let wn = 2.0 * std::f64::consts::PI * p.servo_freq_hz;
        let (j, kt, ke, r, c) =
            (p.flap_inertia_kgm2, p.motor_kt, p.motor_ke, p.motor_r_ohm, p.flap_friction_nms_per_rad);
        let k_load = p.flap_spring_nm_per_rad + p.aero_hinge_m3_per_rad * q_now;
        let kp = (r / kt * (j * wn * wn - k_load)).max(0.0);
        let kd = (r / kt * (2.0 * p.servo_damping * wn * j - c) - ke).max(0.0);
        let v_supply = p.supply_voltage_v;
        let asym_gain = if no_flaps { p.no_flaps_asymmetry_gain } else { 1.0 };
        let (sig_a, sig_b, sig_v) =
            (p.sigma_a * (h / 2.0).sqrt(), (2.0 * p.rate_b * h).sqrt(), p.sigma_v * (2.0 * p.rate_v * h).sqrt());
        let (lambda, beta_a, c_ay, sigma_r, g_a, sigma_y) = (p.lambda, p.beta_a, p.c_ay, p.sigma_r, p.g_a, p.sigma_y);
        let (rate_b, rate_v, v_off) = (p.rate_b, p.rate_v, p.v_offset);
        let lag_k = h / p.lag_tau_star;

        let mut acc = ModalState::default();
        let mut us_acc = 0.0;
        let mut power = [0.0f64; N_FLAPS];
        for _ in 0..n_sub {
            // Flap servos: dimensional time (a mechanical system does not scale with U).
            if !no_flaps {
                for i in 0..N_FLAPS {
                    let (th, th_dot) = (self.theta[i], self.theta_dot[i]);
                    let v_ff = r * k_load * cmd[i] / kt;
                    let volts = (v_ff + kp * (cmd[i] - th) - kd * th_dot).clamp(-v_supply, v_supply);
                    let amps = (volts - ke * th_dot) / r;
                    let acc_i = (kt * amps - k_load * th - c * th_dot) / j;
                    self.theta_dot[i] += acc_i * h_s;
                    self.theta[i] += self.theta_dot[i] * h_s;
                    power[i] += (volts * amps).abs();
                }
            }
            // u_s > 0 inward ("clapping"), u_a = (θ_R − θ_L)/2 ("snaking").
            let u_s = 0.5 * (self.theta[0] + self.theta[1]);
            let u_a = 0.5 * (self.theta[1] - self.theta[0]);
            let u_a_rate_star = 0.5 * (self.theta_dot[1] - self.theta_dot[0]) * w / u;

            let (n1, n2, n3, n4, n5) = (
                normal(&mut self.rng),
                normal(&mut self.rng),
                normal(&mut self.rng),
                normal(&mut self.rng),
                normal(&mut self.rng),
            );
            let y = self.y;
            self.y += (lambda * (y - y * y * y) + beta_a * u_a + c_ay * self.a_re) * h + sigma_y * sqrt_h * n1;
            let (ar, ai) = (self.a_re, self.a_im);
            let a2 = ar * ar + ai * ai;
            self.a_re += (sigma_r * ar - omega_s * ai - sigma_r * a2 * ar + g_a * u_a_rate_star) * h + sig_a * n2;
            self.a_im += (sigma_r * ai + omega_s * ar - sigma_r * a2 * ai) * h + sig_a * n3;
            self.b += -rate_b * self.b * h + sig_b * n4;
            self.v += -rate_v * (self.v - v_off) * h + sig_v * n5;
            let y2 = self.y * self.y;
            self.lag_y2 += (y2 - self.lag_y2) * lag_k;

            acc.y += self.y;
            acc.y2 += y2;
            acc.a_re += self.a_re;
            acc.a_im += self.a_im;
            acc.a2 += self.a_re * self.a_re + self.a_im * self.a_im;
            acc.b += self.b;
            acc.v += self.v;
            us_acc += u_s;
        }
        let inv = 1.0 / n_sub as f64;
        let m = ModalState {
            y: acc.y * inv,
            y2: acc.y2 * inv,
            a_re: acc.a_re * inv,
            a_im: acc.a_im * inv,
            a2: acc.a2 * inv,
            b: acc.b * inv,
            v: acc.v * inv,
            cb: 0.0,
        };
        let u_s = us_acc * inv;

        // Base pressure and drag.
        let p = &self.p;
        let cb0 = if no_flaps { p.cb0_no_flaps } else { p.cb0_flaps };
        let x = u_s / p.boat_tail_opt_rad;
        let boat_tail = p.boat_tail_gain * (2.0 * x - x * x);
        let asym_cost = |y2: f64| -p.alpha_y * (y2 - p.y2_ref);
        let common = cb0 + boat_tail - p.alpha_a * (m.a2 - p.a2_ref) + p.c_b * m.b;
        let cb = common + asym_cost(m.y2);
        let cb_drag = if p.lagged_asymmetry { common + asym_cost(self.lag_y2) } else { cb };
        let rho = f64::from(self.flow.air.rho_kgm3);
        let q = 0.5 * rho * u * u;
        let area = f64::from(self.rig.frontal_area_m2());
        let cd0 = if no_flaps { p.cd0_no_flaps } else { p.cd0_flaps };
        let d0 = cd0 * q * area;
        // Slow drift: exact OU over one tick.
        let rho_drift = (-TICK_S / p.drift_tau_s).exp();
        let drift_noise = normal(&mut self.rng);
        self.drift = rho_drift * self.drift + p.drift_rel * (1.0 - rho_drift * rho_drift).sqrt() * drift_noise;
        let load_noise = normal(&mut self.rng);
        let drag = d0 * (1.0 - p.drag_base_sensitivity * (cb_drag - cb0) / cb0.abs()) * (1.0 + self.drift)
            + p.load_cell_noise_rel * d0 * load_noise;

        // Spatially correlated OU noise, one exact OU step per tick.
        let rho_eps = (-dt_star_tick / p.eps_tau_star).exp();
        let kick = (1.0 - rho_eps * rho_eps).sqrt();
        for k in 0..N_TAPS {
            let n = normal(&mut self.rng);
            self.eps_raw[k] = rho_eps * self.eps_raw[k] + kick * n;
        }
        let (g_y, g_s, g_v, eps_std, noise_pa) = (p.g_y * asym_gain, p.g_shedding, p.g_v, p.eps_std, p.sensor_noise_pa);
        for k in 0..N_TAPS {
            let row = &self.eps_chol[k * N_TAPS..k * N_TAPS + k + 1];
            let eps: f64 = row.iter().zip(&self.eps_raw[..=k]).map(|(l, e)| l * e).sum();
            // y > 0: the right half (z > 0) in stronger suction, so CoP_z > 0.
            let cp = cb * self.psi0[k] - (g_y * m.y + g_s * m.a_re) * self.phi_z[k]
                + g_v * m.v * self.phi_h[k]
                + eps_std * eps;
            let n = normal(&mut self.rng);
            out.pressure_pa[k] = (q * cp + noise_pa * n) as f32;
        }

        let mut flap_power = [0.0f32; N_FLAPS];
        let mut voltage = [0.0f32; N_FLAPS];
        for i in 0..N_FLAPS {
            flap_power[i] = (power[i] * inv) as f32;
            let vn = normal(&mut self.rng);
            voltage[i] = (p.supply_voltage_v + 0.01 * vn) as f32;
        }
        self.last = ModalState { cb, ..m };
        self.seq += 1;
        out.seq = self.seq;
        out.t_ns = self.seq * (TICK_S * 1e9) as u64;
        out.drag_n = drag as f32;
        out.flap_power_w = flap_power;
        out.flap_voltage_v = voltage;
        out.flap_angle_rad = Some([self.theta[0] as f32, self.theta[1] as f32]);
        out.u_inf_mps = u as f32;
        out.rho_kgm3 = self.flow.air.rho_kgm3;
        out.nu_m2s = self.flow.air.nu_m2s;
    }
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
