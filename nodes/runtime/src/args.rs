//! Command-line arguments shared by every node and tool that joins the bus.

use std::path::{Path, PathBuf};

use clap::{Args, ValueEnum};
use serde_json::json;

use crate::access::{Joining, Proof};
use crate::error::RuntimeError;

/// How long a message sent with Block may wait for a full link before the link is closed,
/// µs (five ticks at 100 Hz).
pub const BLOCKED_LINK_CLOSE_US: i64 = 50_000;

/// The default bus endpoint: the router `react up` serves on loopback.
pub const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// zenoh session mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Talks to everyone directly once introduced (lowest latency between nodes).
    Peer,
    /// Talks only through a router; fails fast when the router is unreachable.
    Client,
    /// Routes for others (`react up` runs one in-process).
    Router,
}

impl Mode {
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Client => "client",
            Mode::Router => "router",
        }
    }
}

/// How to join the bus (zenoh's `CommonArgs`, with REACT's safe defaults: multicast
/// scouting off, the loopback router as the default endpoint).
#[derive(Debug, Clone, Default, Args)]
pub struct BusArgs {
    /// zenoh configuration file (JSON5); the flags below override it.
    #[arg(long = "zenoh-config", value_name = "FILE", env = "REACT_ZENOH_CONFIG")]
    pub zenoh_config: Option<PathBuf>,
    /// Session mode [default: from the config file, else peer].
    #[arg(long, value_enum)]
    pub mode: Option<Mode>,
    /// Endpoints to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)
    /// [default: from the config file, else tcp/127.0.0.1:7447].
    #[arg(long, value_name = "ENDPOINT", env = "REACT_CONNECT", value_delimiter = ',')]
    pub connect: Vec<String>,
    /// Endpoints to listen on (repeatable) [default: tcp/127.0.0.1:0 for peers].
    #[arg(long, value_name = "ENDPOINT", value_delimiter = ',')]
    pub listen: Vec<String>,
    /// Enable zenoh multicast scouting (off by default: on shared machines it finds
    /// other graphs' sessions).
    #[arg(long)]
    pub multicast_scouting: bool,
    /// zenoh's low-latency unicast transport (no batching, no QoS priorities). Both ends
    /// of a link must set it; it trades priority separation for a shorter hop.
    #[arg(long, env = "REACT_LOW_LATENCY")]
    pub low_latency: bool,
    /// Join an authenticated bus: the directory `react access init` made (the identities'
    /// passwords and the rights derived from the graph).
    #[arg(long = "bus-access", value_name = "DIR", env = "REACT_BUS_ACCESS")]
    pub access: Option<PathBuf>,
    /// The identity to join an authenticated bus as (a node's name, an operator,
    /// `observer`); `react up` passes each node its name.
    #[arg(long = "bus-user", value_name = "NAME", env = "REACT_BUS_USER")]
    pub user: Option<String>,
    /// Accepted for compatibility with zenoh's examples; multicast is off unless enabled.
    #[arg(long, hide = true)]
    pub no_multicast_scouting: bool,
}

/// A `tcp/127.0.0.1:<port>` endpoint on a port that was free a moment ago (benchmarks and
/// tests that need a private bus; never a fixed port).
pub fn free_loopback_endpoint() -> std::io::Result<String> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
    Ok(format!("tcp/127.0.0.1:{port}"))
}

/// Checks an endpoint string (`proto/address:port`) is one this build can use.
pub fn validate_endpoint(field: &str, ep: &str) -> Result<(), RuntimeError> {
    let (proto, addr) = ep
        .split_once('/')
        .ok_or_else(|| RuntimeError::config(field, format!("{ep:?} is not an endpoint like tcp/127.0.0.1:7447")))?;
    if proto.is_empty() || addr.is_empty() {
        return Err(RuntimeError::config(field, format!("{ep:?} is not an endpoint like tcp/127.0.0.1:7447")));
    }
    let supported = ["tcp", "tls"];
    let known_but_off = ["quic", "udp", "ws", "unixsock-stream"];
    if !supported.contains(&proto) {
        let why = if known_but_off.contains(&proto) {
            "this build supports tcp and tls"
        } else {
            "unknown protocol, expected tcp or tls"
        };
        return Err(RuntimeError::config(field, format!("{ep:?}: {why}")));
    }
    Ok(())
}

