//! `react-logger bench`: the writer's sustained rate with zstd, and the CPU it costs per
//! 100 Hz rig recorded. All topics of each rig at their real rates (sensors, cmd,
//! setpoint at 100 Hz; NodeStats of four nodes at 1 Hz), written as fast as possible
//! through the same path as the node's writer thread (publish-time parse included; the
//! zenoh receive is not: `react bench bus` measures that hop).

use std::time::Instant;

use nix::sys::resource::{getrusage, UsageWho};
use react_messages::*;
use react_recording::{RunWriter, WriterOptions};
use serde_json::json;

fn cpu_seconds() -> f64 {
    match getrusage(UsageWho::RUSAGE_SELF) {
        Ok(u) => {
            let t = |tv: nix::sys::time::TimeVal| tv.tv_sec() as f64 + tv.tv_usec() as f64 / 1e6;
            t(u.user_time()) + t(u.system_time())
        }
        Err(_) => f64::NAN,
    }
}

/// Both ways of flushing, in the same run: handing chunks to the OS only, and `fsync` at
/// every flush (the default). The segment is written in the working directory, on the disk
/// recordings go to (a tmpfs would make fsync free).
pub fn run(rigs: usize, seconds: u64) -> anyhow::Result<()> {
    for fsync in [false, true] {
        one(rigs, seconds, fsync)?;
    }
    Ok(())
}

/// Rig `r`'s sensor frame, command and setpoint of one tick, encoded.
fn rig_tick(tick: u64, t_ns: u64, r: usize) -> anyhow::Result<[Vec<u8>; 3]> {
    let mut f = SensorFrame::zeroed(tick, t_ns, 15.0, 1.225, 1.5e-5);
    for (i, p) in f.pressure_pa.iter_mut().enumerate() {
        // Noisy like real taps (compression must not look better than it is).
        let h = (tick.wrapping_mul(2_654_435_761) ^ (i as u64 * 40_503) ^ r as u64) % 1000;
        *p = -13.7 - 0.01 * i as f32 + h as f32 * 1e-3;
    }
    f.drag_n = 1.357 + (tick % 13) as f32 * 1e-3;
    f.flap_angle_rad = Some([0.01, -0.01]);
    let c = FlapCommand {
        seq: tick,
        t_ns,
        action: [0.1, -0.1],
        controller: "proportional".into(),
        policy_version: 0,
        compute_us: 2.5,
    };
    let s = FlapSetpoint {
        seq: tick,
        t_ns,
        action: [0.1, -0.1],
        angle_rad: [0.026, -0.026],
        limited: false,
        reason: SetpointReason::Ok,
    };
    Ok([encode(&f)?, encode(&c)?, encode(&s)?])
}

fn one(rigs: usize, seconds: u64, fsync: bool) -> anyhow::Result<()> {
    let dir = tempfile::tempdir_in(".")?;
    let mut w = RunWriter::create(dir.path(), "bench", WriterOptions { fsync, ..WriterOptions::default() })?;
    let mut flush_ms = Vec::new();
    let rig_names: Vec<RigName> = (0..rigs).map(|r| RigName::new(format!("sim{r}"))).collect::<Result<_, _>>()?;
    let keys: Vec<[String; 3]> =
        rig_names.iter().map(|r| [topics::sensors(r), topics::cmd(r), topics::setpoint(r)]).collect();
    let stats_keys: Vec<String> = (0..rigs * 4)
        .map(|i| NodeName::new(format!("node{i}")).map(|n| topics::stats(&n)))
        .collect::<Result<_, _>>()?;
    let mut payload_bytes = 0u64;
    let mut messages = 0u64;
    let t_wall = Instant::now();
    let c0 = cpu_seconds();
    let ticks = seconds * 100;
    for tick in 0..ticks {
        let t_ns = 1_700_000_000_000_000_000 + tick * 10_000_000;
        for (r, k) in keys.iter().enumerate() {
            for (key, bytes) in k.iter().zip(rig_tick(tick, t_ns, r)?) {
                let pt = crate::node::publish_time_of(&bytes);
                w.write(key, &bytes, t_ns + 150_000, pt)?;
                payload_bytes += bytes.len() as u64;
                messages += 1;
            }
        }
        if tick % 100 == 0 {
            for key in &stats_keys {
                let st = NodeStats { node: "x".into(), t_ns, ..Default::default() };
                let bytes = encode(&st)?;
                w.write(key, &bytes, t_ns, t_ns)?;
                payload_bytes += bytes.len() as u64;
                messages += 1;
            }
        }
        // The node flushes every 500 ms.
        if tick % 50 == 49 {
            let t = Instant::now();
            w.flush()?;
            flush_ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    let file_bytes = w.bytes();
    w.finish()?;
    let wall = t_wall.elapsed().as_secs_f64();
    let cpu = cpu_seconds() - c0;
    let rig_seconds = (rigs as u64 * seconds) as f64;
    flush_ms.sort_by(f64::total_cmp);
    let q = |p: f64| flush_ms.get(((flush_ms.len().max(1) - 1) as f64 * p) as usize).copied().unwrap_or(f64::NAN);
    println!(
        "{}",
        json!({
            "bench": "logger_write", "compression": "zstd", "fsync": fsync, "rigs": rigs, "rig_seconds": rig_seconds,
            "flushes": flush_ms.len(), "flush_ms_p50": q(0.5), "flush_ms_p99": q(0.99), "flush_ms_max": q(1.0),
            "messages": messages, "messages_per_s": messages as f64 / wall,
            "payload_mb_per_s": payload_bytes as f64 / wall / 1e6, "file_mb_per_s": file_bytes as f64 / wall / 1e6,
            "compression_ratio": payload_bytes as f64 / file_bytes.max(1) as f64,
            "cpu_s": cpu, "cpu_percent_of_one_core_per_rig": 100.0 * cpu / rig_seconds,
            "cpu_percent_of_one_core_for_all_rigs_in_real_time": 100.0 * cpu / seconds as f64,
        })
    );
    Ok(())
}
