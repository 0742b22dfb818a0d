//! From a run folder (recording + phase log) to per-phase time series: one pass over the
//! recorded messages, each frame and setpoint routed to its phase by `seq`.

use std::path::Path;

use anyhow::Context;
use react_messages::rig::RigGeometry;
use react_messages::{aero, topics, FlapSetpoint, PivFrame, RigName, SensorFrame, N_TAPS};
use react_recording::Contents;

use react_analysis::phase::{PhaseSeries, PhaseSetup, TapStats};

use crate::plan::{PhaseLog, PhaseOutcome, TICKS_PER_S};

/// One phase's per-tick series, index i = tick `start_seq + i`. Missing ticks are NaN.
#[derive(Debug, Clone)]
pub struct PhaseData {
    pub outcome: PhaseOutcome,
    pub drag_n: Vec<f64>,
    pub base_pressure_pa: Vec<f64>,
    pub cop_z: Vec<f64>,
    /// Flap actions applied (setpoints, after the safety envelope), normalised.
    pub action: Vec<[f64; 2]>,
    pub flap_power_w: Vec<f64>,
    /// Per-tap Cp statistics over the measured window (mean/std maps).
    pub taps: TapStats,
    pub u_inf_mps: f64,
    pub rho_kgm3: f64,
    pub frames: u64,
    pub piv: Vec<PivFrame>,
}

impl PhaseData {
    fn new(outcome: PhaseOutcome) -> Self {
        let n = (outcome.end_seq - outcome.start_seq) as usize;
        Self {
            outcome,
            drag_n: vec![f64::NAN; n],
            base_pressure_pa: vec![f64::NAN; n],
            cop_z: vec![f64::NAN; n],
            action: vec![[f64::NAN; 2]; n],
            flap_power_w: vec![f64::NAN; n],
            taps: TapStats::new(N_TAPS),
            u_inf_mps: f64::NAN,
            rho_kgm3: f64::NAN,
            frames: 0,
            piv: Vec::new(),
        }
    }

    /// Index of the first tick used for statistics.
    pub fn measured_from(&self) -> usize {
        (self.outcome.measured_from_seq.saturating_sub(self.outcome.start_seq) as usize).min(self.drag_n.len())
    }

    /// The measured window of a series.
    pub fn measured<'a, T>(&self, series: &'a [T]) -> &'a [T] {
        &series[self.measured_from().min(series.len())..]
    }

    /// The measured window as the analysis crate's phase series.
    pub fn series(&self, rig: &RigGeometry) -> PhaseSeries {
        let setup = PhaseSetup {
            dt_s: 1.0 / TICKS_PER_S,
            u_inf_mps: self.u_inf_mps,
            rho_kgm3: self.rho_kgm3,
            area_m2: f64::from(rig.frontal_area_m2()),
            width_m: f64::from(rig.width_m),
            n_taps: N_TAPS,
        };
        let mut s = PhaseSeries::new(setup);
        s.drag_n = self.measured(&self.drag_n).to_vec();
        s.base_pressure_pa = self.measured(&self.base_pressure_pa).to_vec();
        s.cop_z = self.measured(&self.cop_z).to_vec();
        s.command = self.measured(&self.action).to_vec();
        s.flap_power_w = self.measured(&self.flap_power_w).to_vec();
        s.taps = self.taps.clone();
        s
    }

    fn index(&self, seq: u64) -> Option<usize> {
        (seq >= self.outcome.start_seq && seq < self.outcome.end_seq).then(|| (seq - self.outcome.start_seq) as usize)
    }
}

/// A run as the report sees it.
#[derive(Debug)]
pub struct RunData {
    pub log: PhaseLog,
    pub phases: Vec<PhaseData>,
    pub rig: RigGeometry,
    pub warnings: Vec<String>,
    pub undecodable: usize,
}

/// The rig geometry the run used: the policy server's `[config.geometry]` in the run's
/// manifest, else the default model.
fn geometry(run_dir: &Path) -> anyhow::Result<RigGeometry> {
    let path = run_dir.join("deploy.toml");
    let Ok(text) = std::fs::read_to_string(&path) else { return Ok(RigGeometry::default()) };
    let raw: toml::Table = toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let geometry = raw
        .get("node")
        .and_then(toml::Value::as_array)
        .into_iter()
        .flatten()
        .filter_map(|n| n.get("config")?.get("geometry").cloned())
        .next();
    let g: RigGeometry = match geometry {
        Some(v) => v.try_into().with_context(|| format!("{}: node.config.geometry", path.display()))?,
        None => RigGeometry::default(),
    };
    g.validated().map_err(|e| anyhow::anyhow!("{}: geometry: {e}", path.display()))
}

