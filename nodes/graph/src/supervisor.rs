//! `react up`: start this host's share of a manifest as child processes, supervise them
//! (restart policies, prefixed logs), stop them cleanly (SIGINT, grace, SIGKILL).

use std::path::{Path, PathBuf};
use std::process::{ExitCode, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context;
use nix::sys::signal::{killpg, Signal};
use nix::unistd::Pid;
use react_runtime::{Bus, BusArgs, Mode, Shutdown};
use tokio::io::{AsyncBufReadExt, AsyncRead, BufReader};
use tokio::process::{Child, Command};
use tokio::task::JoinSet;
use tracing::{error, info, warn};

use crate::manifest::{LaunchSpec, Manifest, RestartPolicy};

/// Longest back-off between restarts.
const MAX_BACKOFF: Duration = Duration::from_secs(30);
/// A run this many initial back-offs long (at least 1 s) was healthy: the next failure is
/// a new incident and waits the initial back-off again, not the doubled one (a node that
/// crashes once an hour must not end up 30 s down each time).
const HEALTHY_RUN_BACKOFFS: u32 = 10;

#[derive(Debug, Clone)]
pub struct UpOptions {
    pub manifest: PathBuf,
    pub host: Option<String>,
    /// Replaces every endpoint of the manifest (tests, several graphs on one machine).
    pub endpoint: Option<String>,
    /// Validate and print the plan, start nothing.
    pub check: bool,
}

/// How a supervised node ended.
#[derive(Debug)]
enum Outcome {
    /// Exited with status 0 by itself.
    Exited,
    /// Stopped by the supervisor during shutdown.
    Stopped,
    /// Failed for good (after its restarts).
    Failed(String),
}

/// Runs `react up`. Manifest errors are returned before anything starts.
pub async fn up(opts: UpOptions) -> anyhow::Result<ExitCode> {
    let mut m = Manifest::load(&opts.manifest)?;
    if let Some(ep) = &opts.endpoint {
        m.override_endpoint(ep)?;
    }
    let host = m.select_host(opts.host.as_deref())?;
    let react_dir = std::env::current_exe()
        .ok()
        .and_then(|p| p.parent().map(Path::to_path_buf))
        .unwrap_or_else(|| PathBuf::from("."));
    let plan = m.plan(host.as_deref(), &react_dir)?;
    let serves_router = m.serves_router(host.as_deref());
    if opts.check {
        print_plan(&m, host.as_deref(), &plan, serves_router);
    }
    let state = tempfile::Builder::new().prefix("react-up-").tempdir().context("creating the state directory")?;
    let launches = write_configs(plan, state.path())?;
    if opts.check {
        return Ok(if check_node_configs(&launches).await { ExitCode::SUCCESS } else { ExitCode::from(2) });
    }
    // An authenticated bus: the policy is rewritten from this manifest at every start.
    let access = crate::access::prepare(&m)?;
    let (shutdown, kill_now) = stop_signals()?;
    let (router, denial_watch) =
        if serves_router { serve_router(&m, access.clone(), &shutdown).await? } else { (None, None) };
    let grace = Duration::from_millis(m.supervisor.grace_ms);
    let width = launches.iter().map(|l| l.name.len()).max().unwrap_or(0);
    info!(manifest = %m.file.display(), graph = %m.name, host = host.as_deref().unwrap_or("(single host)"), nodes = launches.len(), "starting graph");
    let mut tasks = JoinSet::new();
    for l in launches {
        let env = node_env(&m, access.as_deref());
        let ctx = NodeCtx { env, shutdown: shutdown.clone(), kill_now: kill_now.clone(), grace, width };
        tasks.spawn(async move {
            let (name, required) = (l.name.clone(), l.spec.required);
            (name, required, supervise(l, ctx).await)
        });
    }
    let failed_required = join_nodes(tasks, &shutdown).await;
    // A host that serves the bus keeps serving it after its own nodes are done (other
    // hosts' nodes and tools depend on it) until Ctrl-C or a required failure.
    if router.is_some() && failed_required.is_empty() && !shutdown.is_triggered() {
        info!("all local nodes ended; still serving the bus (Ctrl-C to stop)");
        shutdown.wait().await;
    }
    if let Some(w) = denial_watch {
        // Its last word (the total refused) before the router goes.
        let _ = tokio::time::timeout(Duration::from_secs(2), w).await;
    }
    if let Some(r) = router {
        if let Err(e) = r.close(Duration::from_secs(2)).await {
            warn!("closing the router: {e}");
        }
    }
    drop(state);
    if failed_required.is_empty() {
        info!("graph stopped");
        Ok(ExitCode::SUCCESS)
    } else {
        error!("graph failed: {}", failed_required.join(", "));
        Ok(ExitCode::FAILURE)
    }
}

/// Each node's inline `[node.config]` written to `<dir>/<node>.toml` for it to load.
fn write_configs(plan: Vec<LaunchSpec>, dir: &Path) -> anyhow::Result<Vec<LaunchSpec>> {
    plan.into_iter()
        .map(|l| {
            let config_file = match (&l.spec.config, &l.config_file) {
                (Some(table), _) => {
                    let path = dir.join(format!("{}.toml", l.name));
                    let text = toml::to_string(table)
                        .with_context(|| format!("node {}: serialising [node.config]", l.name))?;
                    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
                    Some(path)
                }
                (None, f) => f.clone(),
            };
            Ok(LaunchSpec { config_file, ..l })
        })
        .collect()
}

/// The graph's stop signals: the first SIGINT or SIGTERM stops it gracefully, a second
/// kills it.
fn stop_signals() -> anyhow::Result<(Shutdown, Shutdown)> {
    use tokio::signal::unix::{signal, SignalKind};
    let (shutdown, kill_now) = (Shutdown::new(), Shutdown::new());
    let mut int = signal(SignalKind::interrupt()).context("installing SIGINT handler")?;
    let mut term = signal(SignalKind::terminate()).context("installing SIGTERM handler")?;
    let (s, k) = (shutdown.clone(), kill_now.clone());
    tokio::spawn(async move {
        tokio::select! { _ = int.recv() => {}, _ = term.recv() => {} }
        info!("stopping the graph (Ctrl-C again to kill)");
        s.trigger();
        tokio::select! { _ = int.recv() => {}, _ = term.recv() => {} }
        warn!("killing the graph");
        k.trigger();
    });
    Ok((shutdown, kill_now))
}

/// The bus router this host serves, and on an authenticated bus the task that reports
/// what its access control refused.
async fn serve_router(
    m: &Manifest,
    access: Option<PathBuf>,
    shutdown: &Shutdown,
) -> anyhow::Result<(Option<Bus>, Option<tokio::task::JoinHandle<()>>)> {
    let listen = m.router_listen();
    let authenticated = access.is_some();
    let args = BusArgs { mode: Some(Mode::Router), listen: listen.clone(), access, ..BusArgs::default() };
    let bus = Bus::open(&args)
        .await
        .with_context(|| format!("serving the bus on {} (is another `react up` using it?)", listen.join(", ")))?;
    info!(endpoints = %listen.join(", "), "bus router up");
    let watch = authenticated.then(|| tokio::spawn(watch_access_denials(bus.clone(), shutdown.clone())));
    Ok((Some(bus), watch))
}

/// The environment every node gets: where the bus is, its access, the manifest.
fn node_env(m: &Manifest, access: Option<&Path>) -> Vec<(String, String)> {
    let mut env = vec![("REACT_CONNECT".to_string(), m.bus.connect.join(","))];
    if let Some(z) = m.zenoh_config_path() {
        env.push(("REACT_ZENOH_CONFIG".to_string(), z.display().to_string()));
    }
    if let Some(dir) = access {
        // Each node joins as itself (REACT_BUS_USER, set per node in `spawn`).
        env.push(("REACT_BUS_ACCESS".to_string(), dir.display().to_string()));
    }
    // The logger records the manifest a run was started from.
    let manifest_path = std::fs::canonicalize(&m.file).unwrap_or_else(|_| m.file.clone());
    env.push(("REACT_MANIFEST".to_string(), manifest_path.display().to_string()));
    env
}

/// Waits for every node's supervisor; a required node's failure stops the graph.
/// Returns the required nodes that failed.
async fn join_nodes(mut tasks: JoinSet<(String, bool, Outcome)>, shutdown: &Shutdown) -> Vec<String> {
    let mut failed_required = Vec::new();
    while let Some(joined) = tasks.join_next().await {
        let Ok((name, required, outcome)) = joined else {
            continue;
        };
        match outcome {
            Outcome::Failed(why) if required => {
                error!(node = %name, "required node failed: {why}; stopping the graph");
                failed_required.push(name);
                shutdown.trigger();
            }
            Outcome::Failed(why) => warn!(node = %name, "optional node failed: {why}"),
            Outcome::Exited => info!(node = %name, "node finished"),
            Outcome::Stopped => {}
        }
    }
    failed_required
}

/// Runs every REACT node binary of the plan with `--check-config` on the config it would
/// get: a typo in a node's table is reported before anything starts. Other programs
/// (`command = [...]`) are not checked.
async fn check_node_configs(launches: &[LaunchSpec]) -> bool {
    let mut ok = true;
    // Node binaries are `react-<node>`; `react` itself (tools run as nodes) has no config.
    let is_node = |l: &&LaunchSpec| {
        l.spec.bin.is_some() && l.program.file_name().is_some_and(|f| f.to_string_lossy().starts_with("react-"))
    };
    for l in launches.iter().filter(is_node) {
        let mut cmd = Command::new(&l.program);
        cmd.args(&l.args).arg("--check-config").env("REACT_NODE_NAME", &l.name).env("RUST_LOG", "off");
        match &l.config_file {
            Some(cf) => cmd.env("REACT_NODE_CONFIG", cf),
            None => cmd.env_remove("REACT_NODE_CONFIG"),
        };
        cmd.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).kill_on_drop(true);
        let verdict = match tokio::time::timeout(Duration::from_secs(60), cmd.output()).await {
            Err(_) => Err("did not answer --check-config within 60 s".to_string()),
            Ok(Err(e)) => Err(format!("cannot run {}: {e}", l.program.display())),
            Ok(Ok(out)) if out.status.success() => Ok(()),
            Ok(Ok(out)) => {
                // The node prints "<name>: <error>"; toml's errors span several lines.
                let text = String::from_utf8_lossy(&out.stdout);
                let text = text.trim();
                let text = text.strip_prefix(&format!("{}: ", l.name)).unwrap_or(text);
                Err(if text.is_empty() {
                    format!("config check failed ({})", out.status)
                } else {
                    text.lines().collect::<Vec<_>>().join("\n    ")
                })
            }
        };
        match verdict {
            Ok(()) => println!("node {}: config ok", l.name),
            Err(e) => {
                ok = false;
                println!("node {}: CONFIG ERROR: {e}", l.name);
            }
        }
    }
    ok
}

