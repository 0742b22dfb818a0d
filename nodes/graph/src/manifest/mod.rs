//! Deploy manifests: which nodes run on which host, how they find the bus, how they are
//! supervised. TOML, strict: an unknown field, a duplicate name, a bad endpoint or a
//! missing binary is reported with the file and the field before anything starts.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use react_messages::RigName;
use react_runtime::{validate_endpoint, DEFAULT_ENDPOINT};
use serde::Deserialize;

mod validate;

use validate::strip_field;

/// A manifest error: the file, the field and what was expected.
#[derive(Debug, thiserror::Error)]
#[error("{file}: {field}: {problem}")]
pub struct ManifestError {
    pub file: PathBuf,
    pub field: String,
    pub problem: String,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// A label for logs.
    #[serde(default)]
    pub name: String,
    #[serde(default)]
    pub bus: BusSection,
    #[serde(default)]
    pub supervisor: SupervisorSection,
    /// The machines of the graph. Optional when everything runs on one host.
    #[serde(default)]
    pub hosts: BTreeMap<String, HostSection>,
    #[serde(default, rename = "node")]
    pub nodes: Vec<NodeSpec>,
    /// Resolve relative paths against this directory instead of the file's own (set by
    /// `react run` in the copy it leaves in a run folder).
    #[serde(default)]
    pub base_dir: Option<PathBuf>,
    /// Directory of the manifest file (relative paths resolve against it).
    #[serde(skip)]
    pub dir: PathBuf,
    #[serde(skip)]
    pub file: PathBuf,
    /// The rigs of a `[rigs]` section, its nodes already expanded ([`crate::rigs`]);
    /// empty for a manifest without one.
    #[serde(skip)]
    pub rigs: Vec<RigName>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BusSection {
    /// Where every node connects (zenoh endpoints).
    #[serde(default = "default_connect")]
    pub connect: Vec<String>,
    /// Base zenoh config (JSON5) for every node, relative to the manifest.
    #[serde(default)]
    pub zenoh_config: Option<PathBuf>,
    /// A router that `react up` serves in-process on one host.
    #[serde(default)]
    pub router: Option<RouterSection>,
    /// An authenticated bus with rights derived from the graph (`react access`).
    #[serde(default)]
    pub access: Option<AccessSection>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AccessSection {
    /// Directory of the identities' passwords, certificates (`certs/`) and the derived
    /// policy, relative to the manifest (`react access init` makes it; each host needs the
    /// passwords on `tcp/` endpoints, or `certs/ca.pem` and its own identities' certificates
    /// on `tls/` endpoints).
    pub dir: PathBuf,
    /// Operators: the identities that may reset the e-stop (they may also conduct runs).
    #[serde(default)]
    pub operators: Vec<String>,
}

impl Default for BusSection {
    fn default() -> Self {
        Self { connect: default_connect(), zenoh_config: None, router: None, access: None }
    }
}

fn default_connect() -> Vec<String> {
    vec![DEFAULT_ENDPOINT.to_string()]
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RouterSection {
    /// The host whose `react up` runs the router.
    pub host: String,
    /// Endpoints the router listens on [default: the bus's `connect` endpoints].
    #[serde(default)]
    pub listen: Vec<String>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SupervisorSection {
    /// Time between SIGINT and SIGKILL when stopping a node, ms.
    #[serde(default = "default_grace_ms")]
    pub grace_ms: u64,
}

impl Default for SupervisorSection {
    fn default() -> Self {
        Self { grace_ms: default_grace_ms() }
    }
}

fn default_grace_ms() -> u64 {
    5_000
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HostSection {
    /// Free text shown in `react up --check` (address, role).
    #[serde(default)]
    pub description: String,
}

/// Restart policy of a node.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicy {
    Never,
    /// Restart after a non-zero exit or a crash, with exponential back-off, up to a limit.
    OnFailure,
}

impl RestartPolicy {
    /// As the manifest spells it.
    pub fn as_str(self) -> &'static str {
        match self {
            RestartPolicy::Never => "never",
            RestartPolicy::OnFailure => "on-failure",
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NodeSpec {
    /// Unique node name (liveliness `react/@alive/<name>`, stats, log prefix).
    pub name: String,
    /// A REACT node binary: found next to `react`, then on PATH (or a path, relative
    /// to the manifest). It receives its name, config and bus settings.
    #[serde(default)]
    pub bin: Option<String>,
    /// Any other program, as argv; it receives the same settings as environment variables.
    #[serde(default)]
    pub command: Option<Vec<String>>,
    /// Extra arguments.
    #[serde(default)]
    pub args: Vec<String>,
    /// Host this node runs on [default: the only host].
    #[serde(default)]
    pub host: Option<String>,
    #[serde(default = "default_restart")]
    pub restart: RestartPolicy,
    /// Restarts allowed by `on-failure` before the node counts as failed.
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    /// First back-off, doubled after each restart (capped at 30 s), ms.
    #[serde(default = "default_backoff_ms")]
    pub backoff_ms: u64,
    /// A required node that fails (after its restarts) stops the graph with an error.
    #[serde(default = "yes")]
    pub required: bool,
    #[serde(default)]
    pub env: BTreeMap<String, String>,
    /// Node configuration, written to a TOML file passed as `--node-config`.
    #[serde(default)]
    pub config: Option<toml::Table>,
    /// Or a config file, relative to the manifest.
    #[serde(default)]
    pub config_file: Option<PathBuf>,
    /// Run as a task of the process group of this name instead of a process of its own
    /// ([`crate::groups`]): one `react-process` per group on one bus session.
    #[serde(default)]
    pub process: Option<String>,
    /// A member's fault drill (process groups only).
    #[serde(default)]
    pub drill: Option<crate::groups::Drill>,
}

fn default_restart() -> RestartPolicy {
    RestartPolicy::Never
}
fn default_max_restarts() -> u32 {
    5
}
fn default_backoff_ms() -> u64 {
    500
}
fn yes() -> bool {
    true
}

/// A node resolved for launching.
#[derive(Debug, Clone)]
pub struct LaunchSpec {
    pub name: String,
    pub program: PathBuf,
    pub args: Vec<String>,
    pub spec: NodeSpec,
    pub config_file: Option<PathBuf>,
}

impl Manifest {
    /// Reads and validates a manifest (everything but binaries, see [`Manifest::plan`]).
    pub fn load(path: &Path) -> Result<Manifest, ManifestError> {
        Self::load_with_rigs(path, None)
    }

    /// [`Manifest::load`] with the `[rigs]` count replaced by `rigs` when given.
    pub fn load_with_rigs(path: &Path, rigs: Option<usize>) -> Result<Manifest, ManifestError> {
        let err =
            |field: &str, problem: String| ManifestError { file: path.to_path_buf(), field: field.into(), problem };
        let text = std::fs::read_to_string(path).map_err(|e| err("(file)", format!("cannot read: {e}")))?;
        // toml's message carries line, column and the offending key.
        let syntax = |e: toml::de::Error| err("(syntax)", e.to_string().trim_end().to_string());
        let mut raw: toml::Table = toml::from_str(&text).map_err(syntax)?;
        let (mut m, rigs): (Manifest, _) = if raw.contains_key("rigs") || rigs.is_some() {
            let rigs = crate::rigs::expand(&mut raw, rigs).map_err(|(f, p)| err(&f, p))?;
            let m = toml::Value::Table(raw).try_into().map_err(|e: toml::de::Error| err("(fields)", e.to_string()))?;
            (m, rigs)
        } else {
            // Parsed from the text again, so a field's error keeps its line.
            (toml::from_str(&text).map_err(syntax)?, Vec::new())
        };
        m.rigs = rigs;
        m.file = path.to_path_buf();
        m.dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        if let Some(b) = &m.base_dir {
            m.dir = m.dir.join(b);
        }
        m.validate()?;
        Ok(m)
    }

    fn err(&self, field: impl Into<String>, problem: impl Into<String>) -> ManifestError {
        ManifestError { file: self.file.clone(), field: field.into(), problem: problem.into() }
    }

    fn host_names(&self) -> Vec<&str> {
        self.hosts.keys().map(String::as_str).collect()
    }

    /// The host `react up` acts for: `--host`, else the only one, else this machine's
    /// hostname if the manifest names it.
    pub fn select_host(&self, requested: Option<&str>) -> Result<Option<String>, ManifestError> {
        if let Some(h) = requested {
            if self.hosts.is_empty() || self.hosts.contains_key(h) {
                return Ok(Some(h.to_string()));
            }
            return Err(self.err("--host", format!("unknown host {h:?}, expected one of {:?}", self.host_names())));
        }
        match self.hosts.len() {
            0 => Ok(None),
            1 => Ok(self.hosts.keys().next().cloned()),
            _ => {
                let me = nix::unistd::gethostname().ok().and_then(|h| h.into_string().ok()).unwrap_or_default();
                if self.hosts.contains_key(&me) {
                    Ok(Some(me))
                } else {
                    Err(self.err(
                        "--host",
                        format!(
                            "several hosts and none is this machine ({me:?}): pass --host, one of {:?}",
                            self.host_names()
                        ),
                    ))
                }
            }
        }
    }

    /// Whether node `n` runs on `host` (`None`: a single-host manifest).
    pub fn runs_on(&self, n: &NodeSpec, host: Option<&str>) -> bool {
        match (host, &n.host) {
            (None, _) => true,
            (Some(_), None) => true,
            (Some(h), Some(nh)) => h == nh,
        }
    }

    /// Whether `host` serves the in-process router.
    pub fn serves_router(&self, host: Option<&str>) -> bool {
        match (&self.bus.router, host) {
            (None, _) => false,
            (Some(_), None) => true,
            (Some(r), Some(h)) => r.host == h,
        }
    }

    /// Router listen endpoints (default: the connect endpoints).
    pub fn router_listen(&self) -> Vec<String> {
        match &self.bus.router {
            Some(r) if !r.listen.is_empty() => r.listen.clone(),
            _ => self.bus.connect.clone(),
        }
    }

    /// Replaces every endpoint (connect and router listen) with `endpoint` (tests and
    /// several graphs on one machine).
    pub fn override_endpoint(&mut self, endpoint: &str) -> Result<(), ManifestError> {
        validate_endpoint("", endpoint).map_err(|e| self.err("--endpoint", strip_field(&e.to_string())))?;
        self.bus.connect = vec![endpoint.to_string()];
        if let Some(r) = &mut self.bus.router {
            r.listen = vec![endpoint.to_string()];
        }
        Ok(())
    }

    /// Resolves this host's nodes: programs found, config files located. `react_dir` is
    /// where the `react` binary lives (node binaries are built next to it).
    pub fn plan(&self, host: Option<&str>, react_dir: &Path) -> Result<Vec<LaunchSpec>, ManifestError> {
        let mut out = Vec::new();
        for (i, n) in self.nodes.iter().enumerate() {
            if !self.runs_on(n, host) {
                continue;
            }
            let (program, mut args) = match (&n.bin, &n.command) {
                (Some(bin), _) => {
                    let program = resolve_bin(bin, &self.dir, react_dir).ok_or_else(|| {
                        self.err(
                            format!("node[{i}].bin"),
                            format!(
                                "no executable {bin:?} next to react ({}) or on PATH; build it with `cargo build --workspace --bins`",
                                react_dir.display()
                            ),
                        )
                    })?;
                    (program, Vec::new())
                }
                (None, Some(argv)) => {
                    let program = resolve_bin(&argv[0], &self.dir, react_dir).ok_or_else(|| {
                        self.err(format!("node[{i}].command[0]"), format!("no executable {:?} on PATH", argv[0]))
                    })?;
                    (program, argv[1..].to_vec())
                }
                (None, None) => unreachable!("validated"),
            };
            args.extend(n.args.iter().cloned());
            out.push(LaunchSpec {
                name: n.name.clone(),
                program,
                args,
                spec: n.clone(),
                config_file: n.config_file.as_ref().map(|f| self.dir.join(f)),
            });
        }
        crate::groups::fold(self, out, react_dir)
    }

    /// The access directory of an authenticated bus (None: the bus is open).
    pub fn access_dir(&self) -> Option<PathBuf> {
        self.bus.access.as_ref().map(|a| self.dir.join(&a.dir))
    }

    /// The zenoh config file for nodes, resolved.
    pub fn zenoh_config_path(&self) -> Option<PathBuf> {
        self.bus.zenoh_config.as_ref().map(|z| self.dir.join(z))
    }
}

fn is_executable(p: &Path) -> bool {
    use std::os::unix::fs::PermissionsExt;
    p.metadata().map(|m| m.is_file() && m.permissions().mode() & 0o111 != 0).unwrap_or(false)
}

/// A path (relative to the manifest), else next to `react`, else on PATH.
pub(crate) fn resolve_bin(name: &str, manifest_dir: &Path, react_dir: &Path) -> Option<PathBuf> {
    if name.contains('/') {
        let p = manifest_dir.join(name);
        return is_executable(&p).then_some(p);
    }
    let beside = react_dir.join(name);
    if is_executable(&beside) {
        return Some(beside);
    }
    std::env::var_os("PATH")
        .into_iter()
        .flat_map(|paths| std::env::split_paths(&paths).collect::<Vec<_>>())
        .map(|dir| dir.join(name))
        .find(|p| is_executable(p))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn load_str(text: &str) -> Result<Manifest, ManifestError> {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("m.toml");
        std::fs::write(&p, text).expect("write");
        Manifest::load(&p)
    }

    #[test]
    fn minimal_manifest_gets_defaults() {
        let m = load_str("[[node]]\nname = \"a\"\ncommand = [\"sh\", \"-c\", \"true\"]\n").expect("valid");
        assert_eq!(m.bus.connect, vec!["tcp/127.0.0.1:7447"]);
        assert_eq!(m.nodes[0].restart, RestartPolicy::Never);
        assert!(m.nodes[0].required);
        assert_eq!(m.supervisor.grace_ms, 5000);
    }

    #[test]
    fn errors_name_the_field() {
        let cases = [
            ("[[node]]\nname = \"a\"\ncommand = [\"sh\"]\nrestat = \"never\"\n", "restat"),
            (
                "[[node]]\nname = \"a\"\ncommand = [\"sh\"]\n[[node]]\nname = \"a\"\ncommand = [\"sh\"]\n",
                "node[1].name: duplicate node name \"a\" (also node[0])",
            ),
            ("[bus]\nconnect = [\"127.0.0.1:7447\"]\n", "bus.connect[0]"),
            ("[bus]\nconnect = [\"udp/127.0.0.1:7447\"]\n", "bus.connect[0]"),
            ("[[node]]\nname = \"a\"\n", "node[0].bin: expected"),
            ("[[node]]\nname = \"a/b\"\ncommand = [\"sh\"]\n", "node[0].name"),
            ("[[node]]\nname = \"a\"\ncommand = [\"sh\"]\nrestart = \"always\"\n", "unknown variant `always`"),
            ("[hosts.x]\n[hosts.y]\n[[node]]\nname = \"a\"\ncommand = [\"sh\"]\n", "node[0].host"),
            ("[hosts.x]\n[[node]]\nname = \"a\"\ncommand = [\"sh\"]\nhost = \"z\"\n", "unknown host \"z\""),
            ("[supervisor]\ngrace_ms = 0\n", "supervisor.grace_ms"),
        ];
        for (text, want) in cases {
            let e = load_str(text).expect_err(text).to_string();
            assert!(e.contains(want), "{text:?}: {e}");
            assert!(e.contains("m.toml"), "names the file: {e}");
        }
    }

    #[test]
    fn a_rigs_section_expands_before_validation_and_its_count_can_be_overridden() {
        let farm = "[rigs]\ncount = 2\n[[node]]\nname = \"sim\"\ncommand = [\"sh\"]\nrigs = \"each\"\n\
                    [[node]]\nname = \"learner\"\ncommand = [\"sh\"]\nrigs = \"all\"\n";
        let m = load_str(farm).expect("valid");
        let rigs: Vec<&str> = m.rigs.iter().map(RigName::as_str).collect();
        assert_eq!(rigs, ["sim0", "sim1"]);
        let names: Vec<&str> = m.nodes.iter().map(|n| n.name.as_str()).collect();
        assert_eq!(names, ["sim-sim0", "sim-sim1", "learner"]);
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("m.toml");
        std::fs::write(&p, farm).expect("write");
        assert_eq!(Manifest::load_with_rigs(&p, Some(4)).expect("valid").nodes.len(), 5);
        let e = load_str(&farm.replace("count = 2", "count = 0")).expect_err("no rigs").to_string();
        assert!(e.contains("m.toml: rigs.count"), "{e}");
        // Fields of the expanded nodes are still checked.
        let e = load_str(&farm.replace("rigs = \"all\"", "rigs = \"all\"\nrestat = 1")).expect_err("typo").to_string();
        assert!(e.contains("restat"), "{e}");
        assert!(load_str("[[node]]\nname = \"a\"\ncommand = [\"sh\"]\n").expect("valid").rigs.is_empty());
    }

    #[test]
    fn missing_binary_is_reported_before_start() {
        let m = load_str("[[node]]\nname = \"sim\"\nbin = \"react-no-such-node\"\n").expect("valid");
        let e = m.plan(None, Path::new("/nonexistent")).expect_err("missing").to_string();
        assert!(e.contains("node[0].bin") && e.contains("react-no-such-node"), "{e}");
    }

    #[test]
    fn hosts_split_the_graph() {
        let m = load_str(
            "[bus]\nconnect = [\"tcp/127.0.0.1:7447\"]\nrouter = { host = \"a\" }\n[hosts.a]\n[hosts.b]\n\
             [[node]]\nname = \"x\"\ncommand = [\"sh\"]\nhost = \"a\"\n[[node]]\nname = \"y\"\ncommand = [\"sh\"]\nhost = \"b\"\n",
        )
        .expect("valid");
        let a = m.plan(Some("a"), Path::new("/")).expect("plan");
        let b = m.plan(Some("b"), Path::new("/")).expect("plan");
        assert_eq!(a.iter().map(|l| l.name.as_str()).collect::<Vec<_>>(), ["x"]);
        assert_eq!(b.iter().map(|l| l.name.as_str()).collect::<Vec<_>>(), ["y"]);
        assert!(m.serves_router(Some("a")) && !m.serves_router(Some("b")));
        assert!(m.select_host(Some("c")).is_err());
    }
}
