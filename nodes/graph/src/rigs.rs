//! Several rigs from one manifest without copy-paste. A `[rigs]` section names the rigs
//! (`count` of them called `<prefix>0` …, or an explicit `names` list), and a node marked
//! `rigs = "each"` is one node per rig, `rigs = "all"` one node for all of them:
//!
//! ```toml
//! [rigs]
//! count = 4            # sim0 … sim3 (`react run … --set rigs=N` overrides the count)
//!
//! [[node]]
//! name = "wake-sim"    # runs as wake-sim-sim0 … wake-sim-sim3
//! bin = "react-wake-sim"
//! rigs = "each"        # config.rig set to the rig; an integer config.seed + the rig's index
//!
//! [[node]]
//! name = "learner"
//! bin = "react-learner"
//! rigs = "all"         # config.rigs = ["sim0", …, "sim3"]
//! ```
//!
//! The expansion happens on the manifest's table before anything else reads it, so every
//! check, `react up --check`, the access policy and the manifest `react run` leaves in a run
//! folder see the concrete nodes. A rig's simulator gets a different seed than its
//! neighbours' (identical rigs would feed a learner the same turbulence N times).

use react_messages::{NodeName, RigName};
use toml::{Table, Value};

/// Node names are `<name>-<rig>` and rig names must each be one key chunk.
const MAX_RIGS: usize = 64;

/// The rigs a manifest's `[rigs]` section names (with `count` replaced by `count_override`
/// when given), and its nodes expanded for them. A manifest without `[rigs]` is left as it
/// is (an override then is an error: there is no template to repeat). Errors name the field.
pub fn expand(raw: &mut Table, count_override: Option<usize>) -> Result<Vec<RigName>, (String, String)> {
    let Some(section) = raw.remove("rigs") else {
        return match count_override {
            Some(n) => Err(("rigs".into(), format!("{n} rigs asked for, but the manifest has no [rigs] section"))),
            None => Ok(Vec::new()),
        };
    };
    let rigs = rig_names(&section, count_override)?;
    let nodes = match raw.remove("node") {
        None => Vec::new(),
        Some(Value::Array(a)) => a,
        Some(_) => return Err(("node".into(), "expected an array of [[node]] tables".into())),
    };
    let mut out = Vec::with_capacity(nodes.len() * rigs.len());
    for (i, node) in nodes.into_iter().enumerate() {
        let Value::Table(mut node) = node else {
            return Err((format!("node[{i}]"), "expected a table".into()));
        };
        match node.remove("rigs") {
            None => out.push(Value::Table(node)),
            Some(Value::String(s)) if s == "each" => {
                for (k, rig) in rigs.iter().enumerate() {
                    out.push(Value::Table(for_rig(&node, i, k, rig)?));
                }
            }
            Some(Value::String(s)) if s == "all" => {
                let list = rigs.iter().map(|r| Value::String(r.as_str().into())).collect();
                config_of(&mut node, i)?.insert("rigs".into(), Value::Array(list));
                out.push(Value::Table(node));
            }
            Some(other) => {
                return Err((format!("node[{i}].rigs"), format!("expected \"each\" or \"all\", got {other}")));
            }
        }
    }
    raw.insert("node".into(), Value::Array(out));
    Ok(rigs)
}