fn print_plan(m: &Manifest, host: Option<&str>, plan: &[LaunchSpec], router: bool) {
    let label = if m.name.is_empty() { String::new() } else { format!(" ({})", m.name) };
    println!("manifest {}{label} is valid", m.file.display());
    let about = host.and_then(|h| m.hosts.get(h)).map(|h| h.description.as_str()).filter(|d| !d.is_empty());
    match about {
        Some(d) => println!("host: {} - {d}", host.unwrap_or_default()),
        None => println!("host: {}", host.unwrap_or("(single host)")),
    }
    println!("bus: connect {}", m.bus.connect.join(", "));
    if router {
        println!("router: served here on {}", m.router_listen().join(", "));
    }
    println!("access: {}", crate::access::summary(m));
    for l in plan {
        let policy = match l.spec.restart {
            RestartPolicy::Never => "never".to_string(),
            RestartPolicy::OnFailure => {
                format!("on-failure (max {}, back-off {} ms)", l.spec.max_restarts, l.spec.backoff_ms)
            }
        };
        println!(
            "node {}: {} {}  restart={}  required={}",
            l.name,
            l.program.display(),
            l.args.join(" "),
            policy,
            l.spec.required
        );
        if let Some(members) = crate::groups::member_names(&l.spec) {
            println!("  one process for: {}", members.join(", "));
        }
    }
}

