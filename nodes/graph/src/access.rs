//! Who may send what on an authenticated bus, derived from the manifest's graph
//! (`[bus.access]`), and `react access`.
//!
//! Every node is an identity named as the node; besides them: `conductor` (`react run` and
//! what it publishes), `observer` (taps, status, `react check-rig`: read only, plus
//! engaging the e-stop) and each operator of `[bus.access].operators` (the conductor's
//! rights plus the e-stop reset). A node's rights follow from its binary: only the actuator
//! bridge publishes `setpoint`, only a policy server `cmd`, only a clock source `sensors`,
//! only the learner releases and checkpoints; everyone authenticated may engage the e-stop.
//! A node's keys are those of the rig its config names (`rig`, which every node with a
//! rig's rights must set on an authenticated bus; a node serving several rigs, the learner,
//! names them in `rigs`), so one rig's policy server cannot
//! command another rig; the conductor and operators act on every rig of the graph, and
//! anyone may engage any rig's e-stop. The router `react up` serves checks all of it;
//! every node is its client. Identities prove themselves by password on `tcp/` endpoints
//! and by their own certificate on `tls/` endpoints (`react access init` makes both).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use react_messages::{topics, NodeName, RigName};
use react_runtime::{
    ensure_certificates, ensure_identities, missing_certificates, missing_identities, write_policy, BusArgs, Proof,
    Rights,
};

use crate::manifest::{Manifest, NodeSpec};

/// Not an identity (the router checks, it does not log in), but reserved for clarity.
const ROUTER: &str = "router";
/// The identity of `react run`'s conductor.
pub const CONDUCTOR: &str = "conductor";
/// The read-only identity of monitoring tools.
pub const OBSERVER: &str = "observer";
/// Names no node or operator may take.
pub const RESERVED: [&str; 3] = [ROUTER, CONDUCTOR, OBSERVER];

/// What a node is, as far as its rights go.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    WakeSim,
    SensorBridge,
    ActuatorBridge,
    PolicyServer,
    Learner,
    PivTrigger,
    Logger,
    Conductor,
    /// Any other program, or a `react` tool such as `tap`: reads only.
    Reader,
}

fn role_of(node: &NodeSpec) -> Role {
    let program =
        node.bin.as_deref().or(node.command.as_ref().and_then(|c| c.first()).map(String::as_str)).unwrap_or("");
    let name = Path::new(program).file_name().and_then(|n| n.to_str()).unwrap_or("");
    match name {
        "react-wake-sim" => Role::WakeSim,
        "react-sensor-bridge" => Role::SensorBridge,
        "react-actuator-bridge" => Role::ActuatorBridge,
        "react-policy-server" => Role::PolicyServer,
        "react-learner" => Role::Learner,
        "react-piv-trigger" => Role::PivTrigger,
        "react-logger" => Role::Logger,
        "react" if node.args.first().map(String::as_str) == Some("run") => Role::Conductor,
        _ => Role::Reader,
    }
}

fn any_rig(key: fn(&RigName) -> String) -> String {
    key(&RigName::every())
}

/// The keys `key` names on each of `rigs`.
fn on(rigs: &[RigName], key: fn(&RigName) -> String) -> Vec<String> {
    rigs.iter().map(key).collect()
}

/// What every identity may do: engage any rig's e-stop, announce itself, and ask
/// read-only queryables (the actuator's and the PIV trigger's status, the learner's
/// checkpoints).
fn base_rights(user: &str) -> Rights {
    let own = NodeName::new(user).ok();
    Rights {
        user: user.to_string(),
        publish: [Some(any_rig(topics::estop)), own.as_ref().map(topics::stats)].into_iter().flatten().collect(),
        query: vec![any_rig(topics::actuator_status), any_rig(topics::piv_status), topics::learner_checkpoint_all()],
        // Its liveliness token and the graph tokens of its publishers and subscribers.
        alive: own.iter().flat_map(|n| [topics::alive(n), topics::graph_of(n)]).collect(),
        ..Rights::default()
    }
}

