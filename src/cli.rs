//! The `react` command line.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use react_runtime::BusArgs;

use crate::commands::{
    bench_cmd, estop_cmd, export_cmd, info_cmd, on_tool_bus, play_cmd, record_cmd, schema_cmd, seconds, signalled,
};
use crate::{check_rig, checks, faults, inspect, play};
use react_conductor::report;
use react_graph::{access, supervisor};

/// REACT-rs: real-time RL flow control over a zenoh node graph.
#[derive(Debug, Parser)]
#[command(name = "react", version, about)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Cmd,
}

// Parsed once at start-up: the size of the largest variant costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Subcommand)]
pub enum Cmd {
    /// Start this host's nodes of a deploy manifest and supervise them until Ctrl-C.
    Up {
        manifest: PathBuf,
        /// Which host of the manifest this is [default: the only one, or this hostname].
        #[arg(long)]
        host: Option<String>,
        /// Replace every bus endpoint of the manifest (e.g. tcp/127.0.0.1:7500).
        #[arg(long)]
        endpoint: Option<String>,
        /// Validate the manifest and print the plan; start nothing.
        #[arg(long)]
        check: bool,
    },
    /// Run a scenario: start the graph, drive its phases on rig ticks, stop, write the report.
    Run {
        scenario: PathBuf,
        /// The deploy manifest of the graph (its simulator, controller and bridge).
        #[arg(long, default_value = "deploy/sim.toml")]
        deploy: PathBuf,
        /// Run folder [default: runs/<scenario>-<UTC time>].
        #[arg(long)]
        out: Option<PathBuf>,
        /// Base seed of the initial conditions (same as --set seed=S).
        #[arg(long)]
        seed: Option<u64>,
        /// Override a scenario field, e.g. --set phase_seconds=60 --set controller=filtered.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// Replace every bus endpoint of the manifest (e.g. tcp/127.0.0.1:7501).
        #[arg(long)]
        endpoint: Option<String>,
        /// Check the scenario and the manifest and print the plan; start nothing.
        #[arg(long)]
        check: bool,
        /// Skip the report at the end (`react report <run>` writes it later).
        #[arg(long)]
        no_report: bool,
    },
    /// Reproduce the paper on the simulator: tune the baselines, train REACT, evaluate it
    /// against them (in-process and on the bus), the open-loop replay, the ablations, offline
    /// training from 15 and 17 m/s and the sweep from 6 to 36 m/s; writes OUT/REPRODUCTION.md.
    /// Resumable: a rerun skips finished tasks.
    ///
    /// Examples: react reproduce --budget 1h    react reproduce --budget smoke --out /tmp/r --check
    Reproduce {
        /// smoke (CI, minutes), 1h or 2h (the main training's wall time), full (the paper's
        /// 300 episodes; hours).
        #[arg(long, default_value = "2h")]
        budget: crate::reproduce::Budget,
        #[arg(long, default_value = "results")]
        out: PathBuf,
        /// The simulated graph the bus runs start.
        #[arg(long, default_value = "deploy/sim.toml")]
        deploy: PathBuf,
        /// Where the scenario files are.
        #[arg(long, default_value = "scenarios")]
        scenarios: PathBuf,
        /// Replace the bus endpoint of every bus run (e.g. tcp/127.0.0.1:7600).
        #[arg(long)]
        endpoint: Option<String>,
        /// Ablation trainings that run at once (each uses one core).
        #[arg(long, default_value_t = 2)]
        jobs: usize,
        /// List the tasks, their commands and which are done; run nothing.
        #[arg(long)]
        check: bool,
        /// Forget what finished earlier and run every task again.
        #[arg(long)]
        fresh: bool,
    },
    /// Compute a run's benchmark table and figures into <run>/report.md.
    Report { run: PathBuf },
    /// Print every sample on a key expression, decoded by its topic's type.
    ///
    /// Example: `react tap react/sim0/sensors --field msg.drag_n --count 100`.
    Tap {
        /// Key expression, e.g. react/sim0/sensors or 'react/**'.
        keyexpr: String,
        /// One JSON object per line: {key, type, recv_ns, size, msg | error}
        /// (with --field: {key, recv_ns, value}).
        #[arg(long)]
        json: bool,
        /// Print only this field of each sample, e.g. msg.drag_n or msg.pressure_pa.3.
        #[arg(long)]
        field: Option<String>,
        /// Exit after N samples.
        #[arg(long)]
        count: Option<u64>,
        /// Give up after this many seconds (exit status 3 if --count was not reached).
        #[arg(long)]
        timeout: Option<f64>,
        #[command(flatten)]
        bus: BusArgs,
    },
    /// Live keys with message rate and mean size.
    ///
    /// Per key: rate, mean size, bandwidth, decode errors, inter-arrival min/max/std, and
    /// the nodes publishing (PUBS) and subscribing (SUBS); keys a node declared a
    /// publisher on that stayed silent are listed too.
    ///
    /// Example: `react topics --keyexpr 'react/sim0/**' --seconds 5`.
    Topics {
        #[arg(long, default_value_t = react_messages::topics::everything())]
        keyexpr: String,
        /// Measurement window, s.
        #[arg(long, default_value_t = 2.0)]
        seconds: f64,
        /// One JSON object per key, with the publishers' and subscribers' names.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        bus: BusArgs,
    },
    /// Live nodes (liveliness tokens) with their latest stats.
    ///
    /// Example: `react nodes --json | jq .stats.deadline_misses`.
    Nodes {
        /// How long to wait for liveliness replies, s.
        #[arg(long, default_value_t = 1.0)]
        seconds: f64,
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        bus: BusArgs,
    },
    /// Publish a message given as JSON (t_ns is stamped when left out).
    Pub {
        key: String,
        /// The message as JSON, e.g. '{"engage": true, "source": "me"}'.
        message: String,
        /// Message type [default: the key's].
        #[arg(long = "type")]
        type_name: Option<String>,
        #[arg(long, default_value_t = 1)]
        count: u64,
        #[arg(long, default_value_t = 10.0)]
        rate: f64,
        #[command(flatten)]
        bus: BusArgs,
    },
    /// Fault-injection suite on a graph of its own (sensor bridge, policy server, actuator
    /// bridge on the PXI backend, under `react up`): kills, router restart, e-stop
    /// forgeries, a soak; prints a table (fault, expected, measured, result).
    Faults {
        /// Seconds of random node kills after the single faults (0: none).
        #[arg(long, default_value_t = 60.0)]
        soak_seconds: f64,
        /// Seed of the soak's kill schedule.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Show the millisecond rows without judging them (CI, debug builds, a loaded
        /// machine); restarts, e-stop semantics and recovery are judged either way.
        #[arg(long)]
        no_timing: bool,
        /// One JSON object per row.
        #[arg(long)]
        json: bool,
        /// Also write the table as Markdown to this file.
        #[arg(long)]
        markdown: Option<PathBuf>,
        /// Write what happened within 200 ms of the soak's worst hold (datagrams,
        /// setpoints, kills) to this file, as JSON lines.
        #[arg(long)]
        trace: Option<PathBuf>,
    },
    /// Pre-run conformance check of a running graph: frames, commands, actuators, envelope.
    CheckRig {
        manifest: PathBuf,
        /// The rig to check [default: the one the manifest's nodes name].
        #[arg(long)]
        rig: Option<String>,
        /// Replace every bus endpoint of the manifest (as for `react up`).
        #[arg(long)]
        endpoint: Option<String>,
        /// Listening window, s.
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        /// One JSON object per check.
        #[arg(long)]
        json: bool,
        /// A rehearsal off the rig PC (a laptop, CI, debug builds): show "commands in
        /// time" and the latency without judging them, and need a command for 95 % of the
        /// frames, not 99 %. `react bench tunnel` measures the loop's speed.
        #[arg(long)]
        no_timing: bool,
    },
    /// Engage, inspect or reset a rig's e-stop.
    Estop {
        #[command(subcommand)]
        action: EstopCmd,
    },
    /// Identities and rights of an authenticated bus (`[bus.access]` of a manifest).
    Access {
        #[command(subcommand)]
        action: AccessCmd,
    },
    /// Topics, counts, rates, duration and metadata of a recording (file or run folder).
    Info {
        recording: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Copy a recording with JSON channels and JSON Schemas (what Foxglove decodes).
    Export {
        recording: PathBuf,
        /// Output file [default: <recording>.json.mcap].
        #[arg(long, short)]
        output: Option<PathBuf>,
        /// Only keys this key expression matches, e.g. 'react/*/sensors' (repeatable).
        #[arg(long = "topics")]
        topics: Vec<String>,
    },
    /// Record topics to MCAP without editing a manifest (the logger node's recorder, in
    /// this process) until Ctrl-C or --duration; prints the run folder.
    ///
    /// Example: `react record --keys 'react/sim0/**' --exclude 'react/*/piv/**' --duration 60`.
    Record {
        /// Key expressions to record (repeatable) [default: react/**].
        #[arg(long = "keys")]
        keys: Vec<String>,
        /// Key expressions to leave out (repeatable); counted in the log at the end.
        #[arg(long)]
        exclude: Vec<String>,
        /// Where runs go: <dir>/<run>/<run>-000.mcap.
        #[arg(long, default_value = "runs")]
        dir: PathBuf,
        /// Run name [default: run-<UTC date and time>].
        #[arg(long)]
        run: Option<String>,
        /// Stop after this many seconds.
        #[arg(long)]
        duration: Option<f64>,
        #[command(flatten)]
        bus: BusArgs,
    },
    /// Publish a recording (file or run folder) onto the bus with its recorded timing.
    ///
    /// Messages that make the graph act (flap commands and setpoints, modes, e-stops and
    /// resets, PIV triggers and commands, policy releases) are left out unless
    /// --allow-actuation. Example: `react play runs/r1 --topics 'react/*/sensors'
    /// --remap react/t2=react/sim0 --rate 2`.
    Play(PlayArgs),
    /// The JSON Schema of a message type (its MessagePack map's fields, as `react tap`
    /// prints them); without a type, the types.
    ///
    /// Examples: `react schema`, `react schema SensorFrame`, `react schema flapsetpoint`.
    Schema {
        /// A message type name, case-insensitive.
        type_name: Option<String>,
    },
    /// Benchmarks that print JSON lines.
    Bench {
        #[command(subcommand)]
        which: BenchCmd,
    },
}

/// Which rig's e-stop, on which bus.
/// `react play`.
#[derive(Debug, clap::Args)]
pub struct PlayArgs {
    pub recording: PathBuf,
    /// Pace relative to the recording (2 = twice as fast).
    #[arg(long, default_value_t = 1.0, conflicts_with = "lockstep")]
    pub rate: f64,
    /// Paced by the graph: after each sensor frame, wait for the command answering it
    /// (its rig's `cmd`, the same seq) before playing on.
    #[arg(long)]
    pub lockstep: bool,
    /// How long a lockstep frame waits for its command before the playback goes on
    /// (counted as unanswered).
    #[arg(long, default_value_t = 1000, requires = "lockstep")]
    pub lockstep_timeout_ms: u64,
    /// Start again after the end, until Ctrl-C.
    #[arg(long = "loop")]
    pub repeat: bool,
    /// Only keys this key expression matches (repeatable).
    #[arg(long = "topics")]
    pub topics: Vec<String>,
    /// Leave out keys this key expression matches (repeatable).
    #[arg(long)]
    pub exclude: Vec<String>,
    /// FROM=TO: publish keys under FROM (whole chunks) under TO instead (repeatable).
    #[arg(long)]
    pub remap: Vec<play::Remap>,
    /// Skip the first S seconds of the recording.
    #[arg(long, default_value_t = 0.0)]
    pub start: f64,
    /// Also play the messages that make the graph act (never next to a live rig).
    #[arg(long)]
    pub allow_actuation: bool,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub bus: BusArgs,
}

#[derive(Debug, clap::Args)]
pub struct EstopTarget {
    /// The rig.
    #[arg(long, default_value = "sim0")]
    pub rig: String,
    #[command(flatten)]
    pub bus: BusArgs,
}

#[derive(Debug, Subcommand)]
pub enum EstopCmd {
    /// Latch the flaps at neutral now.
    Engage {
        #[command(flatten)]
        target: EstopTarget,
        /// Who is stopping (shown in the status and the bridge's log).
        #[arg(long, default_value = "react-cli")]
        source: String,
        #[arg(long, default_value = "")]
        reason: String,
    },
    /// Show whether the e-stop is latched, by whom, and the latch id a reset must name.
    Status {
        #[command(flatten)]
        target: EstopTarget,
        #[arg(long)]
        json: bool,
    },
    /// Release a latched e-stop (deliberately: name yourself and the latch).
    Reset {
        #[command(flatten)]
        target: EstopTarget,
        /// You, as the bridge's `operators` list names you.
        #[arg(long)]
        operator: String,
        /// The latch id from `react estop status`.
        #[arg(long)]
        latch: u64,
        #[arg(long, default_value = "")]
        reason: String,
    },
}

#[derive(Debug, Subcommand)]
pub enum AccessCmd {
    /// Create a password for every identity the manifest implies (existing ones are kept)
    /// and the policy; print who may publish, serve and query what.
    Init { manifest: PathBuf },
    /// Print the rights the manifest implies; write nothing.
    Show { manifest: PathBuf },
}

#[derive(Debug, Subcommand)]
pub enum BenchCmd {
    /// Bus hop between two processes on loopback, and inside one process on one session:
    /// latency percentiles and throughput.
    Bus {
        /// Frames in the latency phase.
        #[arg(long, default_value_t = 5_000)]
        count: u64,
        /// Publish rate of the latency phase, Hz.
        #[arg(long, default_value_t = 1_000.0)]
        rate: f64,
        /// Frames in the throughput phase (as fast as possible).
        #[arg(long, default_value_t = 50_000)]
        throughput_count: u64,
        /// Measure only zenoh's default transport (by default both it and the
        /// low-latency transport are measured, one after the other).
        #[arg(long)]
        default_only: bool,
    },
    /// The tunnel path on loopback: PXI datagram in to action datagram out, through the
    /// real sensor bridge, policy server and actuator bridge.
    Tunnel {
        #[arg(long, default_value_t = 3_000)]
        ticks: u64,
        /// The emulated PXI's rate, Hz (0: back to back).
        #[arg(long, default_value_t = 100.0)]
        rate: f64,
        #[arg(long, default_value = "neutral")]
        controller: String,
        /// Each layout (three processes, one process group) measured this many times,
        /// alternately.
        #[arg(long, default_value_t = 3)]
        rounds: u32,
    },
    /// N lockstep rigs' policy ticks: N policy-server processes against one server
    /// answering all N with one batched inference per tick, in the same run.
    Serve {
        /// Numbers of rigs measured, e.g. `--rigs 1 2 4 8`.
        #[arg(long, num_args = 1.., default_values_t = [1usize, 2, 4, 8])]
        rigs: Vec<usize>,
        #[arg(long, default_value_t = 2_000)]
        ticks: u64,
        /// The rigs' tick rate, Hz (0: back to back).
        #[arg(long, default_value_t = 100.0)]
        rate: f64,
        /// Each layout measured this many times per number of rigs, alternately.
        #[arg(long, default_value_t = 2)]
        rounds: u32,
        #[arg(long, default_value = "paper", value_parser = ["paper", "small"])]
        preset: String,
        /// The batched server's batch_wait_us.
        #[arg(long, default_value_t = 300)]
        batch_wait_us: u64,
    },
    /// The learner's throughput against N lockstep simulated rigs: episodes and updates per
    /// hour and the wall time to a fixed return, one `react run` per N.
    Farm {
        /// Numbers of rigs measured.
        #[arg(long, num_args = 1.., default_values_t = [1usize, 2, 4, 8])]
        rigs: Vec<usize>,
        /// Episodes over all rigs per N (each rig runs ⌈episodes / N⌉).
        #[arg(long, default_value_t = 8)]
        episodes: usize,
        #[arg(long, default_value = "scenarios/train-online.toml")]
        scenario: std::path::PathBuf,
        #[arg(long, default_value = "deploy/farm.toml")]
        deploy: std::path::PathBuf,
        /// The return every N chases (default: the mean of the first N's last quarter).
        #[arg(long)]
        target_return: Option<f64>,
        /// Keep the runs here (default: a temporary folder).
        #[arg(long)]
        out: Option<std::path::PathBuf>,
        /// Draw the scaling figure (PNG) here.
        #[arg(long)]
        figure: Option<std::path::PathBuf>,
    },
    /// (internal) the receiving process of the TCP floor of `bench bus`.
    #[command(hide = true)]
    TcpSink {
        #[arg(long)]
        port: u16,
        #[arg(long)]
        bytes: usize,
        #[arg(long)]
        count: u64,
    },
    /// (internal) the receiving process of `bench bus`.
    #[command(hide = true)]
    BusSink {
        #[arg(long)]
        rig: String,
        #[arg(long)]
        connect: String,
        #[arg(long)]
        low_latency: bool,
        /// A client of the benchmark's router (else a peer).
        #[arg(long)]
        client: bool,
        #[arg(long)]
        bus_access: Option<PathBuf>,
        #[arg(long)]
        bus_user: Option<String>,
    },
}

/// Runs a parsed command.
pub async fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    let ok = |()| ExitCode::SUCCESS;
    match cli.command {
        Cmd::Up { manifest, host, endpoint, check } => {
            supervisor::up(supervisor::UpOptions { manifest, host, endpoint, check }).await
        }
        Cmd::Run { scenario, deploy, out, seed, sets, endpoint, check, no_report } => {
            let opts = react_conductor::RunOptions { scenario, deploy, out, seed, sets, endpoint, check, no_report };
            react_conductor::run(opts).await
        }
        Cmd::Reproduce { budget, out, deploy, scenarios, endpoint, jobs, check, fresh } => {
            let o = crate::reproduce::ReproduceOptions { budget, out, deploy, scenarios, endpoint, jobs, check, fresh };
            crate::reproduce::run(o).await
        }
        Cmd::Report { run } => {
            println!("wrote {}", report::write_report(&run)?.display());
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Tap { keyexpr, json, field, count, timeout, bus } => {
            let timeout = timeout.map(|t| seconds(t, "--timeout")).transpose()?;
            let shutdown = signalled()?;
            let opts = inspect::TapOptions { keyexpr, json, field, count, timeout };
            let complete = on_tool_bus(&bus, |b| async move { inspect::tap(&b, opts, shutdown).await }).await?;
            Ok(if complete { ExitCode::SUCCESS } else { ExitCode::from(3) })
        }
        Cmd::Topics { keyexpr, seconds: s, json, bus } => {
            let window = seconds(s, "--seconds")?;
            on_tool_bus(&bus, |b| async move { inspect::topics_report(&b, &keyexpr, window, json).await }).await.map(ok)
        }
        Cmd::Nodes { seconds: s, json, bus } => {
            let window = seconds(s, "--seconds")?;
            on_tool_bus(&bus, |b| async move { inspect::nodes_report(&b, window, json).await }).await.map(ok)
        }
        Cmd::Pub { key, message, type_name, count, rate, bus } => {
            let shutdown = signalled()?;
            let opts = inspect::PubOptions { key, type_name, json: message, count, rate_hz: rate };
            on_tool_bus(&bus, |b| async move { inspect::publish(&b, opts, shutdown).await })
                .await
                .map(|_| ExitCode::SUCCESS)
        }
        Cmd::Estop { action } => estop_cmd(action).await,
        Cmd::Access { action } => {
            match action {
                AccessCmd::Init { manifest } => access::init(&manifest)?,
                AccessCmd::Show { manifest } => access::show(&manifest)?,
            }
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Info { recording, json } => info_cmd(&recording, json),
        Cmd::Record { keys, exclude, dir, run, duration, bus } => {
            record_cmd(keys, exclude, dir, run, duration, bus).await
        }
        Cmd::Play(args) => play_cmd(args).await,
        Cmd::Schema { type_name } => schema_cmd(type_name),
        Cmd::Export { recording, output, topics } => export_cmd(&recording, output, &topics),
        Cmd::Faults { soak_seconds, seed, no_timing, json, markdown, trace } => {
            let judging = if no_timing { checks::Judging::NoTiming } else { checks::Judging::RigPc };
            let opts = faults::FaultsOptions { soak_seconds, seed, judging, json, markdown, trace };
            Ok(if faults::faults(opts).await? { ExitCode::SUCCESS } else { ExitCode::from(1) })
        }
        Cmd::CheckRig { manifest, rig, endpoint, seconds: s, json, no_timing } => {
            seconds(s, "--seconds")?;
            let judging = if no_timing { checks::Judging::NoTiming } else { checks::Judging::RigPc };
            let opts = check_rig::CheckOptions { manifest: &manifest, rig, endpoint, seconds: s, json, judging };
            Ok(if check_rig::check_rig(opts).await? { ExitCode::SUCCESS } else { ExitCode::from(1) })
        }
        Cmd::Bench { which } => bench_cmd(which).await.map(ok),
    }
}
