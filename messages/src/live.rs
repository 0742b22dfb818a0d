//! Live views of a rig: the quantities a lab plots, computed per frame from the raw
//! messages with the project's own definitions ([`crate::aero`]), so the Foxglove bridge's
//! derived channels, the monitoring page and the analysis agree.

use crate::aero::{cop_z, drag_coefficient, dynamic_pressure, power_coefficient};
use crate::rig::RigGeometry;
use crate::{FlapCommand, SensorFrame};
use schemars::JsonSchema;
use serde::Serialize;

/// Ticks of the drag's moving mean: 0.6 s at 100 Hz (the paper's plots).
pub const DRAG_MEAN_TICKS: usize = 60;
/// Frames averaged into one `aero_10hz` message.
pub const DECIMATION: usize = 10;

/// One frame's aerodynamics (`derived/<rig>/aero`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, JsonSchema)]
pub struct Aero {
    pub t_ns: u64,
    pub seq: u64,
    /// Spanwise centre of pressure, dimensionless (`aero::cop_z`); NaN when a tap is not finite.
    pub cop_z: f64,
    pub cd: f64,
    /// Both flaps' electrical power as a coefficient of ½ρU³A.
    pub cp_flaps: f64,
    /// Mean base pressure coefficient over the taps.
    pub mean_cp: f64,
    pub drag_n: f64,
    /// Moving mean of the drag over the last 0.6 s (60 frames).
    pub drag_mean_n: f64,
    /// Receive time minus the frame's stamp, ms (the bus hop as this node sees it).
    pub latency_ms: f64,
}

/// The base Cp as a grid (`derived/<rig>/taps`): rows from the top of the base down,
/// columns from −z to +z.
#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
pub struct TapGrid {
    pub t_ns: u64,
    pub seq: u64,
    pub cp: Vec<Vec<f64>>,
}

/// Who is commanding the flaps (`derived/<rig>/controller`).
#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
pub struct Controller {
    pub t_ns: u64,
    pub seq: u64,
    pub controller: String,
    pub policy_version: u64,
    pub compute_us: f64,
    /// Symmetric and antisymmetric parts of the command: (l + r)/2 and (l − r)/2 (the
    /// reports' convention, `react_analysis::actuation`).
    pub u_s: f64,
    pub u_a: f64,
}

/// The derived state of one rig.
#[derive(Debug, Clone)]
pub struct RigView {
    area_m2: f32,
    geometry: RigGeometry,
    /// Tap indices per grid row, top row first, each row by increasing z.
    rows: Vec<Vec<usize>>,
    drag: Vec<f64>,
    next: usize,
    window: Vec<Aero>,
}

impl RigView {
    pub fn new(geometry: RigGeometry) -> Self {
        let rows = grid_rows(&geometry);
        Self { area_m2: geometry.frontal_area_m2(), geometry, rows, drag: Vec::new(), next: 0, window: Vec::new() }
    }

    /// The frame's aerodynamics and tap grid; `recv_ns` is when the bus delivered it.
    pub fn on_frame(&mut self, f: &SensorFrame, recv_ns: u64) -> (Aero, TapGrid) {
        let q = dynamic_pressure(f.rho_kgm3, f.u_inf_mps);
        let nan = |v: Option<f32>| v.map_or(f64::NAN, f64::from);
        let cp: Vec<f64> = f.pressure_pa.iter().map(|p| f64::from(*p) / f64::from(q)).collect();
        let aero = Aero {
            t_ns: f.t_ns,
            seq: f.seq,
            cop_z: nan(cop_z(&f.pressure_pa, &self.geometry)),
            cd: nan(drag_coefficient(f.drag_n, q, self.area_m2)),
            cp_flaps: nan(power_coefficient(f.total_flap_power_w(), f.rho_kgm3, f.u_inf_mps, self.area_m2)),
            mean_cp: cp.iter().sum::<f64>() / cp.len().max(1) as f64,
            drag_n: f64::from(f.drag_n),
            drag_mean_n: self.push_drag(f64::from(f.drag_n)),
            latency_ms: (recv_ns as f64 - f.t_ns as f64) / 1e6,
        };
        let grid = self.rows.iter().map(|r| r.iter().map(|k| cp.get(*k).copied().unwrap_or(f64::NAN)).collect());
        (aero, TapGrid { t_ns: f.t_ns, seq: f.seq, cp: grid.collect() })
    }

    /// Every [`DECIMATION`]th frame, the mean of the last ones (stamp and seq of the last).
    pub fn decimate(&mut self, a: Aero) -> Option<Aero> {
        self.window.push(a);
        if self.window.len() < DECIMATION {
            return None;
        }
        let n = self.window.len() as f64;
        let mean = |g: fn(&Aero) -> f64| self.window.iter().map(g).sum::<f64>() / n;
        let out = Aero {
            t_ns: a.t_ns,
            seq: a.seq,
            cop_z: mean(|x| x.cop_z),
            cd: mean(|x| x.cd),
            cp_flaps: mean(|x| x.cp_flaps),
            mean_cp: mean(|x| x.mean_cp),
            drag_n: mean(|x| x.drag_n),
            drag_mean_n: a.drag_mean_n,
            latency_ms: mean(|x| x.latency_ms),
        };
        self.window.clear();
        Some(out)
    }