pub fn load(run_dir: &Path) -> anyhow::Result<RunData> {
    let log_path = run_dir.join("phases.json");
    let text = std::fs::read_to_string(&log_path)
        .with_context(|| format!("{}: no phase log (is this a `react run` folder?)", log_path.display()))?;
    let log: PhaseLog = serde_json::from_str(&text).with_context(|| format!("parsing {}", log_path.display()))?;
    let rig = geometry(run_dir)?;
    let contents = react_recording::read_run(run_dir)?;
    let (phases, undecodable) = route(&contents, &log, &rig)?;
    Ok(RunData { log, phases, rig, warnings: contents.warnings.clone(), undecodable })
}

fn route(contents: &Contents, log: &PhaseLog, rig: &RigGeometry) -> anyhow::Result<(Vec<PhaseData>, usize)> {
    let rig_name = RigName::new(log.rig.clone()).map_err(|e| anyhow::anyhow!("phase log rig: {e}"))?;
    let (k_sensors, k_setpoint, k_piv) =
        (topics::sensors(&rig_name), topics::setpoint(&rig_name), topics::piv_frame(&rig_name));
    let mut phases: Vec<PhaseData> = log.phases.iter().cloned().map(PhaseData::new).collect();
    // Phases are in seq order: find by binary search.
    let starts: Vec<u64> = phases.iter().map(|p| p.outcome.start_seq).collect();
    let find = |seq: u64| -> Option<usize> {
        let i = starts.partition_point(|s| *s <= seq);
        i.checked_sub(1)
    };
    let mut bad = 0usize;
    let mut cp = [0f32; N_TAPS];
    let mut cp64 = [0f64; N_TAPS];
    for m in &contents.messages {
        let topic = &*m.topic;
        if topic == k_sensors {
            let Ok(f) = m.decode::<SensorFrame>() else {
                bad += 1;
                continue;
            };
            let Some(pi) = find(f.seq) else { continue };
            let p = &mut phases[pi];
            let Some(i) = p.index(f.seq) else { continue };
            p.drag_n[i] = f64::from(f.drag_n);
            p.base_pressure_pa[i] = aero::mean_base_pressure(&f.pressure_pa, rig).map_or(f64::NAN, f64::from);
            p.cop_z[i] = aero::cop_z(&f.pressure_pa, rig).map_or(f64::NAN, f64::from);
            p.flap_power_w[i] = f64::from(f.total_flap_power_w());
            p.frames += 1;
            let n = p.frames as f64;
            p.u_inf_mps = if n == 1.0 {
                f64::from(f.u_inf_mps)
            } else {
                p.u_inf_mps + (f64::from(f.u_inf_mps) - p.u_inf_mps) / n
            };
            p.rho_kgm3 =
                if n == 1.0 { f64::from(f.rho_kgm3) } else { p.rho_kgm3 + (f64::from(f.rho_kgm3) - p.rho_kgm3) / n };
            if f.seq >= p.outcome.measured_from_seq {
                let q = aero::dynamic_pressure(f.rho_kgm3, f.u_inf_mps);
                if aero::pressure_coefficients_into(&f.pressure_pa, q, &mut cp) {
                    cp64.iter_mut().zip(&cp).for_each(|(d, c)| *d = f64::from(*c));
                    // Length is N_TAPS by construction: push cannot fail here.
                    let _ = p.taps.push(&cp64);
                }
            }
        } else if topic == k_setpoint {
            let Ok(s) = m.decode::<FlapSetpoint>() else {
                bad += 1;
                continue;
            };
            if let Some(pi) = find(s.seq) {
                if let Some(i) = phases[pi].index(s.seq) {
                    phases[pi].action[i] = [f64::from(s.action[0]), f64::from(s.action[1])];
                }
            }
        } else if topic == k_piv {
            match m.decode::<PivFrame>() {
                Ok(f) => {
                    if let Some(pi) = find(f.seq) {
                        phases[pi].piv.push(f);
                    }
                }
                Err(_) => bad += 1,
            }
        }
    }
    Ok((phases, bad))
}
