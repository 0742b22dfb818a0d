//! What a process group runs: its members, each a node kind with its own config, checked
//! at start-up as that node's binary checks it.

use std::collections::BTreeSet;
use std::time::Duration;

use react_graph::RestartPolicy;
use react_messages::NodeName;
use react_runtime::{FieldError, NodeConfig};
use serde::Deserialize;

/// The nodes that can run in a process group: the loop's nodes (their `run` functions take
/// a bus handle and a shutdown, as in their own binaries). The learner, the logger and the
/// tools stay processes of their own.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    WakeSim,
    SensorBridge,
    PolicyServer,
    ActuatorBridge,
    PivTrigger,
}

impl Kind {
    pub const ALL: [Kind; 5] =
        [Kind::WakeSim, Kind::SensorBridge, Kind::PolicyServer, Kind::ActuatorBridge, Kind::PivTrigger];

    /// The binary the node has when it runs alone (what a manifest's `bin` names).
    pub fn bin(self) -> &'static str {
        match self {
            Kind::WakeSim => "react-wake-sim",
            Kind::SensorBridge => "react-sensor-bridge",
            Kind::PolicyServer => "react-policy-server",
            Kind::ActuatorBridge => "react-actuator-bridge",
            Kind::PivTrigger => "react-piv-trigger",
        }
    }

    pub fn from_bin(bin: &str) -> Option<Kind> {
        Kind::ALL.into_iter().find(|k| k.bin() == bin)
    }

    /// Parses and validates `table` as this node's config.
    pub fn check(self, table: &toml::Table) -> Result<(), FieldError> {
        match self {
            Kind::WakeSim => parse::<react_wake_sim::node::WakeSimConfig>(table).map(drop),
            Kind::SensorBridge => parse::<react_sensor_bridge::SensorBridgeConfig>(table).map(drop),
            Kind::PolicyServer => parse::<react_policy_server::PolicyServerConfig>(table).map(drop),
            Kind::ActuatorBridge => parse::<react_actuator_bridge::ActuatorBridgeConfig>(table).map(drop),
            Kind::PivTrigger => parse::<react_piv_trigger::PivTriggerConfig>(table).map(drop),
        }
    }
}

/// `table` as `C`, validated; the field names are relative to `config`.
pub fn parse<C: NodeConfig>(table: &toml::Table) -> Result<C, FieldError> {
    let c: C = toml::Value::Table(table.clone())
        .try_into()
        .map_err(|e: toml::de::Error| FieldError::new("config", e.message().to_string()))?;
    c.validate().map_err(|e| FieldError::new(format!("config.{}", e.field), e.problem))?;
    Ok(c)
}

/// One node of the group, as `react up` writes it from the manifest's node.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MemberSpec {
    /// The node's name (its liveliness token, stats and log lines).
    pub name: String,
    /// Which node it is: one of [`Kind::bin`].
    pub bin: String,
    /// A required member that fails (after its restarts) stops the whole process.
    #[serde(default = "yes")]
    pub required: bool,
    #[serde(default = "never")]
    pub restart: RestartPolicy,
    #[serde(default = "three")]
    pub max_restarts: u32,
    #[serde(default = "half_a_second")]
    pub backoff_ms: u64,
    /// The node's own config, as its binary would read it.
    #[serde(default)]
    pub config: toml::Table,
    /// Fault drill: the member panics this long after each start (what a crashing node does
    /// to the rest of the loop; tests and commissioning drills, never a production manifest).
    #[serde(default)]
    pub drill_panic_after_ms: Option<u64>,
}

fn yes() -> bool {
    true
}
fn never() -> RestartPolicy {
    RestartPolicy::Never
}
fn three() -> u32 {
    3
}
fn half_a_second() -> u64 {
    500
}

/// `react-process`'s config: the members it runs.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProcessConfig {
    #[serde(rename = "member")]
    pub members: Vec<MemberSpec>,
}

/// A member ready to run: its kind known, its config checked.
#[derive(Debug, Clone)]
pub struct Member {
    pub name: NodeName,
    pub kind: Kind,
    pub required: bool,
    pub restart: RestartPolicy,
    pub max_restarts: u32,
    pub backoff: Duration,
    pub config: toml::Table,
    pub drill_panic_after: Option<Duration>,
}

