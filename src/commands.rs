//! The bodies of the `react` subcommands that are not a library call: the tool-bus
//! wrapper, e-stop, record, schema, export and bench (`cli::run` dispatches).

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use react_messages::RigName;
use react_runtime::{estop, BusArgs, Mode, Shutdown};

use crate::cli::{BenchCmd, EstopCmd, PlayArgs};
use crate::{bench_bus, bench_farm, bench_serve, bench_tunnel, inspect, play};

pub(crate) fn seconds(s: f64, what: &str) -> anyhow::Result<Duration> {
    Duration::try_from_secs_f64(s)
        .map_err(|_| anyhow::anyhow!("{what} must be a non-negative number of seconds, got {s}"))
}

async fn run_estop(bus: &react_runtime::Bus, rig: &RigName, action: EstopCmd) -> anyhow::Result<ExitCode> {
    match action {
        EstopCmd::Engage { source, reason, .. } => {
            println!("{}", estop::describe(rig, &estop::engage(bus, rig, &source, &reason).await?, false));
        }
        EstopCmd::Status { json, .. } => println!("{}", estop::describe(rig, &estop::status(bus, rig).await?, json)),
        EstopCmd::Reset { operator, latch, reason, .. } => {
            estop::reset(bus, rig, &operator, latch, &reason).await?;
            println!("rig {rig}: latch {latch} released by {operator}");
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// A shutdown that Ctrl-C and SIGTERM trigger.
pub(crate) fn signalled() -> anyhow::Result<Shutdown> {
    let shutdown = Shutdown::new();
    shutdown.listen_for_signals()?;
    Ok(shutdown)
}

/// Opens a tool's bus, runs `f` on it and closes it (bounded), whatever `f` returned.
pub(crate) async fn on_tool_bus<T, F, Fut>(args: &BusArgs, f: F) -> anyhow::Result<T>
where
    F: FnOnce(react_runtime::Bus) -> Fut,
    Fut: std::future::Future<Output = anyhow::Result<T>>,
{
    let b = inspect::open_tool_bus(args).await?;
    let r = f(b.clone()).await;
    b.close(Duration::from_secs(2)).await.ok();
    r
}

pub(crate) async fn estop_cmd(action: EstopCmd) -> anyhow::Result<ExitCode> {
    let target = match &action {
        EstopCmd::Engage { target, .. } | EstopCmd::Status { target, .. } | EstopCmd::Reset { target, .. } => target,
    };
    let rig = RigName::new(target.rig.clone())?;
    let mut bus = target.bus.clone();
    if let EstopCmd::Reset { operator, .. } = &action {
        // On an authenticated bus the operator resets as themself.
        bus.user = bus.user.or_else(|| bus.access.as_ref().map(|_| operator.clone()));
    }
    on_tool_bus(&bus, |b| async move { run_estop(&b, &rig, action).await }).await
}

/// `react record`: the logger node's recorder on a tool bus, until Ctrl-C or `duration`.
pub(crate) async fn record_cmd(
    keys: Vec<String>,
    exclude: Vec<String>,
    dir: PathBuf,
    run: Option<String>,
    duration: Option<f64>,
    bus: BusArgs,
) -> anyhow::Result<ExitCode> {
    use react_runtime::NodeConfig;
    let run = run.unwrap_or_else(react_logger::node::default_run_name);
    let mut config = react_logger::LoggerConfig { exclude, dir: dir.clone(), run: run.clone(), ..Default::default() };
    if !keys.is_empty() {
        config.keys = keys;
    }
    config.metadata.insert("recorded_by".into(), "react record".into());
    config.validate().map_err(|e| anyhow::anyhow!("--{e}"))?;
    let limit = duration.map(|d| seconds(d, "--duration")).transpose()?;
    let shutdown = signalled()?;
    if let Some(d) = limit {
        let s = shutdown.clone();
        tokio::spawn(async move {
            tokio::time::sleep(d).await;
            s.trigger();
        });
    }
    let folder = dir.join(&run);
    eprintln!("recording {} to {} (Ctrl-C to stop)", config.keys.join(", "), folder.display());
    on_tool_bus(&bus, |b| react_logger::run(config, b, shutdown)).await?;
    println!("{}", folder.display());
    Ok(ExitCode::SUCCESS)
}

/// `react schema [TYPE]`: the message types, or one's JSON Schema.
pub(crate) fn info_cmd(recording: &Path, json: bool) -> anyhow::Result<ExitCode> {
    let info = react_recording::RunInfo::of(&react_recording::read_run(recording)?);
    if json {
        println!("{}", info.to_json());
    } else {
        print!("{info}");
    }
    Ok(ExitCode::SUCCESS)
}

pub(crate) async fn play_cmd(a: PlayArgs) -> anyhow::Result<ExitCode> {
    let selection = play::Selection {
        topics: a.topics,
        exclude: a.exclude,
        remaps: a.remap,
        start_s: a.start,
        allow_actuation: a.allow_actuation,
    };
    let pace = if a.lockstep {
        play::Pace::Lockstep { timeout: Duration::from_millis(a.lockstep_timeout_ms) }
    } else {
        play::Pace::Recorded { rate: a.rate }
    };
    let opts = play::PlayOptions { pace, repeat: a.repeat, json: a.json, selection };
    let shutdown = signalled()?;
    let schedule = play::prepare(&a.recording, &opts)?;
    on_tool_bus(&a.bus, |b| async move { play::run(&b, &schedule, &opts, &shutdown).await })
        .await
        .map(|()| ExitCode::SUCCESS)
}

pub(crate) fn schema_cmd(type_name: Option<String>) -> anyhow::Result<ExitCode> {
    use react_messages::topics::MessageKind;
    let Some(name) = type_name else {
        MessageKind::ALL.iter().for_each(|k| println!("{}", k.name()));
        return Ok(ExitCode::SUCCESS);
    };
    let kind = MessageKind::from_name(&name).ok_or_else(|| {
        let known: Vec<&str> = MessageKind::ALL.iter().map(|k| k.name()).collect();
        anyhow::anyhow!("unknown message type {name:?}; the types are {}", known.join(", "))
    })?;
    println!("{}", serde_json::to_string_pretty(&kind.json_schema())?);
    Ok(ExitCode::SUCCESS)
}

pub(crate) fn export_cmd(
    recording: &std::path::Path,
    output: Option<PathBuf>,
    topics: &[String],
) -> anyhow::Result<ExitCode> {
    let stem = recording.to_string_lossy().trim_end_matches('/').trim_end_matches(".mcap").to_string();
    let out = output.unwrap_or_else(|| PathBuf::from(format!("{stem}.json.mcap")));
    let r = react_recording::export_json(recording, &out, topics)?;
    for w in &r.warnings {
        eprintln!("warning: {w}");
    }
    let peak = peak_memory_bytes().map_or_else(String::new, |b| format!("; peak memory {} MB", b >> 20));
    println!(
        "wrote {} ({} messages, {} without a known type, {} on other keys left out{peak})",
        out.display(),
        r.messages,
        r.untyped,
        r.filtered_out
    );
    Ok(ExitCode::SUCCESS)
}

pub(crate) async fn bench_cmd(which: BenchCmd) -> anyhow::Result<()> {
    match which {
        BenchCmd::Bus { count, rate, throughput_count, default_only } => {
            use bench_bus::Topology;
            use react_runtime::Proof;
            let mut runs = vec![(false, Topology::Peer), (false, Topology::InProcess)];
            if !default_only {
                runs.push((true, Topology::Peer));
            }
            for t in [None, Some(Proof::Password), Some(Proof::Certificate)] {
                runs.push((false, Topology::Routed(t)));
            }
            let mut reference = None;
            for (low_latency, topology) in runs {
                let opts = bench_bus::BenchBusOptions { low_latency, count, rate_hz: rate, throughput_count, topology };
                let hop = bench_bus::bench_bus(opts, reference.filter(|_| !low_latency)).await?;
                reference = reference.or(Some(hop));
            }
        }
        BenchCmd::Tunnel { ticks, rate, controller, rounds } => {
            let opts = bench_tunnel::BenchTunnelOptions { ticks, rate_hz: rate, controller, rounds };
            bench_tunnel::bench_tunnel(opts).await?;
        }
        BenchCmd::Serve { rigs, ticks, rate, rounds, preset, batch_wait_us } => {
            let opts = bench_serve::BenchServeOptions { rigs, ticks, rate_hz: rate, rounds, preset, batch_wait_us };
            bench_serve::bench_serve(opts).await?;
        }
        BenchCmd::Farm { rigs, episodes, scenario, deploy, target_return, out, figure } => {
            let opts = bench_farm::BenchFarmOptions { rigs, episodes, scenario, deploy, target_return, out, figure };
            bench_farm::bench_farm(opts).await?;
        }
        BenchCmd::TcpSink { port, bytes, count } => bench_bus::tcp_sink(port, bytes, count)?,
        BenchCmd::BusSink { rig, connect, low_latency, client, bus_access, bus_user } => {
            let mode = if client { Mode::Client } else { Mode::Peer };
            let args =
                BusArgs { low_latency, access: bus_access, user: bus_user, ..BusArgs::connect_to(connect, mode) };
            bench_bus::bench_sink(&rig, &args).await?;
        }
    }
    Ok(())
}

/// This process's peak resident memory (Linux `VmHWM`), where the system says.
fn peak_memory_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.trim_start_matches("VmHWM:").trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kb * 1024)
}
