//! Every coefficient of the wake model, in one documented, validated struct.
//!
//! Time is nondimensional, t* = t·U/W; pressures are coefficients Cp = p/q; forces scale
//! with q·A. Only the flap servo (a mechanical system), the load-cell drift and the
//! pressure scanner's noise are dimensional, as in a real tunnel.

use serde::{Deserialize, Serialize};

pub use crate::v2::V2Params;

/// Which model the simulator integrates. v1 is kept for regression (SIMULATOR.md as first
/// written); v2 adds the mechanisms of [`V2Params`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelVersion {
    #[default]
    V1,
    V2,
}

impl std::str::FromStr for ModelVersion {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "v1" => Ok(Self::V1),
            "v2" => Ok(Self::V2),
            other => Err(format!("unknown model {other:?} (expected v1 or v2)")),
        }
    }
}

/// Coefficients of the wake model (SIMULATOR.md). Defaults reproduce the paper's body.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WakeParams {
    /// `"v1"` or `"v2"`.
    pub model: ModelVersion,
    /// The v2 mechanisms (ignored by v1).
    pub v2: V2Params,
    /// Largest integration step, t* (Euler–Maruyama sub-steps inside each tick).
    pub max_dt_star: f64,

    // --- bistable lateral asymmetry y: dy = [λ(y − y³) + β_a·u_a + c_Ay·Re A] dt* + σ_y dW
    /// Double-well stiffness λ; the linear pole of a well sits at St = 2λ/2π.
    pub lambda: f64,
    /// Noise σ_y; with λ = 0.1 Kramers gives ≈ 0.14 switches/s at 15 m/s.
    pub sigma_y: f64,
    /// Authority of the antisymmetric flap angle u_a on y, per rad.
    pub beta_a: f64,
    /// Shedding bursts nudging switches (coefficient of Re A in dy).
    pub c_ay: f64,
    /// Asymmetry gain without flaps (the static flaps weaken bistability, paper Fig. 10).
    pub no_flaps_asymmetry_gain: f64,

    // --- shedding: dA = [(σ_r + iω_s)A − σ_r|A|²A + g_a·u̇_a] dt* + σ_A dW_c
    /// Shedding Strouhal number St_W = ω_s/2π.
    pub st_shedding: f64,
    /// Growth rate σ_r (|A| saturates near 1).
    pub sigma_r: f64,
    /// Complex noise σ_A.
    pub sigma_a: f64,
    /// Coupling of the antisymmetric flap rate (in t*) into A; negative: delayed wide-band
    /// feedback of measured asymmetry pumps energy into shedding.
    pub g_a: f64,

    // --- bubble pumping b (OU, unit variance) and vertical gradient v (OU about an offset)
    pub rate_b: f64,
    pub rate_v: f64,
    /// Ground-induced mean of v.
    pub v_offset: f64,
    /// Stationary std of v.
    pub sigma_v: f64,

    // --- flaps, each: J θ̈ = K_t i − k_θ θ − c_θ θ̇ − k_a q θ,  i = (V − K_e θ̇)/R,  P = |V i|
    // V comes from a PD position loop with static feed-forward, designed for the natural
    // frequency and damping below at every q, saturating at the supply voltage.
    /// Mechanical limit, rad (±15°); the normalised command ±1 maps to it.
    pub flap_limit_rad: f64,
    /// Position-loop design: natural frequency, Hz, and damping ratio.
    pub servo_freq_hz: f64,
    pub servo_damping: f64,
    /// Flap and gearing inertia reflected to the hinge J, kg·m².
    pub flap_inertia_kgm2: f64,
    /// Return spring k_θ, N·m/rad.
    pub flap_spring_nm_per_rad: f64,
    /// Viscous friction c_θ, N·m·s/rad (what moving costs beyond inertia).
    pub flap_friction_nms_per_rad: f64,
    /// Aerodynamic hinge stiffness k_a: hinge moment k_a·q·θ, m³/rad (holding a deflection
    /// against the flow costs power ∝ q²).
    pub aero_hinge_m3_per_rad: f64,
    /// Motor torque and back-EMF constants (N·m/A, V·s/rad) and winding resistance (Ω).
    pub motor_kt: f64,
    pub motor_ke: f64,
    pub motor_r_ohm: f64,
    /// Actuator supply voltage, V: the drive saturates here (published in every frame).
    pub supply_voltage_v: f64,

    // --- base pressure: C̄b = Cb0 + ΔC_s(u_s) − α_y(y² − ⟨y²⟩₀) − α_A(|A|² − ⟨|A|²⟩₀) + c_b·b
    /// Cb0 with flaps fitted at rest (−13.72 Pa at 15 m/s, paper).
    pub cb0_flaps: f64,
    /// Cb0 without flaps (−15.97 Pa at 15 m/s, paper).
    pub cb0_no_flaps: f64,
    /// Asymmetry gain G_y: left-half minus right-half mean Cp is ≈ ±G_y.
    pub g_y: f64,
    /// Shedding gain G_A on Re A (0.3–0.5 G_y).
    pub g_shedding: f64,
    /// Vertical gradient gain G_v.
    pub g_v: f64,
    /// Pumping gain c_b.
    pub c_b: f64,
    /// Base-pressure cost of asymmetry α_y (forcing y ≡ 0 recovers ≈ α_y·⟨y²⟩₀).
    pub alpha_y: f64,
    /// Base-pressure cost of shedding α_A.
    pub alpha_a: f64,
    /// Uncontrolled ⟨y²⟩ and ⟨|A|²⟩ (so the uncontrolled wake sits at Cb0).
    pub y2_ref: f64,
    pub a2_ref: f64,
    /// Passive boat-tail gain: ΔC_s = c_s(2u/θ_opt − (u/θ_opt)²), u_s > 0 inward.
    pub boat_tail_gain: f64,
    pub boat_tail_opt_rad: f64,
    /// Mean-shape variation: suction weaker toward the edges by this fraction.
    pub psi_edge: f64,
    /// Spatially correlated OU noise ε: std (Cp), correlation length (in W), time scale (t*).
    pub eps_std: f64,
    pub eps_length_w: f64,
    pub eps_tau_star: f64,
    /// White scanner noise per tap, Pa (does not scale with q).
    pub sensor_noise_pa: f64,

    // --- drag: D/D0 = 1 − s·(C̄b − Cb0)/|Cb0|, D0 = Cd0·q·A, plus load-cell noise and drift
    /// Cd0 with flaps (1.357 N at 15 m/s).
    pub cd0_flaps: f64,
    /// Cd0 without flaps (1.45 N at 15 m/s).
    pub cd0_no_flaps: f64,
    /// Drag change per base-pressure change, s ≈ 0.5 (paper).
    pub drag_base_sensitivity: f64,
    /// Load-cell white noise, fraction of D0 per sample.
    pub load_cell_noise_rel: f64,
    /// Slow load-cell drift: std (fraction of D0) and time constant (s).
    pub drift_rel: f64,
    pub drift_tau_s: f64,
    /// Drag sees a lagged asymmetry energy (time constant in t*) instead of the
    /// instantaneous one, so slow state-dependent actuation pays off. Off by default.
    pub lagged_asymmetry: bool,
    pub lag_tau_star: f64,
}

