//! A manifest's checks, run once when it is loaded: each names the field it refuses.

use std::collections::HashMap;

use react_messages::NodeName;
use react_runtime::validate_endpoint;

use super::{Manifest, ManifestError, NodeSpec};

impl Manifest {
    pub(super) fn validate(&self) -> Result<(), ManifestError> {
        if self.bus.connect.is_empty() {
            return Err(self.err("bus.connect", "must list at least one endpoint, e.g. [\"tcp/127.0.0.1:7447\"]"));
        }
        for (i, ep) in self.bus.connect.iter().enumerate() {
            validate_endpoint("", ep)
                .map_err(|e| self.err(format!("bus.connect[{i}]"), strip_field(&e.to_string())))?;
        }
        if let Some(r) = &self.bus.router {
            for (i, ep) in r.listen.iter().enumerate() {
                validate_endpoint("", ep)
                    .map_err(|e| self.err(format!("bus.router.listen[{i}]"), strip_field(&e.to_string())))?;
            }
            if !self.hosts.is_empty() && !self.hosts.contains_key(&r.host) {
                return Err(self.err(
                    "bus.router.host",
                    format!("unknown host {:?}, expected one of {:?}", r.host, self.host_names()),
                ));
            }
        }
        self.validate_access()?;
        if let Some(z) = &self.bus.zenoh_config {
            let p = self.dir.join(z);
            if !p.is_file() {
                return Err(self.err("bus.zenoh_config", format!("no such file {}", p.display())));
            }
        }
        if self.supervisor.grace_ms == 0 || self.supervisor.grace_ms > 600_000 {
            return Err(
                self.err("supervisor.grace_ms", format!("expected 1 to 600000 ms, got {}", self.supervisor.grace_ms))
            );
        }
        let mut seen: HashMap<&str, usize> = HashMap::new();
        for (i, n) in self.nodes.iter().enumerate() {
            let field = format!("node[{i}].name");
            NodeName::new(n.name.clone()).map_err(|e| self.err(&field, e.to_string()))?;
            if let Some(first) = seen.insert(&n.name, i) {
                return Err(self.err(field, format!("duplicate node name {:?} (also node[{first}])", n.name)));
            }
            self.validate_node(i, n)?;
        }
        crate::groups::validate(self).map_err(|(f, p)| self.err(f, p))
    }

    /// One node's fields but its name (checked, and for uniqueness, by the caller).
    fn validate_node(&self, i: usize, n: &NodeSpec) -> Result<(), ManifestError> {
        let field = |f: &str| format!("node[{i}].{f}");
        match (&n.bin, &n.command) {
            (Some(_), Some(_)) => return Err(self.err(field("bin"), "give either `bin` or `command`, not both")),
            (None, None) => {
                return Err(
                    self.err(field("bin"), "expected `bin = \"react-<node>\"` or `command = [\"program\", ...]`")
                )
            }
            (Some(b), None) if b.trim().is_empty() => return Err(self.err(field("bin"), "must not be empty")),
            (None, Some(c)) if c.is_empty() || c[0].trim().is_empty() => {
                return Err(self.err(field("command"), "expected a non-empty argv, e.g. [\"python3\", \"tap.py\"]"))
            }
            _ => {}
        }
        if n.config.is_some() && n.config_file.is_some() {
            return Err(self.err(field("config"), "give either `config` or `config_file`, not both"));
        }
        if let Some(cf) = &n.config_file {
            let p = self.dir.join(cf);
            if !p.is_file() {
                return Err(self.err(field("config_file"), format!("no such file {}", p.display())));
            }
        }
        if n.backoff_ms == 0 || n.backoff_ms > 60_000 {
            return Err(self.err(field("backoff_ms"), format!("expected 1 to 60000 ms, got {}", n.backoff_ms)));
        }
        match &n.host {
            Some(h) if !self.hosts.is_empty() && !self.hosts.contains_key(h) => {
                return Err(
                    self.err(field("host"), format!("unknown host {h:?}, expected one of {:?}", self.host_names()))
                );
            }
            None if self.hosts.len() > 1 => {
                return Err(self.err(
                    field("host"),
                    format!("the manifest has several hosts; expected one of {:?}", self.host_names()),
                ));
            }
            _ => {}
        }
        for k in n.env.keys() {
            if k.is_empty() || k.contains('=') {
                return Err(self.err(field("env"), format!("invalid variable name {k:?}")));
            }
        }
        Ok(())
    }

    fn validate_access(&self) -> Result<(), ManifestError> {
        let Some(a) = &self.bus.access else {
            return Ok(());
        };
        for (i, op) in a.operators.iter().enumerate() {
            let field = format!("bus.access.operators[{i}]");
            NodeName::new(op.clone()).map_err(|e| self.err(&field, e.to_string()))?;
            if crate::access::RESERVED.contains(&op.as_str()) || self.nodes.iter().any(|n| &n.name == op) {
                return Err(self.err(
                    field,
                    format!("{op:?} is already an identity (a node or one of {:?})", crate::access::RESERVED),
                ));
            }
        }
        match self.nodes.iter().position(|n| crate::access::RESERVED.contains(&n.name.as_str())) {
            Some(i) => Err(self.err(
                format!("node[{i}].name"),
                format!("{:?} is reserved on an authenticated bus", self.nodes[i].name),
            )),
            None => Ok(()),
        }
    }
}

pub(super) fn strip_field(s: &str) -> String {
    // validate_endpoint's message is "bus config: <field>: <problem>"; keep the problem.
    s.trim_start_matches("bus config: ").trim_start_matches(": ").to_string()
}
