//! The deploy manifest a run actually starts: the user's manifest with the settings a
//! scenario needs (simulator clock, speed and seed, the logger writing into the run
//! folder, the policy server starting at neutral, the simulator waiting for the logger and
//! the conductor before its first tick). Written into the run folder, so a run records
//! exactly what ran.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use react_actuator_bridge::ActuatorBridgeConfig;
use react_logger::LoggerConfig;
use react_wake_sim::node::{Clock, WakeSimConfig};
use serde::de::DeserializeOwned;
use serde::Serialize;
use toml::{Table, Value};

use crate::plan::Phase;
use crate::scenario::{ClockChoice, PhaseKind, Protocol, Scenario};
use react_graph::manifest::Manifest;

/// The node name the conductor joins the bus as.
pub const CONDUCTOR: &str = "conductor";

/// What the conductor needs to know about the graph it started.
#[derive(Debug, Clone)]
pub struct Derived {
    pub text: String,
    /// The rigs the run drives, each through the same phases at once (one loop of policy
    /// server, actuator bridge and clock source per rig), in the manifest's order.
    pub rigs: Vec<String>,
    /// The bus endpoint the conductor connects to.
    pub endpoint: String,
    /// Whether the rigs are simulated (the conductor sets their flow); tunnels otherwise.
    pub simulated: bool,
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

/// Edits a node's inline `[node.config]` as its crate's config type: parsed (defaults
/// filled in, unknown keys refused, naming the node), edited, and written back whole, so
/// the derived manifest says every setting the node ran with.
fn edit_config<C: Serialize + DeserializeOwned>(
    node: &mut Table,
    manifest: &Path,
    edit: impl FnOnce(&mut C),
) -> anyhow::Result<()> {
    let name = name_of(node);
    let table = node_config(node, &name, manifest)?;
    let mut config: C = Value::Table(table.clone())
        .try_into()
        .with_context(|| format!("{}: node {name}: [node.config]", manifest.display()))?;
    edit(&mut config);
    *table = Table::try_from(&config).with_context(|| format!("node {name}: writing its derived config"))?;
    Ok(())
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
    let mut checked = Manifest::load_with_rigs(deploy, scenario.rigs)?;
    if let Some(ep) = endpoint {
        checked.override_endpoint(ep)?;
    }
    let mut raw = raw_manifest(deploy, &checked, endpoint, scenario.rigs)?;
    let endpoint = checked.bus.connect.first().cloned().context("the manifest lists no bus endpoint")?;
    let nodes = raw.entry("node").or_insert_with(|| Value::Array(Vec::new()));
    let nodes = nodes.as_array_mut().context("`node` must be an array of tables")?;
    let roles = Roles::find(nodes, deploy, scenario)?;
    let lockstep = lockstep(scenario, nodes, roles.loops[0].sim, deploy)?;
    roles.check_phases(phases, deploy)?;

    let logger = logger_node(nodes);
    edit_config(table(nodes, logger, "logger")?, deploy, |c: &mut LoggerConfig| {
        c.dir = absolute(run_dir.parent().unwrap_or(Path::new(".")));
        c.run = run_dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    })?;
    let mut loop_nodes = vec![name_of(table(nodes, logger, "logger")?)];
    for (k, l) in roles.loops.iter().enumerate() {
        // A server of several rigs is set up once, with its first rig.
        let first_of_server = roles.loops[..k].iter().all(|o| o.server != l.server);
        if first_of_server {
            start_server_at_neutral(table(nodes, l.server, "policy-server")?, deploy, run_dir)?;
        }
        if lockstep {
            edit_config(table(nodes, l.bridge, "actuator-bridge")?, deploy, bridge_for_lockstep)?;
        }
        let server = Some(l.server).filter(|_| first_of_server);
        let rig_nodes = [server, Some(l.bridge), l.piv].into_iter().flatten();
        loop_nodes.extend(rig_nodes.filter_map(|i| nodes[i].as_table().map(name_of)));
    }
    loop_nodes.extend(roles.learner.and_then(|i| nodes[i].as_table().map(name_of)));
    // A learner elsewhere: waited for like the run's own (the simulator starts after it).
    loop_nodes.extend(scenario.learner.clone());
    let mut wait_for = loop_nodes.clone();
    for (k, l) in roles.loops.iter().enumerate() {
        let Some(i) = l.sim else { continue };
        let t = table(nodes, i, "wake-sim")?;
        edit_config(t, deploy, |c: &mut WakeSimConfig| {
            simulator_for_run(c, scenario, phases, lockstep, &loop_nodes, k as u64)
        })?;
        wait_for.push(name_of(t));
    }
    let simulated = roles.loops[0].sim.is_some();
    if !simulated && scenario.simulator_model.is_some() {
        eprintln!("react run: simulator_model is ignored: {} has no simulator node", deploy.display());
    }
    let text = format!(
        "# Derived by `react run` from {} for scenario {:?}: the manifest this run started.\n{}",
        deploy.display(),
        scenario.name,
        toml::to_string_pretty(&raw).context("writing the derived manifest")?
    );
    let access = checked.access_dir().map(|d| std::path::absolute(&d).unwrap_or(d));
    let rigs = roles.loops.into_iter().map(|l| l.rig).collect();
    Ok(Derived { text, rigs, endpoint, simulated, lockstep, wait_for, grace_ms: checked.supervisor.grace_ms, access })
}

/// Seeds of rig k's phases are moved by k × this, so rigs never share turbulence (a plan
/// uses far fewer seeds than this).
pub const RIG_SEED_STRIDE: u64 = 1_000_000;

/// The user's manifest as a table, with its base directory made explicit (the derived
/// manifest lives elsewhere) and the bus endpoint overridden if asked.
fn raw_manifest(
    deploy: &Path,
    checked: &Manifest,
    endpoint: Option<&str>,
    rigs: Option<usize>,
) -> anyhow::Result<Table> {
    let text = std::fs::read_to_string(deploy).with_context(|| format!("reading {}", deploy.display()))?;
    let mut raw: Table = toml::from_str(&text).with_context(|| format!("parsing {}", deploy.display()))?;
    // The run's manifest lists every rig's nodes ([rigs] expanded, as `checked` was).
    react_graph::rigs::expand(&mut raw, rigs).map_err(|(f, p)| anyhow::anyhow!("{}: {f}: {p}", deploy.display()))?;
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
    Ok(raw)
}

/// One rig's loop: where its nodes are in the manifest's `node` array.
struct RigLoop {
    rig: String,
    sim: Option<usize>,
    server: usize,
    bridge: usize,
    piv: Option<usize>,
}

/// Where the nodes a run drives are: a loop per rig (one per policy server), the learner.
struct Roles {
    loops: Vec<RigLoop>,
    learner: Option<usize>,
    /// The scenario's learner runs in another graph.
    learner_elsewhere: bool,
}

impl Roles {
    /// Finds them by binary, each rig's by its `rig`, and refuses a graph the scenario's
    /// protocol cannot run on.
    fn find(nodes: &[Value], deploy: &Path, scenario: &Scenario) -> anyhow::Result<Self> {
        let all = |bin: &str| -> Vec<usize> {
            (0..nodes.len()).filter(|&i| nodes[i].as_table().is_some_and(|t| bin_of(t) == bin)).collect()
        };
        let on_rig = |bin: &str, rig: &str| all(bin).into_iter().find(|&i| rig_of(&nodes[i]) == rig);
        let servers = all("react-policy-server");
        if servers.is_empty() {
            bail!(
                "{}: react run needs a policy-server node (bin = \"react-policy-server\") to switch controllers",
                deploy.display()
            );
        }
        let mut loops: Vec<RigLoop> = Vec::with_capacity(servers.len());
        // A server of several rigs (`rigs = [...]`) is each of its rigs' loop.
        for (server, rig) in servers.into_iter().flat_map(|i| served_rigs(&nodes[i]).into_iter().map(move |r| (i, r))) {
            if loops.iter().any(|l| l.rig == rig) {
                bail!("{}: two policy servers for rig {rig}: a rig has one loop", deploy.display());
            }
            let Some(bridge) = on_rig("react-actuator-bridge", &rig) else {
                bail!(
                    "{}: no actuator-bridge node for rig {rig}: the flaps are never driven without the safety envelope",
                    deploy.display()
                );
            };
            let (sim, piv) = (on_rig("react-wake-sim", &rig), on_rig("react-piv-trigger", &rig));
            loops.push(RigLoop { rig, sim, server, bridge, piv });
        }
        if loops.iter().any(|l| l.sim.is_some() != loops[0].sim.is_some()) {
            bail!("{}: a run drives simulated rigs or tunnels, not both at once", deploy.display());
        }
        let learner = all("react-learner").first().copied();
        match (&scenario.learner, learner) {
            (Some(_), Some(_)) => bail!(
                "{}: the scenario names a learner in another graph (learner = ...) and the manifest has one too",
                deploy.display()
            ),
            (None, None) if scenario.protocol == Protocol::Episodes => bail!(
                "{}: protocol \"episodes\" needs a learner node (bin = \"react-learner\") or the name of one \
                 running elsewhere on the bus (learner = \"...\")",
                deploy.display()
            ),
            _ => {}
        }
        if scenario.piv.is_some() {
            if let Some(l) = loops.iter().find(|l| l.piv.is_none()) {
                bail!(
                    "{}: the scenario asks for PIV bursts ([piv]) but rig {} has no piv-trigger node",
                    deploy.display(),
                    l.rig
                );
            }
        }
        Ok(Self { loops, learner, learner_elsewhere: scenario.learner.is_some() })
    }

