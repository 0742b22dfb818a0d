//! One tick's integration: step sizes and servo gains at the tick's speed, the servo
//! sub-steps and the modal SDEs of v1 and v2.

use react_messages::N_FLAPS;

use super::{normals5, ModalState, WakeModel, TICK_S};
use crate::params::ModelVersion;
use crate::v2;

/// Per-tick constants of the integration.
#[derive(Debug, Clone, Copy)]
pub(super) struct TickConstants {
    pub(super) dt_star: f64,
    pub(super) n_sub: usize,
    pub(super) h: f64,
    pub(super) h_s: f64,
    pub(super) w_over_u: f64,
    pub(super) q: f64,
    pub(super) k_load: f64,
    pub(super) kp: f64,
    pub(super) kd: f64,
    /// 1/R and 1/J: the servo sub-step multiplies (two divisions on its dependency chain
    /// were a visible part of a 36 m/s tick).
    pub(super) inv_r: f64,
    pub(super) inv_j: f64,
    /// Flap authority relative to 15 m/s (v2 boundary layer; 1 otherwise).
    pub(super) authority: f64,
    /// Per-sub-step noise amplitudes of y, A, b, v and the shedding frequency.
    pub(super) sig_y: f64,
    pub(super) sig_a: f64,
    pub(super) sig_b: f64,
    pub(super) sig_v: f64,
    pub(super) omega_s: f64,
}

impl WakeModel {
    /// Step sizes and servo gains for this tick's speed.
    pub(super) fn tick_constants(&self) -> TickConstants {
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
    pub(super) fn integrate_tick(&mut self, cmd: &[f64; N_FLAPS], t: &TickConstants) -> (ModalState, [f64; N_FLAPS]) {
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
}
