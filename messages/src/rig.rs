//! Rig geometry: the body, its base and where the 64 taps sit. Config with the paper's
//! square-back Ahmed body (Sections 2 and Methods) as the default.
//!
//! Coordinates on the base, seen from behind the body (downstream, looking upstream):
//! `z` spanwise from −W/2 (left flap) to +W/2 (right flap), `h` vertical from −H/2
//! (bottom) to +H/2 (top), both from the base centre. Canonical tap order is row-major
//! from the top-left: `k = row · 8 + col`, row 0 at the top, col 0 on the left. The sensor
//! bridge maps the lab's scanner order onto this one.

use serde::{Deserialize, Serialize};

use crate::sensor::N_TAPS;

/// One pressure tap: position on the base and the share of base area it represents.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Tap {
    pub z_m: f32,
    pub h_m: f32,
    /// Relative area weight in the base integrals (equal taps: 1).
    #[serde(default = "one")]
    pub weight: f32,
}

fn one() -> f32 {
    1.0
}

/// The body and its instrumentation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RigGeometry {
    pub body_length_m: f32,
    /// Base width W (spanwise), the reference length of Re, St and t*.
    pub width_m: f32,
    /// Base height H.
    pub height_m: f32,
    pub ground_clearance_m: f32,
    /// Chord of the two rear flaps on the vertical base edges.
    pub flap_chord_m: f32,
    /// The 64 taps in canonical order (empty in a config file = the default 8 × 8 grid).
    pub taps: Vec<Tap>,
}

impl Default for RigGeometry {
    fn default() -> Self {
        let (width_m, height_m) = (0.216, 0.160);
        Self {
            body_length_m: 0.6,
            width_m,
            height_m,
            ground_clearance_m: 0.028,
            flap_chord_m: 0.019,
            taps: uniform_grid(width_m, height_m, 8, 8),
        }
    }
}

/// `rows × cols` taps at the centres of equal cells covering the base.
pub fn uniform_grid(width_m: f32, height_m: f32, rows: usize, cols: usize) -> Vec<Tap> {
    let mut taps = Vec::with_capacity(rows * cols);
    for row in 0..rows {
        for col in 0..cols {
            taps.push(Tap {
                z_m: ((col as f32 + 0.5) / cols as f32 - 0.5) * width_m,
                h_m: (0.5 - (row as f32 + 0.5) / rows as f32) * height_m,
                weight: 1.0,
            });
        }
    }
    taps
}

/// A geometry that cannot be used, with the field at fault.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("rig geometry: {field}: {problem}")]
pub struct GeometryError {
    pub field: String,
    pub problem: String,
}

impl RigGeometry {
    /// Frontal (and base) area A = W·H, m².
    pub fn frontal_area_m2(&self) -> f32 {
        self.width_m * self.height_m
    }

    /// Fills in defaults (an empty tap list becomes the 8 × 8 grid) and checks the rest.
    pub fn validated(mut self) -> Result<Self, GeometryError> {
        let err = |field: &str, problem: String| GeometryError { field: field.into(), problem };
        for (field, v) in [
            ("body_length_m", self.body_length_m),
            ("width_m", self.width_m),
            ("height_m", self.height_m),
            ("flap_chord_m", self.flap_chord_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(err(field, format!("must be a finite length > 0, got {v}")));
            }
        }
        if !(self.ground_clearance_m.is_finite() && self.ground_clearance_m >= 0.0) {
            return Err(err("ground_clearance_m", format!("must be >= 0, got {}", self.ground_clearance_m)));
        }
        if self.taps.is_empty() {
            self.taps = uniform_grid(self.width_m, self.height_m, 8, 8);
        }
        if self.taps.len() != N_TAPS {
            return Err(err("taps", format!("must list {N_TAPS} taps, got {}", self.taps.len())));
        }
        let (hw, hh) = (self.width_m / 2.0 * 1.0001, self.height_m / 2.0 * 1.0001);
        for (k, t) in self.taps.iter().enumerate() {
            if !(t.z_m.is_finite() && t.z_m.abs() <= hw && t.h_m.is_finite() && t.h_m.abs() <= hh) {
                return Err(err(&format!("taps[{k}]"), format!("({}, {}) m is outside the base", t.z_m, t.h_m)));
            }
            if !(t.weight.is_finite() && t.weight > 0.0) {
                return Err(err(&format!("taps[{k}].weight"), format!("must be > 0, got {}", t.weight)));
            }
        }
        Ok(self)
    }
}

/// Air properties used when a source does not measure them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Air {
    pub rho_kgm3: f32,
    pub nu_m2s: f32,
}

impl Default for Air {
    /// Sea-level air; ν = 1.5e-5 m²/s gives the paper's Re = 86 400 at 6 m/s on W.
    fn default() -> Self {
        Self { rho_kgm3: 1.225, nu_m2s: 1.5e-5 }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn default_is_the_paper_body() {
        let g = RigGeometry::default().validated().expect("valid");
        assert!((g.frontal_area_m2() - 0.03456).abs() < 1e-6);
        assert_eq!(g.taps.len(), 64);
        // Tap 0 top-left, tap 63 bottom-right, grid symmetric about the centre.
        assert!(g.taps[0].z_m < 0.0 && g.taps[0].h_m > 0.0);
        assert!(g.taps[63].z_m > 0.0 && g.taps[63].h_m < 0.0);
        let sum_z: f32 = g.taps.iter().map(|t| t.z_m).sum();
        assert!(sum_z.abs() < 1e-5);
    }

    #[test]
    fn bad_geometry_names_the_field() {
        let g = RigGeometry { width_m: -1.0, ..Default::default() };
        let e = g.validated().expect_err("negative width");
        assert_eq!(e.field, "width_m");
        let mut g = RigGeometry::default();
        g.taps[5].z_m = 1.0;
        let e = g.validated().expect_err("tap outside");
        assert_eq!(e.field, "taps[5]");
        let g = RigGeometry { taps: uniform_grid(0.216, 0.16, 4, 4), ..Default::default() };
        assert_eq!(g.validated().expect_err("16 taps").field, "taps");
    }

    #[test]
    fn config_files_may_omit_everything() {
        let g: RigGeometry = serde_json::from_str("{}").expect("defaults");
        assert_eq!(g.validated().expect("valid"), RigGeometry::default());
        assert!(serde_json::from_str::<RigGeometry>(r#"{"widht_m": 1}"#).is_err());
    }
}
