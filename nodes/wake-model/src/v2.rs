//! The v2 mechanisms: what makes the controllers' ranking a property of the physics and
//! not of the noise model (the simulator v2 issue; README "The wake simulator").
//!
//! Each coefficient below names the observation it rests on. Values the stored literature
//! does not give are marked *assumption* and are constrained only by the `calibrate`
//! targets listed with them.

use serde::{Deserialize, Serialize};

/// Coefficients of the v2 mechanisms (used when `WakeParams::model = "v2"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct V2Params {
    /// Lag of the recirculation bubble behind the flap forcing, t* = tU/W:
    /// `τ_f df/dt* = e − f`. Brackston et al. 2016 measured flap-to-wake time scales and
    /// found them Re-independent (so in t*); the value is an *assumption* of bubble length
    /// over reverse-flow speed (≈ 1.2 H / 0.3 U ≈ 3 W/U).
    pub bubble_lag_star: f64,
    /// Inward deflection at which a flap's effect saturates, rad: an inward flap separates
    /// beyond the boat-tail optimum (9–10°, Hsu et al.); outward deflection stays linear.
    pub inward_saturation_rad: f64,
    /// Well depth under symmetric inward deflection: `r = 1 − κ_s·f_s/θ_opt` in
    /// `λ(r·y − y³)` (wells at ±√r). Modest base changes weaken or remove the bistability
    /// (static flaps weaken it, seed paper Fig. "actuator selection"; 0.2 W flaps remove
    /// it, IC lab notes; base blowing, Khan et al. 2024). κ_s is an *assumption*.
    pub well_shrink: f64,
    /// Shedding growth versus asymmetry: `σ(y) = σ_r (1 + κ_yA (y² − 1))`, so a
    /// re-symmetrised wake sheds less antisymmetrically (Evstafyeva et al. 2017; seed paper:
    /// "M1 couples bistable switching with vortex shedding", both suppressed under RL).
    pub shedding_asymmetry_coupling: f64,
    /// Symmetric flap rate pumping the bubble mode b (per t*): pulsed forcing across the
    /// natural wake frequencies shortens the bubble and raises drag (Barros et al. 2015).
    pub g_b: f64,
    /// Base-pressure cost of pumping, `−α_b (b² − 1)` (same sources).
    pub alpha_b: f64,
    /// Shedding's tap shape: antisymmetric, concentrated at the side edges
    /// (`φ_z·|φ_z|^edge`) and in the upper half (`1 + upper·φ_h`); square-back shedding is
    /// lopsided and weakly felt at the base (Bock 2020).
    pub shedding_edge_exponent: f64,
    pub shedding_upper_weight: f64,
    /// Tap shape of pumping: symmetric, centre minus edge (`1 − 2 r²`, r the normalised
    /// radius), the seed paper's "symmetric wake fluctuations" mode.
    pub pumping_shape: bool,
    /// Base pressure of a symmetric, non-shedding, unpumped wake (with flaps, without
    /// flaps): the uncontrolled levels then follow from the dynamics' ⟨y²⟩, ⟨|A|²⟩.
    pub cb_sym_flaps: f64,
    pub cb_sym_no_flaps: f64,
    /// Boat-tail gain of the symmetric flap angle u_s, `c_s(2x − x²)`, x = u_s/θ_opt
    /// (optimum 9–10°, Hsu et al.). Magnitude an *assumption*, bounded by the target that
    /// the best static deflection saves less than the paper's policy.
    pub boat_tail_gain: f64,
    /// Re-dependent authority: the fraction of the flap chord c in the body's turbulent
    /// boundary layer, δ = 0.37·L·Re_L^(−1/5) (1/7-power-law plate, Schlichting), sets the
    /// flap's momentum authority `1 − (2/9)·δ/c` (mean of (u/U)² over the chord),
    /// normalised at 15 m/s. Off: authority independent of U.
    pub boundary_layer_authority: bool,
    /// The flaps move only inward of their rest position: each is driven by a motor against
    /// a return spring, at rest (zero angle) with zero volts, and the lab's commands span
    /// one polarity only, [−5, 0] V (RigasLab/REACT `LABVIEW_Environment.py`: `action −
    /// 2.5` for actions in ±2.5; seed Methods: "the actuators return to their neutral (zero
    /// angle/zero voltage) positions"). The outward half of the command range then holds a
    /// flap at rest. Which polarity is inward and the volts-to-degrees map are not in the
    /// stored sources; the angle per unit command stays `flap_limit_rad`.
    pub inward_only: bool,
}

impl Default for V2Params {
    fn default() -> Self {
        Self {
            bubble_lag_star: 3.0,
            inward_saturation_rad: 10f64.to_radians(),
            well_shrink: 0.3,
            shedding_asymmetry_coupling: 0.5,
            g_b: -3.0,
            alpha_b: 0.003,
            shedding_edge_exponent: 1.0,
            shedding_upper_weight: 0.5,
            pumping_shape: true,
            // Cb0 + α_y⟨y²⟩₀ + α_A⟨|A|²⟩₀ with the uncontrolled v2 means (0.868, 1.04).
            cb_sym_flaps: -0.0996 + 0.010 * 0.868 + 0.006 * 1.04,
            cb_sym_no_flaps: -0.116 + 0.010 * 0.868 + 0.006 * 1.04,
            boat_tail_gain: 0.002,
            boundary_layer_authority: true,
            inward_only: false,
        }
    }
}

