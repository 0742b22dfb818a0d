//! `react-wake-sim headroom`: what the model leaves to a learned policy. Every baseline is
//! tuned on the same footing (grid search with a symmetric offset, drag objective, paired
//! against the uncontrolled wake from the same seed), then evaluated on fresh seeds next to
//! two references the policy server cannot run: a linear estimator on all 64 taps (what
//! information is worth) and a privileged law of the model's hidden state tuned by direct
//! search (what nonlinearity and full state are worth), and an open-loop replay of the
//! privileged commands (what feedback is worth).

use std::collections::BTreeMap;

use react_analysis::spectra::{dominant_strouhal_of, psd, segment_length, DEFAULT_MAX_SEGMENT};
use react_analysis::{mean, sample_std};
use react_wake_model::model::{FlowSetting, WakeModel};
use serde::Serialize;

use crate::bench_controllers::{Candidate, Plant};
use crate::probe::Probe;
use crate::simulate::{driven, probed, Driver, RunRecord, Warmup};

const W: f64 = 0.216;
const WARMUP_TICKS: u64 = 2_000;

mod files;
mod nelder_mead;

pub use files::{candidates_from_tuned, grids_from_scenario, markdown, tuned_toml, Grids};
use nelder_mead::nelder_mead;

/// Lengths and seeds of a headroom study.
#[derive(Debug, Clone, Serialize)]
pub struct HeadroomOptions {
    pub u_mps: f64,
    /// Per candidate while tuning: repeats × seconds (the tune-baselines scenario's 2 × 120 s).
    pub tune_repeats: u64,
    pub tune_seconds: f64,
    /// Evaluation of each tuned controller on fresh seeds (model-based's 3 × 600 s).
    pub eval_repeats: u64,
    pub eval_seconds: f64,
    /// Tuning uses seeds `seed..`, evaluation `seed + 100..`, replays `seed + 200..`.
    pub seed: u64,
    /// Direct-search evaluations of the privileged law.
    pub search_evaluations: usize,
    /// What tuning maximises, for every row alike.
    pub objective: Objective,
    pub threads: usize,
}

impl HeadroomOptions {
    /// Lengths and counts a study can run with; the error names the option.
    pub fn validate(&self) -> Result<(), String> {
        for (name, s) in [("tune-seconds", self.tune_seconds), ("eval-seconds", self.eval_seconds)] {
            if !(s.is_finite() && s >= 1.0) {
                return Err(format!("--{name}: expected at least 1 s of rig time, got {s}"));
            }
        }
        if self.tune_repeats == 0 || self.eval_repeats == 0 {
            return Err("--eval-repeats and the tuning repeats must be at least 1".into());
        }
        if self.search_evaluations < 8 {
            return Err(format!("--search-evaluations: expected at least 8, got {}", self.search_evaluations));
        }
        Ok(())
    }
}

/// What tuning maximises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Objective {
    /// Mean drag reduction.
    Drag,
    /// Mean net energy, drag power saved minus actuation power: the learner's reward.
    NetEnergy,
}

impl std::str::FromStr for Objective {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "drag" => Ok(Self::Drag),
            "net-energy" => Ok(Self::NetEnergy),
            other => Err(format!("unknown objective {other:?} (expected drag or net-energy)")),
        }
    }
}

impl Default for HeadroomOptions {
    fn default() -> Self {
        Self {
            u_mps: 15.0,
            tune_repeats: 2,
            tune_seconds: 120.0,
            eval_repeats: 3,
            eval_seconds: 600.0,
            seed: 11,
            search_evaluations: 120,
            objective: Objective::NetEnergy,
            threads: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        }
    }
}

/// One controlled run against the uncontrolled one from the same seed.
#[derive(Debug, Clone, Serialize)]
pub struct Paired {
    /// Drag reduction, % (positive = less drag).
    pub dd: f64,
    /// Base-pressure recovery, %.
    pub dp: f64,
    /// Actuation power as % of the aerodynamic power saved (NaN when nothing was saved).
    pub power_share: f64,
    /// Drag power saved minus actuation power, J per 10 minutes.
    pub e_net: f64,
    /// Premultiplied peak of the flap commands, St.
    pub st_max: f64,
    #[serde(skip)]
    pub actions: Vec<[f32; 2]>,
    /// CoP_z of every recorded tick (the state–action map reads it beside `actions`).
    #[serde(skip)]
    pub cop_z: Vec<f64>,
}