    fn push_drag(&mut self, d: f64) -> f64 {
        if self.drag.len() < DRAG_MEAN_TICKS {
            self.drag.push(d);
        } else {
            self.drag[self.next] = d;
        }
        self.next = (self.next + 1) % DRAG_MEAN_TICKS;
        self.drag.iter().sum::<f64>() / self.drag.len() as f64
    }
}

pub fn controller(c: &FlapCommand) -> Controller {
    let (l, r) = (f64::from(c.action[0]), f64::from(c.action[1]));
    Controller {
        t_ns: c.t_ns,
        seq: c.seq,
        controller: c.controller.clone(),
        policy_version: c.policy_version,
        compute_us: f64::from(c.compute_us),
        u_s: (l + r) / 2.0,
        u_a: (l - r) / 2.0,
    }
}

/// Taps grouped by height (top first), each group by z: the grid a heat map draws.
fn grid_rows(g: &RigGeometry) -> Vec<Vec<usize>> {
    let mut order: Vec<usize> = (0..g.taps.len()).collect();
    order.sort_by(|a, b| g.taps[*b].h_m.total_cmp(&g.taps[*a].h_m).then(g.taps[*a].z_m.total_cmp(&g.taps[*b].z_m)));
    let mut rows: Vec<Vec<usize>> = Vec::new();
    for k in order {
        match rows.last_mut() {
            Some(row) if (g.taps[row[0]].h_m - g.taps[k].h_m).abs() < 1e-6 => row.push(k),
            _ => rows.push(vec![k]),
        }
    }
    rows
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn frame(seq: u64, drag: f32) -> SensorFrame {
        let mut f = SensorFrame::zeroed(seq, 1_000_000_000, 15.0, 1.225, 1.5e-5);
        f.drag_n = drag;
        f
    }

    #[test]
    fn the_paper_body_gives_an_8_by_8_grid_top_row_first() {
        let mut v = RigView::new(RigGeometry::default());
        let mut f = frame(1, 1.0);
        // Tap 0 is the top-left corner of the uniform grid; tap 63 the bottom-right.
        f.pressure_pa[0] = -10.0;
        f.pressure_pa[63] = -20.0;
        let (_, grid) = v.on_frame(&f, f.t_ns);
        assert_eq!((grid.cp.len(), grid.cp[0].len()), (8, 8));
        let q = f64::from(f.dynamic_pressure_pa());
        assert!((grid.cp[0][0] + 10.0 / q).abs() < 1e-9 && (grid.cp[7][7] + 20.0 / q).abs() < 1e-9, "{grid:?}");
    }

    #[test]
    fn a_left_heavy_base_moves_cop_z_and_the_drag_mean_spans_60_frames() {
        let mut v = RigView::new(RigGeometry::default());
        let mut means = Vec::new();
        for s in 0..70 {
            let mut f = frame(s, if s < 60 { 1.0 } else { 2.0 });
            for (k, tap) in RigGeometry::default().taps.iter().enumerate() {
                f.pressure_pa[k] = if tap.z_m < 0.0 { -30.0 } else { -10.0 };
            }
            let (a, _) = v.on_frame(&f, f.t_ns + 2_000_000);
            means.push(a.drag_mean_n);
            assert!((a.latency_ms - 2.0).abs() < 1e-9);
            assert!(a.cop_z.is_finite() && a.cop_z != 0.0, "{a:?}");
        }
        assert!((means[59] - 1.0).abs() < 1e-12);
        assert!((means[69] - (50.0 + 20.0) / 60.0).abs() < 1e-12, "{}", means[69]);
    }

    #[test]
    fn every_tenth_frame_gives_the_mean_of_ten() {
        let mut v = RigView::new(RigGeometry::default());
        let out: Vec<Aero> = (0..25)
            .filter_map(|s| {
                let (a, _) = v.on_frame(&frame(s, s as f32), 0);
                v.decimate(a)
            })
            .collect();
        assert_eq!(out.len(), 2);
        assert_eq!((out[0].seq, out[0].drag_n), (9, 4.5));
        assert_eq!((out[1].seq, out[1].drag_n), (19, 14.5));
    }

    #[test]
    fn the_command_splits_into_symmetric_and_antisymmetric_parts() {
        let c = FlapCommand {
            seq: 3,
            t_ns: 5,
            action: [0.2, 0.6],
            controller: "react:v4".into(),
            policy_version: 4,
            compute_us: 80.0,
        };
        let d = controller(&c);
        assert!((d.u_s - 0.4).abs() < 1e-6 && (d.u_a + 0.2).abs() < 1e-6, "{d:?}");
        assert_eq!((d.policy_version, d.controller.as_str()), (4, "react:v4"));
    }
}
