//! Scenario files: an experiment protocol in TOML, checked field by field before anything
//! starts, with `--set key=value` overrides, expanded into a flat list of phases
//! ([`crate::plan`]).
//!
//! One flat table per file. `protocol` picks the generator:
//! - `paired`: for every speed, controller and repeat, an uncontrolled reference phase then
//!   a controlled phase from the same initial condition (the paper's benchmark protocol);
//! - `replay`: closed loop from one initial condition, then its recorded commands replayed
//!   open loop from another (paper Methods, closed-loop strategy validation);
//! - `tune`: one reference and one controlled phase per point of a parameter grid;
//! - `episodes`: the online training loop (baseline, interaction, update until the learner
//!   is ready);
//! - `sequence`: explicit `[[phase]]` entries for protocols of your own.
//!
//! Durations are seconds of rig time (100 ticks per second), never wall clock.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

mod validate;

use validate::check_controller;

/// A scenario error: the file, the field and what is wrong.
#[derive(Debug, thiserror::Error)]
#[error("{file}: {field}: {problem}")]
pub struct ScenarioError {
    pub file: PathBuf,
    pub field: String,
    pub problem: String,
}

/// Which generator expands the scenario into phases.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Protocol {
    Paired,
    Replay,
    Tune,
    Episodes,
    Sequence,
}

/// What the uncontrolled reference phase of a pair is.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Reference {
    /// Flaps mounted, held at neutral (the usual baseline).
    #[default]
    Neutral,
    /// Flaps removed (simulator only): the passive effect of the flaps themselves.
    NoFlaps,
}

/// The simulator clock the run asks for.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ClockChoice {
    /// Lockstep when the graph has a simulator, else real time.
    #[default]
    Auto,
    Lockstep,
    Realtime,
}

/// What `tune` ranks candidates by.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Objective {
    /// Largest drag reduction.
    #[default]
    Drag,
    /// Largest net energy saved (drag power saved minus actuation power).
    NetEnergy,
}

/// PIV bursts requested at the start of some phases.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PivPlan {
    pub frames: u32,
    pub rate_hz: f32,
    #[serde(default = "one")]
    pub bursts: u32,
    #[serde(default)]
    pub interval_s: f32,
    /// Phase kinds that get bursts (e.g. ["reference", "control"]).
    pub kinds: Vec<PhaseKind>,
}

/// What a phase is for (also the report's role of the phase).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PhaseKind {
    /// Uncontrolled reference of a pair.
    Reference,
    /// A controller evaluated against its reference.
    Control,
    /// Open-loop replay of a recorded control phase.
    Replay,
    /// Episode baseline (flaps neutral, the reward's reference drag).
    Baseline,
    /// Episode interaction (stochastic policy, training data).
    Interaction,
    /// Episode update (flaps neutral until the learner reports ready).
    Update,
}

/// An explicit phase of a `sequence` scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhaseSpec {
    pub name: String,
    pub kind: PhaseKind,
    /// Controller of the phase [default: neutral for reference/baseline/update].
    #[serde(default)]
    pub controller: Option<String>,
    #[serde(default)]
    pub seconds: Option<f64>,
    #[serde(default)]
    pub u_inf_mps: Option<f64>,
    /// Re-initialise the simulator with this seed before the phase.
    #[serde(default)]
    pub seed: Option<u64>,
    #[serde(default)]
    pub no_flaps: bool,
    /// For `control`: the name of its reference phase; for `replay`: the phase replayed.
    #[serde(default)]
    pub of: Option<String>,
}

