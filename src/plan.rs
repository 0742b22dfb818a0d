//! A scenario expanded into the flat list of phases the conductor drives, and the phase
//! log (`phases.json`) it leaves in the run folder for the report.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::scenario::{PhaseKind, Protocol, Reference, Scenario, ScenarioError};

/// Rig ticks per second of rig time (the PXI's and the simulator's 100 Hz).
pub const TICKS_PER_S: f64 = 100.0;

/// One phase as planned.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Phase {
    pub index: usize,
    /// Unique, readable: e.g. `u15/r2/proportional/control`.
    pub name: String,
    pub kind: PhaseKind,
    /// What the report groups repeats by (controller and its parameters).
    pub group: String,
    pub controller: String,
    pub params: BTreeMap<String, f64>,
    pub deterministic: bool,
    /// Planned length in ticks (`update` phases: the least; they last until the learner is ready).
    pub ticks: u64,
    /// Ticks at the start left out of the statistics.
    pub settle_ticks: u64,
    pub u_inf_mps: f64,
    /// Re-initialise the simulator with this seed at the start of the phase.
    pub reset_seed: Option<u64>,
    pub no_flaps: bool,
    pub repeat: u32,
    pub episode: u64,
    /// `control`: its reference phase; `replay`: the control phase it plays back.
    pub of: Option<usize>,
    /// Record this phase's commands (a later replay plays them).
    pub record_commands: bool,
    /// PIV bursts at the start of the phase.
    pub piv: bool,
}

/// What happened in a phase (the phase log's entries).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhaseOutcome {
    #[serde(flatten)]
    pub phase: Phase,
    /// First and one-past-last rig tick of the phase.
    pub start_seq: u64,
    pub end_seq: u64,
    /// First tick answered by the requested controller (None: never seen).
    pub switched_seq: Option<u64>,
    /// Statistics start here: max(start + settle, switched).
    pub measured_from_seq: u64,
    pub wall_s: f64,
    /// The replay file written from this phase's commands.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub commands_file: Option<String>,
    /// The newest policy version seen answering in this phase.
    #[serde(default)]
    pub policy_version: u64,
}

/// The phase log written as `phases.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhaseLog {
    pub scenario: String,
    pub protocol: Protocol,
    pub rig: String,
    pub clock: String,
    pub objective: crate::scenario::Objective,
    pub phases: Vec<PhaseOutcome>,
    /// Rig seconds / wall seconds over the run.
    pub speedup: f64,
    pub complete: bool,
}

fn ticks(seconds: f64) -> u64 {
    (seconds * TICKS_PER_S).round() as u64
}

fn group_label(controller: &str, params: &BTreeMap<String, f64>) -> String {
    if params.is_empty() {
        return controller.to_string();
    }
    let p: Vec<String> = params.iter().map(|(k, v)| format!("{k}={v}")).collect();
    format!("{controller} {}", p.join(" "))
}

struct Builder<'a> {
    s: &'a Scenario,
    phases: Vec<Phase>,
}

impl Builder<'_> {
    #[allow(clippy::too_many_arguments)]
    fn push(
        &mut self,
        name: String,
        kind: PhaseKind,
        controller: &str,
        params: BTreeMap<String, f64>,
        u: f64,
        reset_seed: Option<u64>,
        repeat: u32,
        of: Option<usize>,
    ) -> usize {
        let index = self.phases.len();
        let no_flaps = kind == PhaseKind::Reference && self.s.reference == Reference::NoFlaps;
        let piv = self.s.piv.as_ref().is_some_and(|p| p.kinds.contains(&kind));
        let group = match kind {
            PhaseKind::Reference if no_flaps => "no flaps".to_string(),
            PhaseKind::Reference => "uncontrolled".to_string(),
            PhaseKind::Replay => format!("replay of {}", group_label(controller, &params)),
            _ => group_label(controller, &params),
        };
        self.phases.push(Phase {
            index,
            name,
            kind,
            group,
            controller: if kind == PhaseKind::Replay { "replay".into() } else { controller.into() },
            params,
            deterministic: self.s.deterministic,
            ticks: ticks(self.s.phase_seconds),
            settle_ticks: ticks(self.s.settle_seconds),
            u_inf_mps: u,
            reset_seed,
            no_flaps,
            repeat,
            episode: 0,
            of,
            record_commands: false,
            piv,
        });
        index
    }
}

