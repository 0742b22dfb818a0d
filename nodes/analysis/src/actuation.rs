//! What a controller does with the flaps, split as the paper's state–action map splits it:
//! the symmetric part `u_s = (left + right)/2` (a boat-tail deflection, no feedback needed)
//! and the antisymmetric part `u_a = (left − right)/2` (what pushes the wake sideways), and
//! how `u_a` follows CoP_z (the symmetry-breaking measure every CoP_z baseline feeds back).
//!
//! A steady symmetric deflection with a dither shows a large `⟨u_s⟩`, a small `std u_a`
//! and `corr(u_a, CoP_z) ≈ 0`; opposition feedback shows a `u_a` correlated with CoP_z and
//! a gain `du_a/dCoP_z` of the law's sign. Commands are the normalised ones (1 = the flap
//! limit, 15° on the lab's rig); the correlation is at lag 0 over the controlled phase
//! (a low-passed law lags CoP_z by tens of milliseconds, much less than the wake's
//! switching time), so it describes the closed loop and cannot by itself tell feedback
//! from the wake following an open-loop command: the open-loop replay does that.

use serde::{Deserialize, Serialize};

use crate::metrics::Stat;
use crate::phase::PhaseSeries;
use crate::signal::hold_gaps;
use crate::AnalysisError;

/// One phase's actuation statistics.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Actuation {
    /// Mean of the symmetric command `(left + right)/2`.
    pub sym_mean: f64,
    /// Its standard deviation over the phase.
    pub sym_std: f64,
    /// Mean of the antisymmetric command `(left − right)/2`.
    pub anti_mean: f64,
    /// Its standard deviation over the phase.
    pub anti_std: f64,
    /// Pearson correlation of `u_a` with CoP_z; `None` when either does not vary.
    pub anti_cop_corr: Option<f64>,
    /// Least-squares slope `du_a/dCoP_z` (command units per unit CoP_z); `None` when
    /// CoP_z does not vary.
    pub anti_cop_gain: Option<f64>,
}

fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len() as f64
}

/// Population (co)variance of two equal-length series.
fn covariance(x: &[f64], y: &[f64]) -> f64 {
    let (mx, my) = (mean(x), mean(y));
    x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum::<f64>() / x.len() as f64
}

impl Actuation {
    /// From a phase's command and CoP_z; a non-finite sample (a lost tick) holds the
    /// previous value. Errors: fewer than 2 ticks, a series with no finite value.
    pub fn of(phase: &PhaseSeries) -> Result<Actuation, AnalysisError> {
        Self::of_series(&phase.cop_z, &phase.command)
    }

    /// [`Actuation::of`] from the two series alone.
    pub fn of_series(cop_z: &[f64], command: &[[f64; 2]]) -> Result<Actuation, AnalysisError> {
        let n = command.len();
        if n < 2 {
            return Err(AnalysisError::invalid("command", format!("{n} ticks, need at least 2")));
        }
        if cop_z.len() != n {
            return Err(AnalysisError::length("cop_z", cop_z.len(), n));
        }
        let held = |x: Vec<f64>, what: &str| hold_gaps(&x).ok_or_else(|| AnalysisError::not_finite(what));
        let sym = held(command.iter().map(|c| (c[0] + c[1]) / 2.0).collect(), "symmetric command")?;
        let anti = held(command.iter().map(|c| (c[0] - c[1]) / 2.0).collect(), "antisymmetric command")?;
        let cop = held(cop_z.to_vec(), "cop_z")?;
        let (var_a, var_c) = (covariance(&anti, &anti), covariance(&cop, &cop));
        let cov = covariance(&anti, &cop);
        // Below this a series is constant up to rounding.
        let varies = |v: f64| v > 1e-18;
        Ok(Actuation {
            sym_mean: mean(&sym),
            sym_std: covariance(&sym, &sym).sqrt(),
            anti_mean: mean(&anti),
            anti_std: var_a.sqrt(),
            anti_cop_corr: (varies(var_a) && varies(var_c)).then(|| cov / (var_a * var_c).sqrt()),
            anti_cop_gain: varies(var_c).then(|| cov / var_c),
        })
    }
}