/// A scenario file. See the module docs and `scenarios/README.md`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    #[serde(default)]
    pub description: String,
    pub protocol: Protocol,
    /// Length of each benchmark phase, s of rig time.
    #[serde(default = "default_phase_seconds")]
    pub phase_seconds: f64,
    /// Start of each phase left out of its statistics (transient after a switch), s.
    #[serde(default = "default_settle_seconds")]
    pub settle_seconds: f64,
    #[serde(default = "one")]
    pub repeats: u32,
    /// Shorthand for `controllers = [controller]`; wins over `controllers` when both are set
    /// (so `--set controller=filtered` works on any scenario).
    #[serde(default)]
    pub controller: Option<String>,
    #[serde(default)]
    pub controllers: Vec<String>,
    /// Free-stream speeds, m/s (the simulator is set to each; a tunnel operator sets them).
    #[serde(default = "default_speeds")]
    pub speeds: Vec<f64>,
    /// Base seed: repeat r starts from seed + r (different initial conditions).
    #[serde(default = "one_u64")]
    pub seed: u64,
    /// `replay`: [closed-loop seed, replay seed].
    #[serde(default)]
    pub seeds: Vec<u64>,
    #[serde(default)]
    pub reference: Reference,
    /// `policy`: evaluate tanh(mean) (true) or sample.
    #[serde(default = "yes")]
    pub deterministic: bool,
    /// Controller parameters sent with each mode switch, by controller name.
    #[serde(default)]
    pub params: BTreeMap<String, BTreeMap<String, f64>>,
    /// A `tuned.toml` written by a `tune` run: its parameters apply where `params` is silent.
    #[serde(default)]
    pub baselines_file: Option<PathBuf>,
    /// `tune`: candidate values per controller and parameter (the grid is their product).
    #[serde(default)]
    pub grid: BTreeMap<String, BTreeMap<String, Vec<f64>>>,
    #[serde(default)]
    pub objective: Objective,
    #[serde(default)]
    pub clock: ClockChoice,
    /// The simulator's model for this experiment (`v1`, `v2`); unset: the manifest's. In
    /// the tunnel (no simulator node) it is ignored with a warning.
    #[serde(default)]
    pub simulator_model: Option<react_wake_model::ModelVersion>,
    #[serde(default)]
    pub piv: Option<PivPlan>,
    /// How many rigs of a deploy manifest with a `[rigs]` section run (each through every
    /// phase, at once); unset: the manifest's count.
    #[serde(default)]
    pub rigs: Option<usize>,
    /// `episodes`: the learner's node name when it runs in another graph on the same bus (a
    /// learner service, e.g. on a GPU host, that several rigs' runs join and leave); the run
    /// waits for it instead of starting one. Unset: the deploy manifest's learner node.
    #[serde(default)]
    pub learner: Option<String>,
    /// `episodes`: number of episodes.
    #[serde(default)]
    pub episodes: Option<u32>,
    /// `episodes`: baseline length, s.
    #[serde(default = "default_baseline_seconds")]
    pub baseline_seconds: f64,
    /// `episodes`: interaction length, ticks.
    #[serde(default = "default_interaction_ticks")]
    pub interaction_ticks: u64,
    /// `episodes`: how long the learner may take to report ready, s of wall time (training
    /// is compute, not rig time).
    #[serde(default = "default_update_timeout_s")]
    pub update_timeout_s: f64,
    /// `sequence`: the phases.
    #[serde(default, rename = "phase")]
    pub phases: Vec<PhaseSpec>,
    /// Directory of the file (relative paths resolve against it).
    #[serde(skip)]
    pub dir: PathBuf,
    #[serde(skip)]
    pub file: PathBuf,
}

fn default_phase_seconds() -> f64 {
    600.0
}
fn default_settle_seconds() -> f64 {
    5.0
}
fn default_speeds() -> Vec<f64> {
    vec![15.0]
}
fn default_baseline_seconds() -> f64 {
    10.0
}
fn default_interaction_ticks() -> u64 {
    4096
}
fn default_update_timeout_s() -> f64 {
    600.0
}
fn one() -> u32 {
    1
}
fn one_u64() -> u64 {
    1
}
fn yes() -> bool {
    true
}

/// Controllers the policy server knows (its `controller` config field).
pub const CONTROLLERS: [&str; 6] = ["neutral", "proportional", "filtered", "loop-shaped", "replay", "policy"];

