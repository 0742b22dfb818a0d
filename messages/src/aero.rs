//! Nondimensional quantities used everywhere: q, Cp, Cd, Re, St, CoP_z, power coefficient.
//!
//! Functions that divide by a measured quantity return `None` when it is too small or not
//! finite, so that no NaN or infinity leaves this module.

use crate::rig::RigGeometry;
use crate::sensor::N_TAPS;

/// Dynamic pressure q = ½ρU², Pa.
pub fn dynamic_pressure(rho_kgm3: f32, u_mps: f32) -> f32 {
    0.5 * rho_kgm3 * u_mps * u_mps
}

/// Below this dynamic pressure (≈ 0.4 m/s) coefficients are meaningless: tunnel off.
pub const MIN_DYNAMIC_PRESSURE_PA: f32 = 0.1;

fn usable_q(q_pa: f32) -> Option<f32> {
    (q_pa.is_finite() && q_pa >= MIN_DYNAMIC_PRESSURE_PA).then_some(q_pa)
}

fn finite(v: f32) -> Option<f32> {
    v.is_finite().then_some(v)
}

/// Pressure coefficient Cp = p / q.
pub fn pressure_coefficient(p_pa: f32, q_pa: f32) -> Option<f32> {
    finite(p_pa / usable_q(q_pa)?)
}

/// Cp of all 64 taps, written into `out` (no allocation: used on the 100 Hz path).
/// Returns false, leaving `out` untouched, when q is unusable or a tap is not finite.
pub fn pressure_coefficients_into(p_pa: &[f32; N_TAPS], q_pa: f32, out: &mut [f32; N_TAPS]) -> bool {
    let Some(q) = usable_q(q_pa) else {
        return false;
    };
    if p_pa.iter().any(|p| !p.is_finite()) {
        return false;
    }
    for (o, p) in out.iter_mut().zip(p_pa) {
        *o = p / q;
    }
    true
}

/// Drag coefficient Cd = D / (q·A).
pub fn drag_coefficient(drag_n: f32, q_pa: f32, area_m2: f32) -> Option<f32> {
    finite(drag_n / (usable_q(q_pa)? * area_m2))
}

/// Power coefficient C_P = P / (½ρU³A) = P / (q·U·A): the reward's unit of power.
pub fn power_coefficient(power_w: f32, rho_kgm3: f32, u_mps: f32, area_m2: f32) -> Option<f32> {
    let q = usable_q(dynamic_pressure(rho_kgm3, u_mps))?;
    finite(power_w / (q * u_mps * area_m2))
}

/// Reynolds number Re = U·L/ν.
pub fn reynolds(u_mps: f32, length_m: f32, nu_m2s: f32) -> f32 {
    u_mps * length_m / nu_m2s
}

/// Strouhal number St = f·L/U.
pub fn strouhal(freq_hz: f32, length_m: f32, u_mps: f32) -> f32 {
    freq_hz * length_m / u_mps
}

/// Spanwise centre of pressure (paper, Section 4):
/// `CoP_z = ∬ p·z dA / (W ∬ p dA)`, the integrals taken as area-weighted tap sums.
/// Dimensionless, in [−½, ½] when all taps have the same sign (as a base in suction has).
/// `None` when the base integral is too small to divide by or a tap is not finite.
pub fn cop_z(p_pa: &[f32; N_TAPS], rig: &RigGeometry) -> Option<f32> {
    let (mut sum_p, mut sum_pz, mut sum_abs) = (0.0f64, 0.0f64, 0.0f64);
    for (p, tap) in p_pa.iter().zip(&rig.taps) {
        if !p.is_finite() {
            return None;
        }
        let wp = f64::from(tap.weight) * f64::from(*p);
        sum_p += wp;
        sum_abs += wp.abs();
        sum_pz += wp * f64::from(tap.z_m);
    }
    // A base whose pressures cancel has no centre of pressure.
    if sum_abs == 0.0 || sum_p.abs() < 1e-6 * sum_abs {
        return None;
    }
    finite((sum_pz / (f64::from(rig.width_m) * sum_p)) as f32)
}

/// Area-weighted mean base pressure, Pa.
pub fn mean_base_pressure(p_pa: &[f32; N_TAPS], rig: &RigGeometry) -> Option<f32> {
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for (p, tap) in p_pa.iter().zip(&rig.taps) {
        num += f64::from(tap.weight) * f64::from(*p);
        den += f64::from(tap.weight);
    }
    finite((num / den) as f32)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn coefficients_at_the_paper_operating_point() {
        let q = dynamic_pressure(1.225, 15.0);
        assert!((q - 137.8125).abs() < 1e-3);
        let area = RigGeometry::default().frontal_area_m2();
        // Paper: 1.357 N with flaps at 15 m/s is Cd ≈ 0.285.
        let cd = drag_coefficient(1.357, q, area).expect("q usable");
        assert!((cd - 0.285).abs() < 0.001, "{cd}");
        // Re at 6 and 36 m/s on W (paper: 86 400 and 518 400).
        assert!((reynolds(6.0, 0.216, 1.5e-5) - 86_400.0).abs() < 1.0);
        assert!((reynolds(36.0, 0.216, 1.5e-5) - 518_400.0).abs() < 5.0);
        assert!((strouhal(7.0, 0.216, 15.0) - 0.1008).abs() < 1e-4);
        // Mean base pressure −13.72 Pa at 15 m/s is Cb ≈ −0.0996 (SIMULATOR.md).
        let cb = pressure_coefficient(-13.72, q).expect("usable");
        assert!((cb + 0.0996).abs() < 1e-4);
    }

    #[test]
    fn tunnel_off_gives_none_not_infinity() {
        assert_eq!(pressure_coefficient(-10.0, 0.0), None);
        assert_eq!(drag_coefficient(1.0, f32::NAN, 0.03), None);
        assert_eq!(power_coefficient(0.1, 1.225, 0.0, 0.03), None);
        let mut out = [7.0; N_TAPS];
        assert!(!pressure_coefficients_into(&[-1.0; N_TAPS], 0.0, &mut out));
        assert_eq!(out[0], 7.0);
        let mut p = [-1.0; N_TAPS];
        p[3] = f32::NAN;
        assert!(!pressure_coefficients_into(&p, 100.0, &mut out));
    }

    #[test]
    fn cop_z_is_zero_for_a_symmetric_base_and_signed_for_an_asymmetric_one() {
        let rig = RigGeometry::default();
        let uniform = [-14.0; N_TAPS];
        assert!(cop_z(&uniform, &rig).expect("defined").abs() < 1e-6);
        // More suction on the right half (z > 0) moves the centre of pressure right.
        let mut p = uniform;
        for (k, tap) in rig.taps.iter().enumerate() {
            if tap.z_m > 0.0 {
                p[k] = -16.0;
            }
        }
        let c = cop_z(&p, &rig).expect("defined");
        // Exact: halves at mean z = ±W/4 → (W/4)(−16 + 14) / (W(−14 − 16)) = 1/60.
        assert!((c - 1.0 / 60.0).abs() < 1e-5, "{c}");
        // Pressures that cancel have no centre.
        let mut zero_sum = [1.0; N_TAPS];
        zero_sum[..32].iter_mut().for_each(|v| *v = -1.0);
        assert_eq!(cop_z(&zero_sum, &rig), None);
    }

    #[test]
    fn mean_base_pressure_weights_taps() {
        let rig = RigGeometry::default();
        let mut p = [-10.0; N_TAPS];
        p[0] = -74.0;
        let m = mean_base_pressure(&p, &rig).expect("finite");
        assert!((m + 11.0).abs() < 1e-4);
    }
}