/// `[rigs]`: `count` (and `prefix`, default "sim") or `names`.
fn rig_names(section: &Value, count_override: Option<usize>) -> Result<Vec<RigName>, (String, String)> {
    let err = |f: &str, p: String| (format!("rigs.{f}"), p);
    let t = section.as_table().ok_or_else(|| ("rigs".to_string(), "expected a table".to_string()))?;
    if let Some(k) = t.keys().find(|k| !["count", "prefix", "names"].contains(&k.as_str())) {
        return Err(err(k, "unknown field (expected count, prefix or names)".into()));
    }
    let names: Vec<String> = match (t.get("names"), t.get("count")) {
        (Some(_), Some(_)) => return Err(err("names", "give either `names` or `count`, not both".into())),
        (Some(_), None) if count_override.is_some() => {
            return Err(err("names", "the rigs are named: a rig count cannot be set for them".into()))
        }
        (Some(Value::Array(a)), None) => a
            .iter()
            .map(|v| v.as_str().map(str::to_string).ok_or_else(|| err("names", format!("expected strings, got {v}"))))
            .collect::<Result<_, _>>()?,
        (Some(v), None) => return Err(err("names", format!("expected a list of rig names, got {v}"))),
        (None, count) => {
            let count = match (count_override, count) {
                (Some(n), _) => n as i64,
                (None, Some(Value::Integer(n))) => *n,
                (None, Some(v)) => return Err(err("count", format!("expected an integer, got {v}"))),
                (None, None) => return Err(err("count", "expected `count = N` or `names = [...]`".into())),
            };
            if !(1..=MAX_RIGS as i64).contains(&count) {
                return Err(err("count", format!("expected 1 to {MAX_RIGS} rigs, got {count}")));
            }
            let prefix = match t.get("prefix") {
                None => "sim",
                Some(Value::String(p)) => p.as_str(),
                Some(v) => return Err(err("prefix", format!("expected a string, got {v}"))),
            };
            (0..count).map(|i| format!("{prefix}{i}")).collect()
        }
    };
    if names.is_empty() || names.len() > MAX_RIGS {
        return Err(err("names", format!("expected 1 to {MAX_RIGS} rigs, got {}", names.len())));
    }
    let mut rigs: Vec<RigName> = Vec::with_capacity(names.len());
    for (i, n) in names.into_iter().enumerate() {
        let rig = RigName::new(n).map_err(|e| err(&format!("names[{i}]"), e.to_string()))?;
        if rigs.contains(&rig) {
            return Err(err(&format!("names[{i}]"), format!("duplicate rig {:?}", rig.as_str())));
        }
        rigs.push(rig);
    }
    Ok(rigs)
}

/// Node `i`'s copy for rig `k`: named `<name>-<rig>`, configured for the rig, its integer
/// seed (if any) moved by the rig's index.
fn for_rig(node: &Table, i: usize, k: usize, rig: &RigName) -> Result<Table, (String, String)> {
    let mut copy = node.clone();
    let name = copy.get("name").and_then(Value::as_str).unwrap_or_default();
    let name = format!("{name}-{}", rig.as_str());
    NodeName::new(name.clone()).map_err(|e| (format!("node[{i}].name"), format!("for rig {}: {e}", rig.as_str())))?;
    copy.insert("name".into(), Value::String(name));
    // Each rig's loop is its own process group: a crash takes one rig, not the farm.
    if let Some(Value::String(group)) = copy.get_mut("process") {
        *group = format!("{group}-{}", rig.as_str());
    }
    let config = config_of(&mut copy, i)?;
    if config.contains_key("rig") {
        return Err((format!("node[{i}].config.rig"), "a node with rigs = \"each\" gets its rig from [rigs]".into()));
    }
    config.insert("rig".into(), Value::String(rig.as_str().into()));
    if let Some(Value::Integer(seed)) = config.get_mut("seed") {
        *seed += k as i64;
    }
    Ok(copy)
}