/// [`Actuation`] over the repeats of one controller: each statistic's mean ± std.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ActuationSummary {
    /// Repeats summarised.
    pub n: usize,
    /// ⟨u_s⟩ over repeats.
    pub sym_mean: Option<Stat>,
    /// std u_s over repeats.
    pub sym_std: Option<Stat>,
    /// ⟨u_a⟩ over repeats.
    pub anti_mean: Option<Stat>,
    /// std u_a over repeats.
    pub anti_std: Option<Stat>,
    /// corr(u_a, CoP_z) over the repeats that had it.
    pub anti_cop_corr: Option<Stat>,
    /// du_a/dCoP_z over the repeats that had it.
    pub anti_cop_gain: Option<Stat>,
}

impl ActuationSummary {
    /// Summarises repeats. Errors on an empty slice.
    pub fn of(repeats: &[Actuation]) -> Result<ActuationSummary, AnalysisError> {
        if repeats.is_empty() {
            return Err(AnalysisError::empty("repeats to summarise"));
        }
        let col = |f: &dyn Fn(&Actuation) -> Option<f64>| Stat::of(&repeats.iter().filter_map(f).collect::<Vec<_>>());
        Ok(ActuationSummary {
            n: repeats.len(),
            sym_mean: col(&|a| Some(a.sym_mean)),
            sym_std: col(&|a| Some(a.sym_std)),
            anti_mean: col(&|a| Some(a.anti_mean)),
            anti_std: col(&|a| Some(a.anti_std)),
            anti_cop_corr: col(&|a| a.anti_cop_corr),
            anti_cop_gain: col(&|a| a.anti_cop_gain),
        })
    }

    fn cells(&self) -> [Option<Stat>; 6] {
        [self.sym_mean, self.sym_std, self.anti_mean, self.anti_std, self.anti_cop_corr, self.anti_cop_gain]
    }
}

/// The actuation table in Markdown, one row per controller (cells as the benchmark table's).
pub fn render_actuation_table(rows: &[(String, ActuationSummary)]) -> String {
    let mut out = String::from(
        "| Controller | n | ⟨u_s⟩ | std u_s | ⟨u_a⟩ | std u_a | corr(u_a, CoP_z) | du_a/dCoP_z |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for (name, s) in rows {
        out.push_str(&format!("| {} | {} |", name.replace('|', "\\|"), s.n));
        for stat in s.cells() {
            out.push_str(&format!(" {} |", crate::table::cell(stat, s.n, 3)));
        }
        out.push('\n');
    }
    out
}

/// The paper's state–action map, binned: the mean symmetric and antisymmetric command
/// against the symmetry-breaking measure (CoP_z in units of its own standard deviation,
/// so maps of different speeds and controllers share an axis). Opposition feedback shows
/// a `u_a` that falls through zero across the bins; a held deflection a flat `u_a` and a
/// flat `u_s`; a one-sided law (only the flap on the wake's side moves) a `u_s` that rises
/// with `|CoP_z|`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateActionMap {
    /// Standard deviation of CoP_z the bins are scaled by.
    pub cop_std: f64,
    /// From the most negative CoP_z to the most positive.
    pub bins: Vec<MapBin>,
}

/// One bin of a [`StateActionMap`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MapBin {
    /// Bin centre, CoP_z / std.
    pub centre: f64,
    /// Ticks in the bin.
    pub ticks: usize,
    /// Mean `u_s` of those ticks (`None` in an empty bin).
    pub sym_mean: Option<f64>,
    /// Mean `u_a` of those ticks (`None` in an empty bin).
    pub anti_mean: Option<f64>,
}

