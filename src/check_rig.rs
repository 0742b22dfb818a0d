//! `react check-rig <manifest>`: the pre-run conformance check of a running graph. It joins
//! the manifest's bus as a client, listens for a few seconds and prints a pass/fail table:
//! frames at the expected rate, shape and units; a command and a setpoint for every frame;
//! actuator writes keeping pace; the safety envelope configured. The same check runs on
//! the simulator and on the tunnel (or its emulation): it looks only at the topics.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::Context;
use react_messages::rig::RigGeometry;
use react_messages::{
    aero, decode, topics, ActuatorStatus, FlapCommand, FlapSetpoint, RigName, SensorFrame, SetpointReason,
};
use react_runtime::{Bus, BusArgs};
use serde_json::json;

use crate::checks::{check, Check, Judging};
use crate::inspect::open_tool_bus;
use crate::manifest::Manifest;

pub struct CheckOptions<'a> {
    pub manifest: &'a Path,
    pub rig: Option<String>,
    pub endpoint: Option<String>,
    pub seconds: f64,
    pub json: bool,
    pub judging: Judging,
}

fn coverage_min_pct(judging: Judging) -> f64 {
    match judging {
        Judging::RigPc => 99.0,
        // A host that falls behind makes the policy server skip to the newest frame.
        Judging::NoTiming => 95.0,
    }
}

/// The rig and clock the manifest describes (from its nodes' `rig` and `clock` keys).
fn rig_of(m: &Manifest, requested: Option<String>) -> anyhow::Result<(RigName, bool)> {
    let rigs: BTreeSet<String> =
        m.nodes.iter().filter_map(|n| n.config.as_ref()?.get("rig")?.as_str().map(str::to_string)).collect();
    let lockstep = m
        .nodes
        .iter()
        .any(|n| n.config.as_ref().and_then(|c| c.get("clock")).and_then(|c| c.as_str()) == Some("lockstep"));
    let rig = match requested {
        Some(r) => r,
        None if rigs.len() == 1 => rigs.into_iter().next().unwrap_or_default(),
        None if rigs.is_empty() => anyhow::bail!("the manifest's nodes name no rig; give --rig"),
        None => anyhow::bail!("the manifest names several rigs {rigs:?}; give --rig"),
    };
    Ok((RigName::new(rig)?, lockstep))
}

async fn status(bus: &Bus, rig: &RigName) -> Option<ActuatorStatus> {
    let replies = bus.query(&topics::actuator_status(rig), None, Duration::from_secs(2)).await.ok()?;
    replies.into_iter().find_map(|r| r.result.ok().and_then(|b| decode::<ActuatorStatus>(&b).ok()))
}

pub async fn check_rig(opts: CheckOptions<'_>) -> anyhow::Result<bool> {
    let mut m = Manifest::load(opts.manifest)?;
    if let Some(ep) = &opts.endpoint {
        m.override_endpoint(ep)?;
    }
    let (rig, lockstep) = rig_of(&m, opts.rig.clone())?;
    // A client of the graph's router, like the other tools (a peer would first have to
    // discover the nodes by gossip before their liveliness tokens are visible).
    let args =
        BusArgs { connect: m.bus.connect.clone(), mode: Some(react_runtime::Mode::Client), ..BusArgs::default() };
    let args = crate::access::tool_args(&m, args, crate::access::OBSERVER);
    let bus = open_tool_bus(&args).await?;
    let result = run_checks(&bus, &rig, lockstep, opts.seconds, opts.judging).await;
    bus.close(Duration::from_secs(2)).await.ok();
    let rows = result?;
    let mut context = serde_json::Map::new();
    context.insert("rig".into(), json!(rig.as_str()));
    Ok(crate::checks::print(&format!("check-rig {rig}"), &rows, &context, opts.json))
}