fn paired_of(reference: &RunRecord, r: &RunRecord) -> Paired {
    let u = r.u;
    let saved_w = (reference.mean_drag() - r.mean_drag()) * u;
    let power = r.mean_power();
    Paired {
        dd: 100.0 * (1.0 - r.mean_drag() / reference.mean_drag()),
        dp: 100.0 * (1.0 - r.mean_base() / reference.mean_base()),
        power_share: if saved_w > 0.0 { 100.0 * power / saved_w } else { f64::NAN },
        e_net: (saved_w - power) * 600.0,
        st_max: command_strouhal(&r.actions, u),
        actions: r.actions.clone(),
        cop_z: r.cop_z.clone(),
    }
}

/// St of the premultiplied PSD peak of both flap commands (the report's St_max).
pub fn command_strouhal(actions: &[[f32; 2]], u: f64) -> f64 {
    let flap = |k: usize| actions.iter().map(|a| f64::from(a[k])).collect::<Vec<f64>>();
    let (l, r) = (flap(0), flap(1));
    let seg = segment_length(l.len(), DEFAULT_MAX_SEGMENT);
    let spectrum = psd(&l, 100.0, seg).and_then(|mut s| psd(&r, 100.0, seg).and_then(|sr| s.add(&sr).map(|_| s)));
    spectrum.ok().and_then(|s| dominant_strouhal_of(&s, W, u, (0.005, 1.0)).ok().flatten()).unwrap_or(f64::NAN)
}

/// Runs every `(candidate, seed)` job on `threads` threads against the cached references.
fn run_jobs(
    plant: &Plant,
    o: &HeadroomOptions,
    seconds: f64,
    jobs: &[(Candidate, u64)],
    references: &BTreeMap<u64, RunRecord>,
) -> Result<Vec<Paired>, String> {
    let seeds: Vec<u64> = jobs.iter().map(|j| j.1).collect();
    let make = |i: usize| -> Result<Box<dyn Driver>, String> { Ok(jobs[i].0.driver(plant)? as Box<dyn Driver>) };
    run_paired(&plant.model, o.u_mps, seconds, o.threads, &seeds, &make, references)
}

/// Builds the driver of job `i` (on the worker thread that runs it, so a driver need not
/// be `Send`: a libtorch policy is built where it runs).
pub type DriverFactory<'a> = dyn Fn(usize) -> Result<Box<dyn Driver>, String> + Sync + 'a;

/// Runs job `i` from `seeds[i]` under `make(i)` at `u_mps`, `threads` at a time, each paired
/// against `references[seeds[i]]`; results in job order.
pub fn run_paired(
    proto: &WakeModel,
    u_mps: f64,
    seconds: f64,
    threads: usize,
    seeds: &[u64],
    make: &DriverFactory<'_>,
    references: &BTreeMap<u64, RunRecord>,
) -> Result<Vec<Paired>, String> {
    let flow = FlowSetting { u_inf_mps: u_mps, ..Default::default() };
    let ticks = (seconds * 100.0) as u64;
    let chunk = seeds.len().div_ceil(threads.max(1)).max(1);
    let indices: Vec<usize> = (0..seeds.len()).collect();
    let mut out: Vec<Result<Vec<Paired>, String>> = Vec::new();
    std::thread::scope(|s| {
        let handles: Vec<_> = indices
            .chunks(chunk)
            .map(|part| {
                s.spawn(move || {
                    part.iter()
                        .map(|&i| {
                            let mut d = make(i)?;
                            let warm = Warmup { ticks: WARMUP_TICKS, neutral: false };
                            let r = driven(proto, flow, seeds[i], warm, ticks, d.as_mut());
                            let reference = references.get(&seeds[i]).ok_or("no reference for a seed")?;
                            Ok(paired_of(reference, &r))
                        })
                        .collect::<Result<Vec<_>, String>>()
                })
            })
            .collect();
        for h in handles {
            out.push(h.join().unwrap_or_else(|_| Err("a worker thread panicked".into())));
        }
    });
    Ok(out.into_iter().collect::<Result<Vec<_>, _>>()?.into_iter().flatten().collect())
}

/// The uncontrolled runs of `seeds` at `u_mps` that [`run_paired`] compares against.
pub fn uncontrolled(proto: &WakeModel, u_mps: f64, seconds: f64, seeds: &[u64]) -> BTreeMap<u64, RunRecord> {
    let flow = FlowSetting { u_inf_mps: u_mps, ..Default::default() };
    let ticks = (seconds * 100.0) as u64;
    seeds.iter().map(|&s| (s, probed(proto, flow, s, WARMUP_TICKS, ticks, Probe::Neutral))).collect()
}

