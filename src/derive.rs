//! The deploy manifest a run actually starts: the user's manifest with the settings a
//! scenario needs (simulator clock, speed and seed, the logger writing into the run
//! folder, the policy server starting at neutral, the simulator waiting for the logger and
//! the conductor before its first tick). Written into the run folder, so a run records
//! exactly what ran.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use toml::{Table, Value};

use crate::manifest::Manifest;
use crate::plan::Phase;
use crate::scenario::{ClockChoice, PhaseKind, Protocol, Scenario};

/// The node name the conductor joins the bus as.
pub const CONDUCTOR: &str = "conductor";

/// What the conductor needs to know about the graph it started.
#[derive(Debug, Clone)]
pub struct Derived {
    pub text: String,
    pub rig: String,
    /// The bus endpoint the conductor connects to.
    pub endpoint: String,
    pub simulator: Option<String>,
    pub lockstep: bool,
    /// Nodes that must be alive before the run starts.
    pub wait_for: Vec<String>,
    pub grace_ms: u64,
    /// The access directory of an authenticated bus (absolute), None for an open bus.
    pub access: Option<PathBuf>,
}

fn node_config<'a>(node: &'a mut Table, name: &str, manifest: &Path) -> anyhow::Result<&'a mut Table> {
    if node.contains_key("config_file") {
        bail!(
            "{}: node {name}: react run adjusts this node's settings; give them inline as [node.config] instead of config_file",
            manifest.display()
        );
    }
    node.entry("config")
        .or_insert_with(|| Value::Table(Table::new()))
        .as_table_mut()
        .context("node.config is not a table")
}

fn bin_of(node: &Table) -> &str {
    node.get("bin").and_then(Value::as_str).unwrap_or("")
}

fn name_of(node: &Table) -> String {
    node.get("name").and_then(Value::as_str).unwrap_or("").to_string()
}