/// Adds what `role` may send on `rigs`.
fn add_role(r: &mut Rights, role: Role, rigs: &[RigName]) {
    let (publish, serve, query): (Vec<String>, Vec<String>, Vec<String>) = match role {
        Role::WakeSim => {
            ([on(rigs, topics::sensors), on(rigs, topics::piv_frame)].concat(), on(rigs, topics::sim_control), vec![])
        }
        Role::SensorBridge => (on(rigs, topics::sensors), vec![], vec![]),
        Role::ActuatorBridge => (on(rigs, topics::setpoint), on(rigs, topics::actuator_status), vec![]),
        Role::PolicyServer => (on(rigs, topics::cmd), vec![], vec![]),
        Role::Learner => (
            [vec![topics::learner_policy()], on(rigs, topics::episode)].concat(),
            vec![topics::learner_checkpoint_all()],
            vec![],
        ),
        Role::PivTrigger => (on(rigs, topics::piv_trigger), on(rigs, topics::piv_status), vec![]),
        Role::Logger => (vec![], vec![], on(rigs, topics::sim_control)),
        Role::Conductor => (
            [topics::mode, topics::episode, topics::piv_command, topics::tunnel_flow]
                .iter()
                .flat_map(|k| on(rigs, *k))
                .collect(),
            vec![],
            on(rigs, topics::sim_control),
        ),
        Role::Reader => (vec![], vec![], vec![]),
    };
    r.publish.extend(publish);
    r.serve.extend(serve);
    r.query.extend(query);
}

/// The rigs a node's config names (inline or in its `config_file`): its `rig`, or the
/// `rigs` list of a node serving several (the learner); empty for neither.
fn configured_rigs(m: &Manifest, n: &NodeSpec) -> anyhow::Result<Vec<RigName>> {
    let from_file;
    let table = match (&n.config, &n.config_file) {
        (Some(t), _) => Some(t),
        (None, Some(f)) => {
            let path = m.dir.join(f);
            let text =
                std::fs::read_to_string(&path).with_context(|| format!("node {}: {}", n.name, path.display()))?;
            from_file =
                toml::from_str::<toml::Table>(&text).with_context(|| format!("node {}: {}", n.name, path.display()))?;
            Some(&from_file)
        }
        (None, None) => None,
    };
    let rig_name = |v: &toml::Value, field: &str| -> anyhow::Result<RigName> {
        let s = v.as_str().with_context(|| format!("node {}: {field} must be a string", n.name))?;
        if s == "*" {
            // A learner service: every rig's keys.
            return Ok(RigName::every());
        }
        RigName::new(s).with_context(|| format!("node {}: {field}", n.name))
    };
    let mut rigs = Vec::new();
    if let Some(rig) = table.and_then(|t| t.get("rig")) {
        rigs.push(rig_name(rig, "rig")?);
    }
    if let Some(list) = table.and_then(|t| t.get("rigs")) {
        let list = list.as_array().with_context(|| format!("node {}: rigs must be a list of rig names", n.name))?;
        for (i, r) in list.iter().enumerate() {
            rigs.push(rig_name(r, &format!("rigs[{i}]"))?);
        }
    }
    Ok(rigs)
}

/// Every identity of the graph with its rights. A node that sends on a rig's keys must
/// name its rig (the error says which node).
pub fn identities(m: &Manifest) -> anyhow::Result<Vec<Rights>> {
    let mut node_rigs = Vec::new();
    for n in &m.nodes {
        let rigs = configured_rigs(m, n)?;
        let role = role_of(n);
        if rigs.is_empty() && !matches!(role, Role::Reader | Role::Logger | Role::Conductor) {
            bail!(
                "bus.access: node {}: set [node.config] rig = \"...\": on an authenticated bus its rights are for its rig",
                n.name
            );
        }
        node_rigs.push((n, role, rigs));
    }
    let mut graph_rigs: Vec<RigName> = node_rigs.iter().flat_map(|(_, _, r)| r.iter().cloned()).collect();
    graph_rigs.sort_by(|a, b| a.as_str().cmp(b.as_str()));
    graph_rigs.dedup();
    let mut out = Vec::new();
    let mut conductor = base_rights(CONDUCTOR);
    add_role(&mut conductor, Role::Conductor, &graph_rigs);
    out.push(conductor);
    out.push(base_rights(OBSERVER));
    // A process group joins as one identity, named after it, with its members' rights.
    let mut groups: BTreeMap<&str, Rights> = BTreeMap::new();
    for (n, role, rigs) in node_rigs {
        let mut r = base_rights(&n.name);
        add_role(&mut r, role, if rigs.is_empty() { &graph_rigs } else { &rigs });
        match &n.process {
            None => out.push(r),
            Some(g) => merge(groups.entry(g).or_insert_with(|| Rights { user: g.clone(), ..Rights::default() }), r),
        }
    }
    out.extend(groups.into_values());
    for op in m.bus.access.iter().flat_map(|a| &a.operators) {
        let mut r = base_rights(op);
        add_role(&mut r, Role::Conductor, &graph_rigs);
        r.publish.extend(on(&graph_rigs, topics::estop_reset));
        out.push(r);
    }
    Ok(out)
}