impl StateActionMap {
    /// `bins` equal bins over ±`half_width` standard deviations (ticks beyond go to the
    /// outer bins) from equal-length CoP_z and command series; non-finite ticks are left
    /// out. Errors: unequal lengths, fewer than 2 finite ticks, a CoP_z that does not vary,
    /// no bins or a non-positive width.
    pub fn of(cop_z: &[f64], command: &[[f64; 2]], bins: usize, half_width: f64) -> Result<Self, AnalysisError> {
        if cop_z.len() != command.len() {
            return Err(AnalysisError::length("command", command.len(), cop_z.len()));
        }
        if bins == 0 || !(half_width.is_finite() && half_width > 0.0) {
            return Err(AnalysisError::invalid("bins", format!("{bins} bins over ±{half_width}")));
        }
        let ticks: Vec<(f64, f64, f64)> = cop_z
            .iter()
            .zip(command)
            .map(|(c, u)| (*c, (u[0] + u[1]) / 2.0, (u[0] - u[1]) / 2.0))
            .filter(|(c, s, a)| c.is_finite() && s.is_finite() && a.is_finite())
            .collect();
        if ticks.len() < 2 {
            return Err(AnalysisError::invalid("cop_z", format!("{} finite ticks, need at least 2", ticks.len())));
        }
        let c: Vec<f64> = ticks.iter().map(|t| t.0).collect();
        let cop_std = covariance(&c, &c).sqrt();
        if cop_std <= 1e-12 {
            return Err(AnalysisError::invalid("cop_z", "does not vary"));
        }
        let width = 2.0 * half_width / bins as f64;
        let mut sums = vec![(0usize, 0.0, 0.0); bins];
        let centre = mean(&c);
        for (cz, s, a) in &ticks {
            let x = (cz - centre) / cop_std;
            let k = (((x + half_width) / width).floor().max(0.0) as usize).min(bins - 1);
            sums[k] = (sums[k].0 + 1, sums[k].1 + s, sums[k].2 + a);
        }
        let bins = sums
            .iter()
            .enumerate()
            .map(|(k, &(n, s, a))| MapBin {
                centre: -half_width + (k as f64 + 0.5) * width,
                ticks: n,
                sym_mean: (n > 0).then(|| s / n as f64),
                anti_mean: (n > 0).then(|| a / n as f64),
            })
            .collect();
        Ok(Self { cop_std, bins })
    }
}

