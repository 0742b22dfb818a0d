//! `react run`: the conductor. Starts the graph of a deploy manifest (as `react up`, a
//! child process whose log goes to the run folder), joins the bus, drives the scenario's
//! phases on rig ticks (publishing `mode`, `episode`, simulator control and PIV commands),
//! stops the graph and writes the report.
//!
//! Phases are counted in frames of the rig, never wall clock: in lockstep a ten-minute
//! phase takes as long as the loop needs. The conductor never sits in the 100 Hz path; it
//! only listens to frames and commands.

use std::path::{Path, PathBuf};
use std::process::{ExitCode, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use react_messages::{now_ns, ControlMode, NodeName};
use react_runtime::{Bus, BusArgs, Mode, Shutdown};

use crate::derive::{self, Derived, CONDUCTOR};
use crate::driver::{neutral, rig_suffix, Driver, Links};
use crate::plan::{self, Phase, PhaseLog, PhaseOutcome, TICKS_PER_S};
use crate::progress::Progress;
use crate::scenario::{Protocol, Scenario};

/// `react run` options.
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub scenario: PathBuf,
    pub deploy: PathBuf,
    pub out: Option<PathBuf>,
    pub seed: Option<u64>,
    pub sets: Vec<String>,
    pub endpoint: Option<String>,
    /// Plan and derive only; start nothing.
    pub check: bool,
    pub no_report: bool,
}

pub async fn run(opts: RunOptions) -> anyhow::Result<ExitCode> {
    let (scenario, sets) = load_scenario(&opts)?;
    let phases = plan::expand(&scenario)?;
    let run_dir = match &opts.out {
        Some(d) => d.clone(),
        None => PathBuf::from("runs").join(format!("{}-{}", scenario.name, stamp())),
    };
    let derived = derive::derive(&opts.deploy, &scenario, &phases, &run_dir, opts.endpoint.as_deref())?;
    print_plan(&scenario, &phases, &derived, &run_dir, opts.check);
    if opts.check {
        return Ok(ExitCode::SUCCESS);
    }
    let deploy_path = prepare_run_dir(&run_dir, &scenario, &opts, &sets, &derived)?;

    let shutdown = Shutdown::new();
    shutdown.listen_for_signals()?;
    let mut graph = Graph::start(&deploy_path, &run_dir, derived.grace_ms)?;
    println!(
        "graph starting (log: {}); tap it with `react tap --connect {} 'react/{}/**'`",
        graph.log.display(),
        derived.endpoint,
        if derived.rigs.len() == 1 { derived.rigs[0].as_str() } else { "*" }
    );
    let result = conduct(&scenario, &phases, &derived, &run_dir, &mut graph, &shutdown).await;
    let stopped = graph.stop().await;
    let logs = match result {
        Ok(logs) => logs,
        Err(e) => {
            eprintln!("{}", graph.tail(20));
            return Err(e);
        }
    };
    stopped?;
    for log in &logs {
        println!(
            "run {} on rig {}: {} phases, {:.0} s of rig time in {:.1} s ({:.1}× real time)",
            if log.complete { "complete" } else { "stopped early" },
            log.rig,
            log.phases.len(),
            log.phases.iter().map(|p| (p.end_seq - p.start_seq) as f64).sum::<f64>() / TICKS_PER_S,
            log.phases.iter().map(|p| p.wall_s).sum::<f64>(),
            log.speedup
        );
    }
    // The report is the first rig's (phases.json); the others' logs are beside it.
    if !opts.no_report && run_dir.join("phases.json").exists() {
        let report = crate::report::write_report(&run_dir)?;
        println!("report: {} (rig {})", report.display(), derived.rigs[0]);
    }
    Ok(if logs.len() < derived.rigs.len() {
        ExitCode::FAILURE
    } else if logs.iter().all(|l| l.complete) {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(130)
    })
}