struct NodeCtx {
    env: Vec<(String, String)>,
    shutdown: Shutdown,
    kill_now: Shutdown,
    grace: Duration,
    width: usize,
}

async fn supervise(l: LaunchSpec, ctx: NodeCtx) -> Outcome {
    let mut restarts = 0u32;
    let mut backoff = Duration::from_millis(l.spec.backoff_ms);
    loop {
        if ctx.shutdown.is_triggered() {
            return Outcome::Stopped;
        }
        let (mut child, forwarders) = match spawn(&l, &ctx) {
            Ok(c) => c,
            Err(e) => return Outcome::Failed(format!("cannot start {}: {e}", l.program.display())),
        };
        let pid = child.id();
        let started = Instant::now();
        info!(node = %l.name, pid, "started");
        let status = tokio::select! {
            s = child.wait() => s,
            _ = ctx.shutdown.wait() => {
                stop(&l.name, &mut child, &ctx).await;
                finish_forwarding(forwarders).await;
                return Outcome::Stopped;
            }
        };
        finish_forwarding(forwarders).await;
        if ctx.shutdown.is_triggered() {
            return Outcome::Stopped;
        }
        let why = match status {
            Ok(s) if s.success() => return Outcome::Exited,
            Ok(s) => describe_status(s),
            Err(e) => format!("cannot wait for it: {e}"),
        };
        if l.spec.restart == RestartPolicy::OnFailure && restarts < l.spec.max_restarts {
            restarts += 1;
            let initial = Duration::from_millis(l.spec.backoff_ms);
            if started.elapsed() >= (initial * HEALTHY_RUN_BACKOFFS).max(Duration::from_secs(1)) {
                backoff = initial;
            }
            warn!(node = %l.name, "{why}; restart {restarts}/{} in {backoff:?}", l.spec.max_restarts);
            tokio::select! {
                _ = tokio::time::sleep(backoff) => {}
                _ = ctx.shutdown.wait() => return Outcome::Stopped,
            }
            backoff = (backoff * 2).min(MAX_BACKOFF);
            continue;
        }
        let limit = if l.spec.restart == RestartPolicy::OnFailure {
            format!(" (after {restarts} restarts)")
        } else {
            String::new()
        };
        return Outcome::Failed(format!("{why}{limit}"));
    }
}