/// Adds `more`'s keys to `into`'s (each once).
fn merge(into: &mut Rights, more: Rights) {
    for (to, from) in [
        (&mut into.publish, more.publish),
        (&mut into.serve, more.serve),
        (&mut into.query, more.query),
        (&mut into.alive, more.alive),
    ] {
        for k in from {
            if !to.contains(&k) {
                to.push(k);
            }
        }
    }
}

fn users(rights: &[Rights]) -> Vec<String> {
    rights.iter().map(|r| r.user.clone()).collect()
}

/// How this graph's identities prove themselves: by its endpoints' scheme.
fn proof(m: &Manifest) -> anyhow::Result<Proof> {
    let mut endpoints = m.bus.connect.clone();
    endpoints.extend(m.router_listen());
    Ok(Proof::of_endpoints("bus.connect", &endpoints)?)
}

/// The names clients may dial the router by (its certificate must carry them): the
/// endpoints' hosts, loopback, and `localhost`; never an unspecified listen address.
fn router_names(m: &Manifest) -> Vec<String> {
    let mut names = vec!["127.0.0.1".to_string(), "localhost".to_string()];
    for ep in m.bus.connect.iter().chain(&m.router_listen()) {
        let addr = ep.split_once('/').map_or(ep.as_str(), |(_, a)| a);
        let host = addr.rsplit_once(':').map_or(addr, |(h, _)| h).trim_start_matches('[').trim_end_matches(']');
        if !host.is_empty() && !["0.0.0.0", "::"].contains(&host) && !names.iter().any(|n| n == host) {
            names.push(host.to_string());
        }
    }
    names
}

/// What the graph's identities lack for `proof` (empty when every one is ready).
fn missing(m: &Manifest, dir: &Path, rights: &[Rights], proof: Proof) -> anyhow::Result<Vec<String>> {
    Ok(match proof {
        Proof::Password => missing_identities(dir, &users(rights))
            .with_context(|| format!("bus.access: run `react access init {}` first", m.file.display()))?
            .into_iter()
            .map(|u| format!("a password for {u}"))
            .collect(),
        Proof::Certificate => {
            let (users, names) = missing_certificates(dir, &users(rights), &router_names(m));
            let mut out: Vec<String> = users.into_iter().map(|u| format!("a certificate for {u}")).collect();
            out.extend(names.into_iter().map(|n| format!("the router's certificate naming {n}")));
            out
        }
    })
}

/// For `react up`: writes the policy the graph implies into the access directory (so it
/// always matches the manifest) and checks every identity can prove itself. Returns the
/// directory, or None for an open bus.
pub fn prepare(m: &Manifest) -> anyhow::Result<Option<PathBuf>> {
    let Some(dir) = m.access_dir() else {
        return Ok(None);
    };
    let rights = identities(m)?;
    let proof = proof(m)?;
    let missing = missing(m, &dir, &rights, proof)?;
    if !missing.is_empty() {
        bail!(
            "bus.access: {} lacks {} (run `react access init {}` and copy what each host needs)",
            dir.display(),
            missing.join(", "),
            m.file.display()
        );
    }
    write_policy(&dir, &rights, proof)?;
    Ok(Some(std::fs::canonicalize(&dir).unwrap_or(dir)))
}

