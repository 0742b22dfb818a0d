//! Every key expression of the system, built here and nowhere else.
//!
//! `<rig>` names one tunnel or simulated tunnel (`t2`, `sim0`); several rigs share a bus.
//! Names are validated once ([`RigName`], [`NodeName`]) so builders cannot produce a key
//! with wildcards or empty chunks.

use std::fmt;

use serde::{Deserialize, Serialize};

mod kind;

pub use kind::{decode_untyped_to_json, inline_refs, MessageKind};

/// First chunk of every key of the system.
pub const ROOT: &str = "react";

/// Why a name cannot be used as a key chunk.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid {what} name {name:?}: {problem}")]
pub struct NameError {
    pub what: &'static str,
    pub name: String,
    pub problem: &'static str,
}

fn check_chunk(what: &'static str, name: &str) -> Result<(), NameError> {
    let err = |problem| NameError { what, name: name.to_string(), problem };
    if name.is_empty() {
        return Err(err("must not be empty"));
    }
    if name.len() > 64 {
        return Err(err("must be at most 64 characters"));
    }
    if name.starts_with('@') {
        return Err(err("must not start with '@' (reserved by zenoh)"));
    }
    let ok = name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.');
    if !ok {
        return Err(err("may contain only ASCII letters, digits, '-', '_' and '.'"));
    }
    Ok(())
}

macro_rules! name_type {
    ($ty:ident, $what:literal) => {
        #[doc = concat!("A validated ", $what, " name, usable as one key chunk.")]
        #[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
        #[serde(try_from = "String", into = "String")]
        pub struct $ty(String);

        impl $ty {
            pub fn new(name: impl Into<String>) -> Result<Self, NameError> {
                let name = name.into();
                check_chunk($what, &name)?;
                Ok(Self(name))
            }
            pub fn as_str(&self) -> &str {
                &self.0
            }
        }
        impl TryFrom<String> for $ty {
            type Error = NameError;
            fn try_from(s: String) -> Result<Self, NameError> {
                Self::new(s)
            }
        }
        impl From<$ty> for String {
            fn from(n: $ty) -> String {
                n.0
            }
        }
        impl std::str::FromStr for $ty {
            type Err = NameError;
            fn from_str(s: &str) -> Result<Self, NameError> {
                Self::new(s)
            }
        }
        impl fmt::Display for $ty {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(&self.0)
            }
        }
    };
}

name_type!(RigName, "rig");
name_type!(NodeName, "node");

impl RigName {
    /// The `*` chunk: builds the key expression of a topic on every rig, for access rules
    /// and subscriptions; a put on it would reach every rig, so nothing publishes on it.
    pub fn every() -> Self {
        Self("*".to_string())
    }
}