fn references(proto: &WakeModel, o: &HeadroomOptions, seconds: f64, seeds: &[u64]) -> BTreeMap<u64, RunRecord> {
    uncontrolled(proto, o.u_mps, seconds, seeds)
}

/// The tuning context: the model, options and the references of the tuning seeds.
pub struct Tuner<'a> {
    plant: &'a Plant,
    o: &'a HeadroomOptions,
    refs: BTreeMap<u64, RunRecord>,
    seeds: Vec<u64>,
}

impl std::fmt::Debug for Tuner<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tuner").field("seeds", &self.seeds).finish()
    }
}

impl<'a> Tuner<'a> {
    pub fn new(plant: &'a Plant, o: &'a HeadroomOptions) -> Self {
        let seeds: Vec<u64> = (0..o.tune_repeats).map(|r| o.seed + r).collect();
        Self { plant, o, refs: references(&plant.model, o, o.tune_seconds, &seeds), seeds }
    }

    /// The objective's mean over the tuning seeds of each candidate.
    pub fn score(&self, candidates: &[Candidate]) -> Result<Vec<f64>, String> {
        let jobs: Vec<(Candidate, u64)> =
            candidates.iter().flat_map(|c| self.seeds.iter().map(move |s| (c.clone(), *s))).collect();
        let res = run_jobs(self.plant, self.o, self.o.tune_seconds, &jobs, &self.refs)?;
        let n = self.seeds.len();
        let value = |p: &Paired| match self.o.objective {
            Objective::Drag => p.dd,
            Objective::NetEnergy => p.e_net,
        };
        Ok(res.chunks(n).map(|c| mean(&c.iter().map(value).collect::<Vec<_>>())).collect())
    }

    /// The best of a grid (the product of every parameter's values).
    pub fn best_of_grid(
        &self,
        controller: &str,
        grid: &BTreeMap<String, Vec<f64>>,
    ) -> Result<(Candidate, f64), String> {
        let candidates = grid_candidates(controller, grid);
        let scores = self.score(&candidates)?;
        best(candidates, scores).ok_or_else(|| format!("{controller}: empty grid"))
    }

    /// Nelder–Mead on the objective from `start` (parameter names and initial values, with
    /// the initial step of each).
    pub fn direct_search(&self, controller: &str, start: &[(&str, f64, f64)]) -> Result<(Candidate, f64), String> {
        let names: Vec<&str> = start.iter().map(|s| s.0).collect();
        let make =
            |x: &[f64]| Candidate::new(controller, &names.iter().zip(x).map(|(n, v)| (*n, *v)).collect::<Vec<_>>());
        let f = |xs: &[Vec<f64>]| -> Result<Vec<f64>, String> {
            let cs: Vec<Candidate> = xs.iter().map(|x| make(x)).collect();
            Ok(self.score(&cs)?.into_iter().map(|s| -s).collect())
        };
        let x0: Vec<f64> = start.iter().map(|s| s.1).collect();
        let steps: Vec<f64> = start.iter().map(|s| s.2).collect();
        let (x, fx) = nelder_mead(f, &x0, &steps, self.o.search_evaluations)?;
        Ok((make(&x), -fx))
    }
}

fn grid_candidates(controller: &str, grid: &BTreeMap<String, Vec<f64>>) -> Vec<Candidate> {
    let mut out = vec![BTreeMap::new()];
    for (k, values) in grid {
        out = out
            .into_iter()
            .flat_map(|p: BTreeMap<String, f64>| {
                values.iter().map(move |v| {
                    let mut q = p.clone();
                    q.insert(k.clone(), *v);
                    q
                })
            })
            .collect();
    }
    out.into_iter().map(|params| Candidate { controller: controller.into(), params }).collect()
}

fn best(candidates: Vec<Candidate>, scores: Vec<f64>) -> Option<(Candidate, f64)> {
    candidates.into_iter().zip(scores).filter(|(_, s)| s.is_finite()).max_by(|a, b| a.1.total_cmp(&b.1))
}

/// One row of the headroom table: a tuned controller evaluated on fresh seeds.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub role: String,
    pub candidate: Candidate,
    /// The objective's value while tuning.
    pub tuned_score: f64,
    pub runs: Vec<Paired>,
}