/// One line for `react up --check`: open, or authenticated and whether every identity can
/// prove itself yet.
pub fn summary(m: &Manifest) -> String {
    let Some(dir) = m.access_dir() else {
        return "open (no [bus.access]; keep the bus on loopback)".into();
    };
    let rights = match identities(m) {
        Ok(r) => r,
        Err(e) => return format!("authenticated, but the rights cannot be derived: {e:#}"),
    };
    let (how, state) = match proof(m) {
        Ok(proof) => (
            if proof == Proof::Certificate { "mutual TLS" } else { "passwords" },
            match missing(m, &dir, &rights, proof) {
                Ok(missing) if missing.is_empty() => "every identity is ready".to_string(),
                Ok(missing) => format!("MISSING {}: run `react access init {}`", missing.join(", "), m.file.display()),
                Err(e) => format!("{e:#}"),
            },
        ),
        Err(e) => ("?", format!("{e:#}")),
    };
    format!("authenticated ({how}), {} identities, rights from this graph ({}): {state}", rights.len(), dir.display())
}

/// `react access init`: creates every identity's password and certificate the manifest
/// implies (keeping existing ones; the router's certificate follows its addresses) and the
/// policy, and prints the rights.
pub fn init(manifest: &Path) -> anyhow::Result<()> {
    let m = Manifest::load(manifest)?;
    let Some(dir) = m.access_dir() else {
        bail!("{}: no [bus.access] section: this graph's bus is open (loopback only)", manifest.display());
    };
    let rights = identities(&m)?;
    let proof = proof(&m)?;
    let added = ensure_identities(&dir, &users(&rights))?;
    let issued = ensure_certificates(&dir, &users(&rights), &router_names(&m))?;
    let policy = write_policy(&dir, &rights, proof)?;
    print!("{}", describe(&rights));
    let list = |v: &[String]| if v.is_empty() { "none".to_string() } else { v.join(", ") };
    println!(
        "passwords added: {}\ncertificates issued: {} (router: {})\naccess directory: {} ({} here; a host \
         needs {}/ca.pem and its own identities' files, never ca.key)",
        list(&added),
        list(&issued),
        router_names(&m).join(", "),
        policy.parent().unwrap_or(&dir).display(),
        if proof == Proof::Certificate { "tls/ endpoints: certificates" } else { "tcp/ endpoints: passwords" },
        react_runtime::CERTS_DIR,
    );
    Ok(())
}

/// `react access show`: the rights table, writing nothing.
pub fn show(manifest: &Path) -> anyhow::Result<()> {
    let m = Manifest::load(manifest)?;
    if m.access_dir().is_none() {
        bail!("{}: no [bus.access] section: this graph's bus is open (loopback only)", manifest.display());
    }
    print!("{}", describe(&identities(&m)?));
    Ok(())
}

fn describe(rights: &[Rights]) -> String {
    let list = |v: &[String]| if v.is_empty() { "-".to_string() } else { v.join(" ") };
    let mut s = String::new();
    for r in rights {
        s.push_str(&format!(
            "{}: publish {}; serve {}; query {}\n",
            r.user,
            list(&r.publish),
            list(&r.serve),
            list(&r.query)
        ));
    }
    s
}