impl Default for WakeParams {
    fn default() -> Self {
        Self {
            model: ModelVersion::default(),
            v2: V2Params::default(),
            max_dt_star: 0.05,
            lambda: 0.1,
            sigma_y: 0.146,
            beta_a: 0.5,
            c_ay: 0.02,
            no_flaps_asymmetry_gain: 1.15,
            st_shedding: 0.10,
            sigma_r: 0.2,
            sigma_a: 0.4,
            g_a: -3.0,
            rate_b: 0.3,
            rate_v: 0.2,
            v_offset: 0.5,
            sigma_v: 0.3,
            flap_limit_rad: 15f64.to_radians(),
            servo_freq_hz: 15.0,
            servo_damping: 0.7,
            // Chosen so that holding costs ≈ 2 W/rad² at 15 m/s (∝ U⁴, mostly aerodynamic)
            // and moving ≈ 0.01 W/(rad/s)² (friction), SIMULATOR.md's power levels.
            flap_inertia_kgm2: 5.0e-5,
            flap_spring_nm_per_rad: 0.005,
            flap_friction_nms_per_rad: 3.5e-3,
            aero_hinge_m3_per_rad: 3.27e-4,
            motor_kt: 0.05,
            motor_ke: 0.05,
            motor_r_ohm: 2.0,
            supply_voltage_v: 12.0,
            cb0_flaps: -0.0996,
            cb0_no_flaps: -0.116,
            g_y: 0.025,
            g_shedding: 0.01,
            g_v: 0.008,
            c_b: 0.003,
            alpha_y: 0.010,
            alpha_a: 0.006,
            y2_ref: 0.868,
            a2_ref: 1.12,
            boat_tail_gain: 0.004,
            boat_tail_opt_rad: 10f64.to_radians(),
            psi_edge: 0.1,
            eps_std: 0.012,
            eps_length_w: 0.25,
            eps_tau_star: 0.5,
            sensor_noise_pa: 0.06,
            cd0_flaps: 0.285,
            cd0_no_flaps: 0.3045,
            drag_base_sensitivity: 0.5,
            load_cell_noise_rel: 0.02,
            drift_rel: 0.003,
            drift_tau_s: 120.0,
            lagged_asymmetry: false,
            lag_tau_star: 20.0,
        }
    }
}

/// A coefficient that cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("wake model: {field}: {problem}")]
pub struct ParamError {
    pub field: &'static str,
    pub problem: String,
}

