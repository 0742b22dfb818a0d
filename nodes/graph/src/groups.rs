//! Process groups: nodes with `process = "<group>"` run as tasks of one `react-process`
//! named after the group (nodes/process), instead of one process each. The members stay
//! nodes of the manifest (the conductor, `react up --check` and the access policy see
//! them); only the launch plan folds them into one process.

use std::collections::BTreeMap;
use std::path::Path;

use react_messages::NodeName;

use crate::manifest::{LaunchSpec, Manifest, ManifestError, NodeSpec, RestartPolicy};

/// The binaries whose nodes can be members (the loop's nodes; `react-process` links them).
pub const GROUPABLE_BINS: [&str; 5] =
    ["react-wake-sim", "react-sensor-bridge", "react-policy-server", "react-actuator-bridge", "react-piv-trigger"];

/// The program that runs a group.
pub const PROCESS_BIN: &str = "react-process";

/// A member's fault drill: it panics this long after each start (`[node.drill]`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Drill {
    pub panic_after_ms: u64,
}

/// Checks every group: members are groupable `bin` nodes with no arguments or environment
/// of their own, one group runs on one host, and its name is nobody else's.
pub fn validate(m: &Manifest) -> Result<(), (String, String)> {
    let mut host_of: BTreeMap<&str, (usize, Option<&str>)> = BTreeMap::new();
    for (i, n) in m.nodes.iter().enumerate() {
        let field = |f: &str| format!("node[{i}].{f}");
        let Some(group) = &n.process else {
            if n.drill.is_some() {
                return Err((field("drill"), "drills run in process groups only (set `process`); a node of its own is drilled with SIGKILL (`react faults`)".into()));
            }
            continue;
        };
        NodeName::new(group.clone()).map_err(|e| (field("process"), e.to_string()))?;
        if let Some(other) = m.nodes.iter().position(|o| &o.name == group) {
            return Err((
                field("process"),
                format!("{group:?} is also node[{other}]'s name; a group needs a name of its own"),
            ));
        }
        match n.bin.as_deref() {
            Some(b) if GROUPABLE_BINS.contains(&b) => {}
            _ => {
                return Err((
                    field("process"),
                    format!(
                        "only these nodes can share a process: {} (`bin`, not `command`)",
                        GROUPABLE_BINS.join(", ")
                    ),
                ))
            }
        }
        if !n.args.is_empty() || !n.env.is_empty() {
            return Err((
                field("process"),
                "a member has no `args` or `env` of its own (one process, one environment)".into(),
            ));
        }
        let host = n.host.as_deref();
        match host_of.get(group.as_str()) {
            Some((first, h)) if *h != host => {
                return Err((field("host"), format!("group {group:?} runs on one host; node[{first}] is on {h:?}")));
            }
            Some(_) => {}
            None => {
                host_of.insert(group, (i, host));
            }
        }
    }
    Ok(())
}

/// `plan` with each group's members replaced by one `react-process` launch, at the first
/// member's place. Members' config files are read into the group's config.
pub fn fold(m: &Manifest, plan: Vec<LaunchSpec>, react_dir: &Path) -> Result<Vec<LaunchSpec>, ManifestError> {
    enum Slot {
        Node(Box<LaunchSpec>),
        Group(String),
    }
    let mut slots = Vec::with_capacity(plan.len());
    let mut members: BTreeMap<String, Vec<LaunchSpec>> = BTreeMap::new();
    for l in plan {
        let Some(g) = l.spec.process.clone() else {
            slots.push(Slot::Node(Box::new(l)));
            continue;
        };
        if !members.contains_key(&g) {
            slots.push(Slot::Group(g.clone()));
        }
        members.entry(g).or_default().push(l);
    }
    slots
        .into_iter()
        .map(|s| match s {
            Slot::Node(l) => Ok(*l),
            Slot::Group(g) => group_launch(m, &g, &members[&g], react_dir),
        })
        .collect()
}

