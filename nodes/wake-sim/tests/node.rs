//! The simulator node on the in-memory bus: lockstep semantics, bad setpoints, control,
//! PIV bursts. No network.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;

use react_messages::*;
use react_runtime::{Bus, Shutdown, StatsRecorder};
use react_wake_sim::node::{run, Clock, WakeSimConfig};

const WAIT: Duration = Duration::from_secs(20);

fn rig() -> RigName {
    RigName::new("sim0").unwrap()
}

fn setpoint(seq: u64, a: [f32; 2]) -> FlapSetpoint {
    FlapSetpoint { seq, t_ns: now_ns(), action: a, angle_rad: [0.0; 2], limited: false, reason: SetpointReason::Ok }
}

fn lockstep(max_ticks: u64) -> WakeSimConfig {
    WakeSimConfig { clock: Clock::Lockstep, max_ticks, lockstep_timeout_ms: 2_000, ..WakeSimConfig::default() }
}

/// Starts the node on its own handle of `bus`; returns its stats and join handle.
fn start(
    bus: &Bus,
    config: WakeSimConfig,
) -> (std::sync::Arc<StatsRecorder>, Shutdown, tokio::task::JoinHandle<anyhow::Result<()>>) {
    let stats = std::sync::Arc::new(StatsRecorder::new("wake-sim"));
    let node_bus = bus.for_node(stats.clone());
    let shutdown = Shutdown::new();
    let s = shutdown.clone();
    (stats, shutdown, tokio::spawn(async move { run(config, node_bus, s).await }))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lockstep_answers_drive_the_flaps_one_tick_later_with_no_miss() {
    let bus = Bus::memory();
    let mut frames = bus.subscribe::<SensorFrame>(&topics::sensors(&rig())).await.unwrap();
    let sp = bus.publisher::<FlapSetpoint>(&topics::setpoint(&rig())).await.unwrap();
    let (stats, _sd, handle) = start(&bus, lockstep(300));
    let mut seqs = Vec::new();
    let mut angles = Vec::new();
    while seqs.len() < 300 {
        let f = tokio::time::timeout(WAIT, frames.recv()).await.expect("frame").expect("bus open").msg;
        seqs.push(f.seq);
        angles.push(f.flap_angle_rad.unwrap());
        // Full right flap, left flap neutral, from tick 100 on.
        let a = if f.seq >= 100 { [0.0, 1.0] } else { [0.0, 0.0] };
        sp.put(&setpoint(f.seq, a)).await.unwrap();
    }
    tokio::time::timeout(WAIT, handle).await.unwrap().unwrap().unwrap();
    assert_eq!(seqs, (1..=300).collect::<Vec<u64>>(), "one frame per tick, strictly increasing");
    assert_eq!(stats.counts().4, 0, "no missed tick");
    // The answer to frame 100 acts during tick 101: frame 100 is still at rest.
    assert_eq!(angles[99][1], 0.0);
    assert!(angles[100][1] > 0.0, "moved during tick 101");
    assert!((angles[299][1] - 15f32.to_radians()).abs() < 0.01, "settled at the limit: {}", angles[299][1]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_setpoints_are_refused_and_counted_and_the_loop_goes_on() {
    let bus = Bus::memory();
    let key = topics::setpoint(&rig());
    let mut frames = bus.subscribe::<SensorFrame>(&topics::sensors(&rig())).await.unwrap();
    let sp = bus.publisher::<FlapSetpoint>(&key).await.unwrap();
    let (stats, _sd, handle) = start(&bus, lockstep(60));
    let mut n = 0;
    while n < 60 {
        let f = tokio::time::timeout(WAIT, frames.recv()).await.unwrap().unwrap().msg;
        n += 1;
        assert!(f.pressure_pa.iter().all(|p| p.is_finite()));
        if n == 60 {
            break; // the node stops after this frame: nothing more is read
        }
        // Garbage, NaN and out-of-range payloads (bypassing the encoder's checks), a stale
        // and a future seq, then the real answer.
        bus.put_raw(&key, vec![0xff, 0x00, 0x13]).await.unwrap();
        let mut nan = setpoint(f.seq, [0.0, 0.0]);
        nan.action[0] = f32::NAN;
        bus.put_raw(&key, rmp_serde::to_vec_named(&nan).unwrap()).await.unwrap();
        bus.put_raw(&key, rmp_serde::to_vec_named(&setpoint(f.seq, [3.0, 0.0])).unwrap()).await.unwrap();
        sp.put(&setpoint(f.seq.saturating_sub(1), [0.5, 0.5])).await.unwrap();
        sp.put(&setpoint(f.seq + 5, [0.5, 0.5])).await.unwrap();
        sp.put(&setpoint(f.seq, [0.0, 0.0])).await.unwrap();
    }
    tokio::time::timeout(WAIT, handle).await.unwrap().unwrap().unwrap();
    let (_, _, decode_errors, _, misses) = stats.counts();
    assert_eq!(decode_errors, 59 * 3, "garbage, NaN and out-of-range refused by the decoder");
    assert_eq!(stats.rejected_count(), 59 * 2, "stale and future seqs refused");
    assert_eq!(misses, 0, "the valid answer still made every tick");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_missing_answer_holds_the_flaps_and_counts_a_miss() {
    let bus = Bus::memory();
    let mut frames = bus.subscribe::<SensorFrame>(&topics::sensors(&rig())).await.unwrap();
    let sp = bus.publisher::<FlapSetpoint>(&topics::setpoint(&rig())).await.unwrap();
    // Long enough that a loaded CI machine still answers the first five in time.
    let config = WakeSimConfig { lockstep_timeout_ms: 300, ..lockstep(20) };
    let (stats, _sd, handle) = start(&bus, config);
    let mut last_angle = 0.0;
    for i in 0..20 {
        let f = tokio::time::timeout(WAIT, frames.recv()).await.unwrap().unwrap().msg;
        last_angle = f.flap_angle_rad.unwrap()[0];
        // Answer only the first five frames (full left flap), then go silent.
        if i < 5 {
            sp.put(&setpoint(f.seq, [1.0, 0.0])).await.unwrap();
        }
    }
    tokio::time::timeout(WAIT, handle).await.unwrap().unwrap().unwrap();
    assert_eq!(stats.counts().4, 14, "ticks 6..19 waited in vain");
    assert!(last_angle > 0.2, "the last command is held, not dropped: {last_angle}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn control_queryable_sets_speed_and_reset_and_refuses_garbage() {
    let bus = Bus::memory();
    let mut frames = bus.subscribe::<SensorFrame>(&topics::sensors(&rig())).await.unwrap();
    let (_stats, shutdown, handle) = start(&bus, WakeSimConfig::default());
    let _ = tokio::time::timeout(WAIT, frames.recv()).await.unwrap();
    let key = topics::sim_control(&rig());
    let req = SimControlRequest { u_inf_mps: Some(20.0), seed: Some(9), reset: true, ..Default::default() };
    let replies = bus.query_typed::<_, SimControlReply>(&key, &req, WAIT).await.unwrap();
    let reply = replies[0].as_ref().unwrap();
    assert!(reply.ok && reply.u_inf_mps == 20.0 && reply.seed == 9, "{reply:?}");
    let seq_at_reset = reply.seq;
    let after = loop {
        let f = tokio::time::timeout(WAIT, frames.recv()).await.unwrap().unwrap().msg;
        if f.seq > seq_at_reset {
            break f;
        }
    };
    assert_eq!(after.u_inf_mps, 20.0);
    assert!(after.seq > seq_at_reset, "seq keeps increasing across a reset");
    let bad = bus.query(&key, Some(vec![9, 9, 9]), WAIT).await.unwrap();
    assert!(bad[0].result.as_ref().unwrap_err().contains("SimControlRequest"));
    let bad_u = bus
        .query(&key, Some(encode(&SimControlRequest { u_inf_mps: Some(-3.0), ..Default::default() }).unwrap()), WAIT)
        .await
        .unwrap();
    assert!(bad_u[0].result.as_ref().unwrap_err().contains("u_inf_mps"));
    shutdown.trigger();
    tokio::time::timeout(WAIT, handle).await.unwrap().unwrap().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn piv_trigger_yields_a_burst_at_the_trigger_rate() {
    let bus = Bus::memory();
    let mut piv = bus.subscribe::<PivFrame>(&topics::piv_frame(&rig())).await.unwrap();
    let mut frames = bus.subscribe::<SensorFrame>(&topics::sensors(&rig())).await.unwrap();
    let trig = bus.publisher::<PivTrigger>(&topics::piv_trigger(&rig())).await.unwrap();
    let (_stats, shutdown, handle) = start(&bus, WakeSimConfig::default());
    let first = tokio::time::timeout(WAIT, frames.recv()).await.unwrap().unwrap().msg;
    trig.put(&PivTrigger { t_ns: now_ns(), seq: first.seq, burst: 3, frames: 5, rate_hz: 20.0 }).await.unwrap();
    let mut got = Vec::new();
    while got.len() < 5 {
        got.push(tokio::time::timeout(WAIT, piv.recv()).await.unwrap().unwrap().msg);
    }
    shutdown.trigger();
    tokio::time::timeout(WAIT, handle).await.unwrap().unwrap().unwrap();
    assert_eq!(got.iter().map(|f| f.index).collect::<Vec<_>>(), vec![0, 1, 2, 3, 4]);
    assert!(got.iter().all(|f| f.burst == 3 && f.u_mps.len() == (f.nx * f.nz) as usize));
    // 20 Hz at a 100 Hz clock: five ticks between frames.
    let gaps: Vec<u64> = got.windows(2).map(|w| w[1].seq - w[0].seq).collect();
    assert_eq!(gaps, vec![5, 5, 5, 5]);
}