/// Derives the run's manifest from `deploy`.
pub fn derive(
    deploy: &Path,
    scenario: &Scenario,
    phases: &[Phase],
    run_dir: &Path,
    endpoint: Option<&str>,
) -> anyhow::Result<Derived> {
    // Full validation first: the user's manifest errors name their file and field.
    let mut checked = Manifest::load(deploy)?;
    if let Some(ep) = endpoint {
        checked.override_endpoint(ep)?;
    }
    let text = std::fs::read_to_string(deploy).with_context(|| format!("reading {}", deploy.display()))?;
    let mut raw: Table = toml::from_str(&text).with_context(|| format!("parsing {}", deploy.display()))?;
    let base = std::path::absolute(checked.dir.clone()).unwrap_or(checked.dir.clone());
    raw.insert("base_dir".into(), Value::String(base.to_string_lossy().into_owned()));
    if let Some(ep) = endpoint {
        let bus = raw.entry("bus").or_insert_with(|| Value::Table(Table::new()));
        if let Some(bus) = bus.as_table_mut() {
            bus.insert("connect".into(), Value::Array(vec![Value::String(ep.into())]));
            if let Some(r) = bus.get_mut("router").and_then(Value::as_table_mut) {
                r.insert("listen".into(), Value::Array(vec![Value::String(ep.into())]));
            }
        }
    }
    let endpoint = checked.bus.connect.first().cloned().context("the manifest lists no bus endpoint")?;
    let nodes = raw.entry("node").or_insert_with(|| Value::Array(Vec::new()));
    let nodes = nodes.as_array_mut().context("`node` must be an array of tables")?;
    let find =
        |nodes: &Vec<Value>, bin: &str| nodes.iter().position(|n| n.as_table().is_some_and(|t| bin_of(t) == bin));
    let sim = find(nodes, "react-wake-sim");
    let server = find(nodes, "react-policy-server");
    let bridge = find(nodes, "react-actuator-bridge");
    let learner = find(nodes, "react-learner");
    let piv = find(nodes, "react-piv-trigger");
    let Some(server) = server else {
        bail!(
            "{}: react run needs a policy-server node (bin = \"react-policy-server\") to switch controllers",
            deploy.display()
        );
    };
    if bridge.is_none() {
        bail!("{}: no actuator-bridge node: the flaps are never driven without the safety envelope", deploy.display());
    }
    if scenario.protocol == Protocol::Episodes && learner.is_none() {
        bail!("{}: protocol \"episodes\" needs a learner node (bin = \"react-learner\")", deploy.display());
    }
    if scenario.piv.is_some() && piv.is_none() {
        bail!("{}: the scenario asks for PIV bursts ([piv]) but the deploy has no piv-trigger node", deploy.display());
    }
    // The rig every node of the loop is configured for.
    let rig = nodes[server]
        .as_table()
        .and_then(|t| t.get("config"))
        .and_then(|c| c.get("rig"))
        .and_then(Value::as_str)
        .unwrap_or("sim0")
        .to_string();

    let sim_pxi =
        sim.and_then(|i| nodes[i].as_table()).and_then(|t| t.get("config")).is_some_and(|c| c.get("pxi").is_some());
    let lockstep = match (scenario.clock, sim) {
        (ClockChoice::Auto, Some(_)) => !sim_pxi,
        (ClockChoice::Auto, None) | (ClockChoice::Realtime, _) => false,
        (ClockChoice::Lockstep, None) => {
            bail!(
                "{}: clock = \"lockstep\" needs the simulator; this deploy has none (use --set clock=realtime)",
                deploy.display()
            )
        }
        (ClockChoice::Lockstep, Some(_)) if sim_pxi => {
            bail!("{}: the simulator emulates the PXI here, which runs on the real-time clock only", deploy.display())
        }
        (ClockChoice::Lockstep, Some(_)) => true,
    };
    if sim.is_none() && phases.iter().any(|p| p.no_flaps) {
        bail!(
            "{}: no-flaps phases need the simulator (a tunnel cannot remove its flaps between phases)",
            deploy.display()
        );
    }

    // Logger: present, writing into the run folder.
    let logger = match find(nodes, "react-logger") {
        Some(i) => i,
        None => {
            let mut t = Table::new();
            t.insert("name".into(), Value::String("logger".into()));
            t.insert("bin".into(), Value::String("react-logger".into()));
            t.insert("required".into(), Value::Boolean(true));
            nodes.push(Value::Table(t));
            nodes.len() - 1
        }
    };
    let run_parent = run_dir.parent().unwrap_or(Path::new("."));
    let run_name = run_dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    {
        let t = nodes[logger].as_table_mut().context("logger node is not a table")?;
        let name = name_of(t);
        let c = node_config(t, &name, deploy)?;
        c.insert("dir".into(), Value::String(absolute(run_parent).to_string_lossy().into_owned()));
        c.insert("run".into(), Value::String(run_name));
    }
    {
        let t = nodes[server].as_table_mut().context("policy-server node is not a table")?;
        let name = name_of(t);
        let c = node_config(t, &name, deploy)?;
        c.insert("controller".into(), Value::String("neutral".into()));
        // Replay phases play the commands the conductor writes into the run directory.
        let baselines = c.entry("baselines").or_insert_with(|| Value::Table(Table::new()));
        let replay = baselines
            .as_table_mut()
            .context("policy-server: baselines is not a table")?
            .entry("replay")
            .or_insert_with(|| Value::Table(Table::new()));
        replay
            .as_table_mut()
            .context("policy-server: baselines.replay is not a table")?
            .insert("dir".into(), Value::String(absolute(run_dir).to_string_lossy().into_owned()));
    }
    if lockstep {
        // In lockstep rig time stands still while the loop waits: a wall-clock deadline
        // there would only turn a slow machine into held ticks.
        let i = bridge.context("bridge")?;
        let t = nodes[i].as_table_mut().context("actuator-bridge node is not a table")?;
        let name = name_of(t);
        let c = node_config(t, &name, deploy)?;
        raise(c, "deadline_ms", 5_000);
        raise(c, "source_timeout_ms", 600_000);
        // Lockstep ticks as fast as the loop answers: a per-second frame limit would only
        // slow the run down.
        c.insert("max_frame_rate_hz".into(), Value::Integer(0));
        // The envelope's hold runs in rig time there, which is the tick count.
        let envelope = c.entry("envelope").or_insert_with(|| Value::Table(Table::new()));
        envelope
            .as_table_mut()
            .context("actuator-bridge: envelope is not a table")?
            .insert("neutral_within_ms".into(), Value::Integer(0));
    }
    let loop_nodes: Vec<String> = [Some(logger), Some(server), bridge, learner, piv]
        .into_iter()
        .flatten()
        .filter_map(|i| nodes[i].as_table().map(name_of))
        .collect();
    let mut simulator = None;
    if let Some(i) = sim {
        let t = nodes[i].as_table_mut().context("wake-sim node is not a table")?;
        let name = name_of(t);
        let c = node_config(t, &name, deploy)?;
        c.insert("clock".into(), Value::String(if lockstep { "lockstep" } else { "realtime" }.into()));
        if let Some(model) = scenario.simulator_model {
            let table = c.entry("model").or_insert(Value::Table(Table::new()));
            let table = table.as_table_mut().context("the simulator's `model` config is not a table")?;
            table.insert("model".into(), Value::try_from(model).context("writing the simulator model")?);
        }
        if let Some(first) = phases.first() {
            c.insert("u_inf_mps".into(), Value::Float(first.u_inf_mps));
            c.insert("seed".into(), Value::Integer(first.reset_seed.unwrap_or(scenario.seed) as i64));
        }
        let mut after: Vec<Value> = c.get("start_after").and_then(Value::as_array).cloned().unwrap_or_default();
        for n in loop_nodes.iter().chain(std::iter::once(&CONDUCTOR.to_string())) {
            if !after.iter().any(|v| v.as_str() == Some(n)) {
                after.push(Value::String(n.clone()));
            }
        }
        c.insert("start_after".into(), Value::Array(after));
        c.entry("start_timeout_ms").or_insert(Value::Integer(120_000));
        simulator = Some(name);
    }
    if sim.is_none() && scenario.simulator_model.is_some() {
        eprintln!("react run: simulator_model is ignored: {} has no simulator node", deploy.display());
    }
    let mut wait_for = loop_nodes;
    if let Some(s) = &simulator {
        wait_for.push(s.clone());
    }
    if phases.iter().any(|p| p.kind == PhaseKind::Update) && learner.is_none() {
        bail!("update phases need a learner node");
    }
    let text = format!(
        "# Derived by `react run` from {} for scenario {:?}: the manifest this run started.\n{}",
        deploy.display(),
        scenario.name,
        toml::to_string_pretty(&raw).context("writing the derived manifest")?
    );
    let access = checked.access_dir().map(|d| std::path::absolute(&d).unwrap_or(d));
    Ok(Derived { text, rig, endpoint, simulator, lockstep, wait_for, grace_ms: checked.supervisor.grace_ms, access })
}