    /// Refuses phases this graph cannot run.
    fn check_phases(&self, phases: &[Phase], deploy: &Path) -> anyhow::Result<()> {
        if self.loops[0].sim.is_none() && phases.iter().any(|p| p.no_flaps) {
            bail!(
                "{}: no-flaps phases need the simulator (a tunnel cannot remove its flaps between phases)",
                deploy.display()
            );
        }
        if phases.iter().any(|p| p.kind == PhaseKind::Update) && self.learner.is_none() && !self.learner_elsewhere {
            bail!("update phases need a learner node");
        }
        Ok(())
    }
}

fn table<'a>(nodes: &'a mut [Value], i: usize, what: &str) -> anyhow::Result<&'a mut Table> {
    nodes[i].as_table_mut().with_context(|| format!("{what} node is not a table"))
}

/// The rigs a policy server answers: its `rigs` list, or its one `rig`.
fn served_rigs(node: &Value) -> Vec<String> {
    let list = node.get("config").and_then(|c| c.get("rigs")).and_then(Value::as_array);
    match list.filter(|l| !l.is_empty()) {
        Some(l) => l.iter().filter_map(Value::as_str).map(String::from).collect(),
        None => vec![rig_of(node)],
    }
}

/// The rig a node is configured for (the nodes' default, `sim0`, when it names none).
fn rig_of(node: &Value) -> String {
    node.get("config").and_then(|c| c.get("rig")).and_then(Value::as_str).unwrap_or("sim0").to_string()
}

