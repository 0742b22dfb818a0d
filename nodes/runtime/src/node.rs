//! A node's life: open the bus, announce liveliness, publish stats, run, drain, close.

use std::future::Future;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

use react_messages::{topics, NodeName};
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;
use tracing::{error, info, warn};

use crate::args::NodeArgs;
use crate::bus::{AliveToken, Bus};
use crate::config::{load_config, NodeConfig};
use crate::shutdown::Shutdown;
use crate::stats::StatsRecorder;
use crate::telemetry::init_tracing;
use crate::Result;

/// How long a node may take to finish its work and close the session after shutdown.
pub const DEFAULT_DRAIN: Duration = Duration::from_secs(2);

/// A running node: its bus handle (with its counters), liveliness and stats publisher.
#[derive(Debug)]
pub struct Node {
    name: NodeName,
    bus: Bus,
    token: AliveToken,
    stats_stop: CancellationToken,
    stats_task: JoinHandle<()>,
}

impl Node {
    /// Joins `bus` as `name`: declares `react/@alive/<name>` and starts the 1 Hz
    /// `react/stats/<name>` publisher.
    pub async fn join(name: NodeName, bus: &Bus) -> Result<Node> {
        let stats = Arc::new(StatsRecorder::new(name.as_str()));
        let bus = bus.for_node(stats.clone());
        let token = bus.declare_alive(&name).await?;
        let publisher = bus.publisher(&topics::stats(&name)).await?;
        let stats_stop = CancellationToken::new();
        let stop = stats_stop.clone();
        let stats_task = tokio::spawn(async move {
            let mut every = tokio::time::interval(Duration::from_secs(1));
            every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
            loop {
                tokio::select! {
                    _ = stop.cancelled() => break,
                    _ = every.tick() => {
                        if let Err(e) = publisher.put(&stats.snapshot()).await {
                            warn!(error = %e, "cannot publish node stats");
                        }
                    }
                }
            }
            // Final counters, so tools see the totals of a node that stopped.
            let _ = publisher.put(&stats.snapshot()).await;
        });
        // The session id is how the router's "bus access refused" names a password client.
        info!(node = %name, session = %bus.session_id().unwrap_or_default(), "joined the bus");
        Ok(Node { name, bus, token, stats_stop, stats_task })
    }

    pub fn name(&self) -> &NodeName {
        &self.name
    }

    /// The node's bus handle; publishers and subscribers made from it count in its stats.
    pub fn bus(&self) -> &Bus {
        &self.bus
    }

    /// Stops the stats publisher (after a final report), undeclares liveliness and closes
    /// the session, all within `drain`.
    pub async fn finish(self, drain: Duration) -> Result<()> {
        let bus = self.leave(drain).await;
        bus.close(drain / 2).await
    }

    /// Stops the stats publisher (after a final report) and undeclares liveliness within
    /// ¾ of `drain`, leaving the session open: a node of a process group leaves a session the
    /// others still use. Returns the bus handle.
    pub async fn leave(self, drain: Duration) -> Bus {
        self.stats_stop.cancel();
        let _ = tokio::time::timeout(drain / 2, self.stats_task).await;
        let _ = tokio::time::timeout(drain / 4, self.token.undeclare()).await;
        self.bus
    }
}

/// A node binary's config at start-up: loaded and validated (errors logged, and printed
/// under `--check-config`). `Err` is the exit code to leave with: 2 for a bad config, 0
/// after `--check-config` printed "config ok".
pub fn start_config<C: NodeConfig>(name: &str, args: &NodeArgs) -> std::result::Result<C, ExitCode> {
    match load_config(args.node_config.as_deref()) {
        Ok(_) if args.check_config => {
            println!("{name}: config ok");
            Err(ExitCode::SUCCESS)
        }
        Ok(c) => Ok(c),
        Err(e) => {
            error!("{e}");
            if args.check_config {
                println!("{name}: {e}");
            }
            Err(ExitCode::from(2))
        }
    }
}

/// Runs a node binary: tracing, config (TOML, validated), signals, bus, `body`, drain.
///
/// `body(config, bus, shutdown)` is the node's `run`; it should return soon after
/// `shutdown` fires. Exit codes: 0 clean, 1 runtime failure, 2 bad config or arguments.
/// The async runtime of a node process (exit 1 when it cannot start).
pub fn start_runtime() -> Result<tokio::runtime::Runtime, ExitCode> {
    crate::build_runtime().map_err(|e| {
        error!("cannot start the async runtime: {e}");
        ExitCode::from(1)
    })
}

/// A node process's start on the runtime: signals handled (SIGINT/SIGTERM shut down), the
/// bus opened. Exit 2 for a bus configuration error, 1 otherwise.
pub async fn open_bus(args: &NodeArgs) -> Result<(Shutdown, Bus), ExitCode> {
    let shutdown = Shutdown::new();
    if let Err(e) = shutdown.listen_for_signals() {
        error!("cannot install signal handlers: {e}");
        return Err(ExitCode::from(1));
    }
    match Bus::open(&args.bus).await {
        Ok(bus) => Ok((shutdown, bus)),
        Err(e) => {
            error!("{e}");
            Err(ExitCode::from(if matches!(e, crate::RuntimeError::Config { .. }) { 2 } else { 1 }))
        }
    }
}

pub fn run_node<C, F, Fut>(default_name: &str, args: NodeArgs, body: F) -> ExitCode
where
    C: NodeConfig,
    F: FnOnce(C, Bus, Shutdown) -> Fut,
    Fut: Future<Output = anyhow::Result<()>>,
{
    let name_str = args.node_name.clone().unwrap_or_else(|| default_name.to_string());
    init_tracing(&name_str);
    let name = match NodeName::new(name_str) {
        Ok(n) => n,
        Err(e) => {
            error!("{e}");
            return ExitCode::from(2);
        }
    };
    let config: C = match start_config(name.as_str(), &args) {
        Ok(c) => c,
        Err(code) => return code,
    };
    let runtime = match start_runtime() {
        Ok(r) => r,
        Err(code) => return code,
    };
    runtime.block_on(async move {
        let (shutdown, bus) = match open_bus(&args).await {
            Ok(opened) => opened,
            Err(code) => return code,
        };
        let node = match Node::join(name, &bus).await {
            Ok(n) => n,
            Err(e) => {
                error!("{e}");
                return ExitCode::from(1);
            }
        };
        let node_bus = node.bus().clone();
        let stop = shutdown.clone();
        let outcome = tokio::select! {
            r = body(config, node_bus, shutdown.clone()) => r,
            // The body had its drain period after shutdown and did not return: abandon it.
            _ = async { stop.wait().await; tokio::time::sleep(DEFAULT_DRAIN).await } => {
                warn!("node did not stop within {DEFAULT_DRAIN:?} of shutdown; abandoning its work");
                Ok(())
            }
        };
        if let Err(e) = node.finish(DEFAULT_DRAIN).await {
            warn!("{e}");
        }
        match outcome {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                error!("{e:#}");
                ExitCode::from(1)
            }
        }
    })
}