fn raise(c: &mut Table, key: &str, at_least: i64) {
    let cur = c.get(key).and_then(Value::as_integer).unwrap_or(0);
    if cur < at_least {
        c.insert(key.into(), Value::Integer(at_least));
    }
}

pub fn absolute(p: &Path) -> PathBuf {
    std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf())
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::plan;

    /// The actuator bridge's config in the manifest derived from deploy/sim.toml.
    fn bridge_config(clock: &str) -> Table {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let sets = [format!("clock={clock}")];
        let scenario = Scenario::load(&root.join("scenarios/paired-benchmark.toml"), &sets).unwrap();
        let phases = plan::expand(&scenario).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let d = derive(&root.join("deploy/sim.toml"), &scenario, &phases, dir.path(), None).unwrap();
        let raw: Table = toml::from_str(&d.text).unwrap();
        let nodes = raw["node"].as_array().unwrap();
        let bridge = nodes.iter().find(|n| bin_of(n.as_table().unwrap()) == "react-actuator-bridge").unwrap();
        bridge["config"].as_table().unwrap().clone()
    }

    #[test]
    fn lockstep_runs_the_bridge_on_rig_time_and_realtime_keeps_the_manifests_bounds() {
        let lockstep = bridge_config("lockstep");
        assert_eq!(lockstep["deadline_ms"].as_integer(), Some(5_000));
        assert_eq!(lockstep["envelope"]["neutral_within_ms"].as_integer(), Some(0), "ticks only");
        assert_eq!(lockstep["envelope"]["hold_ticks"].as_integer(), Some(3), "the manifest's other limits kept");
        let realtime = bridge_config("realtime");
        assert_eq!(realtime["deadline_ms"].as_integer(), Some(8));
        assert_eq!(realtime["envelope"]["neutral_within_ms"].as_integer(), Some(75));
    }
}