/// Whether the run ticks in lockstep: the scenario's clock against what the graph can do.
fn lockstep(scenario: &Scenario, nodes: &[Value], sim: Option<usize>, deploy: &Path) -> anyhow::Result<bool> {
    let sim_pxi = sim.and_then(|i| nodes[i].get("config")).is_some_and(|c| c.get("pxi").is_some());
    Ok(match (scenario.clock, sim) {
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
    })
}

/// The logger node's index, a required one added when the manifest has none.
fn logger_node(nodes: &mut Vec<Value>) -> usize {
    if let Some(i) = nodes.iter().position(|n| n.as_table().is_some_and(|t| bin_of(t) == "react-logger")) {
        return i;
    }
    let mut t = Table::new();
    t.insert("name".into(), Value::String("logger".into()));
    t.insert("bin".into(), Value::String("react-logger".into()));
    t.insert("required".into(), Value::Boolean(true));
    nodes.push(Value::Table(t));
    nodes.len() - 1
}

/// The policy server starts at neutral; its replay baseline plays the commands the
/// conductor writes into the run folder. Edited as a table, the one node that is: its
/// config type lives in a libtorch crate, which the conductor (a default member, built
/// without Python) does not depend on; the server checks these keys when it starts.
fn start_server_at_neutral(t: &mut Table, deploy: &Path, run_dir: &Path) -> anyhow::Result<()> {
    let name = name_of(t);
    let c = node_config(t, &name, deploy)?;
    c.insert("controller".into(), Value::String("neutral".into()));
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
    Ok(())
}

