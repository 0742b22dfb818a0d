//! `react bench serve`: N lockstep rigs' policy ticks answered by N policy-server
//! processes (today's one server per rig) and by one server answering all N with one
//! batched inference per tick, measured one after the other in the same run. This process
//! plays the rigs: every tick it publishes one frame per rig at once and waits for every
//! rig's command; it times each tick (first frame out to last command in) and reads the
//! servers' CPU time from /proc.

use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use hdrhistogram::Histogram;
use react_messages::{now_ns, topics, FlapCommand, RigName, SensorFrame};
use react_runtime::{Bus, BusArgs, Mode, Publisher};
use serde_json::json;

use crate::bench_tunnel::{bin, spawn};

#[derive(Debug, Clone)]
pub struct BenchServeOptions {
    /// The numbers of rigs measured.
    pub rigs: Vec<usize>,
    pub ticks: u64,
    /// The rigs' tick rate, Hz (0: each tick as soon as the last one is answered).
    pub rate_hz: f64,
    /// Each layout measured this many times per number of rigs, alternately.
    pub rounds: u32,
    /// The actor's preset (`paper` is the lab's network).
    pub preset: String,
    /// The batched server's `batch_wait_us`.
    pub batch_wait_us: u64,
}

/// How the N rigs' policies are served.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layout {
    /// One policy-server process per rig.
    Separate,
    /// One process answering every rig (`rigs = [...]`).
    Batched,
}

impl Layout {
    fn name(self) -> &'static str {
        match self {
            Layout::Separate => "separate",
            Layout::Batched => "batched",
        }
    }
}

/// One layout's measurement.
struct Measured {
    p50_us: f64,
    p99_us: f64,
    cpu_us_per_tick: f64,
}

pub async fn bench_serve(opts: BenchServeOptions) -> anyhow::Result<()> {
    if opts.ticks == 0 || opts.rounds == 0 || !(opts.rate_hz >= 0.0 && opts.rate_hz.is_finite()) {
        bail!("--ticks and --rounds must be > 0 and --rate ≥ 0");
    }
    if opts.rigs.is_empty() || opts.rigs.iter().any(|&n| !(1..=64).contains(&n)) {
        bail!("--rigs: each number of rigs 1 to 64, got {:?}", opts.rigs);
    }
    let dir = tempfile::tempdir()?;
    let checkpoint = dir.path().join("policy.safetensors");
    write_checkpoint(&opts.preset, &checkpoint)?;
    for &n in &opts.rigs {
        let mut runs: [Vec<Measured>; 2] = [Vec::new(), Vec::new()];
        for round in 0..opts.rounds {
            for (i, layout) in [Layout::Separate, Layout::Batched].into_iter().enumerate() {
                runs[i].push(run_layout(&opts, layout, n, round, &checkpoint, dir.path()).await?);
            }
        }
        print_ratio(&opts, n, &runs);
    }
    Ok(())
}

