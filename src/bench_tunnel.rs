//! `react bench tunnel`: the tunnel path's latency, PXI-datagram-in to action-datagram-out,
//! on loopback. This process plays the PXI (an observation every period, then it waits for
//! the action) and starts the real graph: sensor bridge, policy server (neutral or a
//! baseline), actuator bridge on the pxi-udp backend, all over zenoh: as three processes
//! (`react up`'s default) and as one process group (`process = "loop"`, one
//! `react-process`), one after the other in the same run, with the ratio.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use hdrhistogram::Histogram;
use react_messages::pxi::{encode_observation, OBS_BYTES, OBS_DOUBLES};
use react_runtime::{Bus, BusArgs, Mode};
use serde_json::json;
use tokio::net::UdpSocket;

#[derive(Debug, Clone)]
pub struct BenchTunnelOptions {
    pub ticks: u64,
    /// The PXI's rate, Hz (0: as fast as the loop answers).
    pub rate_hz: f64,
    pub controller: String,
    /// Processes and group measured alternately this many times each.
    pub rounds: u32,
}

/// How the loop's three nodes run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layout {
    /// One process each, as `react up` starts them by default.
    Processes,
    /// One `react-process` holding all three on one session.
    Group,
}

impl Layout {
    fn name(self) -> &'static str {
        match self {
            Layout::Processes => "processes",
            Layout::Group => "group",
        }
    }
}

/// One of the loop's nodes: its name, binary and config.
struct LoopNode {
    name: &'static str,
    bin: &'static str,
    config: String,
}

pub(crate) fn bin(name: &str) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the react binary")?;
    let p = exe.parent().map(|d| d.join(name)).unwrap_or_default();
    if !p.is_file() {
        bail!("{} not found next to react: build the workspace (make build)", p.display());
    }
    Ok(p)
}

pub(crate) fn spawn(
    name: &str,
    bin_name: &str,
    dir: &Path,
    ep: &str,
    config: &str,
) -> anyhow::Result<tokio::process::Child> {
    let cfg = dir.join(format!("{name}.toml"));
    std::fs::write(&cfg, config)?;
    let mut cmd = tokio::process::Command::new(bin(bin_name)?);
    // Killed, this bench must not leave the nodes running (kill_on_drop needs a drop).
    react_graph::supervisor::set_parent_death_signal(cmd.as_std_mut());
    cmd.arg("--node-config")
        .arg(&cfg)
        .args(["--connect", ep, "--node-name", name])
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .kill_on_drop(true)
        .spawn()
        .with_context(|| format!("starting {bin_name}"))
}

/// A plausible observation datagram for tick `k` (taps near −40 Pa, drag, supply voltage).
pub(crate) fn observation(k: u64) -> [u8; OBS_BYTES] {
    let ch: [f64; OBS_DOUBLES] = std::array::from_fn(|i| match i {
        0..=63 => -40.0 - (k % 7) as f64 - 0.1 * (i % 8) as f64,
        71 => -1.4,
        78 | 79 => 24.0,
        _ => 0.0,
    });
    let mut b = [0u8; OBS_BYTES];
    encode_observation(&ch, &mut b);
    b
}