impl V2Params {
    /// Checks every coefficient; the error names the field (under `v2.`).
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        for (field, v) in
            [("v2.bubble_lag_star", self.bubble_lag_star), ("v2.inward_saturation_rad", self.inward_saturation_rad)]
        {
            if !(v.is_finite() && v > 0.0) {
                return Err((field, format!("must be finite and > 0, got {v}")));
            }
        }
        for (field, v) in [
            ("v2.well_shrink", self.well_shrink),
            ("v2.g_b", self.g_b),
            ("v2.alpha_b", self.alpha_b),
            ("v2.boat_tail_gain", self.boat_tail_gain),
            ("v2.shedding_upper_weight", self.shedding_upper_weight),
        ] {
            if !v.is_finite() {
                return Err((field, format!("must be finite, got {v}")));
            }
        }
        if !(0.0..1.0).contains(&self.shedding_asymmetry_coupling) {
            return Err((
                "v2.shedding_asymmetry_coupling",
                format!("expected 0 to < 1 (growth must stay positive), got {}", self.shedding_asymmetry_coupling),
            ));
        }
        if !(0.0..=4.0).contains(&self.shedding_edge_exponent) {
            return Err(("v2.shedding_edge_exponent", format!("expected 0 to 4, got {}", self.shedding_edge_exponent)));
        }
        if self.shedding_upper_weight.abs() >= 1.0 {
            return Err(("v2.shedding_upper_weight", "must be in (−1, 1): the shape keeps its sign".into()));
        }
        if !(self.cb_sym_flaps < 0.0 && self.cb_sym_no_flaps < 0.0) {
            return Err(("v2.cb_sym_flaps", "base pressure coefficients must be negative (suction)".into()));
        }
        Ok(())
    }
}

/// A flap's aerodynamically effective deflection, rad (inward > 0 saturates smoothly).
#[inline]
pub fn effective_deflection(theta: f64, inward_saturation: f64) -> f64 {
    if theta > 0.0 {
        inward_saturation * (theta / inward_saturation).tanh()
    } else {
        theta
    }
}

/// Turbulent boundary-layer thickness at the base, m (1/7-power-law flat plate).
pub fn boundary_layer_thickness(u_mps: f64, body_length_m: f64, nu_m2s: f64) -> f64 {
    let re_l = u_mps * body_length_m / nu_m2s;
    0.37 * body_length_m * re_l.powf(-0.2)
}

/// Flap authority relative to 15 m/s from the boundary-layer fraction of the chord.
pub fn authority_factor(u_mps: f64, body_length_m: f64, chord_m: f64, nu_m2s: f64) -> f64 {
    let raw = |u: f64| {
        let d = boundary_layer_thickness(u, body_length_m, nu_m2s);
        // A chord inside the layer sees (u/U)² averaged over the chord: c/δ·(7/9)(c/δ)^(2/7).
        if d >= chord_m {
            (7.0 / 9.0) * (chord_m / d).powf(2.0 / 7.0)
        } else {
            1.0 - (2.0 / 9.0) * d / chord_m
        }
    };
    raw(u_mps) / raw(15.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inward_deflection_saturates_and_outward_stays_linear() {
        let s = 10f64.to_radians();
        assert!((effective_deflection(-0.2, s) + 0.2).abs() < 1e-15);
        let e15 = effective_deflection(15f64.to_radians(), s);
        assert!(e15 < 10f64.to_radians() && e15 > 8.5f64.to_radians(), "{}", e15.to_degrees());
        let small = effective_deflection(0.01, s);
        assert!((small / 0.01 - 1.0).abs() < 2e-3, "linear for small angles: {small}");
    }

    #[test]
    fn authority_grows_mildly_with_speed() {
        let a = |u| authority_factor(u, 0.6, 0.019, 1.5e-5);
        assert!((a(15.0) - 1.0).abs() < 1e-12);
        let (a6, a36) = (a(6.0), a(36.0));
        // δ ≈ 18.6 mm at 6 m/s, 13.0 mm at 36 m/s against a 19 mm chord.
        assert!((0.93..0.97).contains(&a6), "{a6}");
        assert!((1.02..1.05).contains(&a36), "{a36}");
        let d = boundary_layer_thickness(15.0, 0.6, 1.5e-5);
        assert!((d - 0.0155).abs() < 0.0005, "{d}");
    }

    #[test]
    fn bad_coefficients_name_the_field() {
        let p = V2Params { bubble_lag_star: 0.0, ..Default::default() };
        assert_eq!(p.validate().unwrap_err().0, "v2.bubble_lag_star");
        let p = V2Params { shedding_asymmetry_coupling: 1.0, ..Default::default() };
        assert_eq!(p.validate().unwrap_err().0, "v2.shedding_asymmetry_coupling");
        assert!(V2Params::default().validate().is_ok());
    }
}