/// The bus arguments of a tool joining `m`'s bus as `user` (an open bus: no credentials).
pub fn tool_args(m: &Manifest, mut args: BusArgs, user: &str) -> BusArgs {
    if let Some(dir) = m.access_dir() {
        args.access = Some(dir);
        args.user = Some(user.to_string());
    }
    args
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn manifest(test: &str, text: &str) -> Manifest {
        let dir = std::env::temp_dir().join(format!("react-access-{test}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("m.toml");
        std::fs::write(&path, text).unwrap();
        Manifest::load(&path).unwrap()
    }

    const GRAPH: &str = r#"
name = "g"
[bus.access]
dir = "access"
operators = ["alice"]
[[node]]
name = "bridge"
bin = "react-actuator-bridge"
config = { rig = "sim0" }
[[node]]
name = "policy"
bin = "react-policy-server"
config = { rig = "sim0" }
[[node]]
name = "policy1"
bin = "react-policy-server"
config = { rig = "sim1" }
[[node]]
name = "watch"
bin = "react"
args = ["tap", "react/**"]
"#;

    fn rights_of<'a>(all: &'a [Rights], user: &str) -> &'a Rights {
        all.iter().find(|r| r.user == user).unwrap_or_else(|| panic!("no identity {user}"))
    }

    #[test]
    fn rights_follow_each_nodes_binary_and_rig() {
        let all = identities(&manifest("rights", GRAPH)).unwrap();
        assert_eq!(users(&all), ["conductor", "observer", "bridge", "policy", "policy1", "watch", "alice"]);
        let has = |who: &str, key: &str| rights_of(&all, who).publish.contains(&key.to_string());
        let bridge = rights_of(&all, "bridge");
        assert!(has("bridge", "react/sim0/setpoint"), "{bridge:?}");
        assert!(bridge.serve.contains(&"react/sim0/actuator/status".to_string()));
        assert!(!has("bridge", "react/sim0/cmd"));
        assert!(has("policy", "react/sim0/cmd") && !has("policy", "react/sim0/setpoint"));
        assert!(!has("policy", "react/sim1/cmd") && !has("policy", "react/*/cmd"), "one rig's server only");
        assert!(has("policy1", "react/sim1/cmd") && !has("policy1", "react/sim0/cmd"));
        let watch = rights_of(&all, "watch");
        assert_eq!(watch.publish, ["react/*/estop", "react/stats/watch"], "a tap only engages and reports");
        assert!(watch.serve.is_empty());
        for who in ["bridge", "policy", "watch", "observer", "conductor"] {
            assert!(!rights_of(&all, who).publish.iter().any(|k| k.ends_with("estop/reset")), "{who} may not reset");
        }
        assert!(has("alice", "react/sim0/estop/reset") && has("alice", "react/sim1/estop/reset"));
        assert!(has("conductor", "react/sim0/mode") && has("conductor", "react/sim1/mode"));
        assert!(watch.query.contains(&"react/*/piv/status".to_string()), "anyone may ask the PIV status");
    }

    #[test]
    fn a_piv_trigger_serves_its_rigs_status_only() {
        let text =
            format!("{GRAPH}[[node]]\nname = \"piv\"\nbin = \"react-piv-trigger\"\nconfig = {{ rig = \"sim1\" }}\n");
        let all = identities(&manifest("piv", &text)).unwrap();
        let piv = rights_of(&all, "piv");
        assert_eq!(piv.serve, ["react/sim1/piv/status"]);
        assert!(piv.publish.contains(&"react/sim1/piv/trigger".to_string()), "{piv:?}");
    }

    #[test]
    fn a_process_group_joins_as_one_identity_with_its_members_rights_and_no_more() {
        let grouped = GRAPH.replace("config = { rig = \"sim0\" }", "config = { rig = \"sim0\" }\nprocess = \"loop\"");
        let all = identities(&manifest("group", &grouped)).unwrap();
        assert_eq!(users(&all), ["conductor", "observer", "policy1", "watch", "loop", "alice"]);
        let group = rights_of(&all, "loop");
        for key in ["react/sim0/setpoint", "react/sim0/cmd", "react/stats/bridge", "react/stats/policy"] {
            assert!(group.publish.contains(&key.to_string()), "{key}: {group:?}");
        }
        assert!(group.serve.contains(&"react/sim0/actuator/status".to_string()));
        assert!(
            group.alive.contains(&"react/@alive/bridge".to_string())
                && group.alive.contains(&"react/@alive/policy".to_string())
        );
        assert!(!group.publish.iter().any(|k| k.contains("sim1") || k.ends_with("estop/reset")), "{group:?}");
        let once = group.publish.iter().filter(|k| k.as_str() == "react/*/estop").count();
        assert_eq!(once, 1, "each key once: {:?}", group.publish);
    }

    #[test]
    fn a_learner_of_several_rigs_gets_each_rigs_episode_topic_and_no_other() {
        let text = format!(
            "{GRAPH}[[node]]\nname = \"learner\"\nbin = \"react-learner\"\nconfig = {{ rigs = [\"sim0\", \"sim1\"] }}\n\
             [[node]]\nname = \"policy2\"\nbin = \"react-policy-server\"\nconfig = {{ rig = \"sim2\" }}\n"
        );
        let all = identities(&manifest("learner-rigs", &text)).unwrap();
        let learner = &rights_of(&all, "learner").publish;
        for key in ["react/sim0/episode", "react/sim1/episode", "react/learner/policy"] {
            assert!(learner.contains(&key.to_string()), "{key}: {learner:?}");
        }
        assert!(!learner.contains(&"react/sim2/episode".to_string()), "a rig it does not learn from: {learner:?}");
        let bad = text.replace("rigs = [\"sim0\", \"sim1\"]", "rigs = [\"sim0\", 3]");
        let e = identities(&manifest("learner-bad", &bad)).expect_err("not a name");
        assert!(format!("{e:#}").contains("node learner: rigs[1] must be a string"), "{e:#}");
    }

    #[test]
    fn a_node_with_a_rigs_rights_must_name_its_rig() {
        let m = manifest("norig", &GRAPH.replace("config = { rig = \"sim1\" }\n", ""));
        let e = identities(&m).expect_err("policy1 names no rig");
        assert!(format!("{e:#}").contains("node policy1: set [node.config] rig"), "{e:#}");
    }

    #[test]
    fn up_refuses_a_graph_whose_identities_have_no_password() {
        let m = manifest("prepare", GRAPH);
        let _ = std::fs::remove_dir_all(m.access_dir().unwrap());
        let e = prepare(&m).expect_err("no passwords yet");
        assert!(format!("{e:#}").contains("react access init"), "{e:#}");
        ensure_identities(&m.access_dir().unwrap(), &["conductor".into()]).unwrap();
        let e = prepare(&m).expect_err("nodes lack passwords");
        assert!(format!("{e:#}").contains("lacks a password for observer, a password for bridge"), "{e:#}");
        ensure_identities(&m.access_dir().unwrap(), &users(&identities(&m).unwrap())).unwrap();
        let dir = prepare(&m).unwrap().expect("an access directory");
        assert!(dir.join(react_runtime::POLICY_FILE).is_file());
    }

    #[test]
    fn on_tls_up_needs_every_certificate_and_the_router_named_as_clients_dial_it() {
        let text = GRAPH.replace(
            "[bus.access]",
            "[bus]\nconnect = [\"tls/rig-pc.local:7447\"]\nrouter = { host = \"local\", listen = [\"tls/0.0.0.0:7447\", \"tls/[::1]:7448\"] }\n[hosts.local]\n[bus.access]",
        );
        let m = manifest("tls", &text);
        assert_eq!(router_names(&m), ["127.0.0.1", "localhost", "rig-pc.local", "::1"]);
        let _ = std::fs::remove_dir_all(m.access_dir().unwrap());
        ensure_identities(&m.access_dir().unwrap(), &users(&identities(&m).unwrap())).unwrap();
        let e = prepare(&m).expect_err("passwords are not enough on tls/");
        assert!(format!("{e:#}").contains("lacks a certificate for conductor"), "{e:#}");
        let names = ["127.0.0.1".to_string()];
        ensure_certificates(&m.access_dir().unwrap(), &users(&identities(&m).unwrap()), &names).unwrap();
        let e = prepare(&m).expect_err("the router's certificate lacks a name clients dial");
        assert!(format!("{e:#}").contains("the router's certificate naming rig-pc.local"), "{e:#}");
        ensure_certificates(&m.access_dir().unwrap(), &users(&identities(&m).unwrap()), &router_names(&m)).unwrap();
        let dir = prepare(&m).unwrap().expect("an access directory");
        let policy = std::fs::read_to_string(dir.join(react_runtime::POLICY_FILE)).unwrap();
        assert!(policy.contains("cert_common_names") && !policy.contains("usernames"), "{policy}");
        assert!(summary(&m).contains("mutual TLS"), "{}", summary(&m));
    }
}