/// The scenario with the `--set` overrides (and `--seed` as one), and those overrides.
fn load_scenario(opts: &RunOptions) -> anyhow::Result<(Scenario, Vec<String>)> {
    let mut sets = opts.sets.clone();
    if let Some(seed) = opts.seed {
        sets.push(format!("seed={seed}"));
    }
    let mut scenario = Scenario::load(&opts.scenario, &sets)?;
    if let (Some(seed), Protocol::Replay) = (opts.seed, scenario.protocol) {
        // Keep the replay's offset from the closed-loop seed.
        let shift = seed as i64 - scenario.seeds[0] as i64;
        scenario.seeds = scenario.seeds.iter().map(|s| (*s as i64 + shift).max(0) as u64).collect();
    }
    Ok((scenario, sets))
}

/// The run's one-line summary, and with `--check` every phase.
fn print_plan(scenario: &Scenario, phases: &[Phase], derived: &Derived, run_dir: &Path, check: bool) {
    println!(
        "scenario {} ({:?}): {} phases, {:.0} s of rig time, clock {}, rigs {}, run folder {}",
        scenario.name,
        scenario.protocol,
        phases.len(),
        plan::total_ticks(phases) as f64 / TICKS_PER_S,
        if derived.lockstep { "lockstep" } else { "realtime" },
        derived.rigs.join(", "),
        run_dir.display()
    );
    if check {
        for p in phases {
            println!(
                "  {:>3}  {:<40} {:<12} {:>7} ticks  U={} m/s",
                p.index,
                p.name,
                format!("{:?}", p.kind),
                p.ticks,
                p.u_inf_mps
            );
        }
    }
}

/// A fresh run folder with the resolved scenario and the derived manifest (and, on an
/// authenticated bus, identities for the nodes the run adds); the manifest's path.
fn prepare_run_dir(
    run_dir: &Path,
    scenario: &Scenario,
    opts: &RunOptions,
    sets: &[String],
    derived: &Derived,
) -> anyhow::Result<PathBuf> {
    if run_dir.join("phases.json").exists() {
        bail!("{} already holds a run; choose another --out", run_dir.display());
    }
    std::fs::create_dir_all(run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let resolved = toml::to_string_pretty(scenario).context("writing the resolved scenario")?;
    std::fs::write(
        run_dir.join("scenario.toml"),
        format!("# {} with overrides {:?}\n{resolved}", opts.scenario.display(), sets),
    )?;
    let deploy_path = run_dir.join("deploy.toml");
    std::fs::write(&deploy_path, &derived.text)?;
    if let Some(dir) = &derived.access {
        // Nodes the run adds (a logger) join an authenticated bus as themselves too.
        let graph = react_graph::manifest::Manifest::load(&deploy_path)?;
        let users: Vec<String> = graph.nodes.iter().map(|n| n.name.clone()).collect();
        let added = react_runtime::ensure_identities(dir, &users)?;
        if !added.is_empty() {
            println!("bus access: new identities {} in {}", added.join(", "), dir.display());
        }
    }
    Ok(deploy_path)
}

fn stamp() -> String {
    // RFC 3339 to the second, without the characters file systems dislike.
    humantime::format_rfc3339_seconds(std::time::SystemTime::now()).to_string().replace([':', 'Z'], "")
}

/// The `react up` child running the graph.
struct Graph {
    child: tokio::process::Child,
    log: PathBuf,
    grace: Duration,
}

impl Graph {
    fn start(manifest: &Path, run_dir: &Path, grace_ms: u64) -> anyhow::Result<Graph> {
        let exe = std::env::current_exe().context("locating the react binary")?;
        let log = run_dir.join("graph.log");
        let out = std::fs::File::create(&log).with_context(|| format!("creating {}", log.display()))?;
        let err = out.try_clone()?;
        let child = tokio::process::Command::new(exe)
            .arg("up")
            .arg(manifest)
            .stdin(Stdio::null())
            .stdout(Stdio::from(out))
            .stderr(Stdio::from(err))
            .kill_on_drop(true)
            .spawn()
            .context("starting `react up`")?;
        Ok(Graph { child, log, grace: Duration::from_millis(grace_ms) })
    }

    fn exited(&mut self) -> Option<std::process::ExitStatus> {
        self.child.try_wait().ok().flatten()
    }

    async fn stop(&mut self) -> anyhow::Result<()> {
        if self.exited().is_some() {
            return Ok(());
        }
        if let Some(pid) = self.child.id() {
            let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), nix::sys::signal::Signal::SIGINT);
        }
        match tokio::time::timeout(self.grace + Duration::from_secs(5), self.child.wait()).await {
            Ok(Ok(status)) if status.success() || status.code() == Some(130) => Ok(()),
            Ok(Ok(status)) => bail!("the graph exited with {status} (log: {})", self.log.display()),
            Ok(Err(e)) => bail!("waiting for the graph: {e}"),
            Err(_) => {
                let _ = self.child.kill().await;
                bail!("the graph did not stop within {:?}; killed", self.grace + Duration::from_secs(5))
            }
        }
    }

    fn tail(&self, lines: usize) -> String {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        let v: Vec<&str> = text.lines().collect();
        format!("last lines of {}:\n{}", self.log.display(), v[v.len().saturating_sub(lines)..].join("\n"))
    }
}