async fn run_checks(
    bus: &Bus,
    rig: &RigName,
    lockstep: bool,
    seconds: f64,
    judging: Judging,
) -> anyhow::Result<Vec<Check>> {
    let mut frames_sub = bus.subscribe::<SensorFrame>(&topics::sensors(rig)).await?;
    let mut cmds_sub = bus.subscribe::<FlapCommand>(&topics::cmd(rig)).await?;
    let mut sp_sub = bus.subscribe::<FlapSetpoint>(&topics::setpoint(rig)).await?;
    let alive = bus.alive_nodes(Duration::from_secs(1)).await.context("listing live nodes")?;
    let window = Duration::from_secs_f64(seconds);
    // Skip the first 200 ms: subscriptions settle, a tick in flight may be half seen.
    tokio::time::sleep(Duration::from_millis(200)).await;
    let before = status(bus, rig).await;
    while frames_sub.try_recv().is_some() || cmds_sub.try_recv().is_some() || sp_sub.try_recv().is_some() {}
    let start = Instant::now();
    let mut frames: Vec<(SensorFrame, u64)> = Vec::new();
    let mut cmds: BTreeMap<u64, FlapCommand> = BTreeMap::new();
    let mut sps: BTreeMap<u64, FlapSetpoint> = BTreeMap::new();
    while start.elapsed() < window {
        let left = window.saturating_sub(start.elapsed());
        tokio::select! {
            Some(f) = frames_sub.recv() => frames.push((f.msg, f.recv_ns)),
            Some(c) = cmds_sub.recv() => { cmds.insert(c.msg.seq, c.msg); }
            Some(s) = sp_sub.recv() => { sps.insert(s.msg.seq, s.msg); }
            _ = tokio::time::sleep(left) => break,
        }
    }
    let elapsed = start.elapsed().as_secs_f64();
    let after = status(bus, rig).await;
    // Answers to the last frames may still be in flight.
    let settle = Instant::now();
    while settle.elapsed() < Duration::from_millis(300) {
        tokio::select! {
            Some(c) = cmds_sub.recv() => { cmds.insert(c.msg.seq, c.msg); }
            Some(s) = sp_sub.recv() => { sps.insert(s.msg.seq, s.msg); }
            _ = tokio::time::sleep(Duration::from_millis(50)) => {}
        }
    }

    let mut rows = Vec::new();
    let n = frames.len();
    let rate = n as f64 / elapsed;
    if lockstep {
        rows.push(Check {
            name: "frame rate".into(),
            pass: None,
            measured: format!("{rate:.0} Hz"),
            expected: "lockstep: not real time".into(),
        });
    } else {
        rows.push(check(
            "frame rate",
            (95.0..=105.0).contains(&rate),
            format!("{rate:.1} Hz ({n} frames)"),
            "100 Hz ± 5 %",
        ));
    }
    if n == 0 {
        rows.push(check("frames present", false, "none".into(), "a running clock source"));
        return Ok(rows);
    }
    let seqs: Vec<u64> = frames.iter().map(|(f, _)| f.seq).collect();
    let increasing = seqs.windows(2).all(|w| w[1] > w[0]);
    let lost: u64 = seqs.windows(2).map(|w| w[1].saturating_sub(w[0]).saturating_sub(1)).sum();
    rows.push(check(
        "seq strictly increasing, none lost",
        increasing && lost as f64 <= 0.01 * n as f64,
        format!("{lost} missing of {}", seqs[n - 1] - seqs[0] + 1),
        "increasing, ≤ 1 % missing",
    ));
    let rig_geo = RigGeometry::default();
    let (mut bad_shape, mut bad_units, mut bad_cp, mut bad_cd) = (0, 0, 0, 0);
    let mut cds = Vec::new();
    for (f, _) in &frames {
        if !f.pressure_pa.iter().all(|p| p.is_finite()) || !f.drag_n.is_finite() {
            bad_shape += 1;
            continue;
        }
        let units_ok = (1.0..=60.0).contains(&f.u_inf_mps)
            && (0.9..=1.4).contains(&f.rho_kgm3)
            && (1.0e-5..=2.5e-5).contains(&f.nu_m2s)
            && f.flap_power_w.iter().chain(&f.flap_voltage_v).all(|v| v.is_finite());
        bad_units += usize::from(!units_ok);
        let q = f.dynamic_pressure_pa();
        bad_cp += usize::from(!f.pressure_pa.iter().all(|p| (-3.0..=1.5).contains(&(p / q))));
        match aero::drag_coefficient(f.drag_n, q, rig_geo.frontal_area_m2()) {
            Some(cd) if (0.05..=2.0).contains(&cd) => cds.push(cd),
            _ => bad_cd += 1,
        }
    }
    rows.push(check("64 finite taps and drag", bad_shape == 0, format!("{bad_shape} bad frames"), "every frame"));
    let f0 = &frames[0].0;
    rows.push(check(
        "flow conditions (U, ρ, ν)",
        bad_units == 0,
        format!("U {:.2} m/s, ρ {:.3}, ν {:.2e}; {bad_units} bad", f0.u_inf_mps, f0.rho_kgm3, f0.nu_m2s),
        "U 1–60 m/s, ρ 0.9–1.4, ν 1–2.5e-5",
    ));
    rows.push(check(
        "base pressures as Cp",
        bad_cp == 0,
        format!("{bad_cp} frames outside"),
        "Cp in [-3, 1.5] (gauge Pa, q from U)",
    ));
    let mean_cd = cds.iter().sum::<f32>() / cds.len().max(1) as f32;
    rows.push(check(
        "drag positive, plausible Cd",
        bad_cd == 0,
        format!("mean Cd {mean_cd:.3}; {bad_cd} frames outside"),
        "Cd in [0.05, 2] (drag sign and units)",
    ));
    let skew_ms =
        frames.iter().map(|(f, recv)| (*recv as f64 - f.t_ns as f64) / 1e6).fold(0.0f64, |a, b| a.max(b.abs()));
    rows.push(check(
        "frame clock vs this host",
        skew_ms < 1000.0,
        format!("max |recv − t_ns| {skew_ms:.1} ms"),
        "< 1 s",
    ));

    rows.extend(loop_rows(&frames, &cmds, &sps, lockstep, judging));

    for node in ["actuator-bridge", "policy-server"] {
        let live = alive.iter().any(|a| a == node);
        rows.push(check(
            if node == "actuator-bridge" { "actuator bridge alive" } else { "policy server alive" },
            live,
            live.to_string(),
            "true",
        ));
    }
    match (before, after) {
        (Some(b), Some(a)) => {
            let writes = a.writes.saturating_sub(b.writes);
            let errors = a.write_errors.saturating_sub(b.write_errors);
            let ratio = writes as f64 / n as f64;
            rows.push(check(
                "commands reach the actuators",
                ratio >= 0.95 && errors == 0,
                format!(
                    "{writes} writes for {n} frames, {errors} errors ({})",
                    a.backend.split(" (").next().unwrap_or("")
                ),
                "one write per frame, no errors",
            ));
            let env: serde_json::Value = serde_json::from_str(&a.envelope_json).unwrap_or_default();
            let within = |k: &str| {
                env[k].as_array().is_some_and(|v| v.iter().all(|x| x.as_f64().is_some_and(|x| x.abs() <= 1.0)))
            };
            let ok = within("min")
                && within("max")
                && a.ticks_to_neutral <= 10
                && env["max_step"].as_f64().is_some_and(|s| s > 0.0);
            rows.push(check(
                "safety envelope configured",
                ok,
                format!(
                    "min {} max {} max_step {} neutral within {} ticks",
                    env["min"], env["max"], env["max_step"], a.ticks_to_neutral
                ),
                "limits in [-1, 1], neutral within 10 ticks",
            ));
            rows.push(check("not e-stopped", !a.estopped, a.estopped.to_string(), "false"));
        }
        _ => rows.push(check("actuator bridge status", false, "no answer on actuator/status".into(), "an answer")),
    }
    Ok(rows)
}