fn group_launch(
    m: &Manifest,
    group: &str,
    members: &[LaunchSpec],
    react_dir: &Path,
) -> Result<LaunchSpec, ManifestError> {
    let err = |field: String, problem: String| ManifestError { file: m.file.clone(), field, problem };
    let program = crate::manifest::resolve_bin(PROCESS_BIN, &m.dir, react_dir).ok_or_else(|| {
        err(
            format!("process {group:?}"),
            format!(
                "no executable {PROCESS_BIN} next to react ({}); build it with `cargo build --workspace --bins`",
                react_dir.display()
            ),
        )
    })?;
    let mut tables = Vec::with_capacity(members.len());
    for l in members {
        tables.push(toml::Value::Table(member_table(l).map_err(|p| err(format!("node {}", l.name), p))?));
    }
    let first = &members[0].spec;
    let spec = NodeSpec {
        name: group.to_string(),
        bin: Some(PROCESS_BIN.into()),
        required: members.iter().any(|l| l.spec.required),
        // The members restart inside; the process itself (a native crash) restarts when any
        // member asks for restarts, as often as the most patient one.
        restart: if members.iter().any(|l| l.spec.restart == RestartPolicy::OnFailure) {
            RestartPolicy::OnFailure
        } else {
            RestartPolicy::Never
        },
        max_restarts: members.iter().map(|l| l.spec.max_restarts).max().unwrap_or(0),
        backoff_ms: members.iter().map(|l| l.spec.backoff_ms).min().unwrap_or(first.backoff_ms),
        config: Some(toml::Table::from_iter([("member".to_string(), toml::Value::Array(tables))])),
        config_file: None,
        process: None,
        drill: None,
        ..first.clone()
    };
    Ok(LaunchSpec { name: group.to_string(), program, args: Vec::new(), spec, config_file: None })
}

/// The members of a group's launch (`react up --check` lists them); `None` for a node.
pub fn member_names(spec: &NodeSpec) -> Option<Vec<String>> {
    if spec.bin.as_deref() != Some(PROCESS_BIN) {
        return None;
    }
    let members = spec.config.as_ref()?.get("member")?.as_array()?;
    Some(members.iter().filter_map(|m| Some(m.get("name")?.as_str()?.to_string())).collect())
}

