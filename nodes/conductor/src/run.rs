//! `react run`: the conductor. Starts the graph of a deploy manifest (as `react up`, a
//! child process whose log goes to the run folder), joins the bus, drives the scenario's
//! phases on rig ticks (publishing `mode`, `episode`, simulator control and PIV commands),
//! stops the graph and writes the report.
//!
//! Phases are counted in frames of the rig, never wall clock: in lockstep a ten-minute
//! phase takes as long as the loop needs. The conductor never sits in the 100 Hz path; it
//! only listens to frames and commands.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{ExitCode, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use react_messages::{
    now_ns, topics, ControlMode, EpisodeEvent, EpisodePhase, FlapCommand, NodeName, PhaseEvent, PivCommand, RigName,
    SensorFrame, SimControlReply, SimControlRequest,
};
use react_runtime::{Bus, BusArgs, Mode, Publisher, Shutdown, Subscriber};
use tracing::{info, warn};

use crate::derive::{self, Derived, CONDUCTOR};
use crate::plan::{self, Phase, PhaseLog, PhaseOutcome, TICKS_PER_S};
use crate::progress::Progress;
use crate::scenario::{PhaseKind, Protocol, Scenario};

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

/// Frames a controller switch may take before the mode is sent again.
const SWITCH_RETRY_TICKS: u64 = 50;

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
        derived.rig
    );
    let result = conduct(&scenario, &phases, &derived, &run_dir, &mut graph, &shutdown).await;
    let stopped = graph.stop().await;
    let log = match result {
        Ok(log) => log,
        Err(e) => {
            eprintln!("{}", graph.tail(20));
            return Err(e);
        }
    };
    stopped?;
    println!(
        "run {}: {} phases, {:.0} s of rig time in {:.1} s ({:.1}× real time)",
        if log.complete { "complete" } else { "stopped early" },
        log.phases.len(),
        log.phases.iter().map(|p| (p.end_seq - p.start_seq) as f64).sum::<f64>() / TICKS_PER_S,
        log.phases.iter().map(|p| p.wall_s).sum::<f64>(),
        log.speedup
    );
    if !opts.no_report {
        let report = crate::report::write_report(&run_dir)?;
        println!("report: {}", report.display());
    }
    Ok(if log.complete { ExitCode::SUCCESS } else { ExitCode::from(130) })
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
        "scenario {} ({:?}): {} phases, {:.0} s of rig time, clock {}, rig {}, run folder {}",
        scenario.name,
        scenario.protocol,
        phases.len(),
        plan::total_ticks(phases) as f64 / TICKS_PER_S,
        if derived.lockstep { "lockstep" } else { "realtime" },
        derived.rig,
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

/// The conductor's bus handles.
struct Links {
    bus: Bus,
    rig: RigName,
    frames: Subscriber<SensorFrame>,
    cmds: Subscriber<FlapCommand>,
    episodes: Subscriber<EpisodeEvent>,
    mode: Publisher<ControlMode>,
    episode: Publisher<EpisodeEvent>,
    piv: Publisher<PivCommand>,
}