fn describe_status(s: std::process::ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (s.code(), s.signal()) {
        (Some(c), _) => format!("exited with status {c}"),
        (None, Some(sig)) => format!("killed by signal {}", Signal::try_from(sig).map(|s| s.as_str()).unwrap_or("?")),
        _ => "ended".into(),
    }
}

type Forwarders = Vec<tokio::task::JoinHandle<()>>;

fn spawn(l: &LaunchSpec, ctx: &NodeCtx) -> std::io::Result<(Child, Forwarders)> {
    let mut cmd = Command::new(&l.program);
    cmd.args(&l.args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        // Own process group: a terminal Ctrl-C reaches only the supervisor, which then
        // stops children in order; signals to the group also reach grandchildren.
        .process_group(0)
        .kill_on_drop(true)
        .env("REACT_NODE_NAME", &l.name)
        .env("REACT_BUS_USER", &l.name);
    for (k, v) in &ctx.env {
        cmd.env(k, v);
    }
    if let Some(cf) = &l.config_file {
        cmd.env("REACT_NODE_CONFIG", cf);
    }
    for (k, v) in &l.spec.env {
        cmd.env(k, v);
    }
    set_parent_death_signal(cmd.as_std_mut());
    let mut child = cmd.spawn()?;
    let mut forwarders = Vec::new();
    if let Some(out) = child.stdout.take() {
        forwarders.push(tokio::spawn(forward(out, l.name.clone(), ctx.width, false)));
    }
    if let Some(err) = child.stderr.take() {
        forwarders.push(tokio::spawn(forward(err, l.name.clone(), ctx.width, true)));
    }
    Ok((child, forwarders))
}

/// Logs what the router's access control refused, once a second per source and kind
/// (zenoh only counts; this names who), and the total at the end.
async fn watch_access_denials(router: Bus, shutdown: Shutdown) {
    let mut counter = react_runtime::DenialCounter::default();
    let mut unreadable = false;
    let mut every = tokio::time::interval(Duration::from_secs(1));
    loop {
        tokio::select! {
            _ = every.tick() => {}
            _ = shutdown.wait() => break,
        }
        match router.access_denials(Duration::from_secs(1)).await {
            Ok(now) => {
                for d in counter.update(&now) {
                    warn!(
                        from = %d.who(),
                        kind = %d.kind,
                        direction = %d.direction,
                        count = d.count,
                        total = counter.total(),
                        "bus access refused"
                    );
                }
            }
            Err(e) if !unreadable => {
                warn!("cannot read the router's access-control counters: {e}");
                unreadable = true;
            }
            Err(_) => {}
        }
    }
    if counter.total() > 0 {
        warn!(total = counter.total(), "bus access refused while the graph ran");
    }
}

/// Children get SIGTERM if the supervisor dies (even by SIGKILL), so no orphaned node
/// keeps driving flaps. (Also used by `react faults` for the graph it starts.)
#[allow(unsafe_code)]
pub fn set_parent_death_signal(cmd: &mut std::process::Command) {
    use std::os::unix::process::CommandExt;
    // SAFETY: the closure runs between fork and exec and only calls prctl(2), which is
    // async-signal-safe; it allocates nothing and touches no locks.
    unsafe {
        cmd.pre_exec(|| nix::sys::prctl::set_pdeathsig(Signal::SIGTERM).map_err(std::io::Error::from));
    }
}

async fn forward(stream: impl AsyncRead + Unpin, name: String, width: usize, is_err: bool) {
    use std::io::Write;
    let mut reader = BufReader::new(stream);
    let mut line = Vec::new();
    loop {
        line.clear();
        match reader.read_until(b'\n', &mut line).await {
            Ok(0) | Err(_) => break,
            Ok(_) => {
                let text = String::from_utf8_lossy(&line);
                let text = text.trim_end_matches(['\n', '\r']);
                let formatted = format!("{name:>width$} | {text}\n");
                // Output errors (closed terminal) must not stop supervision.
                let _ = if is_err {
                    std::io::stderr().lock().write_all(formatted.as_bytes())
                } else {
                    std::io::stdout().lock().write_all(formatted.as_bytes())
                };
            }
        }
    }
}

async fn finish_forwarding(forwarders: Forwarders) {
    // A grandchild may hold the pipe open; do not wait for it forever.
    for f in forwarders {
        let _ = tokio::time::timeout(Duration::from_secs(1), f).await;
    }
}

/// SIGINT to the node's process group, up to `grace` to exit, then SIGKILL.
async fn stop(name: &str, child: &mut Child, ctx: &NodeCtx) {
    let Some(pid) = child.id() else { return };
    let group = Pid::from_raw(pid as i32);
    let t0 = Instant::now();
    if let Err(e) = killpg(group, Signal::SIGINT) {
        warn!(node = name, "cannot signal: {e}");
    }
    let exited = tokio::select! {
        r = tokio::time::timeout(ctx.grace, child.wait()) => r.is_ok(),
        _ = ctx.kill_now.wait() => false,
    };
    if exited {
        info!(node = name, "stopped in {} ms", t0.elapsed().as_millis());
        return;
    }
    warn!(node = name, "did not stop within {:?}: SIGKILL", ctx.grace);
    let _ = killpg(group, Signal::SIGKILL);
    let _ = child.wait().await;
}