pub async fn bench_tunnel(opts: BenchTunnelOptions) -> anyhow::Result<()> {
    if opts.ticks == 0 || !(opts.rate_hz >= 0.0 && opts.rate_hz.is_finite()) || opts.rounds == 0 {
        bail!("--ticks and --rounds must be > 0 and --rate ≥ 0");
    }
    let mut p50 = [Vec::new(), Vec::new()];
    let mut p99 = [Vec::new(), Vec::new()];
    for round in 0..opts.rounds {
        for (i, layout) in [Layout::Processes, Layout::Group].into_iter().enumerate() {
            let (a, b) = run_layout(&opts, layout, round).await?;
            p50[i].push(a);
            p99[i].push(b);
        }
    }
    let median = |v: &[f64]| {
        let mut v = v.to_vec();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let range = |v: &[f64]| [v.iter().copied().fold(f64::INFINITY, f64::min), v.iter().copied().fold(0.0, f64::max)];
    println!(
        "{}",
        json!({
            "bench": "tunnel_loop_group_vs_processes", "rounds": opts.rounds, "controller": opts.controller,
            "p50_us_processes": range(&p50[0]), "p50_us_group": range(&p50[1]),
            "p99_us_processes": range(&p99[0]), "p99_us_group": range(&p99[1]),
            "p50_group_over_processes": median(&p50[1]) / median(&p50[0]),
            "p99_group_over_processes": median(&p99[1]) / median(&p99[0]),
        })
    );
    Ok(())
}

/// The three nodes' configs for one run: their own rig name and ports.
fn loop_nodes(rig: &str, controller: &str, pxi_addr: std::net::SocketAddr, obs_port: u16) -> [LoopNode; 3] {
    [
        LoopNode {
            name: "policy-server",
            bin: "react-policy-server",
            config: format!("rig = \"{rig}\"\ncontroller = \"{controller}\"\n"),
        },
        LoopNode {
            name: "actuator-bridge",
            bin: "react-actuator-bridge",
            config: format!("rig = \"{rig}\"\nbackend = \"pxi-udp\"\nsource_timeout_ms = 600000\n[pxi]\npxi_addr = \"{pxi_addr}\"\nbind_addr = \"127.0.0.1:0\"\n"),
        },
        LoopNode {
            name: "sensor-bridge",
            bin: "react-sensor-bridge",
            config: format!("rig = \"{rig}\"\nbind_addr = \"127.0.0.1:{obs_port}\"\n"),
        },
    ]
}

/// Starts the loop in `layout`: three processes, or one `react-process` with the three
/// as members.
fn start(layout: Layout, nodes: &[LoopNode], dir: &Path, ep: &str) -> anyhow::Result<Vec<tokio::process::Child>> {
    match layout {
        Layout::Processes => nodes.iter().map(|n| spawn(n.name, n.bin, dir, ep, &n.config)).collect(),
        Layout::Group => {
            let mut members = Vec::new();
            for n in nodes {
                let config: toml::Table = toml::from_str(&n.config)?;
                let m = toml::Table::from_iter([
                    ("name".to_string(), toml::Value::from(n.name)),
                    ("bin".to_string(), n.bin.into()),
                    ("config".to_string(), config.into()),
                ]);
                members.push(toml::Value::Table(m));
            }
            let text = toml::to_string(&toml::Table::from_iter([("member".to_string(), toml::Value::Array(members))]))?;
            Ok(vec![spawn("loop", "react-process", dir, ep, &text)?])
        }
    }
}

/// One layout's run: its JSON line; returns its p50 and p99, µs.
async fn run_layout(opts: &BenchTunnelOptions, layout: Layout, round: u32) -> anyhow::Result<(f64, f64)> {
    let ep = react_runtime::free_loopback_endpoint()?;
    let bus = Bus::open(&BusArgs { mode: Some(Mode::Router), listen: vec![ep.clone()], ..BusArgs::default() }).await?;
    let dir = tempfile::tempdir()?;
    let pxi = UdpSocket::bind("127.0.0.1:0").await?;
    let pxi_addr = pxi.local_addr()?;
    let obs_port = std::net::UdpSocket::bind("127.0.0.1:0")?.local_addr()?.port();
    let rig = format!("bench{}r{round}{}", std::process::id(), layout.name());
    let nodes = loop_nodes(&rig, &opts.controller, pxi_addr, obs_port);
    let _children = start(layout, &nodes, dir.path(), &ep)?;
    for n in &nodes {
        bus.wait_for_node(n.name, Duration::from_secs(60)).await.with_context(|| format!("waiting for {}", n.name))?;
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    let mut buf = [0u8; 64];
    // Drain the start-up neutral datagrams for a bounded time: with no observations yet,
    // the bridge's source is lost and it repeats neutral every 10 ms until the first one.
    let drained_by = tokio::time::Instant::now() + Duration::from_millis(300);
    while tokio::time::timeout_at(drained_by, pxi.recv(&mut buf)).await.is_ok() {}

    let Loop { h, late, lost, extra } = time_ticks(&pxi, &format!("127.0.0.1:{obs_port}"), opts).await?;
    let us = |q: f64| h.value_at_quantile(q) as f64 / 1e3;
    println!(
        "{}",
        json!({
            "bench": "tunnel_loop", "path": "PXI datagram → sensor-bridge → policy-server → actuator-bridge → PXI datagram",
            "layout": layout.name(), "round": round,
            "controller": opts.controller, "ticks": opts.ticks, "rate_hz": opts.rate_hz,
            "p50_us": us(0.5), "p99_us": us(0.99), "max_us": h.max() as f64 / 1e3,
            "answers_missing_within_tick": lost, "late_ticks": late, "extra_datagrams": extra,
        })
    );
    bus.close(Duration::from_secs(2)).await.ok();
    Ok((us(0.5), us(0.99)))
}

/// What the timed ticks measured: answer latencies, late ticks, missing answers and
/// datagrams that answered nothing.
struct Loop {
    h: Histogram<u64>,
    late: u64,
    lost: u64,
    extra: u64,
}

/// The observation datagrams at the PXI's rate (warm-up ticks first, untimed), each timed
/// to its action datagram.
async fn time_ticks(pxi: &UdpSocket, obs_to: &str, opts: &BenchTunnelOptions) -> anyhow::Result<Loop> {
    let mut buf = [0u8; 64];
    let period = if opts.rate_hz > 0.0 { Some(Duration::from_secs_f64(1.0 / opts.rate_hz)) } else { None };
    let mut h = Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3)?;
    let (mut late, mut lost, mut extra) = (0u64, 0u64, 0u64);
    let warmup = (opts.ticks / 20).max(20);
    let start = Instant::now();
    for k in 0..warmup + opts.ticks {
        let tick_at = period.map(|p| start + p.mul_f64(k as f64));
        if let Some(t) = tick_at {
            tokio::time::sleep_until(t.into()).await;
        }
        // A datagram already waiting answers nothing this tick sent (a neutral repeat, a
        // late answer): counted, never timed as this tick's answer.
        while pxi.try_recv(&mut buf).is_ok() {
            extra += u64::from(k >= warmup);
        }
        let t0 = Instant::now();
        pxi.send_to(&observation(k), obs_to).await?;
        // The PXI holds the action until its next tick: an answer after that is late.
        let budget = period.unwrap_or(Duration::from_secs(1));
        match tokio::time::timeout(budget, pxi.recv(&mut buf)).await {
            Ok(Ok(_)) => {
                if k >= warmup {
                    let _ = h.record((t0.elapsed().as_nanos() as u64).max(1));
                }
            }
            _ => {
                if k >= warmup {
                    lost += 1;
                }
            }
        }
        if let Some(t) = tick_at {
            if Instant::now() > t + budget {
                late += u64::from(k >= warmup);
            }
        }
    }
    Ok(Loop { h, late, lost, extra })
}