/// Expands a validated scenario into phases.
pub fn expand(s: &Scenario) -> Result<Vec<Phase>, ScenarioError> {
    let tuned = s.tuned_params()?;
    let mut b = Builder { s, phases: Vec::new() };
    let none = BTreeMap::new;
    match s.protocol {
        Protocol::Paired => {
            for &u in &s.speeds {
                for r in 0..s.repeats {
                    for c in &s.controllers {
                        let seed = s.seed + u64::from(r);
                        let tag = format!("u{u}/r{}/{c}", r + 1);
                        let reference = b.push(
                            format!("{tag}/reference"),
                            PhaseKind::Reference,
                            "neutral",
                            none(),
                            u,
                            Some(seed),
                            r,
                            None,
                        );
                        // The controlled phase starts from the same initial condition.
                        b.push(
                            format!("{tag}/control"),
                            PhaseKind::Control,
                            c,
                            s.params_for(c, &tuned),
                            u,
                            Some(seed),
                            r,
                            Some(reference),
                        );
                    }
                }
            }
        }
        Protocol::Replay => {
            let c = &s.controllers[0];
            let (a, z) = (s.seeds[0], s.seeds[1]);
            let u = s.speeds[0];
            let params = s.params_for(c, &tuned);
            for r in 0..s.repeats {
                let tag = format!("r{}", r + 1);
                let off = u64::from(r) * 1000;
                let ref_a = b.push(
                    format!("{tag}/closed/reference"),
                    PhaseKind::Reference,
                    "neutral",
                    none(),
                    u,
                    Some(a + off),
                    r,
                    None,
                );
                let closed = b.push(
                    format!("{tag}/closed/control"),
                    PhaseKind::Control,
                    c,
                    params.clone(),
                    u,
                    Some(a + off),
                    r,
                    Some(ref_a),
                );
                b.phases[closed].record_commands = true;
                let ref_z = b.push(
                    format!("{tag}/replay/reference"),
                    PhaseKind::Reference,
                    "neutral",
                    none(),
                    u,
                    Some(z + off),
                    r,
                    None,
                );
                let rp = b.push(
                    format!("{tag}/replay/replay"),
                    PhaseKind::Replay,
                    c,
                    params.clone(),
                    u,
                    Some(z + off),
                    r,
                    Some(closed),
                );
                // The report pairs a replay with the reference run from its own seed.
                b.phases[rp].group = format!("replay of {}", b.phases[closed].group);
                let _ = ref_z;
            }
        }
        Protocol::Tune => {
            let u = s.speeds[0];
            for r in 0..s.repeats {
                let seed = s.seed + u64::from(r);
                let reference = b.push(
                    format!("r{}/reference", r + 1),
                    PhaseKind::Reference,
                    "neutral",
                    none(),
                    u,
                    Some(seed),
                    r,
                    None,
                );
                for (c, grid) in &s.grid {
                    for point in grid_points(grid) {
                        let mut params = s.params_for(c, &tuned);
                        params.extend(point);
                        let name = format!("r{}/{}", r + 1, group_label(c, &params).replace(' ', "/"));
                        b.push(name, PhaseKind::Control, c, params, u, Some(seed), r, Some(reference));
                    }
                }
            }
        }
        Protocol::Episodes => {
            let episodes = s.episodes.unwrap_or(1);
            let u = s.speeds[0];
            for e in 0..u64::from(episodes) {
                let reset = if e == 0 { Some(s.seed) } else { None };
                let i =
                    b.push(format!("e{}/baseline", e + 1), PhaseKind::Baseline, "neutral", none(), u, reset, 0, None);
                b.phases[i].ticks = ticks(s.baseline_seconds);
                b.phases[i].settle_ticks = 0;
                let i = b.push(
                    format!("e{}/interaction", e + 1),
                    PhaseKind::Interaction,
                    "policy",
                    none(),
                    u,
                    None,
                    0,
                    None,
                );
                b.phases[i].ticks = s.interaction_ticks;
                b.phases[i].settle_ticks = 0;
                b.phases[i].deterministic = false;
                let i = b.push(format!("e{}/update", e + 1), PhaseKind::Update, "neutral", none(), u, None, 0, None);
                b.phases[i].ticks = 1;
                b.phases[i].settle_ticks = 0;
                for p in &mut b.phases[i - 2..=i] {
                    p.episode = e + 1;
                }
            }
        }
        Protocol::Sequence => {
            let mut by_name: BTreeMap<&str, usize> = BTreeMap::new();
            for spec in &s.phases {
                let controller = spec.controller.clone().unwrap_or_else(|| "neutral".into());
                let of = spec.of.as_deref().and_then(|n| by_name.get(n).copied());
                let params = s.params_for(&controller, &tuned);
                let u = spec.u_inf_mps.unwrap_or(s.speeds[0]);
                let i = b.push(spec.name.clone(), spec.kind, &controller, params, u, spec.seed, 0, of);
                if let Some(sec) = spec.seconds {
                    b.phases[i].ticks = ticks(sec);
                    b.phases[i].settle_ticks = b.phases[i].settle_ticks.min(b.phases[i].ticks / 2);
                }
                b.phases[i].no_flaps = spec.no_flaps;
                if spec.kind == PhaseKind::Replay {
                    if let Some(o) = of {
                        b.phases[o].record_commands = true;
                        b.phases[i].group = format!("replay of {}", b.phases[o].group);
                        b.phases[i].params = BTreeMap::new();
                    }
                }
                by_name.insert(&spec.name, i);
            }
        }
    }
    Ok(b.phases)
}

