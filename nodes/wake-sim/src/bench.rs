//! `react-wake-sim bench`: in-process ticks per second, and closed-loop ticks per second
//! in lockstep against a zero controller in a second process over zenoh.

use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use react_messages::{topics, FlapSetpoint, NodeName, RigName, SensorFrame, SetpointReason};
use react_runtime::{Bus, BusArgs, Mode, Shutdown};
use react_wake_model::model::{FlowSetting, WakeModel};
use react_wake_model::params::{ModelVersion, WakeParams};
use serde_json::json;

use crate::node::{Clock, WakeSimConfig};

/// Ticks per second of `WakeModel::step_into` on one thread.
pub fn in_process(model: ModelVersion, u: f64, ticks: u64) -> f64 {
    #[allow(clippy::expect_used)]
    let mut m = WakeModel::new(
        WakeParams { model, ..WakeParams::default() },
        Default::default(),
        FlowSetting { u_inf_mps: u, ..Default::default() },
        1,
    )
    .expect("defaults");
    let mut frame = m.step([0.0; 2]);
    for _ in 0..1000 {
        m.step_into([0.1, -0.1], &mut frame);
    }
    let t0 = Instant::now();
    for i in 0..ticks {
        let a = if i % 2 == 0 { 0.1 } else { -0.1 };
        m.step_into([a, -a], &mut frame);
    }
    std::hint::black_box(&frame);
    ticks as f64 / t0.elapsed().as_secs_f64()
}

/// Closed loop in lockstep: this process runs the simulator node, a child process
/// (`react-wake-sim bench-responder`) answers every frame with a zero setpoint.
pub async fn closed_loop(ticks: u64) -> anyhow::Result<f64> {
    let endpoint = react_runtime::free_loopback_endpoint()?;
    let rig = RigName::new(format!("bench{}", std::process::id()))?;
    let bus =
        Bus::open(&BusArgs { mode: Some(Mode::Peer), listen: vec![endpoint.clone()], ..BusArgs::default() }).await?;
    let exe = std::env::current_exe()?;
    let mut child = tokio::process::Command::new(exe)
        .args(["bench-responder", "--rig", rig.as_str(), "--connect", &endpoint])
        .kill_on_drop(true)
        .spawn()
        .context("starting the responder")?;
    bus.wait_for_node(&format!("responder-{rig}"), Duration::from_secs(20)).await?;
    let config = WakeSimConfig {
        rig: rig.to_string(),
        clock: Clock::Lockstep,
        max_ticks: ticks,
        lockstep_timeout_ms: 2_000,
        ..WakeSimConfig::default()
    };
    let t0 = Instant::now();
    crate::node::run(config, bus.clone(), Shutdown::new()).await?;
    let rate = ticks as f64 / t0.elapsed().as_secs_f64();
    let misses = bus.stats().counts().4;
    let _ = child.kill().await;
    bus.close(Duration::from_secs(2)).await.ok();
    if misses > 0 {
        bail!("{misses} lockstep ticks timed out: the measurement is not closed-loop");
    }
    Ok(rate)
}

/// The zero controller of the closed-loop bench: answers every frame with neutral.
pub async fn responder(rig: &str, endpoint: &str) -> anyhow::Result<()> {
    let rig = RigName::new(rig)?;
    let bus = Bus::open(&BusArgs::connect_to(endpoint, Mode::Peer)).await?;
    let mut frames = bus.subscribe::<SensorFrame>(&topics::sensors(&rig)).await?;
    let setpoints = bus.publisher::<FlapSetpoint>(&topics::setpoint(&rig)).await?;
    let _token = bus.declare_alive(&NodeName::new(format!("responder-{rig}"))?).await?;
    while let Ok(Some(f)) = tokio::time::timeout(Duration::from_secs(30), frames.recv()).await {
        let sp = FlapSetpoint {
            seq: f.msg.seq,
            t_ns: react_messages::now_ns(),
            action: [0.0; 2],
            angle_rad: [0.0; 2],
            limited: false,
            reason: SetpointReason::Ok,
        };
        setpoints.put(&sp).await?;
    }
    Ok(())
}

pub async fn bench(ticks: u64, closed_loop_ticks: u64) -> anyhow::Result<()> {
    for model in [ModelVersion::V1, ModelVersion::V2] {
        for u in [15.0, 36.0] {
            let rate = in_process(model, u, ticks);
            println!(
                "{}",
                json!({"bench": "wake_sim_in_process", "model": model, "u_mps": u, "ticks": ticks, "ticks_per_s": rate, "goal_ticks_per_s": 100_000, "threads": 1})
            );
        }
    }
    let rate = closed_loop(closed_loop_ticks).await?;
    println!(
        "{}",
        json!({"bench": "wake_sim_closed_loop_lockstep", "transport": "zenoh tcp loopback, two processes", "ticks": closed_loop_ticks, "ticks_per_s": rate, "realtime_factor": rate / 100.0})
    );
    Ok(())
}
