//! `react bench tunnel`: the tunnel path's latency, PXI-datagram-in to action-datagram-out,
//! on loopback. This process plays the PXI (an observation every period, then it waits for
//! the action) and starts the real graph: sensor bridge, policy server (neutral or a
//! baseline), actuator bridge on the pxi-udp backend, all over zenoh.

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
}

fn bin(name: &str) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the react binary")?;
    let p = exe.parent().map(|d| d.join(name)).unwrap_or_default();
    if !p.is_file() {
        bail!("{} not found next to react: build the workspace (make build)", p.display());
    }
    Ok(p)
}

fn spawn(name: &str, bin_name: &str, dir: &Path, ep: &str, config: &str) -> anyhow::Result<tokio::process::Child> {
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
    if opts.ticks == 0 || !(opts.rate_hz >= 0.0 && opts.rate_hz.is_finite()) {
        bail!("--ticks must be > 0 and --rate ≥ 0");
    }
    let ep = react_runtime::free_loopback_endpoint()?;
    let bus = Bus::open(&BusArgs { mode: Some(Mode::Router), listen: vec![ep.clone()], ..BusArgs::default() }).await?;
    let dir = tempfile::tempdir()?;
    let pxi = UdpSocket::bind("127.0.0.1:0").await?;
    let pxi_addr = pxi.local_addr()?;
    let obs_port = std::net::UdpSocket::bind("127.0.0.1:0")?.local_addr()?.port();
    let rig = format!("bench{}", std::process::id());
    let _server = spawn(
        "policy-server",
        "react-policy-server",
        dir.path(),
        &ep,
        &format!("rig = \"{rig}\"\ncontroller = \"{}\"\n", opts.controller),
    )?;
    let _bridge = spawn(
        "actuator-bridge",
        "react-actuator-bridge",
        dir.path(),
        &ep,
        &format!("rig = \"{rig}\"\nbackend = \"pxi-udp\"\nsource_timeout_ms = 600000\n[pxi]\npxi_addr = \"{pxi_addr}\"\nbind_addr = \"127.0.0.1:0\"\n"),
    )?;
    let _sensor = spawn(
        "sensor-bridge",
        "react-sensor-bridge",
        dir.path(),
        &ep,
        &format!("rig = \"{rig}\"\nbind_addr = \"127.0.0.1:{obs_port}\"\n"),
    )?;
    for n in ["policy-server", "actuator-bridge", "sensor-bridge"] {
        bus.wait_for_node(n, Duration::from_secs(60)).await.with_context(|| format!("waiting for {n}"))?;
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    let mut buf = [0u8; 64];
    // Drain the start-up neutral datagrams for a bounded time: with no observations yet,
    // the bridge's source is lost and it repeats neutral every 10 ms until the first one.
    let drained_by = tokio::time::Instant::now() + Duration::from_millis(300);
    while tokio::time::timeout_at(drained_by, pxi.recv(&mut buf)).await.is_ok() {}

    let Loop { h, late, lost, extra } = time_ticks(&pxi, &format!("127.0.0.1:{obs_port}"), &opts).await?;
    let us = |q: f64| h.value_at_quantile(q) as f64 / 1e3;
    println!(
        "{}",
        json!({
            "bench": "tunnel_loop", "path": "PXI datagram → sensor-bridge → policy-server → actuator-bridge → PXI datagram",
            "controller": opts.controller, "ticks": opts.ticks, "rate_hz": opts.rate_hz,
            "p50_us": us(0.5), "p99_us": us(0.99), "max_us": h.max() as f64 / 1e3,
            "answers_missing_within_tick": lost, "late_ticks": late, "extra_datagrams": extra,
        })
    );
    bus.close(Duration::from_secs(2)).await.ok();
    Ok(())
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