/// `react/<rig>/sensors`: SensorFrame, 100 Hz.
pub fn sensors(rig: &RigName) -> String {
    format!("{ROOT}/{rig}/sensors")
}
/// `react/<rig>/cmd`: FlapCommand, 100 Hz.
pub fn cmd(rig: &RigName) -> String {
    format!("{ROOT}/{rig}/cmd")
}
/// `react/<rig>/setpoint`: FlapSetpoint, 100 Hz.
pub fn setpoint(rig: &RigName) -> String {
    format!("{ROOT}/{rig}/setpoint")
}
/// `react/<rig>/mode`: ControlMode, on change.
pub fn mode(rig: &RigName) -> String {
    format!("{ROOT}/{rig}/mode")
}
/// `react/<rig>/episode`: EpisodeEvent, per phase.
pub fn episode(rig: &RigName) -> String {
    format!("{ROOT}/{rig}/episode")
}
/// `react/<rig>/estop`: EStop, on demand.
pub fn estop(rig: &RigName) -> String {
    format!("{ROOT}/{rig}/estop")
}
/// `react/<rig>/estop/reset`: EStopReset, from an operator only.
pub fn estop_reset(rig: &RigName) -> String {
    format!("{ROOT}/{rig}/estop/reset")
}
/// `react/<rig>/piv/trigger`: PivTrigger, per burst.
pub fn piv_trigger(rig: &RigName) -> String {
    format!("{ROOT}/{rig}/piv/trigger")
}
/// `react/<rig>/piv/command`: PivCommand, on demand (start acquisition).
pub fn piv_command(rig: &RigName) -> String {
    format!("{ROOT}/{rig}/piv/command")
}
/// `react/<rig>/piv/status`: queryable, the PIV trigger answers PivStatus.
pub fn piv_status(rig: &RigName) -> String {
    format!("{ROOT}/{rig}/piv/status")
}
/// `react/<rig>/piv/frame`: PivFrame, burst rate.
pub fn piv_frame(rig: &RigName) -> String {
    format!("{ROOT}/{rig}/piv/frame")
}
/// `react/<rig>/sim/control`: queryable, SimControlRequest → SimControlReply.
pub fn sim_control(rig: &RigName) -> String {
    format!("{ROOT}/{rig}/sim/control")
}
/// `react/*/sim/control`: every rig's simulator control queryable.
pub fn sim_control_all() -> String {
    format!("{ROOT}/*/sim/control")
}
/// `react/<rig>/tunnel/flow`: FlowConditions from the tunnel's speed controller.
pub fn tunnel_flow(rig: &RigName) -> String {
    format!("{ROOT}/{rig}/tunnel/flow")
}
/// `react/<rig>/actuator/status`: queryable, the actuator bridge answers ActuatorStatus.
pub fn actuator_status(rig: &RigName) -> String {
    format!("{ROOT}/{rig}/actuator/status")
}
/// `react/<rig>/**`: everything of one rig.
pub fn rig_all(rig: &RigName) -> String {
    format!("{ROOT}/{rig}/**")
}
/// `react/learner/policy`: PolicyRelease, per version.
pub fn learner_policy() -> String {
    format!("{ROOT}/learner/policy")
}
/// `react/learner/checkpoint/<version>`: queryable answering safetensors bytes.
pub fn learner_checkpoint(version: u64) -> String {
    format!("{ROOT}/learner/checkpoint/{version}")
}
/// `react/learner/checkpoint/*`: every version (what the learner's queryable declares).
pub fn learner_checkpoint_all() -> String {
    format!("{ROOT}/learner/checkpoint/*")
}
/// `react/stats/<node>`: NodeStats, 1 Hz.
pub fn stats(node: &NodeName) -> String {
    format!("{ROOT}/stats/{node}")
}
/// `react/stats/*`: the stats of every node.
pub fn stats_all() -> String {
    format!("{ROOT}/stats/*")
}
/// `react/@alive/<node>`: the node's liveliness token.
pub fn alive(node: &NodeName) -> String {
    format!("{ROOT}/@alive/{node}")
}
/// `react/@alive/*`: every node's liveliness token.
pub fn alive_all() -> String {
    format!("{ROOT}/@alive/*")
}

/// What a node declared on a key, as its graph token announces it (`react topics` counts
/// publishers and subscribers per key from these, as ROS 2's graph does).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Endpoint {
    Publisher,
    Subscriber,
}

impl Endpoint {
    fn chunk(self) -> &'static str {
        match self {
            Self::Publisher => "pub",
            Self::Subscriber => "sub",
        }
    }
}

/// `react/@graph/<node>/<pub|sub>/<key expression>`: the liveliness token a node holds
/// while it has a publisher or subscriber on `keyexpr`. Wildcards and `%` are
/// percent-escaped, so the token is a plain key.
pub fn graph_token(node: &NodeName, endpoint: Endpoint, keyexpr: &str) -> String {
    let escaped = keyexpr.replace('%', "%25").replace('*', "%2A").replace('$', "%24");
    format!("{ROOT}/@graph/{node}/{}/{escaped}", endpoint.chunk())
}

/// `react/@graph/<node>/**`: every graph token of `node` (its liveliness rights).
pub fn graph_of(node: &NodeName) -> String {
    format!("{ROOT}/@graph/{node}/**")
}

/// `react/@graph/**`: every node's graph tokens.
pub fn graph_all() -> String {
    format!("{ROOT}/@graph/**")
}

/// (node, endpoint, key expression) of a graph token; None for any other key.
pub fn parse_graph_token(key: &str) -> Option<(String, Endpoint, String)> {
    let rest = key.strip_prefix(ROOT)?.strip_prefix("/@graph/")?;
    let (node, rest) = rest.split_once('/')?;
    let (chunk, escaped) = rest.split_once('/')?;
    let endpoint = [Endpoint::Publisher, Endpoint::Subscriber].into_iter().find(|e| e.chunk() == chunk)?;
    let keyexpr = escaped.replace("%2A", "*").replace("%24", "$").replace("%25", "%");
    (!node.is_empty() && !keyexpr.is_empty()).then(|| (node.to_string(), endpoint, keyexpr))
}