impl BusArgs {
    /// Arguments that connect to `endpoint` in `mode`, multicast off.
    pub fn connect_to(endpoint: impl Into<String>, mode: Mode) -> Self {
        Self { connect: vec![endpoint.into()], mode: Some(mode), ..Self::default() }
    }

    /// Builds the zenoh configuration: the file if given, then the flags. Without a file,
    /// a peer listens on an ephemeral loopback port (never on every interface) and
    /// connects to the loopback router.
    pub fn to_zenoh_config(&self) -> Result<zenoh::Config, RuntimeError> {
        let mut config = match &self.zenoh_config {
            Some(path) => zenoh::Config::from_file(path)
                .map_err(|e| RuntimeError::config("--zenoh-config", format!("{}: {e}", path.display())))?,
            None => zenoh::Config::default(),
        };
        let from_file = self.zenoh_config.is_some();
        let mut set = |key: &str, value: serde_json::Value| {
            config.insert_json5(key, &value.to_string()).map_err(|e| RuntimeError::config(key, e.to_string()))
        };
        let mode = self.effective_mode(from_file)?;
        if let Some(mode) = mode {
            set("mode", json!(mode.as_str()))?;
        }
        for ep in &self.connect {
            validate_endpoint("--connect", ep)?;
        }
        for ep in &self.listen {
            validate_endpoint("--listen", ep)?;
        }
        if !self.connect.is_empty() {
            set("connect/endpoints", json!(self.connect))?;
        } else if !from_file && mode != Some(Mode::Router) {
            set("connect/endpoints", json!([DEFAULT_ENDPOINT]))?;
        }
        if !self.listen.is_empty() {
            set("listen/endpoints", json!(self.listen))?;
        } else if !from_file && mode == Some(Mode::Peer) {
            set("listen/endpoints", json!(["tcp/127.0.0.1:0"]))?;
        }
        if self.access.is_some() && mode != Some(Mode::Router) {
            // A client of the checking router accepts no links of its own.
            set("listen/endpoints", json!([]))?;
        }
        set("scouting/multicast/enabled", json!(self.multicast_scouting))?;
        // A link that cannot take a message sent with Block (stats, modes, status) within
        // this time is closed, and its peer reconnects: zenoh's default, 5 s, let one cut
        // link to a remote subscriber hold a router's forwarding, and with it the rig's
        // loop, for seconds (tests/hosts.rs).
        set("transport/link/tx/queue/congestion_control/block/wait_before_close", json!(BLOCKED_LINK_CLOSE_US))?;
        if self.low_latency {
            set("transport/unicast/lowlatency", json!(true))?;
            set("transport/unicast/qos/enabled", json!(false))?;
        }
        if self.connect.is_empty() && (mode == Some(Mode::Router) || (!from_file && !self.listen.is_empty())) {
            // A session that only listens has nobody to wait for at open.
            set("open/return_conditions/connect_scouted", json!(false))?;
        }
        if let Some(dir) = &self.access {
            self.apply_access(&mut config, dir, mode)?;
        }
        // Peers take the timestamps from payloads (t_ns); zenoh's own are not needed.
        Ok(config)
    }

    /// The session's mode: as asked, a client on an authenticated bus (only the router
    /// checks who sends what, so no peers there), a peer by default without a config file.
    fn effective_mode(&self, from_file: bool) -> Result<Option<Mode>, RuntimeError> {
        Ok(match (&self.access, self.mode) {
            (Some(_), Some(Mode::Peer)) => {
                return Err(RuntimeError::config(
                    "--mode",
                    "peer is not allowed on an authenticated bus: only the router checks who sends what",
                ))
            }
            // On an authenticated bus everything but the router is its client.
            (Some(_), None) => Some(Mode::Client),
            (None, mode) => mode.or(if from_file { None } else { Some(Mode::Peer) }),
            (Some(_), mode) => mode,
        })
    }

