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

/// What a protocol asks of one phase; [`Builder::push`] fills in the rest from the
/// scenario (length, settling, determinism, PIV, group).
struct Planned<'c> {
    name: String,
    kind: PhaseKind,
    controller: &'c str,
    params: BTreeMap<String, f64>,
    u: f64,
    reset_seed: Option<u64>,
    repeat: u32,
    of: Option<usize>,
}

impl Planned<'_> {
    /// A phase of `kind` at `u` with neutral flaps, no reset, repeat 0, of nothing.
    fn new(kind: PhaseKind, u: f64) -> Self {
        Self {
            name: String::new(),
            kind,
            controller: "neutral",
            params: BTreeMap::new(),
            u,
            reset_seed: None,
            repeat: 0,
            of: None,
        }
    }
}

struct Builder<'a> {
    s: &'a Scenario,
    tuned: BTreeMap<String, BTreeMap<String, f64>>,
    phases: Vec<Phase>,
}

impl Builder<'_> {
    /// A controller's parameters: the scenario's over the tuned file's.
    fn params(&self, controller: &str) -> BTreeMap<String, f64> {
        self.s.params_for(controller, &self.tuned)
    }

    fn push(&mut self, p: Planned<'_>) -> usize {
        let index = self.phases.len();
        let kind = p.kind;
        let no_flaps = kind == PhaseKind::Reference && self.s.reference == Reference::NoFlaps;
        let piv = self.s.piv.as_ref().is_some_and(|v| v.kinds.contains(&kind));
        let group = match kind {
            PhaseKind::Reference if no_flaps => "no flaps".to_string(),
            PhaseKind::Reference => "uncontrolled".to_string(),
            PhaseKind::Replay => format!("replay of {}", group_label(p.controller, &p.params)),
            _ => group_label(p.controller, &p.params),
        };
        self.phases.push(Phase {
            index,
            name: p.name,
            kind,
            group,
            controller: if kind == PhaseKind::Replay { "replay".into() } else { p.controller.into() },
            params: p.params,
            deterministic: self.s.deterministic,
            ticks: ticks(self.s.phase_seconds),
            settle_ticks: ticks(self.s.settle_seconds),
            u_inf_mps: p.u,
            reset_seed: p.reset_seed,
            no_flaps,
            repeat: p.repeat,
            episode: 0,
            of: p.of,
            record_commands: false,
            piv,
        });
        index
    }

    /// An uncontrolled phase, then `controller`'s from the same seed, paired with it.
    fn pair(
        &mut self,
        tag: &str,
        controller: &str,
        params: BTreeMap<String, f64>,
        u: f64,
        seed: u64,
        repeat: u32,
    ) -> usize {
        let reference = self.push(Planned {
            name: format!("{tag}/reference"),
            reset_seed: Some(seed),
            repeat,
            ..Planned::new(PhaseKind::Reference, u)
        });
        self.push(Planned {
            name: format!("{tag}/control"),
            controller,
            params,
            reset_seed: Some(seed),
            repeat,
            of: Some(reference),
            ..Planned::new(PhaseKind::Control, u)
        })
    }
}

/// Expands a validated scenario into phases.
pub fn expand(s: &Scenario) -> Result<Vec<Phase>, ScenarioError> {
    let mut b = Builder { s, tuned: s.tuned_params()?, phases: Vec::new() };
    match s.protocol {
        Protocol::Paired => paired(&mut b),
        Protocol::Replay => replay(&mut b),
        Protocol::Tune => tune(&mut b),
        Protocol::Episodes => episodes(&mut b),
        Protocol::Sequence => sequence(&mut b),
    }
    Ok(b.phases)
}

/// Per speed, repeat and controller: uncontrolled, then controlled from the same seed.
fn paired(b: &mut Builder<'_>) {
    let s = b.s;
    for &u in &s.speeds {
        for r in 0..s.repeats {
            for c in &s.controllers {
                let params = b.params(c);
                b.pair(&format!("u{u}/r{}/{c}", r + 1), c, params, u, s.seed + u64::from(r), r);
            }
        }
    }
}

/// Per repeat: the closed loop paired from the first seed, recording its commands, then
/// those commands replayed open loop, paired from the second seed.
fn replay(b: &mut Builder<'_>) {
    let s = b.s;
    let (c, u) = (&s.controllers[0], s.speeds[0]);
    let (a, z) = (s.seeds[0], s.seeds[1]);
    for r in 0..s.repeats {
        let off = u64::from(r) * 1000;
        let closed = b.pair(&format!("r{}/closed", r + 1), c, b.params(c), u, a + off, r);
        b.phases[closed].record_commands = true;
        let tag = format!("r{}/replay", r + 1);
        b.push(Planned {
            name: format!("{tag}/reference"),
            reset_seed: Some(z + off),
            repeat: r,
            ..Planned::new(PhaseKind::Reference, u)
        });
        let rp = b.push(Planned {
            name: format!("{tag}/replay"),
            controller: c,
            params: b.params(c),
            reset_seed: Some(z + off),
            repeat: r,
            of: Some(closed),
            ..Planned::new(PhaseKind::Replay, u)
        });
        // The report pairs a replay with the reference run from its own seed.
        b.phases[rp].group = format!("replay of {}", b.phases[closed].group);
    }
}