/// `react/**`: every topic of the system (not liveliness, whose chunk is verbatim).
pub fn everything() -> String {
    format!("{ROOT}/**")
}

/// Whether `key` (a concrete key, no wildcards) is matched by the key expression `expr`,
/// as zenoh matches: chunks split at `/`; `*` is exactly one chunk, `**` zero or more; a
/// chunk starting with `@` (verbatim, like `@alive`) is matched only by itself. For
/// filtering recorded keys, where no bus is there to ask.
pub fn key_matches(expr: &str, key: &str) -> bool {
    fn go(e: &[&str], k: &[&str]) -> bool {
        match (e.first(), k.first()) {
            (None, None) => true,
            (Some(&"**"), _) => go(&e[1..], k) || k.first().is_some_and(|c| !c.starts_with('@')) && go(e, &k[1..]),
            (Some(&"*"), Some(c)) => !c.starts_with('@') && go(&e[1..], &k[1..]),
            (Some(x), Some(c)) => x == c && go(&e[1..], &k[1..]),
            _ => false,
        }
    }
    let (e, k): (Vec<&str>, Vec<&str>) = (expr.split('/').collect(), key.split('/').collect());
    go(&e, &k)
}

/// The node name of a liveliness or stats key (`react/@alive/<node>`, `react/stats/<node>`).
pub fn node_of_key(key: &str) -> Option<&str> {
    let rest = key.strip_prefix(ROOT)?.strip_prefix('/')?;
    let name = rest.strip_prefix("@alive/").or_else(|| rest.strip_prefix("stats/"))?;
    (!name.is_empty() && !name.contains('/')).then_some(name)
}