async fn join(derived: &Derived, graph: &mut Graph, shutdown: &Shutdown) -> anyhow::Result<Bus> {
    let args = BusArgs {
        access: derived.access.clone(),
        user: derived.access.as_ref().map(|_| react_graph::access::CONDUCTOR.to_string()),
        ..BusArgs::connect_to(derived.endpoint.clone(), Mode::Client)
    };
    let deadline = Instant::now() + Duration::from_secs(30);
    // Wait for the router's port first: zenoh logs a warning for every refused attempt.
    if let Some(addr) = derived.endpoint.strip_prefix("tcp/") {
        while tokio::net::TcpStream::connect(addr).await.is_err() && Instant::now() < deadline {
            if let Some(status) = graph.exited() {
                bail!("the graph exited ({status}) before the bus came up\n{}", graph.tail(20));
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
    let bus = loop {
        match Bus::open(&args).await {
            Ok(b) => break b,
            Err(e) => {
                if let Some(status) = graph.exited() {
                    bail!("the graph exited ({status}) before the bus came up\n{}", graph.tail(20));
                }
                if Instant::now() > deadline || shutdown.is_triggered() {
                    bail!("no bus at {} after 30 s: {e}", derived.endpoint);
                }
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
        }
    };
    for n in &derived.wait_for {
        let t0 = Instant::now();
        loop {
            if bus.wait_for_node(n, Duration::from_millis(500)).await.is_ok() {
                break;
            }
            if let Some(status) = graph.exited() {
                bail!("the graph exited ({status}) while waiting for {n}\n{}", graph.tail(20));
            }
            if t0.elapsed() > Duration::from_secs(90) || shutdown.is_triggered() {
                bail!("node {n} did not come up within 90 s\n{}", graph.tail(20));
            }
        }
    }
    Ok(bus)
}

/// Every rig through the phases at once, one [`Driver`] each; their phase logs, the first
/// rig's first. A rig that fails is reported and the others go on (a farm keeps training
/// when one rig drops out); the run fails when every rig did.
async fn conduct(
    scenario: &Scenario,
    phases: &[Phase],
    derived: &Derived,
    run_dir: &Path,
    graph: &mut Graph,
    shutdown: &Shutdown,
) -> anyhow::Result<Vec<PhaseLog>> {
    let bus = join(derived, graph, shutdown).await?;
    let me = NodeName::new(CONDUCTOR).map_err(|e| anyhow::anyhow!("{e}"))?;
    // Our liveliness token is what the simulators wait for before their first tick.
    let token = bus.declare_alive(&me).await?;
    let mut links = Vec::with_capacity(derived.rigs.len());
    for rig in &derived.rigs {
        links.push(Links::open(&bus, rig).await?);
    }
    let progress = Progress::new(phases.len());
    let t_run = Instant::now();
    let rigs = links.into_iter().enumerate().map(|(k, l)| {
        let driver = Driver {
            links: l,
            derived,
            k,
            last_seq: None,
            progress: (k == 0).then_some(&progress),
            shutdown,
            run_dir,
            expected_policy: None,
        };
        drive(driver, scenario, phases, t_run)
    });
    let results = tokio::select! {
        r = futures_util::future::join_all(rigs) => r,
        status = graph_exit(graph) => {
            bail!("the graph exited ({status}) during the run\n{}", graph.tail(20));
        }
    };
    progress.finish();
    token.undeclare().await.ok();
    bus.close(Duration::from_secs(2)).await.ok();
    let mut logs = Vec::with_capacity(results.len());
    let mut first_error = None;
    for (rig, r) in derived.rigs.iter().zip(results) {
        match r {
            Ok(log) => logs.push(log),
            Err(e) if derived.rigs.len() > 1 => {
                eprintln!("react run: rig {rig} stopped: {e:#}");
                first_error.get_or_insert(e);
            }
            Err(e) => return Err(e),
        }
    }
    match (logs.is_empty(), first_error) {
        (true, Some(e)) => Err(e.context("every rig stopped")),
        _ => Ok(logs),
    }
}

/// Resolves when the graph's process has exited (checked twice a second).
async fn graph_exit(graph: &mut Graph) -> std::process::ExitStatus {
    loop {
        if let Some(status) = graph.exited() {
            return status;
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
}

/// One rig through every phase; its phase log, written after each phase.
async fn drive(mut d: Driver<'_>, scenario: &Scenario, phases: &[Phase], t_run: Instant) -> anyhow::Result<PhaseLog> {
    let mut log = PhaseLog {
        scenario: scenario.name.clone(),
        protocol: scenario.protocol,
        rig: d.links.rig.to_string(),
        clock: if d.derived.lockstep { "lockstep" } else { "realtime" }.into(),
        objective: scenario.objective,
        phases: Vec::new(),
        speedup: 0.0,
        complete: false,
    };
    for phase in phases {
        if d.shutdown.is_triggered() {
            break;
        }
        let outcome = d.phase(scenario, phase, &log.phases).await.with_context(|| format!("rig {}", d.links.rig))?;
        log.phases.push(outcome);
        log.speedup = speedup(&log.phases, t_run.elapsed());
        write_log(d.run_dir, d.k, &log)?;
    }
    d.switch(&ControlMode { t_ns: now_ns(), controller: "neutral".into(), ..neutral() }).await?;
    log.complete = log.phases.len() == phases.len();
    log.speedup = speedup(&log.phases, t_run.elapsed());
    write_log(d.run_dir, d.k, &log)?;
    Ok(log)
}

fn speedup(done: &[PhaseOutcome], wall: Duration) -> f64 {
    let rig_s = done.iter().map(|p| (p.end_seq - p.start_seq) as f64).sum::<f64>() / TICKS_PER_S;
    rig_s / wall.as_secs_f64().max(1e-9)
}

/// `phases.json` for the first rig (what the report reads), `phases-<rig>.json` for others.
fn write_log(run_dir: &Path, k: usize, log: &PhaseLog) -> anyhow::Result<()> {
    let rig = react_messages::RigName::new(log.rig.clone()).map_err(|e| anyhow::anyhow!("rig: {e}"))?;
    let name = format!("phases{}.json", rig_suffix(k, &rig));
    let tmp = run_dir.join(format!("{name}.tmp"));
    std::fs::write(&tmp, serde_json::to_vec_pretty(log)?)?;
    std::fs::rename(&tmp, run_dir.join(name))?;
    Ok(())
}
