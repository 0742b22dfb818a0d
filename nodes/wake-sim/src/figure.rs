//! `react-wake-sim plot`: the README's picture of the model: CoP_z time series at two
//! speeds, their PSD against St (collapse) and their PDF (bimodality).

use react_analysis::figures::{panels_png, Panel, Series};
use react_analysis::{density, moving_mean, psd};
use react_wake_model::model::{FlowSetting, WakeModel};
use react_wake_model::params::{ModelVersion, WakeParams};

use crate::probe::Probe;
use crate::simulate::probed;

pub fn plot(model: &WakeParams, out: &str, speeds: &[f64], seconds: f64, seed: u64) -> anyhow::Result<()> {
    let params = WakeModel::new(model.clone(), Default::default(), FlowSetting::default(), seed)?;
    let w = 0.216;
    let mut panels = Vec::new();
    let mut spectra = Vec::new();
    let mut pdf = Vec::new();
    for &u in speeds {
        let r = probed(
            &params,
            FlowSetting { u_inf_mps: u, ..Default::default() },
            seed,
            2_000,
            (seconds * 100.0) as u64,
            Probe::Neutral,
        );
        let shown = r.cop_z.len().min(6_000);
        let smooth = moving_mean(&r.cop_z, ((20.0 * 15.0 / u).round() as usize).max(1));
        panels.push(Panel {
            title: format!("CoP_z at U = {u} m/s (Re = {:.0})", u * w / 1.5e-5),
            x_label: "t (s)".into(),
            y_label: "CoP_z".into(),
            series: vec![
                Series { label: "100 Hz".into(), points: (0..shown).map(|i| (i as f64 * 0.01, r.cop_z[i])).collect() },
                Series {
                    label: "13.9 W/U moving mean".into(),
                    points: (0..shown).map(|i| (i as f64 * 0.01, smooth[i])).collect(),
                },
            ],
            log_x: false,
            log_y: false,
        });
        let nperseg = ((4096.0 * 15.0 / u) as usize).max(256);
        if let Ok(s) = psd(&r.cop_z, 100.0, nperseg) {
            spectra.push(Series {
                label: format!("{u} m/s"),
                points: s.freq_hz.iter().zip(&s.psd).skip(1).map(|(f, p)| (f * w / u, p * u / w)).collect(),
            });
        }
        let d = density(&r.cop_z, -0.12, 0.12, 60);
        pdf.push(Series {
            label: format!("{u} m/s"),
            points: d.iter().enumerate().map(|(i, v)| (-0.12 + (i as f64 + 0.5) * 0.004, *v)).collect(),
        });
    }
    panels.push(Panel {
        title: "PSD of CoP_z against St = fW/U".into(),
        x_label: "St".into(),
        y_label: "PSD (per unit St)".into(),
        series: spectra,
        log_x: true,
        log_y: true,
    });
    panels.push(Panel {
        title: "PDF of CoP_z".into(),
        x_label: "CoP_z".into(),
        y_label: "density".into(),
        series: pdf,
        log_x: false,
        log_y: false,
    });
    panels_png(std::path::Path::new(out), (1400, 900), 2, &panels)?;
    Ok(())
}

/// The tap shapes of both models (asymmetry, shedding, vertical, pumping) as 8 × 8 maps,
/// one row per model.
pub fn tap_shapes(out: &str) -> anyhow::Result<()> {
    use react_analysis::figures::{tap_maps_png, TapLayout, TapMap};
    let titles = ["asymmetry y", "shedding Re A", "vertical v", "pumping b (beyond uniform)"];
    let mut maps = Vec::new();
    let mut layout = None;
    for version in [ModelVersion::V1, ModelVersion::V2] {
        let p = WakeParams { model: version, ..WakeParams::default() };
        let m = WakeModel::new(p, Default::default(), FlowSetting::default(), 1)?;
        layout.get_or_insert_with(|| TapLayout {
            z_m: m.rig().taps.iter().map(|t| f64::from(t.z_m)).collect(),
            h_m: m.rig().taps.iter().map(|t| f64::from(t.h_m)).collect(),
        });
        let basis = m.tap_basis();
        for (t, shape) in titles.iter().zip(&basis[1..]) {
            let name = format!("{version:?}").to_lowercase();
            maps.push(TapMap { title: format!("{name}: {t}"), unit: "shape".into(), values: shape.to_vec() });
        }
    }
    let layout = layout.ok_or_else(|| anyhow::anyhow!("no model"))?;
    tap_maps_png(out, &layout, &maps, 4)?;
    Ok(())
}