/// One member as `react-process` reads it (nodes/process `MemberSpec`).
fn member_table(l: &LaunchSpec) -> Result<toml::Table, String> {
    let s = &l.spec;
    let config = match (&s.config, &l.config_file) {
        (Some(t), _) => t.clone(),
        (None, Some(f)) => {
            let text = std::fs::read_to_string(f).map_err(|e| format!("cannot read {}: {e}", f.display()))?;
            toml::from_str(&text).map_err(|e| format!("{}: {e}", f.display()))?
        }
        (None, None) => toml::Table::new(),
    };
    let mut t = toml::Table::new();
    t.insert("name".into(), s.name.clone().into());
    t.insert("bin".into(), s.bin.clone().unwrap_or_default().into());
    t.insert("required".into(), s.required.into());
    t.insert("restart".into(), s.restart.as_str().into());
    t.insert("max_restarts".into(), i64::from(s.max_restarts).into());
    t.insert("backoff_ms".into(), (s.backoff_ms.min(i64::MAX as u64) as i64).into());
    if let Some(d) = s.drill {
        t.insert("drill_panic_after_ms".into(), (d.panic_after_ms.min(i64::MAX as u64) as i64).into());
    }
    t.insert("config".into(), config.into());
    Ok(t)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    /// A manifest in a folder that also holds stand-in executables of `bins`.
    fn setup(text: &str, bins: &[&str]) -> (tempfile::TempDir, Result<Manifest, ManifestError>) {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("bridge.toml"), "backend = \"bus\"\n").unwrap();
        for b in bins {
            let p = dir.path().join(b);
            std::fs::write(&p, "#!/bin/sh\n").unwrap();
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o755)).unwrap();
        }
        let p = dir.path().join("m.toml");
        std::fs::write(&p, text).unwrap();
        let m = Manifest::load(&p);
        (dir, m)
    }

    const LOOP: &str = "[[node]]\nname = \"logger\"\nbin = \"react-logger\"\n\
        [[node]]\nname = \"sim\"\nbin = \"react-wake-sim\"\nprocess = \"loop\"\n[node.config]\nseed = 3\n\
        [[node]]\nname = \"server\"\nbin = \"react-policy-server\"\nprocess = \"loop\"\nrequired = false\nrestart = \"on-failure\"\nmax_restarts = 7\n[node.drill]\npanic_after_ms = 900\n\
        [[node]]\nname = \"bridge\"\nbin = \"react-actuator-bridge\"\nprocess = \"loop\"\nconfig_file = \"bridge.toml\"\n";

    #[test]
    fn a_group_is_one_launch_of_react_process_with_its_members_in_order() {
        let bins = ["react-logger", "react-wake-sim", "react-policy-server", "react-actuator-bridge", PROCESS_BIN];
        let (d, m) = setup(LOOP, &bins);
        let m = m.expect("valid");
        let plan = m.plan(None, d.path()).expect("plan");
        let names: Vec<&str> = plan.iter().map(|l| l.name.as_str()).collect();
        assert_eq!(names, ["logger", "loop"]);
        let g = &plan[1];
        assert!(g.program.ends_with(PROCESS_BIN));
        assert!(g.spec.required && g.spec.restart == RestartPolicy::OnFailure && g.spec.max_restarts == 7);
        let members = g.spec.config.as_ref().unwrap()["member"].as_array().unwrap();
        let member = |i: usize, k: &str| members[i].as_table().unwrap().get(k).cloned();
        let order: Vec<String> = (0..3).map(|i| member(i, "name").unwrap().as_str().unwrap().to_string()).collect();
        assert_eq!(order, ["sim", "server", "bridge"]);
        assert_eq!(member(0, "config").unwrap()["seed"].as_integer(), Some(3));
        assert_eq!(member(1, "restart").unwrap().as_str(), Some("on-failure"));
        assert_eq!(member(1, "required").unwrap().as_bool(), Some(false));
        assert_eq!(member(1, "drill_panic_after_ms").unwrap().as_integer(), Some(900));
        assert_eq!(member(0, "drill_panic_after_ms"), None);
        assert_eq!(member(2, "config").unwrap()["backend"].as_str(), Some("bus"), "config_file read in");
        assert_eq!(member_names(&g.spec).unwrap(), ["sim", "server", "bridge"]);
        assert_eq!(member_names(&plan[0].spec), None);

        // Without react-process, the plan says what to build.
        let (d, m) = setup(LOOP, &bins[..4]);
        let e = m.expect("valid").plan(None, d.path()).expect_err("no react-process").to_string();
        assert!(e.contains(PROCESS_BIN) && e.contains("cargo build"), "{e}");
    }

    #[test]
    fn groups_are_refused_where_one_process_cannot_hold_them() {
        let refused = |text: &str, field: &str, says: &str| {
            let (_d, m) = setup(text, &[]);
            let e = m.expect_err("refused").to_string();
            assert!(e.contains(field) && e.contains(says), "{e}");
        };
        let node =
            |name: &str, bin: &str, extra: &str| format!("[[node]]\nname = \"{name}\"\nbin = \"{bin}\"\n{extra}");
        refused(&node("l", "react-learner", "process = \"loop\"\n"), "node[0].process", "only these nodes");
        refused(
            &format!("{}{}", node("a", "react-wake-sim", "process = \"a\"\n"), node("b", "react-logger", "")),
            "node[0].process",
            "also node[0]'s name",
        );
        refused(&node("a", "react-wake-sim", "process = \"loop\"\nargs = [\"-v\"]\n"), "node[0].process", "no `args`");
        refused(
            &format!(
                "[hosts.x]\n[hosts.y]\n{}{}",
                node("a", "react-wake-sim", "process = \"loop\"\nhost = \"x\"\n"),
                node("b", "react-policy-server", "process = \"loop\"\nhost = \"y\"\n")
            ),
            "node[1].host",
            "one host",
        );
        refused(
            &node("a", "react-wake-sim", "[node.drill]\npanic_after_ms = 5\n"),
            "node[0].drill",
            "process groups only",
        );
    }
}