fn print_ratio(opts: &BenchServeOptions, n: usize, runs: &[Vec<Measured>; 2]) {
    let median = |v: Vec<f64>| {
        let mut v = v;
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let range = |v: Vec<f64>| [v.iter().copied().fold(f64::INFINITY, f64::min), v.iter().copied().fold(0.0, f64::max)];
    let of = |i: usize, f: fn(&Measured) -> f64| runs[i].iter().map(f).collect::<Vec<_>>();
    let ratio = |f: fn(&Measured) -> f64| median(of(1, f)) / median(of(0, f));
    println!(
        "{}",
        json!({
            "bench": "serve_batched_vs_separate", "rigs": n, "rounds": opts.rounds, "preset": opts.preset,
            "rate_hz": opts.rate_hz, "batch_wait_us": opts.batch_wait_us,
            "tick_p50_us_separate": range(of(0, |m| m.p50_us)), "tick_p50_us_batched": range(of(1, |m| m.p50_us)),
            "tick_p99_us_separate": range(of(0, |m| m.p99_us)), "tick_p99_us_batched": range(of(1, |m| m.p99_us)),
            "cpu_us_per_tick_separate": range(of(0, |m| m.cpu_us_per_tick)),
            "cpu_us_per_tick_batched": range(of(1, |m| m.cpu_us_per_tick)),
            "tick_p50_batched_over_separate": ratio(|m| m.p50_us),
            "tick_p99_batched_over_separate": ratio(|m| m.p99_us),
            "cpu_batched_over_separate": ratio(|m| m.cpu_us_per_tick),
        })
    );
}

/// A freshly initialised actor of `preset` (the plumbing's speed does not depend on what
/// the weights learned).
fn write_checkpoint(preset: &str, out: &Path) -> anyhow::Result<()> {
    let status = std::process::Command::new(bin("react-policy-server")?)
        .args(["init-checkpoint", "--preset", preset, "--out"])
        .arg(out)
        .stdout(Stdio::null())
        .status()
        .context("running react-policy-server init-checkpoint")?;
    if !status.success() {
        bail!("react-policy-server init-checkpoint --preset {preset} failed ({status})");
    }
    Ok(())
}

/// The server configs of a layout: one per rig, or one for all.
fn server_configs(layout: Layout, rigs: &[RigName], checkpoint: &Path, batch_wait_us: u64) -> Vec<(String, String)> {
    let common =
        format!("controller = \"policy\"\ndeterministic = true\ncheckpoint = {:?}\n", checkpoint.display().to_string());
    match layout {
        Layout::Separate => rigs
            .iter()
            .enumerate()
            .map(|(k, r)| (format!("policy-server-{k}"), format!("rig = \"{r}\"\n{common}")))
            .collect(),
        Layout::Batched => {
            let list: Vec<String> = rigs.iter().map(|r| format!("\"{r}\"")).collect();
            let cfg = format!("rigs = [{}]\nbatch_wait_us = {batch_wait_us}\n{common}", list.join(", "));
            vec![("policy-server".into(), cfg)]
        }
    }
}

async fn run_layout(
    opts: &BenchServeOptions,
    layout: Layout,
    n: usize,
    round: u32,
    checkpoint: &Path,
    dir: &Path,
) -> anyhow::Result<Measured> {
    let ep = react_runtime::free_loopback_endpoint()?;
    let bus = Bus::open(&BusArgs { mode: Some(Mode::Router), listen: vec![ep.clone()], ..BusArgs::default() }).await?;
    let tag = format!("s{}r{round}{}", std::process::id(), layout.name());
    let rigs: Vec<RigName> = (0..n).map(|k| RigName::new(format!("{tag}{k}"))).collect::<Result<_, _>>()?;
    let servers = server_configs(layout, &rigs, checkpoint, opts.batch_wait_us);
    let mut children = Vec::new();
    for (name, config) in &servers {
        children.push(spawn(name, "react-policy-server", dir, &ep, config)?);
    }
    for (name, _) in &servers {
        bus.wait_for_node(name, Duration::from_secs(60)).await.with_context(|| format!("waiting for {name}"))?;
    }
    let mut frames = Vec::with_capacity(n);
    for r in &rigs {
        frames.push(bus.publisher::<SensorFrame>(&topics::sensors(r)).await?);
    }
    let cmd_keys: Vec<String> = rigs.iter().map(topics::cmd).collect();
    let mut cmds = bus.subscribe_each::<FlapCommand>(&cmd_keys).await?;
    // Discovery of the new publishers and subscriber.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let pids: Vec<u32> = children.iter().filter_map(|c| c.id()).collect();
    let ticks = Ticks { frames: &frames, keys: &cmd_keys, period: period(opts.rate_hz) };
    ticks.run(&mut cmds, (opts.ticks / 10).max(20), 0).await?;
    let cpu0 = cpu_seconds(&pids)?;
    let timed = ticks.run(&mut cmds, opts.ticks, (opts.ticks / 10).max(20)).await?;
    let cpu_us_per_tick = (cpu_seconds(&pids)? - cpu0) * 1e6 / opts.ticks as f64;
    let us = |q: f64| timed.h.value_at_quantile(q) as f64 / 1e3;
    let m = Measured { p50_us: us(0.5), p99_us: us(0.99), cpu_us_per_tick };
    println!(
        "{}",
        json!({
            "bench": "serve", "path": "N rigs' frames → policy server(s) → N commands, one tick",
            "layout": layout.name(), "rigs": n, "round": round, "processes": servers.len(),
            "preset": opts.preset, "ticks": opts.ticks, "rate_hz": opts.rate_hz,
            "tick_p50_us": m.p50_us, "tick_p99_us": m.p99_us, "tick_max_us": timed.h.max() as f64 / 1e3,
            "cpu_us_per_tick": m.cpu_us_per_tick, "cpu_us_per_rig_tick": m.cpu_us_per_tick / n as f64,
            "missing_commands": timed.missing,
        })
    );
    drop(children);
    bus.close(Duration::from_secs(2)).await.ok();
    Ok(m)
}

fn period(rate_hz: f64) -> Option<Duration> {
    (rate_hz > 0.0).then(|| Duration::from_secs_f64(1.0 / rate_hz))
}

/// The rigs' side of the ticks.
struct Ticks<'a> {
    frames: &'a [Publisher<SensorFrame>],
    keys: &'a [String],
    period: Option<Duration>,
}