/// Per repeat: one uncontrolled phase, then every grid point of every controller
/// against it from the same seed.
fn tune(b: &mut Builder<'_>) {
    let s = b.s;
    let u = s.speeds[0];
    for r in 0..s.repeats {
        let seed = s.seed + u64::from(r);
        let reference = b.push(Planned {
            name: format!("r{}/reference", r + 1),
            reset_seed: Some(seed),
            repeat: r,
            ..Planned::new(PhaseKind::Reference, u)
        });
        for (c, grid) in &s.grid {
            for point in grid_points(grid) {
                let mut params = b.params(c);
                params.extend(point);
                b.push(Planned {
                    name: format!("r{}/{}", r + 1, group_label(c, &params).replace(' ', "/")),
                    controller: c,
                    params,
                    reset_seed: Some(seed),
                    repeat: r,
                    of: Some(reference),
                    ..Planned::new(PhaseKind::Control, u)
                });
            }
        }
    }
}

/// Per episode: baseline (neutral), interaction (the stochastic policy), update (until
/// the learner is ready); the simulator is seeded once, at the first.
fn episodes(b: &mut Builder<'_>) {
    let s = b.s;
    let u = s.speeds[0];
    for e in 0..u64::from(s.episodes.unwrap_or(1)) {
        let at = |kind, what: &str| Planned { name: format!("e{}/{what}", e + 1), ..Planned::new(kind, u) };
        let baseline =
            b.push(Planned { reset_seed: (e == 0).then_some(s.seed), ..at(PhaseKind::Baseline, "baseline") });
        let interaction = b.push(Planned { controller: "policy", ..at(PhaseKind::Interaction, "interaction") });
        let update = b.push(at(PhaseKind::Update, "update"));
        for (i, t) in [(baseline, ticks(s.baseline_seconds)), (interaction, s.interaction_ticks), (update, 1)] {
            b.phases[i].ticks = t;
        }
        b.phases[interaction].deterministic = false;
        for p in &mut b.phases[baseline..=update] {
            p.settle_ticks = 0;
            p.episode = e + 1;
        }
    }
}

/// The scenario's own phases in order; `of` names an earlier phase.
fn sequence(b: &mut Builder<'_>) {
    let s = b.s;
    let mut by_name: BTreeMap<&str, usize> = BTreeMap::new();
    for spec in &s.phases {
        let controller = spec.controller.as_deref().unwrap_or("neutral");
        let of = spec.of.as_deref().and_then(|n| by_name.get(n).copied());
        let i = b.push(Planned {
            name: spec.name.clone(),
            controller,
            params: b.params(controller),
            reset_seed: spec.seed,
            of,
            ..Planned::new(spec.kind, spec.u_inf_mps.unwrap_or(s.speeds[0]))
        });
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
    fn sequence_plans_its_own_phases_and_links_a_replay_to_what_it_replays() {
        let s = scenario(
            concat!(
                "name = \"s\"\nprotocol = \"sequence\"\nphase_seconds = 10\nsettle_seconds = 4\n",
                "[[phase]]\nname = \"ref\"\nkind = \"reference\"\nseed = 5\n",
                "[[phase]]\nname = \"loop\"\nkind = \"control\"\ncontroller = \"proportional\"\nof = \"ref\"\nseconds = 6\n",
                "[[phase]]\nname = \"open\"\nkind = \"replay\"\ncontroller = \"proportional\"\nof = \"loop\"\nu_inf_mps = 20\n",
            ),
            &[],
        );
        let p = expand(&s).unwrap();
        assert_eq!(p.len(), 3);
        assert_eq!((p[0].controller.as_str(), p[0].reset_seed, p[0].ticks), ("neutral", Some(5), 1000));
        // Its own length; settling at most half of it.
        assert_eq!((p[1].of, p[1].ticks, p[1].settle_ticks), (Some(0), 600, 300));
        assert!(p[1].record_commands && !p[0].record_commands);
        assert_eq!((p[2].of, p[2].controller.as_str(), p[2].u_inf_mps), (Some(1), "replay", 20.0));
        assert_eq!(p[2].group, format!("replay of {}", p[1].group));
        assert!(p[2].params.is_empty());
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