fn config_of(node: &mut Table, i: usize) -> Result<&mut Table, (String, String)> {
    if node.contains_key("config_file") {
        return Err((
            format!("node[{i}].config_file"),
            "a node repeated per rig needs its settings inline ([node.config]) to set its rig".into(),
        ));
    }
    node.entry("config")
        .or_insert_with(|| Value::Table(Table::new()))
        .as_table_mut()
        .ok_or_else(|| (format!("node[{i}].config"), "expected a table".into()))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn expanded(text: &str, count: Option<usize>) -> Result<(Vec<String>, Table), (String, String)> {
        let mut t: Table = toml::from_str(text).unwrap();
        let rigs = expand(&mut t, count)?;
        Ok((rigs.iter().map(|r| r.as_str().to_string()).collect(), t))
    }

    const FARM: &str = r#"
[rigs]
count = 3
[[node]]
name = "sim"
bin = "react-wake-sim"
rigs = "each"
[node.config]
seed = 7
u_inf_mps = 15.0
[[node]]
name = "learner"
bin = "react-learner"
rigs = "all"
[[node]]
name = "logger"
bin = "react-logger"
"#;

    fn node<'a>(t: &'a Table, name: &str) -> &'a Table {
        let nodes = t["node"].as_array().unwrap();
        nodes.iter().filter_map(Value::as_table).find(|n| n["name"].as_str() == Some(name)).unwrap()
    }

    #[test]
    fn each_repeats_a_node_per_rig_and_all_lists_every_rig() {
        let (rigs, t) = expanded(FARM, None).unwrap();
        assert_eq!(rigs, ["sim0", "sim1", "sim2"]);
        let names: Vec<&str> = t["node"].as_array().unwrap().iter().map(|n| n["name"].as_str().unwrap()).collect();
        assert_eq!(names, ["sim-sim0", "sim-sim1", "sim-sim2", "learner", "logger"]);
        for (k, rig) in rigs.iter().enumerate() {
            let c = node(&t, &format!("sim-{rig}"))["config"].as_table().unwrap();
            assert_eq!(c["rig"].as_str(), Some(rig.as_str()));
            assert_eq!(c["seed"].as_integer(), Some(7 + k as i64), "each rig its own turbulence");
            assert_eq!(c["u_inf_mps"].as_float(), Some(15.0));
            assert!(!node(&t, &format!("sim-{rig}")).contains_key("rigs"));
        }
        let learner = node(&t, "learner")["config"]["rigs"].as_array().unwrap();
        assert_eq!(learner.iter().map(|v| v.as_str().unwrap()).collect::<Vec<_>>(), ["sim0", "sim1", "sim2"]);
        assert!(!node(&t, "logger").contains_key("config"), "a node without `rigs` is left alone");
        assert!(!t.contains_key("rigs"));
        // A grouped template is one group per rig.
        let (_, t) = expanded(&FARM.replace("rigs = \"each\"", "rigs = \"each\"\nprocess = \"loop\""), None).unwrap();
        assert_eq!(node(&t, "sim-sim2")["process"].as_str(), Some("loop-sim2"));
    }

    #[test]
    fn the_count_can_be_overridden_and_names_or_a_prefix_name_the_rigs() {
        assert_eq!(expanded(FARM, Some(1)).unwrap().0, ["sim0"]);
        assert_eq!(expanded(FARM, Some(5)).unwrap().1["node"].as_array().unwrap().len(), 7);
        let named = FARM.replace("count = 3", "names = [\"t2\", \"sim9\"]");
        assert_eq!(expanded(&named, None).unwrap().0, ["t2", "sim9"]);
        let prefixed = FARM.replace("count = 3", "count = 2\nprefix = \"bay\"");
        assert_eq!(expanded(&prefixed, None).unwrap().0, ["bay0", "bay1"]);
        let plain = "[[node]]\nname = \"a\"\nbin = \"x\"\n";
        let (rigs, t) = expanded(plain, None).unwrap();
        assert!(rigs.is_empty());
        assert_eq!(t["node"].as_array().unwrap().len(), 1);
    }

    #[test]
    fn errors_name_the_field_that_is_wrong() {
        let cases: [(String, Option<usize>, &str); 9] = [
            (FARM.into(), Some(0), "rigs.count"),
            (FARM.into(), Some(65), "rigs.count"),
            (FARM.replace("count = 3", "count = \"3\""), None, "rigs.count"),
            (FARM.replace("count = 3", "names = [\"a\", \"a\"]"), None, "rigs.names[1]"),
            (FARM.replace("count = 3", "names = [\"a/b\"]"), None, "rigs.names[0]"),
            (FARM.replace("count = 3", "names = [\"a\"]"), Some(2), "rigs.names"),
            (FARM.replace("count = 3", "cout = 3"), None, "rigs.cout"),
            (FARM.replace("rigs = \"all\"", "rigs = \"some\""), None, "node[1].rigs"),
            (FARM.replace("seed = 7", "seed = 7\nrig = \"sim0\""), None, "node[0].config.rig"),
        ];
        for (text, count, field) in cases {
            let (f, problem) = expanded(&text, count).expect_err(field);
            assert_eq!(f, field, "{problem}");
        }
        let (f, _) = expanded("[[node]]\nname = \"a\"\nbin = \"x\"\n", Some(2)).expect_err("no template");
        assert_eq!(f, "rigs");
    }
}