fn bridge_for_lockstep(c: &mut ActuatorBridgeConfig) {
    // In lockstep rig time stands still while the loop waits: a wall-clock deadline there
    // would only turn a slow machine into held ticks.
    c.deadline_ms = c.deadline_ms.max(5_000);
    c.source_timeout_ms = c.source_timeout_ms.max(600_000);
    // Lockstep ticks as fast as the loop answers: a per-second frame limit would only
    // slow the run down.
    c.max_frame_rate_hz = 0;
    // The envelope's hold runs in rig time there, which is the tick count.
    c.envelope.neutral_within_ms = 0;
}

/// The simulator of the run's `k`-th rig on the run's clock, model, first speed and seed
/// (moved by the rig's [`RIG_SEED_STRIDE`]), waiting for the loops' nodes and the
/// conductor before its first tick.
fn simulator_for_run(
    c: &mut WakeSimConfig,
    scenario: &Scenario,
    phases: &[Phase],
    lockstep: bool,
    loop_nodes: &[String],
    k: u64,
) {
    c.clock = if lockstep { Clock::Lockstep } else { Clock::Realtime };
    if let Some(model) = scenario.simulator_model {
        c.model.model = model;
    }
    if let Some(first) = phases.first() {
        c.u_inf_mps = first.u_inf_mps;
        c.seed = first.reset_seed.unwrap_or(scenario.seed) + k * RIG_SEED_STRIDE;
    }
    for n in loop_nodes.iter().chain(std::iter::once(&CONDUCTOR.to_string())) {
        if !c.start_after.contains(n) {
            c.start_after.push(n.clone());
        }
    }
    // The run's nodes (a learner loading libtorch) may take a while to come up.
    c.start_timeout_ms = c.start_timeout_ms.max(120_000);
}