/// The loop's rows: a command and a setpoint for every frame, none stale, frame →
/// setpoint latency. `frames` is not empty.
fn loop_rows(
    frames: &[(SensorFrame, u64)],
    cmds: &BTreeMap<u64, FlapCommand>,
    sps: &BTreeMap<u64, FlapSetpoint>,
    lockstep: bool,
    judging: Judging,
) -> Vec<Check> {
    let n = frames.len();
    let answered = frames.iter().filter(|(f, _)| cmds.contains_key(&f.seq)).count();
    let applied = frames.iter().filter(|(f, _)| sps.contains_key(&f.seq)).count();
    let pct = |k: usize| 100.0 * k as f64 / n as f64;
    let min = coverage_min_pct(judging);
    let bar = format!("≥ {min:.0} %");
    let mut rows = vec![
        check("a command for every frame", pct(answered) >= min, format!("{:.1} %", pct(answered)), &bar),
        check("a setpoint for every frame", pct(applied) >= min, format!("{:.1} %", pct(applied)), &bar),
    ];
    let stale =
        frames.iter().filter_map(|(f, _)| sps.get(&f.seq)).filter(|s| s.reason == SetpointReason::Stale).count();
    rows.push(judging.timed(
        "commands in time (not stale)",
        stale as f64 <= 0.01 * n as f64,
        format!("{stale} stale"),
        "≤ 1 %",
    ));
    let mut loop_ms: Vec<f64> =
        frames.iter().filter_map(|(f, _)| sps.get(&f.seq).map(|s| (s.t_ns as f64 - f.t_ns as f64) / 1e6)).collect();
    loop_ms.sort_by(f64::total_cmp);
    if let Some(p99) = loop_ms.get(loop_ms.len().saturating_sub(1) * 99 / 100) {
        let p50 = loop_ms[loop_ms.len() / 2];
        rows.push(judging.timed(
            "frame → setpoint latency",
            lockstep || *p99 < 8.0,
            format!("p50 {p50:.2} ms, p99 {p99:.2} ms"),
            "p99 < 8 ms",
        ));
    }
    rows
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 300 frames 10 ms apart; every frame but the first `unanswered` answered, the next
    /// `stale` stale, each setpoint `latency_ms` after its frame. The rows on the rig PC,
    /// then those of a rehearsal.
    fn run(unanswered: usize, stale: usize, latency_ms: u64) -> Vec<Check> {
        let frames: Vec<(SensorFrame, u64)> =
            (0..300).map(|k| (SensorFrame::zeroed(k, k * 10_000_000, 15.0, 1.225, 1.5e-5), 0)).collect();
        let (mut cmds, mut sps) = (BTreeMap::new(), BTreeMap::new());
        for (f, _) in frames.iter().skip(unanswered) {
            let c = FlapCommand {
                seq: f.seq,
                t_ns: f.t_ns,
                action: [0.0; 2],
                controller: "neutral".into(),
                policy_version: 0,
                compute_us: 1.0,
            };
            cmds.insert(f.seq, c);
            let reason = if (f.seq as usize) < unanswered + stale { SetpointReason::Stale } else { SetpointReason::Ok };
            let t_ns = f.t_ns + latency_ms * 1_000_000;
            let s = FlapSetpoint { seq: f.seq, t_ns, action: [0.0; 2], angle_rad: [0.0; 2], limited: false, reason };
            sps.insert(f.seq, s);
        }
        loop_rows(&frames, &cmds, &sps, false, Judging::RigPc)
            .into_iter()
            .chain(loop_rows(&frames, &cmds, &sps, false, Judging::NoTiming))
            .collect()
    }

    fn verdict(rows: &[Check], judging: usize, name: &str) -> Option<bool> {
        rows.iter().filter(|r| r.name == name).nth(judging).map(|r| r.pass).expect("the row is there")
    }

    #[test]
    fn a_rehearsal_shows_the_real_time_rows_without_judging_them() {
        // 2 % stale and a 17 ms p99, as a loaded two-core CI runner gave on debug builds.
        let rows = run(0, 6, 17);
        for name in ["commands in time (not stale)", "frame → setpoint latency"] {
            assert_eq!(verdict(&rows, 0, name), Some(false), "{name} judged on the rig PC");
            assert_eq!(verdict(&rows, 1, name), None, "{name} shown only in a rehearsal");
        }
        let rehearsal = rows.iter().filter(|r| r.name == "frame → setpoint latency").nth(1).unwrap();
        assert!(rehearsal.measured.contains("p99 17.00 ms") && rehearsal.expected.contains("--no-timing"));
    }

    #[test]
    fn skipped_frames_fail_the_rig_pc_at_1_percent_and_a_rehearsal_at_5() {
        // 6 of 300 unanswered (2 %): the rig PC's bar fails, a rehearsal's passes.
        let rows = run(6, 0, 2);
        for name in ["a command for every frame", "a setpoint for every frame"] {
            assert_eq!(verdict(&rows, 0, name), Some(false), "{name} on the rig PC");
            assert_eq!(verdict(&rows, 1, name), Some(true), "{name} in a rehearsal");
        }
        // 18 of 300 (6 %): a policy server that misses that much fails a rehearsal too.
        let rows = run(18, 0, 2);
        assert_eq!(verdict(&rows, 1, "a command for every frame"), Some(false));
        // In time and all answered: every row passes on the rig PC.
        let rows = run(0, 0, 2);
        assert!(rows.iter().take(4).all(|r| r.pass == Some(true)), "{rows:?}");
        assert_eq!(rows.len(), 8);
    }
}