async fn join(derived: &Derived, graph: &mut Graph, shutdown: &Shutdown) -> anyhow::Result<Links> {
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
    let rig = RigName::new(derived.rig.clone()).map_err(|e| anyhow::anyhow!("rig: {e}"))?;
    let links = Links {
        frames: bus.subscribe(&topics::sensors(&rig)).await?,
        cmds: bus.subscribe(&topics::cmd(&rig)).await?,
        episodes: bus.subscribe(&topics::episode(&rig)).await?,
        mode: bus.publisher(&topics::mode(&rig)).await?,
        episode: bus.publisher(&topics::episode(&rig)).await?,
        piv: bus.publisher(&topics::piv_command(&rig)).await?,
        rig,
        bus,
    };
    for n in &derived.wait_for {
        let t0 = Instant::now();
        loop {
            if links.bus.wait_for_node(n, Duration::from_millis(500)).await.is_ok() {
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
    Ok(links)
}

async fn conduct(
    scenario: &Scenario,
    phases: &[Phase],
    derived: &Derived,
    run_dir: &Path,
    graph: &mut Graph,
    shutdown: &Shutdown,
) -> anyhow::Result<PhaseLog> {
    let mut links = join(derived, graph, shutdown).await?;
    let me = NodeName::new(CONDUCTOR).map_err(|e| anyhow::anyhow!("{e}"))?;
    // Our liveliness token is what the simulator waits for before its first tick.
    let token = links.bus.declare_alive(&me).await?;
    let mut log = PhaseLog {
        scenario: scenario.name.clone(),
        protocol: scenario.protocol,
        rig: derived.rig.clone(),
        clock: if derived.lockstep { "lockstep" } else { "realtime" }.into(),
        objective: scenario.objective,
        phases: Vec::new(),
        speedup: 0.0,
        complete: false,
    };
    let progress = Progress::new(phases.len());
    let mut driver = Driver {
        links: &mut links,
        derived,
        last_seq: None,
        progress: &progress,
        shutdown,
        run_dir,
        expected_policy: None,
    };
    let t_run = Instant::now();
    for phase in phases {
        if shutdown.is_triggered() {
            break;
        }
        if let Some(status) = graph.exited() {
            bail!("the graph exited ({status}) during the run\n{}", graph.tail(20));
        }
        let outcome = driver.phase(scenario, phase, &log.phases).await?;
        log.phases.push(outcome);
        log.speedup = speedup(&log.phases, t_run.elapsed());
        write_log(run_dir, &log)?;
    }
    driver.switch(&ControlMode { t_ns: now_ns(), controller: "neutral".into(), ..neutral() }).await?;
    progress.finish();
    log.complete = log.phases.len() == phases.len();
    log.speedup = speedup(&log.phases, t_run.elapsed());
    write_log(run_dir, &log)?;
    token.undeclare().await.ok();
    links.bus.close(Duration::from_secs(2)).await.ok();
    Ok(log)
}

fn speedup(done: &[PhaseOutcome], wall: Duration) -> f64 {
    let rig_s = done.iter().map(|p| (p.end_seq - p.start_seq) as f64).sum::<f64>() / TICKS_PER_S;
    rig_s / wall.as_secs_f64().max(1e-9)
}

fn write_log(run_dir: &Path, log: &PhaseLog) -> anyhow::Result<()> {
    let tmp = run_dir.join("phases.json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(log)?)?;
    std::fs::rename(&tmp, run_dir.join("phases.json"))?;
    Ok(())
}

fn neutral() -> ControlMode {
    ControlMode {
        t_ns: 0,
        controller: "neutral".into(),
        deterministic: true,
        params: BTreeMap::new(),
        source: String::new(),
    }
}

fn episode_phase(kind: PhaseKind) -> EpisodePhase {
    match kind {
        PhaseKind::Reference | PhaseKind::Baseline => EpisodePhase::Baseline,
        PhaseKind::Control | PhaseKind::Replay => EpisodePhase::Evaluation,
        PhaseKind::Interaction => EpisodePhase::Interaction,
        PhaseKind::Update => EpisodePhase::Update,
    }
}

/// Does a command's controller label say `controller` answered it?
fn answered_by(label: &str, controller: &str) -> bool {
    match controller {
        "policy" => label.starts_with("react:"),
        c => label == c,
    }
}

struct Driver<'a> {
    links: &'a mut Links,
    derived: &'a Derived,
    last_seq: Option<u64>,
    progress: &'a Progress,
    shutdown: &'a Shutdown,
    run_dir: &'a Path,
    /// The policy version the learner's last `Ready` announced (label `v<N>`): the next
    /// interaction waits until the policy server runs it.
    expected_policy: Option<u64>,
}

impl Driver<'_> {
    async fn switch(&self, mode: &ControlMode) -> anyhow::Result<()> {
        self.links.mode.put(mode).await.context("publishing mode")
    }

    async fn sim_control(&self, req: &SimControlRequest) -> anyhow::Result<SimControlReply> {
        let key = topics::sim_control(&self.links.rig);
        let replies = self.links.bus.query_typed::<_, SimControlReply>(&key, req, Duration::from_secs(10)).await?;
        match replies.into_iter().next() {
            Some(Ok(r)) if r.ok => Ok(r),
            Some(Ok(r)) => bail!("simulator refused {req:?}: {}", r.message),
            Some(Err(e)) => bail!("simulator control reply: {e}"),
            None => bail!("the simulator did not answer {key} within 10 s"),
        }
    }

    /// The next frame, waiting as long as the rig needs (bounded in wall time).
    async fn next_frame(&mut self) -> anyhow::Result<SensorFrame> {
        let limit = if self.derived.lockstep { Duration::from_secs(30) } else { Duration::from_secs(5) };
        loop {
            tokio::select! {
                _ = self.shutdown.wait() => bail!("interrupted"),
                f = tokio::time::timeout(limit, self.links.frames.recv()) => match f {
                    Ok(Some(f)) => {
                        if self.last_seq.is_some_and(|s| f.msg.seq <= s) {
                            continue;
                        }
                        self.last_seq = Some(f.msg.seq);
                        return Ok(f.msg);
                    }
                    Ok(None) => bail!("the sensor subscription closed"),
                    Err(_) => bail!("no frame from rig {} for {limit:?}", self.derived.rig),
                },
            }
        }
    }

    async fn phase(&mut self, s: &Scenario, p: &Phase, done: &[PhaseOutcome]) -> anyhow::Result<PhaseOutcome> {
        let t0 = Instant::now();
        let floor = self.set_flow(p).await?;
        let mode = mode_for(p, done)?;
        self.switch(&mode).await?;
        let start_seq = self.first_tick(p, s, &mode, floor).await?;
        self.links.episode.put(&phase_event(p, PhaseEvent::Start, start_seq)).await?;
        if let (true, Some(piv)) = (p.piv, &s.piv) {
            let cmd = PivCommand {
                t_ns: now_ns(),
                frames: piv.frames,
                rate_hz: piv.rate_hz,
                bursts: piv.bursts,
                interval_s: piv.interval_s,
            };
            self.links.piv.put(&cmd).await?;
        }
        self.progress.start_phase(p);
        let (watch, end) = self.follow(p, s, &mode, start_seq).await?;
        self.links.episode.put(&phase_event(p, PhaseEvent::End, end)).await?;
        if watch.switched.is_none() {
            warn!(phase = %p.name, controller = %p.controller, "the requested controller never answered in this phase (refused mode? see graph.log)");
        }
        let measured_from_seq = (start_seq + p.settle_ticks).max(watch.switched.unwrap_or(start_seq));
        let commands_file = if p.record_commands { Some(self.write_commands(p, &watch.commands)?) } else { None };
        let wall_s = t0.elapsed().as_secs_f64();
        info!(phase = %p.name, start_seq, end_seq = end, wall_s = format!("{wall_s:.2}"), "phase done");
        Ok(PhaseOutcome {
            phase: p.clone(),
            start_seq,
            end_seq: end,
            switched_seq: watch.switched,
            measured_from_seq,
            wall_s,
            commands_file,
            policy_version: watch.policy_version,
        })
    }

    /// The phase's flow: the simulator's speed, seed and flaps (returns the last tick
    /// before the change), or the tunnel's speed reached.
    async fn set_flow(&mut self, p: &Phase) -> anyhow::Result<u64> {
        let floor = self.last_seq.unwrap_or(0);
        if self.derived.simulator.is_none() {
            self.wait_for_speed(p.u_inf_mps).await?;
            return Ok(floor);
        }
        let req = SimControlRequest {
            u_inf_mps: Some(p.u_inf_mps as f32),
            seed: p.reset_seed,
            no_flaps: Some(p.no_flaps),
            reset: p.reset_seed.is_some(),
        };
        let r = self.sim_control(&req).await.with_context(|| format!("phase {}", p.name))?;
        // Frames up to the reply's seq were produced before the change.
        Ok(floor.max(r.seq))
    }

    /// The phase's first tick: the first frame after `floor`; for an interaction, the
    /// first the policy answers.
    async fn first_tick(&mut self, p: &Phase, s: &Scenario, mode: &ControlMode, floor: u64) -> anyhow::Result<u64> {
        let mut frame = self.next_frame().await?;
        while frame.seq <= floor {
            frame = self.next_frame().await?;
        }
        if p.kind == PhaseKind::Interaction {
            // Training data must come from the policy: the interaction starts once it
            // answers (its first version may still be on its way to the policy server).
            frame = self.wait_for_controller(mode, s.update_timeout_s).await?;
        }
        Ok(frame.seq)
    }

    /// Ticks through the phase (and, for an update, until the learner is ready),
    /// watching the commands and episode events; returns what it saw and the end tick.
    async fn follow(
        &mut self,
        p: &Phase,
        s: &Scenario,
        mode: &ControlMode,
        start_seq: u64,
    ) -> anyhow::Result<(Watch, u64)> {
        let end_seq = start_seq + p.ticks;
        let mut w =
            Watch { switched: None, commands: BTreeMap::new(), policy_version: 0, ready: p.kind != PhaseKind::Update };
        let mut retried = false;
        let ready_deadline = Instant::now() + Duration::from_secs_f64(s.update_timeout_s);
        let mut seq = start_seq;
        loop {
            while let Some(c) = self.links.cmds.try_recv() {
                w.command(&c.msg, p, start_seq);
            }
            while let Some(e) = self.links.episodes.try_recv() {
                if let Some(v) = w.event(&e.msg, p) {
                    self.expected_policy = Some(v);
                }
            }
            if w.switched.is_none() && !retried && seq >= start_seq + SWITCH_RETRY_TICKS {
                warn!(phase = %p.name, controller = %p.controller, "no command from the requested controller yet; sending the mode again");
                self.switch(&ControlMode { t_ns: now_ns(), ..mode.clone() }).await?;
                retried = true;
            }
            if seq + 1 >= end_seq && w.ready {
                break;
            }
            if p.kind == PhaseKind::Update && seq + 1 >= end_seq && Instant::now() > ready_deadline {
                bail!("phase {}: the learner did not report ready within {} s", p.name, s.update_timeout_s);
            }
            seq = self.next_frame().await?.seq;
            self.progress.tick(seq - start_seq + 1);
        }
        Ok((w, seq + 1))
    }

    fn write_commands(&self, p: &Phase, commands: &BTreeMap<u64, [f32; 2]>) -> anyhow::Result<String> {
        if commands.is_empty() {
            bail!("phase {}: no commands of {} were recorded to replay", p.name, p.controller);
        }
        let path = derive::absolute(&self.run_dir.join(format!("commands-{:03}.csv", p.index)));
        let (rows, filled) = consecutive_commands(commands);
        if filled > 0 {
            warn!(
                phase = %p.name, filled, ticks = rows.len(),
                "commands of some ticks were not received (control data may be dropped on a busy bus): the replay holds the previous command there"
            );
        }
        let mut f = std::io::BufWriter::new(std::fs::File::create(&path)?);
        writeln!(f, "tick,left,right")?;
        for (seq, a) in rows {
            writeln!(f, "{seq},{},{}", a[0], a[1])?;
        }
        f.flush()?;
        Ok(path.to_string_lossy().into_owned())
    }

    /// Frames until a command from `mode`'s controller appears (for `policy`: running the
    /// version the learner last announced), the mode re-sent every [`SWITCH_RETRY_TICKS`];
    /// returns the first frame after it.
    async fn wait_for_controller(&mut self, mode: &ControlMode, timeout_s: f64) -> anyhow::Result<SensorFrame> {
        let t0 = Instant::now();
        let mut since_sent = 0u64;
        loop {
            let frame = self.next_frame().await?;
            while let Some(c) = self.links.cmds.try_recv() {
                let current =
                    mode.controller != "policy" || self.expected_policy.is_none_or(|v| c.msg.policy_version >= v);
                if answered_by(&c.msg.controller, &mode.controller) && current {
                    return self.next_frame().await;
                }
            }
            since_sent += 1;
            if since_sent >= SWITCH_RETRY_TICKS {
                self.switch(&ControlMode { t_ns: now_ns(), ..mode.clone() }).await?;
                since_sent = 0;
            }
            if t0.elapsed().as_secs_f64() > timeout_s {
                bail!(
                    "controller {} did not take over within {timeout_s} s (seq {}); see graph.log",
                    mode.controller,
                    frame.seq
                );
            }
        }
    }

    /// In the tunnel the operator sets the speed: wait until the frames report it.
    async fn wait_for_speed(&mut self, u: f64) -> anyhow::Result<()> {
        let mut announced = false;
        let t0 = Instant::now();
        loop {
            let f = self.next_frame().await?;
            if (f64::from(f.u_inf_mps) - u).abs() <= 0.02 * u {
                return Ok(());
            }
            if !announced {
                warn!(target_mps = u, measured_mps = f.u_inf_mps, "set the tunnel to the phase's speed; waiting");
                announced = true;
            }
            if t0.elapsed() > Duration::from_secs(900) {
                bail!("the tunnel did not reach U = {u} m/s within 15 minutes (measured {} m/s)", f.u_inf_mps);
            }
        }
    }
}

/// The recorded commands on consecutive ticks (what a replay file must hold): a tick whose
/// command the conductor did not receive (commands travel with drop-on-congestion) holds the
/// previous one. Returns the rows and how many were filled.
fn consecutive_commands(commands: &BTreeMap<u64, [f32; 2]>) -> (Vec<(u64, [f32; 2])>, usize) {
    let mut rows: Vec<(u64, [f32; 2])> = Vec::with_capacity(commands.len());
    let mut filled = 0;
    for (&seq, &a) in commands {
        while let Some(&(last, held)) = rows.last().filter(|(last, _)| last + 1 < seq) {
            rows.push((last + 1, held));
            filled += 1;
        }
        rows.push((seq, a));
    }
    (rows, filled)
}

/// What the conductor saw of a phase's commands and events.
struct Watch {
    /// First tick the requested controller answered.
    switched: Option<u64>,
    /// The commands to record for a later replay, by tick.
    commands: BTreeMap<u64, [f32; 2]>,
    /// The newest policy version seen answering.
    policy_version: u64,
    /// The learner reported ready (always, outside update phases).
    ready: bool,
}

impl Watch {
    fn command(&mut self, c: &FlapCommand, p: &Phase, start_seq: u64) {
        if c.seq < start_seq {
            return;
        }
        if self.switched.is_none() && answered_by(&c.controller, &p.controller) {
            self.switched = Some(c.seq);
        }
        if c.controller.starts_with("react:") {
            self.policy_version = self.policy_version.max(c.policy_version);
        }
        if p.record_commands && self.switched.is_some() {
            self.commands.entry(c.seq).or_insert(c.action);
        }
    }

    /// The learner's Ready for this phase's episode: the version it released, if named.
    fn event(&mut self, e: &EpisodeEvent, p: &Phase) -> Option<u64> {
        if e.event != PhaseEvent::Ready || e.episode != p.episode {
            return None;
        }
        self.ready = true;
        e.label.strip_prefix('v').and_then(|v| v.parse::<u64>().ok())
    }
}

/// The mode a phase asks for; a replay names the commands its phase recorded.
fn mode_for(p: &Phase, done: &[PhaseOutcome]) -> anyhow::Result<ControlMode> {
    let mut mode = ControlMode {
        t_ns: now_ns(),
        controller: p.controller.clone(),
        deterministic: p.deterministic,
        params: p.params.clone(),
        source: String::new(),
    };
    if p.kind == PhaseKind::Replay {
        let src = p.of.and_then(|o| done.get(o)).and_then(|o| o.commands_file.clone());
        mode.source = src.with_context(|| format!("phase {}: the phase to replay recorded no commands", p.name))?;
        mode.params.clear();
    }
    Ok(mode)
}

/// The phase's start or end on the `episode` topic.
fn phase_event(p: &Phase, event: PhaseEvent, seq: u64) -> EpisodeEvent {
    EpisodeEvent {
        t_ns: now_ns(),
        seq,
        episode: p.episode,
        phase: episode_phase(p.kind),
        event,
        phase_ticks: p.ticks,
        label: p.name.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_ticks_of_a_recording_hold_the_previous_command() {
        let commands: BTreeMap<u64, [f32; 2]> =
            [(10, [0.1, -0.1]), (11, [0.2, -0.2]), (14, [0.5, -0.5]), (15, [0.6, -0.6])].into_iter().collect();
        let (rows, filled) = consecutive_commands(&commands);
        let ticks: Vec<u64> = rows.iter().map(|r| r.0).collect();
        assert_eq!(ticks, [10, 11, 12, 13, 14, 15]);
        assert_eq!(filled, 2);
        assert_eq!(rows[2].1, [0.2, -0.2]);
        assert_eq!(rows[3].1, [0.2, -0.2]);
        assert_eq!(rows[4].1, [0.5, -0.5]);
        assert_eq!(consecutive_commands(&BTreeMap::new()).1, 0);
    }
}