/// Sets `key` (dotted for nested tables, e.g. `params.filtered.gain`) to `value`, read as
/// a TOML value (`60`, `[6.0, 12.0]`, `true`) or, failing that, as a bare string.
pub fn apply_override(table: &mut toml::Table, assignment: &str) -> Result<(), String> {
    let (key, value) = assignment.split_once('=').ok_or_else(|| format!("--set {assignment:?}: expected key=value"))?;
    let key = key.trim();
    if key.is_empty() {
        return Err(format!("--set {assignment:?}: empty key"));
    }
    let value = value.trim();
    let parsed: toml::Value = match toml::from_str::<toml::Table>(&format!("v = {value}")) {
        Ok(mut t) => t.remove("v").unwrap_or_else(|| toml::Value::String(value.into())),
        Err(_) => toml::Value::String(value.to_string()),
    };
    let mut parts: Vec<&str> = key.split('.').collect();
    let last = parts.pop().unwrap_or(key);
    let mut cur = table;
    for p in parts {
        let entry = cur.entry(p.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        cur = entry.as_table_mut().ok_or_else(|| format!("--set {key}: {p} is not a table"))?;
    }
    cur.insert(last.to_string(), parsed);
    Ok(())
}

impl Scenario {
    /// Reads a scenario, applies `--set` overrides and validates it.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Scenario, ScenarioError> {
        let err =
            |field: &str, problem: String| ScenarioError { file: path.to_path_buf(), field: field.into(), problem };
        let text = std::fs::read_to_string(path).map_err(|e| err("(file)", format!("cannot read: {e}")))?;
        let mut table: toml::Table =
            toml::from_str(&text).map_err(|e| err("(syntax)", e.to_string().trim_end().to_string()))?;
        for o in overrides {
            apply_override(&mut table, o).map_err(|e| err("--set", e))?;
        }
        let mut s: Scenario = toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| err("(fields)", e.message().trim_end().to_string()))?;
        s.file = path.to_path_buf();
        s.dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        if let Some(c) = s.controller.take() {
            s.controllers = vec![c];
        }
        s.validate()?;
        Ok(s)
    }

    pub(crate) fn err(&self, field: impl Into<String>, problem: impl Into<String>) -> ScenarioError {
        ScenarioError { file: self.file.clone(), field: field.into(), problem: problem.into() }
    }

    /// Parameters of `controller`: the scenario's `params`, then the tuned file's.
    pub fn params_for(
        &self,
        controller: &str,
        tuned: &BTreeMap<String, BTreeMap<String, f64>>,
    ) -> BTreeMap<String, f64> {
        let mut p = tuned.get(controller).cloned().unwrap_or_default();
        if let Some(own) = self.params.get(controller) {
            p.extend(own.iter().map(|(k, v)| (k.clone(), *v)));
        }
        p
    }

    /// Reads `baselines_file` (a `tuned.toml`: `[params.<controller>]` tables), if any.
    pub fn tuned_params(&self) -> Result<BTreeMap<String, BTreeMap<String, f64>>, ScenarioError> {
        let Some(f) = &self.baselines_file else { return Ok(BTreeMap::new()) };
        let path = self.dir.join(f);
        let text = std::fs::read_to_string(&path)
            .map_err(|e| self.err("baselines_file", format!("cannot read {}: {e}", path.display())))?;
        #[derive(Deserialize)]
        struct Tuned {
            params: BTreeMap<String, BTreeMap<String, f64>>,
        }
        let t: Tuned = toml::from_str(&text)
            .map_err(|e| self.err("baselines_file", format!("{}: {}", path.display(), e.message())))?;
        for c in t.params.keys() {
            check_controller(c).map_err(|p| self.err("baselines_file", format!("{}: {p}", path.display())))?;
        }
        Ok(t.params)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn write(dir: &Path, text: &str) -> PathBuf {
        let p = dir.join("s.toml");
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn overrides_parse_values_and_bare_strings() {
        let mut t = toml::Table::new();
        apply_override(&mut t, "phase_seconds=60").unwrap();
        apply_override(&mut t, "controller=filtered").unwrap();
        apply_override(&mut t, "speeds=[6.0, 12.0]").unwrap();
        apply_override(&mut t, "params.filtered.gain=2.5").unwrap();
        assert_eq!(t["phase_seconds"].as_integer(), Some(60));
        assert_eq!(t["controller"].as_str(), Some("filtered"));
        assert_eq!(t["speeds"].as_array().unwrap().len(), 2);
        assert_eq!(t["params"]["filtered"]["gain"].as_float(), Some(2.5));
        assert!(apply_override(&mut t, "novalue").is_err());
    }

    #[test]
    fn errors_name_file_and_field() {
        let d = tempfile::tempdir().unwrap();
        let p = write(d.path(), "name = \"x\"\nprotocol = \"paired\"\ncontroller = \"pid\"\n");
        let e = Scenario::load(&p, &[]).unwrap_err().to_string();
        assert!(e.contains("s.toml") && e.contains("controllers[0]") && e.contains("pid"), "{e}");

        let p = write(d.path(), "name = \"x\"\nprotocol = \"paired\"\n");
        let e = Scenario::load(&p, &[]).unwrap_err().to_string();
        assert!(e.contains("controllers") && e.contains("name the controller"), "{e}");

        let p = write(d.path(), "name = \"x\"\nprotocol = \"sequence\"\n[[phase]]\nname = \"a\"\nkind = \"warmup\"\n");
        let e = Scenario::load(&p, &[]).unwrap_err().to_string();
        assert!(e.contains("warmup") && e.contains("reference"), "{e}");

        let p = write(d.path(), "name = \"x\"\nprotocol = \"paired\"\ncontroller = \"neutral\"\nphase_secs = 3\n");
        let e = Scenario::load(&p, &[]).unwrap_err().to_string();
        assert!(e.contains("phase_secs"), "{e}");
    }

    #[test]
    fn controller_shorthand_wins_over_the_list() {
        let d = tempfile::tempdir().unwrap();
        let p =
            write(d.path(), "name = \"x\"\nprotocol = \"paired\"\ncontrollers = [\"proportional\", \"filtered\"]\n");
        let s = Scenario::load(&p, &["controller=loop-shaped".into(), "repeats=2".into()]).unwrap();
        assert_eq!(s.controllers, vec!["loop-shaped".to_string()]);
        assert_eq!(s.repeats, 2);
    }
}