/// The product of a parameter grid, in a stable order.
fn grid_points(grid: &BTreeMap<String, Vec<f64>>) -> Vec<BTreeMap<String, f64>> {
    let mut out = vec![BTreeMap::new()];
    for (k, vals) in grid {
        out = out
            .into_iter()
            .flat_map(|p| {
                vals.iter().map(move |v| {
                    let mut q = p.clone();
                    q.insert(k.clone(), *v);
                    q
                })
            })
            .collect();
    }
    out
}

/// Total planned rig ticks.
pub fn total_ticks(phases: &[Phase]) -> u64 {
    phases.iter().map(|p| p.ticks).sum()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use std::path::Path;

    fn scenario(text: &str, sets: &[&str]) -> Scenario {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("s.toml");
        std::fs::write(&p, text).unwrap();
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        Scenario::load(Path::new(&p), &sets).unwrap()
    }

    #[test]
    fn paired_alternates_reference_and_control_from_the_same_seed() {
        let s = scenario(
            "name = \"p\"\nprotocol = \"paired\"\ncontrollers = [\"proportional\", \"filtered\"]\nrepeats = 2\nphase_seconds = 10\nsettle_seconds = 1\n[params.filtered]\ncorner_hz = 3\n",
            &[],
        );
        let p = expand(&s).unwrap();
        assert_eq!(p.len(), 8);
        assert_eq!(p[0].kind, PhaseKind::Reference);
        assert_eq!((p[1].kind, p[1].of, p[1].reset_seed), (PhaseKind::Control, Some(0), p[0].reset_seed));
        assert_eq!(p[3].group, "filtered corner_hz=3");
        assert_eq!(p[4].reset_seed, Some(2));
        assert_eq!((p[0].ticks, p[0].settle_ticks), (1000, 100));
        assert_eq!(total_ticks(&p), 8000);
    }

    #[test]
    fn replay_records_then_plays_back_from_another_seed() {
        let s = scenario("name = \"r\"\nprotocol = \"replay\"\ncontroller = \"filtered\"\nseeds = [1, 7]\n", &[]);
        let p = expand(&s).unwrap();
        assert_eq!(p.len(), 4);
        assert!(p[1].record_commands);
        assert_eq!((p[3].kind, p[3].of, p[3].controller.as_str()), (PhaseKind::Replay, Some(1), "replay"));
        assert_eq!(p[3].reset_seed, Some(7));
        assert_eq!(p[3].group, "replay of filtered");
    }

    #[test]
    fn tune_spans_the_grid_against_one_reference() {
        let s = scenario(
            "name = \"t\"\nprotocol = \"tune\"\n[grid.proportional]\ngain = [1, 2]\n[grid.filtered]\ngain = [1, 2]\ncorner_hz = [2, 4, 8]\n",
            &[],
        );
        let p = expand(&s).unwrap();
        assert_eq!(p.len(), 1 + 2 + 6);
        assert!(p[1..].iter().all(|x| x.of == Some(0) && x.reset_seed == Some(1)));
        assert_eq!(p.iter().filter(|x| x.controller == "filtered").count(), 6);
    }

    #[test]
    fn episodes_repeat_baseline_interaction_update() {
        let s = scenario("name = \"e\"\nprotocol = \"episodes\"\nepisodes = 2\ninteraction_ticks = 50\n", &[]);
        let p = expand(&s).unwrap();
        let kinds: Vec<PhaseKind> = p.iter().map(|x| x.kind).collect();
        use PhaseKind::*;
        assert_eq!(kinds, vec![Baseline, Interaction, Update, Baseline, Interaction, Update]);
        assert_eq!((p[1].ticks, p[1].deterministic, p[4].episode), (50, false, 2));
    }
}