impl Row {
    fn stat(&self, f: impl Fn(&Paired) -> f64) -> (f64, f64) {
        let v: Vec<f64> = self.runs.iter().map(f).collect();
        (mean(&v), if v.len() > 1 { sample_std(&v) } else { 0.0 })
    }
    pub fn dd(&self) -> (f64, f64) {
        self.stat(|p| p.dd)
    }
    pub fn power_share(&self) -> (f64, f64) {
        self.stat(|p| p.power_share)
    }
    pub fn e_net(&self) -> (f64, f64) {
        self.stat(|p| p.e_net)
    }
}

/// The whole study's result.
#[derive(Debug, Clone, Serialize)]
pub struct Headroom {
    pub options: HeadroomOptions,
    pub rows: Vec<Row>,
}

impl Headroom {
    pub fn row(&self, role: &str) -> Option<&Row> {
        self.rows.iter().find(|r| r.role == role)
    }
}

/// Tunes every row, evaluates it on fresh seeds, replays the privileged commands.
pub fn study(plant: &Plant, o: &HeadroomOptions, grids: &Grids) -> Result<Headroom, String> {
    o.validate()?;
    // The estimator's fit first, outside the worker threads.
    plant.estimator();
    let tuner = Tuner::new(plant, o);
    let mut tuned: Vec<(String, Candidate, f64)> = Vec::new();
    for (controller, grid) in grids {
        let (c, s) = tuner.best_of_grid(controller, grid)?;
        tuned.push((controller.clone(), c, s));
    }
    let static_grid: BTreeMap<String, Vec<f64>> =
        [("offset".to_string(), (0..=10).map(|i| f64::from(i) * 0.1).collect())].into_iter().collect();
    let (c, s) = tuner.best_of_grid("static", &static_grid)?;
    tuned.push(("static".into(), c, s));
    if let Some(filtered) = grids.get("filtered") {
        let (c, s) = tuner.best_of_grid("estimator", filtered)?;
        tuned.push(("estimator".into(), c, s));
    }
    let (c, s) = tuner.direct_search(
        "privileged",
        &[("k_y", 0.5, 0.3), ("k_f", 0.0, 0.5), ("offset", 0.3, 0.2), ("sym_near", 0.0, 0.2), ("sym_follow", 0.0, 0.5)],
    )?;
    tuned.push(("privileged".into(), c, s));
    evaluate(plant, o, tuned)
}

fn evaluate(plant: &Plant, o: &HeadroomOptions, tuned: Vec<(String, Candidate, f64)>) -> Result<Headroom, String> {
    let seeds: Vec<u64> = (0..o.eval_repeats).map(|r| o.seed + 100 + r).collect();
    let refs = references(&plant.model, o, o.eval_seconds, &seeds);
    let mut rows = Vec::new();
    for (role, candidate, tuned_score) in tuned {
        let jobs: Vec<(Candidate, u64)> = seeds.iter().map(|s| (candidate.clone(), *s)).collect();
        let runs = run_jobs(plant, o, o.eval_seconds, &jobs, &refs)?;
        rows.push(Row { role, candidate, tuned_score, runs });
    }
    if let Some(p) = rows.iter().find(|r| r.role == "privileged").cloned() {
        rows.push(replay_row(&plant.model, o, &p));
    }
    Ok(Headroom { options: o.clone(), rows })
}

/// The privileged commands of each evaluation run played open loop from other seeds.
fn replay_row(proto: &WakeModel, o: &HeadroomOptions, privileged: &Row) -> Row {
    let flow = FlowSetting { u_inf_mps: o.u_mps, ..Default::default() };
    let ticks = (o.eval_seconds * 100.0) as u64;
    let runs = privileged
        .runs
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let seed = o.seed + 200 + i as u64;
            let reference = probed(proto, flow, seed, WARMUP_TICKS, ticks, Probe::Neutral);
            let r =
                probed(proto, flow, seed, WARMUP_TICKS, ticks, Probe::Replay { actions: p.actions.clone(), next: 0 });
            paired_of(&reference, &r)
        })
        .collect();
    Row { role: "privileged-replay".into(), candidate: Candidate::new("replay", &[]), tuned_score: f64::NAN, runs }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_grid_is_the_product_of_its_values() {
        let grid: BTreeMap<String, Vec<f64>> =
            [("a".to_string(), vec![1.0, 2.0]), ("b".to_string(), vec![3.0, 4.0, 5.0])].into_iter().collect();
        let c = grid_candidates("proportional", &grid);
        assert_eq!(c.len(), 6);
        assert!(c.iter().any(|c| c.params["a"] == 2.0 && c.params["b"] == 5.0));
    }
}