/// The rig of a rig-scoped key (`react/<rig>/...`, e.g. `react/sim0/sensors`), when the key
/// is one of the system's rig topics.
pub fn rig_of_key(key: &str) -> Option<RigName> {
    let rest = key.strip_prefix(ROOT)?.strip_prefix('/')?;
    let (rig, _) = rest.split_once('/')?;
    let kind = MessageKind::of_key(key)?;
    let global = matches!(kind, MessageKind::PolicyRelease | MessageKind::NodeStats);
    if global {
        return None;
    }
    RigName::new(rig).ok()
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn rig() -> RigName {
        RigName::new("sim0").expect("valid")
    }

    #[test]
    fn a_graph_token_round_trips_wildcards_and_names_its_node() {
        let node = NodeName::new("logger").unwrap();
        for (e, k) in [
            (Endpoint::Subscriber, "react/**"),
            (Endpoint::Publisher, "react/sim0/sensors"),
            (Endpoint::Subscriber, "react/*/a%b/$*x"),
        ] {
            let token = graph_token(&node, e, k);
            assert!(!token.contains('*') && !token.contains('$'), "{token}");
            assert!(key_matches(&graph_all(), &token) && key_matches(&graph_of(&node), &token), "{token}");
            assert_eq!(parse_graph_token(&token), Some(("logger".to_string(), e, k.to_string())));
        }
        assert_eq!(parse_graph_token("react/@alive/logger"), None);
        assert_eq!(parse_graph_token("react/@graph/logger/put/react/x"), None);
    }

    #[test]
    fn key_expressions_match_chunks_as_zenoh_does() {
        let yes = [
            ("react/**", "react/sim0/sensors"),
            ("react/**", "react"),
            ("react/*/sensors", "react/sim0/sensors"),
            ("react/sim0/**/status", "react/sim0/actuator/status"),
            ("react/sim0/**/status", "react/sim0/status"),
            ("react/@alive/*", "react/@alive/logger"),
        ];
        let no = [
            ("react/*/sensors", "react/sim0/x/sensors"),
            ("react/*", "react/sim0/sensors"),
            ("react/sim0/cmd", "react/sim0/cmd/x"),
            ("react/**", "react/@alive/logger"),
            ("react/*/logger", "react/@alive/logger"),
            ("react/sim1/**", "react/sim0/sensors"),
        ];
        for (e, k) in yes {
            assert!(key_matches(e, k), "{e} should match {k}");
        }
        for (e, k) in no {
            assert!(!key_matches(e, k), "{e} should not match {k}");
        }
    }

    #[test]
    fn builders_match_the_contract() {
        let r = rig();
        assert_eq!(sensors(&r), "react/sim0/sensors");
        assert_eq!(cmd(&r), "react/sim0/cmd");
        assert_eq!(setpoint(&r), "react/sim0/setpoint");
        assert_eq!(mode(&r), "react/sim0/mode");
        assert_eq!(episode(&r), "react/sim0/episode");
        assert_eq!(estop(&r), "react/sim0/estop");
        assert_eq!(estop_reset(&r), "react/sim0/estop/reset");
        assert_eq!(piv_trigger(&r), "react/sim0/piv/trigger");
        assert_eq!(piv_frame(&r), "react/sim0/piv/frame");
        assert_eq!(sim_control(&r), "react/sim0/sim/control");
        assert!(key_matches(&sim_control_all(), &sim_control(&r)));
        assert_eq!(learner_policy(), "react/learner/policy");
        assert_eq!(learner_checkpoint(12), "react/learner/checkpoint/12");
        let n = NodeName::new("wake-sim").expect("valid");
        assert_eq!(stats(&n), "react/stats/wake-sim");
        assert_eq!(alive(&n), "react/@alive/wake-sim");
    }

    #[test]
    fn every_published_key_maps_to_its_type() {
        let r = rig();
        let n = NodeName::new("x").expect("valid");
        let cases = [
            (sensors(&r), MessageKind::SensorFrame),
            (cmd(&r), MessageKind::FlapCommand),
            (setpoint(&r), MessageKind::FlapSetpoint),
            (mode(&r), MessageKind::ControlMode),
            (episode(&r), MessageKind::EpisodeEvent),
            (estop(&r), MessageKind::EStop),
            (estop_reset(&r), MessageKind::EStopReset),
            (piv_trigger(&r), MessageKind::PivTrigger),
            (piv_frame(&r), MessageKind::PivFrame),
            (tunnel_flow(&r), MessageKind::FlowConditions),
            (piv_command(&r), MessageKind::PivCommand),
            (learner_policy(), MessageKind::PolicyRelease),
            (stats(&n), MessageKind::NodeStats),
        ];
        for (key, kind) in cases {
            assert_eq!(MessageKind::of_key(&key), Some(kind), "{key}");
        }
        assert_eq!(MessageKind::of_key("react/sim0/unknown"), None);
        assert_eq!(MessageKind::of_key("other/sim0/sensors"), None);
        assert_eq!(MessageKind::of_key(&sim_control(&r)), None);
        assert_eq!(MessageKind::of_key(&actuator_status(&r)), None, "a queryable, not a topic");
    }

    #[test]
    fn names_reject_wildcards_and_separators() {
        for bad in ["", "a/b", "*", "a**", "@x", "has space", "a$b", "é"] {
            assert!(RigName::new(bad).is_err(), "{bad:?} accepted");
        }
        let e = NodeName::new("a/b").expect_err("must fail");
        assert!(e.to_string().contains("node name \"a/b\""), "{e}");
        assert!(RigName::new("t2").is_ok());
        assert!(NodeName::new("policy-server_2.b").is_ok());
    }

    #[test]
    fn node_of_key_reads_alive_and_stats() {
        assert_eq!(node_of_key("react/@alive/sim"), Some("sim"));
        assert_eq!(node_of_key("react/stats/learner"), Some("learner"));
        assert_eq!(node_of_key("react/sim0/sensors"), None);
        assert_eq!(node_of_key("react/stats/"), None);
    }

    #[test]
    fn rig_of_key_reads_rig_topics_only() {
        assert_eq!(rig_of_key("react/sim0/sensors").map(|r| r.to_string()).as_deref(), Some("sim0"));
        assert_eq!(rig_of_key("react/t2/estop/reset").map(|r| r.to_string()).as_deref(), Some("t2"));
        assert_eq!(rig_of_key("react/stats/learner"), None);
        assert_eq!(rig_of_key("react/learner/policy"), None);
        assert_eq!(rig_of_key("react/sim0/unknown"), None);
        assert_eq!(rig_of_key("other/sim0/sensors"), None);
    }
}