struct Timed {
    h: Histogram<u64>,
    missing: u64,
}

impl Ticks<'_> {
    /// `count` ticks numbered from `first`: each rig's frame, then every rig's command
    /// (a tick whose commands do not all come within a period, or a second without a
    /// rate, counts its missing ones and is not timed).
    async fn run(
        &self,
        cmds: &mut react_runtime::Subscriber<FlapCommand>,
        count: u64,
        first: u64,
    ) -> anyhow::Result<Timed> {
        let mut h = Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3)?;
        let mut missing = 0u64;
        let budget = self.period.unwrap_or(Duration::from_secs(1));
        let start = Instant::now();
        for k in 0..count {
            let seq = first + k + 1;
            if let Some(p) = self.period {
                tokio::time::sleep_until((start + p.mul_f64(k as f64)).into()).await;
            }
            let t0 = Instant::now();
            for (i, f) in self.frames.iter().enumerate() {
                f.put(&frame(seq, i)).await?;
            }
            let mut answered = vec![false; self.frames.len()];
            let deadline = tokio::time::Instant::now() + budget;
            while answered.iter().any(|a| !a) {
                let Ok(Some(c)) = tokio::time::timeout_at(deadline, cmds.recv()).await else { break };
                if let (true, Some(i)) = (c.msg.seq == seq, self.keys.iter().position(|key| *key == c.key)) {
                    answered[i] = true;
                }
            }
            let unanswered = answered.iter().filter(|a| !**a).count() as u64;
            missing += unanswered;
            if unanswered == 0 {
                let _ = h.record((t0.elapsed().as_nanos() as u64).max(1));
            }
        }
        Ok(Timed { h, missing })
    }
}

/// Rig `i`'s frame `seq`: taps near −40 Pa, a different flow per rig.
fn frame(seq: u64, i: usize) -> SensorFrame {
    let mut f = SensorFrame::zeroed(seq, now_ns(), 15.0, 1.225, 1.5e-5);
    for (k, p) in f.pressure_pa.iter_mut().enumerate() {
        *p = -40.0 - 0.5 * ((k % 8) as f32 - 3.5) + (seq as f32 * 0.05 + i as f32).sin();
    }
    f
}

/// User plus system CPU time of the processes, seconds (`/proc/<pid>/stat`).
fn cpu_seconds(pids: &[u32]) -> anyhow::Result<f64> {
    // /proc counts in USER_HZ, which Linux fixes at 100 for user space on every mainstream
    // architecture.
    let tick = 100.0;
    let mut total = 0.0;
    for pid in pids {
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"))
            .with_context(|| format!("reading /proc/{pid}/stat"))?;
        // Fields after the command name: state is field 3, utime 14, stime 15.
        let rest = stat.rsplit_once(')').map(|(_, r)| r).context("malformed /proc stat")?;
        let f: Vec<&str> = rest.split_whitespace().collect();
        let field = |i: usize| f.get(i - 3).and_then(|v| v.parse::<f64>().ok()).context("malformed /proc stat");
        total += (field(14)? + field(15)?) / tick;
    }
    Ok(total)
}