    /// The authenticated bus's credentials and rights from the access directory `dir`.
    fn apply_access(&self, config: &mut zenoh::Config, dir: &Path, mode: Option<Mode>) -> Result<(), RuntimeError> {
        let (joining, field, endpoints) = match (mode, self.user.as_deref()) {
            (Some(Mode::Router), _) => (Joining::Router, "--listen", &self.listen),
            (_, Some(user)) => (Joining::As(user), "--connect", &self.connect),
            (_, None) => return Err(RuntimeError::config("--bus-user", "required with --bus-access")),
        };
        // Endpoints given only in the zenoh config file count too.
        let key = if field == "--listen" { "listen/endpoints" } else { "connect/endpoints" };
        let endpoints: Vec<String> = if endpoints.is_empty() {
            config.get_json(key).ok().and_then(|j| serde_json::from_str(&j).ok()).unwrap_or_default()
        } else {
            endpoints.clone()
        };
        let proof = Proof::of_endpoints(field, &endpoints)?;
        crate::access::apply(config, dir, joining, proof)?;
        if matches!(joining, Joining::Router) {
            // Its own counters of refused messages (Bus::access_denials); clients may not
            // query `@/**` (the policy denies every key it does not name).
            config
                .insert_json5("adminspace/enabled", "true")
                .map_err(|e| RuntimeError::config("adminspace/enabled", e.to_string()))?;
        }
        Ok(())
    }
}

/// Arguments every node binary takes: its name, its config file, and how to join the bus.
#[derive(Debug, Clone, Args)]
pub struct NodeArgs {
    /// Node name (liveliness and stats key); `react up` passes the manifest's name.
    #[arg(long = "node-name", env = "REACT_NODE_NAME")]
    pub node_name: Option<String>,
    /// Node configuration file (TOML); `react up` writes the manifest's `[node.config]`.
    #[arg(long = "node-config", value_name = "FILE", env = "REACT_NODE_CONFIG")]
    pub node_config: Option<PathBuf>,
    /// Load and validate the config, print the verdict and exit (0 valid, 2 invalid)
    /// without joining the bus (`react up --check` runs every node this way).
    #[arg(long = "check-config")]
    pub check_config: bool,
    #[command(flatten)]
    pub bus: BusArgs,
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn a_blocked_link_is_closed_after_the_bound_and_tls_endpoints_in_a_file_choose_certificates() {
        let c = BusArgs::default().to_zenoh_config().unwrap();
        let key = "transport/link/tx/queue/congestion_control/block/wait_before_close";
        assert_eq!(c.get_json(key).unwrap(), BLOCKED_LINK_CLOSE_US.to_string());
        let dir = std::env::temp_dir().join(format!("react-args-{}-{}", std::process::id(), rand::random::<u64>()));
        crate::certs::ensure_certificates(&dir, &["a".into()], &["127.0.0.1".into()]).unwrap();
        crate::access::ensure_identities(&dir, &["a".into()]).unwrap();
        let file = dir.join("z.json5");
        std::fs::write(&file, r#"{ mode: "client", connect: { endpoints: ["tls/127.0.0.1:7447"] } }"#).unwrap();
        let args = BusArgs {
            zenoh_config: Some(file),
            access: Some(dir.clone()),
            user: Some("a".into()),
            ..BusArgs::default()
        };
        let c = args.to_zenoh_config().unwrap();
        let tls = c.get_json("transport/link/tls/connect_certificate").unwrap();
        assert!(tls.contains("certs/a.pem"), "the file's tls/ endpoint chose certificates: {tls}");
        assert_eq!(c.get_json("transport/auth/usrpwd/user").unwrap(), "null", "and no password");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn defaults_are_loopback_peer_without_multicast() {
        let c = BusArgs::default().to_zenoh_config().expect("valid");
        let s = format!("{c}");
        assert!(s.contains("127.0.0.1:7447"), "{s}");
        assert!(s.contains("tcp/127.0.0.1:0"), "{s}");
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        let on = BusArgs { multicast_scouting: true, ..Default::default() }.to_zenoh_config().unwrap();
        assert_eq!(on.get_json("scouting/multicast/enabled").unwrap(), "true", "the flag reaches zenoh");
    }

    #[test]
    fn bad_endpoints_are_named() {
        let a = BusArgs { connect: vec!["127.0.0.1:7447".into()], ..Default::default() };
        let e = a.to_zenoh_config().expect_err("no protocol");
        assert!(e.to_string().contains("--connect"), "{e}");
        let a = BusArgs { listen: vec!["quic/127.0.0.1:1".into()], ..Default::default() };
        let e = a.to_zenoh_config().expect_err("quic not built");
        assert!(e.to_string().contains("--listen") && e.to_string().contains("quic"), "{e}");
    }

    #[test]
    fn missing_config_file_is_named() {
        let a = BusArgs { zenoh_config: Some("/nonexistent/z.json5".into()), ..Default::default() };
        let e = a.to_zenoh_config().expect_err("missing");
        assert!(e.to_string().contains("/nonexistent/z.json5"), "{e}");
    }
}