impl WakeParams {
    /// The parameters that must be finite and > 0.
    fn positive_fields(&self) -> [(&'static str, f64); 22] {
        [
            ("flap_inertia_kgm2", self.flap_inertia_kgm2),
            ("flap_friction_nms_per_rad", self.flap_friction_nms_per_rad),
            ("motor_kt", self.motor_kt),
            ("motor_ke", self.motor_ke),
            ("motor_r_ohm", self.motor_r_ohm),
            ("supply_voltage_v", self.supply_voltage_v),
            ("max_dt_star", self.max_dt_star),
            ("lambda", self.lambda),
            ("st_shedding", self.st_shedding),
            ("sigma_r", self.sigma_r),
            ("rate_b", self.rate_b),
            ("rate_v", self.rate_v),
            ("flap_limit_rad", self.flap_limit_rad),
            ("servo_freq_hz", self.servo_freq_hz),
            ("servo_damping", self.servo_damping),
            ("eps_length_w", self.eps_length_w),
            ("eps_tau_star", self.eps_tau_star),
            ("cd0_flaps", self.cd0_flaps),
            ("cd0_no_flaps", self.cd0_no_flaps),
            ("drift_tau_s", self.drift_tau_s),
            ("lag_tau_star", self.lag_tau_star),
            ("boat_tail_opt_rad", self.boat_tail_opt_rad),
        ]
    }

    /// The parameters that must be finite (of any sign unless checked elsewhere).
    fn finite_fields(&self) -> [(&'static str, f64); 24] {
        [
            ("flap_spring_nm_per_rad", self.flap_spring_nm_per_rad),
            ("aero_hinge_m3_per_rad", self.aero_hinge_m3_per_rad),
            ("sigma_y", self.sigma_y),
            ("beta_a", self.beta_a),
            ("c_ay", self.c_ay),
            ("no_flaps_asymmetry_gain", self.no_flaps_asymmetry_gain),
            ("sigma_a", self.sigma_a),
            ("g_a", self.g_a),
            ("v_offset", self.v_offset),
            ("sigma_v", self.sigma_v),
            ("g_y", self.g_y),
            ("g_shedding", self.g_shedding),
            ("g_v", self.g_v),
            ("c_b", self.c_b),
            ("alpha_y", self.alpha_y),
            ("alpha_a", self.alpha_a),
            ("y2_ref", self.y2_ref),
            ("a2_ref", self.a2_ref),
            ("boat_tail_gain", self.boat_tail_gain),
            ("psi_edge", self.psi_edge),
            ("eps_std", self.eps_std),
            ("sensor_noise_pa", self.sensor_noise_pa),
            ("load_cell_noise_rel", self.load_cell_noise_rel),
            ("drift_rel", self.drift_rel),
        ]
    }

    /// The noise levels, each >= 0.
    fn noise_fields(&self) -> [(&'static str, f64); 7] {
        [
            ("sigma_y", self.sigma_y),
            ("sigma_a", self.sigma_a),
            ("sigma_v", self.sigma_v),
            ("eps_std", self.eps_std),
            ("sensor_noise_pa", self.sensor_noise_pa),
            ("load_cell_noise_rel", self.load_cell_noise_rel),
            ("drift_rel", self.drift_rel),
        ]
    }

    /// Checks every coefficient; the error names the field.
    pub fn validate(&self) -> Result<(), ParamError> {
        for (field, v) in self.positive_fields() {
            if !(v.is_finite() && v > 0.0) {
                return Err(ParamError { field, problem: format!("must be finite and > 0, got {v}") });
            }
        }
        for (field, v) in self.finite_fields() {
            if !v.is_finite() {
                return Err(ParamError { field, problem: format!("must be finite, got {v}") });
            }
        }
        for (field, v) in self.noise_fields() {
            if v < 0.0 {
                return Err(ParamError { field, problem: format!("a noise level must be >= 0, got {v}") });
            }
        }
        if !(self.cb0_flaps < 0.0 && self.cb0_no_flaps < 0.0) {
            return Err(ParamError {
                field: "cb0_flaps",
                problem: "base pressure coefficients must be negative (suction)".into(),
            });
        }
        if self.max_dt_star > 0.2 {
            return Err(ParamError {
                field: "max_dt_star",
                problem: format!("must be <= 0.2 for a stable integration, got {}", self.max_dt_star),
            });
        }
        if self.flap_spring_nm_per_rad < 0.0 || self.aero_hinge_m3_per_rad < 0.0 {
            return Err(ParamError {
                field: "flap_spring_nm_per_rad",
                problem: "spring and hinge stiffness must be >= 0".into(),
            });
        }
        if !(0.0..=0.5).contains(&self.psi_edge) {
            return Err(ParamError { field: "psi_edge", problem: format!("expected 0 to 0.5, got {}", self.psi_edge) });
        }
        self.v2.validate().map_err(|(field, problem)| ParamError { field, problem })
    }

    /// The defaults with the v2 mechanisms switched on.
    pub fn v2() -> Self {
        Self { model: ModelVersion::V2, ..Self::default() }
    }
}