/// A Markdown table of state–action maps, one column pair (⟨u_s⟩, ⟨u_a⟩) per labelled map;
/// the maps must share their bins.
pub fn render_state_action_table(maps: &[(String, StateActionMap)]) -> String {
    let Some((_, first)) = maps.first() else { return String::new() };
    let mut s = String::from("| CoP_z / std |");
    for (label, m) in maps {
        s.push_str(&format!(" {label} ⟨u_s⟩ | {label} ⟨u_a⟩ | (std CoP_z {:.4}) |", m.cop_std));
    }
    s.push_str("\n|---:|");
    s.push_str(&"---:|---:|---|".repeat(maps.len()));
    s.push('\n');
    let cell = |v: Option<f64>| v.map_or("–".to_string(), |x| format!("{x:+.3}"));
    for (k, b) in first.bins.iter().enumerate() {
        s.push_str(&format!("| {:+.2} |", b.centre));
        for (_, m) in maps {
            let bin = m.bins.get(k);
            let n = bin.map_or(0, |b| b.ticks);
            s.push_str(&format!(
                " {} | {} | {n} ticks |",
                cell(bin.and_then(|b| b.sym_mean)),
                cell(bin.and_then(|b| b.anti_mean))
            ));
        }
        s.push('\n');
    }
    s
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::phase::PhaseSetup;

    fn phase(cmd: impl Fn(usize, f64) -> [f64; 2]) -> PhaseSeries {
        let setup =
            PhaseSetup { dt_s: 0.01, u_inf_mps: 15.0, rho_kgm3: 1.225, area_m2: 0.03456, width_m: 0.216, n_taps: 1 };
        let mut s = PhaseSeries::new(setup);
        for i in 0..5000 {
            // A slowly switching CoP_z with a faster wobble.
            let cop = if (i / 700) % 2 == 0 { 0.02 } else { -0.02 } + 0.005 * (i as f64 * 0.3).sin();
            s.cop_z.push(cop);
            s.command.push(cmd(i, cop));
            s.drag_n.push(1.4);
            s.base_pressure_pa.push(-16.0);
            s.flap_power_w.push(0.1);
        }
        s
    }

    #[test]
    fn opposition_feedback_and_a_dithered_symmetric_hold_are_told_apart() {
        // u_a = −10 CoP_z on top of an offset of 0.4: left = 0.4 + u_a, right = 0.4 − u_a.
        let feedback = Actuation::of(&phase(|_, cop| [0.4 - 10.0 * cop, 0.4 + 10.0 * cop])).unwrap();
        assert!((feedback.sym_mean - 0.4).abs() < 1e-9 && feedback.sym_std < 1e-9);
        assert!((feedback.anti_cop_gain.unwrap() + 10.0).abs() < 1e-9, "{feedback:?}");
        assert!((feedback.anti_cop_corr.unwrap() + 1.0).abs() < 1e-9);
        // Both flaps at 0.85 with a dither that ignores the wake.
        let hold = Actuation::of(&phase(|i, _| {
            let d = 0.05 * ((i * 7919 % 101) as f64 / 50.0 - 1.0);
            [0.85 + d, 0.85 + d * 0.5]
        }))
        .unwrap();
        assert!((hold.sym_mean - 0.85).abs() < 0.01 && hold.anti_std > 0.005, "{hold:?}");
        assert!(hold.anti_cop_corr.unwrap().abs() < 0.1, "{hold:?}");
        // Flaps held still: no correlation to speak of; a lost tick is held over.
        let mut still = phase(|_, _| [0.3, 0.3]);
        still.command[10] = [f64::NAN, f64::NAN];
        let still = Actuation::of(&still).unwrap();
        assert_eq!((still.anti_cop_corr, still.anti_cop_gain), (None, Some(0.0)));
        assert!((still.sym_mean - 0.3).abs() < 1e-12);
    }

    #[test]
    fn the_table_has_a_row_per_controller_and_bad_phases_are_errors() {
        let a = Actuation::of(&phase(|_, cop| [-cop, cop])).unwrap();
        let s = ActuationSummary::of(&[a, a]).unwrap();
        let t = render_actuation_table(&[("filtered".into(), s)]);
        assert_eq!(t.lines().count(), 3);
        assert!(t.lines().nth(2).unwrap().starts_with("| filtered | 2 | 0.000 ± 0.000 |"), "{t}");
        assert!(ActuationSummary::of(&[]).is_err());
        let mut short = phase(|_, _| [0.0, 0.0]);
        short.cop_z.pop();
        assert!(matches!(Actuation::of(&short), Err(AnalysisError::Length { .. })));
        let mut lost = phase(|_, _| [0.0, 0.0]);
        lost.cop_z.iter_mut().for_each(|c| *c = f64::NAN);
        assert!(matches!(Actuation::of(&lost), Err(AnalysisError::NotFinite { .. })));
    }

    /// Opposition u_a = −k·CoP_z with a constant u_s: the map's u_a falls through zero
    /// with the law's slope, u_s is flat, and every tick lands in a bin.
    #[test]
    fn the_state_action_map_shows_an_opposition_law_and_a_held_deflection() {
        let n = 20_000;
        let cop: Vec<f64> = (0..n).map(|i| 0.02 * ((i as f64) * 0.37).sin()).collect();
        let std = (cop.iter().map(|c| c * c).sum::<f64>() / n as f64).sqrt();
        let command: Vec<[f64; 2]> = cop.iter().map(|c| [0.5 - 10.0 * c, 0.5 + 10.0 * c]).collect();
        let m = StateActionMap::of(&cop, &command, 8, 2.0).unwrap();
        assert!((m.cop_std - std).abs() < 1e-3 * std, "std {} against {std}", m.cop_std);
        assert_eq!(m.bins.iter().map(|b| b.ticks).sum::<usize>(), n);
        let anti: Vec<f64> = m.bins.iter().filter_map(|b| b.anti_mean).collect();
        assert!(anti.len() >= 6, "{anti:?}");
        assert!(anti.windows(2).all(|w| w[1] < w[0]), "u_a must fall with CoP_z: {anti:?}");
        let half_bin = 0.5 * (4.0 / 8.0) * 10.0 * std;
        for b in m.bins.iter().filter(|b| b.ticks > 0 && b.centre.abs() < 1.5) {
            let expected = -10.0 * b.centre * std;
            let a = b.anti_mean.unwrap();
            assert!((a - expected).abs() < half_bin, "bin {}: {a} against {expected}", b.centre);
        }
        for b in m.bins.iter().filter(|b| b.ticks > 0) {
            assert!((b.sym_mean.unwrap() - 0.5).abs() < 1e-12);
        }
        let table = render_state_action_table(&[("policy".into(), m)]);
        assert_eq!(table.lines().count(), 2 + 8, "{table}");
    }

    #[test]
    fn the_state_action_map_refuses_what_it_cannot_bin() {
        let cop = vec![0.01; 100];
        let command = vec![[0.0, 0.0]; 100];
        assert!(StateActionMap::of(&cop, &command, 8, 2.0).is_err(), "a constant CoP_z has no scale");
        assert!(StateActionMap::of(&cop[..99], &command, 8, 2.0).is_err(), "lengths differ");
        let varying: Vec<f64> = (0..100).map(f64::from).collect();
        assert!(StateActionMap::of(&varying, &command, 8, 2.0).is_ok());
        assert!(StateActionMap::of(&varying, &command, 0, 2.0).is_err(), "no bins");
        assert!(StateActionMap::of(&varying, &command, 8, f64::NAN).is_err(), "no width");
    }
}