pub fn absolute(p: &Path) -> PathBuf {
    std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf())
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::plan;

    /// The manifest derived from `deploy` (deploy/sim.toml by default) for the paired
    /// benchmark with `sets`.
    fn derived(deploy: Option<&Path>, sets: &[String]) -> anyhow::Result<Table> {
        let root = &Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let scenario = Scenario::load(&root.join("scenarios/paired-benchmark.toml"), sets).unwrap();
        let phases = plan::expand(&scenario).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let deploy = deploy.map_or_else(|| root.join("deploy/sim.toml"), Path::to_path_buf);
        let d = derive(&deploy, &scenario, &phases, dir.path(), None)?;
        Ok(toml::from_str(&d.text).unwrap())
    }

    fn node_of(raw: &Table, bin: &str) -> Table {
        let nodes = raw["node"].as_array().unwrap();
        let node = nodes.iter().find(|n| bin_of(n.as_table().unwrap()) == bin).unwrap();
        node["config"].as_table().unwrap().clone()
    }

    /// The actuator bridge's config in the manifest derived from deploy/sim.toml.
    fn bridge_config(clock: &str) -> Table {
        node_of(&derived(None, &[format!("clock={clock}")]).unwrap(), "react-actuator-bridge")
    }

    #[test]
    fn the_simulator_and_the_logger_get_the_runs_settings_as_their_own_config_types() {
        let raw = derived(None, &["clock=lockstep".into(), "seed=7".into(), "simulator_model=v2".into()]).unwrap();
        let sim: WakeSimConfig = Value::Table(node_of(&raw, "react-wake-sim")).try_into().unwrap();
        assert_eq!((sim.clock, sim.seed, sim.model.model), (Clock::Lockstep, 7, react_wake_model::ModelVersion::V2));
        for n in ["logger", "policy-server", "actuator-bridge", CONDUCTOR] {
            assert!(sim.start_after.iter().any(|a| a == n), "{n} in {:?}", sim.start_after);
        }
        assert!(sim.start_timeout_ms >= 120_000);
        let logger: LoggerConfig = Value::Table(node_of(&raw, "react-logger")).try_into().unwrap();
        assert!(logger.dir.is_absolute() && !logger.run.is_empty(), "{logger:?}");
        let bridge: ActuatorBridgeConfig = Value::Table(node_of(&raw, "react-actuator-bridge")).try_into().unwrap();
        assert_eq!((bridge.max_frame_rate_hz, bridge.source_timeout_ms), (0, 600_000));
    }

    #[test]
    fn a_misspelt_setting_of_an_edited_node_fails_the_derivation_naming_the_node() {
        let root = &Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let text = std::fs::read_to_string(root.join("deploy/sim.toml")).unwrap();
        let typo = text.replacen("deadline_ms = 8", "deadline_msec = 8", 1);
        assert_ne!(typo, text);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("sim.toml");
        // The manifest's relative paths resolve from the repository, as the original's do.
        std::fs::write(
            &p,
            typo.replace("\"zenoh-local.json5\"", &format!("{:?}", root.join("deploy/zenoh-local.json5"))),
        )
        .unwrap();
        let e = derived(Some(&p), &["clock=lockstep".into()]).expect_err("unknown field");
        let msg = format!("{e:#}");
        assert!(msg.contains("node actuator-bridge") && msg.contains("deadline_msec"), "{msg}");
    }

    /// The manifest derived from deploy/farm.toml for train-online with `rigs` rigs.
    fn farm(rigs: usize) -> (Derived, Table) {
        let root = &Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let sets = [format!("rigs={rigs}")];
        let scenario = Scenario::load(&root.join("scenarios/train-online.toml"), &sets).unwrap();
        let phases = plan::expand(&scenario).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let d = derive(&root.join("deploy/farm.toml"), &scenario, &phases, dir.path(), None).unwrap();
        let raw = toml::from_str(&d.text).unwrap();
        (d, raw)
    }

    fn configs_of(raw: &Table, bin: &str) -> Vec<Table> {
        let nodes = raw["node"].as_array().unwrap().iter().map(|n| n.as_table().unwrap());
        nodes.filter(|n| bin_of(n) == bin).map(|n| n["config"].as_table().unwrap().clone()).collect()
    }

    #[test]
    fn a_farm_runs_one_loop_per_rig_each_simulator_on_its_own_seeds_and_one_learner_for_all() {
        let (d, raw) = farm(3);
        assert_eq!(d.rigs, ["sim0", "sim1", "sim2"]);
        assert!(d.simulated && d.lockstep);
        let sims = configs_of(&raw, "react-wake-sim");
        let seeds: Vec<i64> = sims.iter().map(|c| c["seed"].as_integer().unwrap()).collect();
        let stride = RIG_SEED_STRIDE as i64;
        assert_eq!(seeds, [seeds[0], seeds[0] + stride, seeds[0] + 2 * stride], "rig k's seeds moved by k strides");
        for (k, c) in sims.iter().enumerate() {
            assert_eq!(c["rig"].as_str(), Some(d.rigs[k].as_str()));
            let after: Vec<&str> = c["start_after"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
            for n in ["policy-server-sim0", "actuator-bridge-sim2", "learner", "logger", CONDUCTOR] {
                assert!(after.contains(&n), "{n} in {after:?}");
            }
        }
        for c in configs_of(&raw, "react-policy-server") {
            assert_eq!(c["controller"].as_str(), Some("neutral"), "every server starts at neutral");
        }
        for c in configs_of(&raw, "react-actuator-bridge") {
            assert_eq!(c["max_frame_rate_hz"].as_integer(), Some(0), "every bridge on lockstep time");
        }
        let learner = &configs_of(&raw, "react-learner")[0];
        assert_eq!(learner["rigs"].as_array().unwrap().len(), 3);
        for n in ["wake-sim-sim1", "policy-server-sim2", "learner", "logger"] {
            assert!(d.wait_for.iter().any(|w| w == n), "{n} in {:?}", d.wait_for);
        }
        assert_eq!(farm(1).0.rigs, ["sim0"], "--set rigs overrides the manifest's count");
    }

    #[test]
    fn a_rig_without_its_own_actuator_bridge_is_refused_by_name() {
        let root = &Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let dir = tempfile::tempdir().unwrap();
        // The farm's bridge as one node of rig sim0 instead of one per rig.
        let p = edited_farm(dir.path(), |farm| {
            let bridge = node_mut(farm, "react-actuator-bridge");
            assert_eq!(bridge.remove("rigs").and_then(|v| v.as_str().map(String::from)).as_deref(), Some("each"));
            bridge["config"].as_table_mut().unwrap().insert("rig".into(), "sim0".into());
        });
        let scenario = Scenario::load(&root.join("scenarios/train-online.toml"), &[]).unwrap();
        let phases = plan::expand(&scenario).unwrap();
        let e = derive(&p, &scenario, &phases, dir.path(), None).expect_err("sim1 has no bridge");
        assert!(format!("{e:#}").contains("no actuator-bridge node for rig sim1"), "{e:#}");
    }

    /// deploy/farm.toml with one node edited, written where its relative paths still resolve.
    fn edited_farm(dir: &Path, edit: impl FnOnce(&mut Table)) -> PathBuf {
        let root = &Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let mut farm: toml::Table =
            toml::from_str(&std::fs::read_to_string(root.join("deploy/farm.toml")).unwrap()).unwrap();
        let zenoh = root.join("deploy/zenoh-local.json5").display().to_string();
        farm["bus"].as_table_mut().unwrap().insert("zenoh_config".into(), zenoh.into());
        edit(&mut farm);
        let p = dir.join("farm.toml");
        std::fs::write(&p, toml::to_string(&farm).unwrap()).unwrap();
        p
    }

    fn node_mut<'a>(farm: &'a mut Table, bin: &str) -> &'a mut Table {
        let nodes = farm["node"].as_array_mut().unwrap();
        nodes.iter_mut().find(|n| n["bin"].as_str() == Some(bin)).unwrap().as_table_mut().unwrap()
    }

    #[test]
    fn one_policy_server_for_all_rigs_is_every_rigs_loop() {
        let root = &Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let dir = tempfile::tempdir().unwrap();
        let p = edited_farm(dir.path(), |farm| {
            node_mut(farm, "react-policy-server").insert("rigs".into(), "all".into());
        });
        let scenario = Scenario::load(&root.join("scenarios/train-online.toml"), &["rigs=3".into()]).unwrap();
        let phases = plan::expand(&scenario).unwrap();
        let d = derive(&p, &scenario, &phases, dir.path(), None).unwrap();
        assert_eq!(d.rigs, ["sim0", "sim1", "sim2"], "each rig of the one server is a loop");
        let raw: Table = toml::from_str(&d.text).unwrap();
        let servers = configs_of(&raw, "react-policy-server");
        assert_eq!(servers.len(), 1);
        assert_eq!(servers[0]["controller"].as_str(), Some("neutral"));
        assert_eq!(servers[0]["rigs"].as_array().unwrap().len(), 3);
        assert_eq!(d.wait_for.iter().filter(|w| *w == "policy-server").count(), 1, "{:?}", d.wait_for);
        assert_eq!(configs_of(&raw, "react-actuator-bridge").len(), 3, "still one bridge per rig");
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