impl ProcessConfig {
    /// Every member checked (name, kind, its node's config), in order.
    pub fn members(&self) -> Result<Vec<Member>, FieldError> {
        if self.members.is_empty() {
            return Err(FieldError::new("member", "a process group needs at least one [[member]]"));
        }
        let mut seen = BTreeSet::new();
        let mut out = Vec::with_capacity(self.members.len());
        for (i, m) in self.members.iter().enumerate() {
            let at = |field: &str| format!("member[{i}].{field}");
            let name = NodeName::new(m.name.clone()).map_err(|e| FieldError::new(at("name"), e.to_string()))?;
            if !seen.insert(m.name.clone()) {
                return Err(FieldError::new(at("name"), format!("{:?} is a member twice", m.name)));
            }
            let kind = Kind::from_bin(&m.bin).ok_or_else(|| {
                let known: Vec<&str> = Kind::ALL.iter().map(|k| k.bin()).collect();
                FieldError::new(
                    at("bin"),
                    format!("{:?} cannot run in a process group (one of {})", m.bin, known.join(", ")),
                )
            })?;
            kind.check(&m.config).map_err(|e| FieldError::new(at(&e.field), e.problem))?;
            if m.backoff_ms == 0 {
                return Err(FieldError::new(at("backoff_ms"), "must be at least 1"));
            }
            out.push(Member {
                name,
                kind,
                required: m.required,
                restart: m.restart,
                max_restarts: m.max_restarts,
                backoff: Duration::from_millis(m.backoff_ms),
                config: m.config.clone(),
                drill_panic_after: m.drill_panic_after_ms.map(Duration::from_millis),
            });
        }
        Ok(out)
    }
}

impl NodeConfig for ProcessConfig {
    fn validate(&self) -> Result<(), FieldError> {
        self.members().map(drop)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn config(text: &str) -> ProcessConfig {
        toml::from_str(text).expect("parses")
    }

    #[test]
    fn every_member_is_checked_as_its_own_node_would_check_it() {
        let ok = config(
            "[[member]]\nname = \"wake-sim\"\nbin = \"react-wake-sim\"\n\
             [[member]]\nname = \"bridge\"\nbin = \"react-actuator-bridge\"\nrestart = \"on-failure\"\n[member.config]\nbackend = \"bus\"\n",
        );
        let m = ok.members().unwrap();
        assert_eq!((m[0].kind, m[1].kind), (Kind::WakeSim, Kind::ActuatorBridge));
        assert_eq!(m[1].restart, RestartPolicy::OnFailure);

        let e = config("[[member]]\nname = \"s\"\nbin = \"react-wake-sim\"\n[member.config]\nu_inf_mps = -3.0\n")
            .validate()
            .unwrap_err();
        assert!(e.field.starts_with("member[0].config.u_inf_mps"), "{e}");
        let e = config("[[member]]\nname = \"s\"\nbin = \"react-wake-sim\"\n[member.config]\nspeed = 3.0\n")
            .validate()
            .unwrap_err();
        assert!(e.field == "member[0].config" && e.problem.contains("speed"), "{e}");
        let e = config("[[member]]\nname = \"l\"\nbin = \"react-learner\"\n").validate().unwrap_err();
        assert!(e.field == "member[0].bin" && e.problem.contains("react-policy-server"), "{e}");
        let e = config("[[member]]\nname = \"a\"\nbin = \"react-wake-sim\"\n[[member]]\nname = \"a\"\nbin = \"react-piv-trigger\"\n")
            .validate()
            .unwrap_err();
        assert_eq!(e.field, "member[1].name", "{e}");
        assert_eq!(config("").validate().unwrap_err().field, "member");
    }

    #[test]
    fn every_kind_the_manifest_may_group_is_a_kind_here() {
        for bin in react_graph::GROUPABLE_BINS {
            assert!(Kind::from_bin(bin).is_some(), "{bin}");
        }
        assert_eq!(react_graph::GROUPABLE_BINS.len(), Kind::ALL.len());
    }
}
