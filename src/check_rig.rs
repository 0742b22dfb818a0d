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
    aero, decode, topics, ActuatorStatus, FlapCommand, FlapSetpoint, Message, PivStatus, RigName, SensorFrame,
    SetpointReason,
};
use react_runtime::{Bus, BusArgs};
use serde_json::json;

use crate::checks::{check, Check, Judging};
use crate::inspect::open_tool_bus;
use react_graph::manifest::Manifest;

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

/// The first decodable answer of a status queryable, if any comes within 2 s.
async fn status<M: Message>(bus: &Bus, key: &str) -> Option<M> {
    let replies = bus.query(key, None, Duration::from_secs(2)).await.ok()?;
    replies.into_iter().find_map(|r| r.result.ok().and_then(|b| decode::<M>(&b).ok()))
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
    let args = react_graph::access::tool_args(&m, args, react_graph::access::OBSERVER);
    let bus = open_tool_bus(&args).await?;
    let result = run_checks(&bus, &rig, lockstep, opts.seconds, opts.judging).await;
    bus.close(Duration::from_secs(2)).await.ok();
    let rows = result?;
    let mut context = serde_json::Map::new();
    context.insert("rig".into(), json!(rig.as_str()));
    Ok(crate::checks::print(&format!("check-rig {rig}"), &rows, &context, opts.json))
}

/// What the check saw on the bus.
struct Observed {
    /// Frames with their receive time here, ns.
    frames: Vec<(SensorFrame, u64)>,
    cmds: BTreeMap<u64, FlapCommand>,
    sps: BTreeMap<u64, FlapSetpoint>,
    /// Live node names at the start.
    alive: Vec<String>,
    /// The actuator bridge's status before and after the window.
    before: Option<ActuatorStatus>,
    after: Option<ActuatorStatus>,
    /// The PIV trigger's status after the window, if one answers.
    piv: Option<PivStatus>,
    /// Length of the listening window, s.
    elapsed_s: f64,
}

async fn run_checks(
    bus: &Bus,
    rig: &RigName,
    lockstep: bool,
    seconds: f64,
    judging: Judging,
) -> anyhow::Result<Vec<Check>> {
    let o = listen(bus, rig, Duration::from_secs_f64(seconds)).await?;
    let mut rows = vec![rate_row(&o, lockstep)];
    if o.frames.is_empty() {
        rows.push(check("frames present", false, "none".into(), "a running clock source"));
        return Ok(rows);
    }
    rows.push(sequence_row(&o.frames));
    rows.extend(frame_rows(&o.frames));
    rows.extend(loop_rows(&o.frames, &o.cmds, &o.sps, lockstep, judging));
    rows.extend(alive_rows(&o.alive));
    rows.extend(actuator_rows(o.before.as_ref(), o.after.as_ref(), o.frames.len()));
    rows.extend(piv_rows(&o.alive, o.piv.as_ref()));
    Ok(rows)
}

/// Listens to the rig's frames, commands and setpoints for `window`, with the actuator
/// status queried on either side.
async fn listen(bus: &Bus, rig: &RigName, window: Duration) -> anyhow::Result<Observed> {
    let mut frames_sub = bus.subscribe::<SensorFrame>(&topics::sensors(rig)).await?;
    let mut cmds_sub = bus.subscribe::<FlapCommand>(&topics::cmd(rig)).await?;
    let mut sp_sub = bus.subscribe::<FlapSetpoint>(&topics::setpoint(rig)).await?;
    let alive = bus.alive_nodes(Duration::from_secs(1)).await.context("listing live nodes")?;
    // Skip the first 200 ms: subscriptions settle, a tick in flight may be half seen.
    tokio::time::sleep(Duration::from_millis(200)).await;
    let before = status(bus, &topics::actuator_status(rig)).await;
    while frames_sub.try_recv().is_some() || cmds_sub.try_recv().is_some() || sp_sub.try_recv().is_some() {}
    let start = Instant::now();
    let (mut frames, mut cmds, mut sps) = (Vec::new(), BTreeMap::new(), BTreeMap::new());
    while start.elapsed() < window {
        let left = window.saturating_sub(start.elapsed());
        tokio::select! {
            Some(f) = frames_sub.recv() => frames.push((f.msg, f.recv_ns)),
            Some(c) = cmds_sub.recv() => { cmds.insert(c.msg.seq, c.msg); }
            Some(s) = sp_sub.recv() => { sps.insert(s.msg.seq, s.msg); }
            _ = tokio::time::sleep(left) => break,
        }
    }
    let elapsed_s = start.elapsed().as_secs_f64();
    let after = status(bus, &topics::actuator_status(rig)).await;
    // Answers to the last frames may still be in flight.
    let settle = Instant::now();
    while settle.elapsed() < Duration::from_millis(300) {
        tokio::select! {
            Some(c) = cmds_sub.recv() => { cmds.insert(c.msg.seq, c.msg); }
            Some(s) = sp_sub.recv() => { sps.insert(s.msg.seq, s.msg); }
            _ = tokio::time::sleep(Duration::from_millis(50)) => {}
        }
    }
    // Outside the window and its settling: on a rig without PIV this waits for no answer.
    let piv = status(bus, &topics::piv_status(rig)).await;
    Ok(Observed { frames, cmds, sps, alive, before, after, piv, elapsed_s })
}

/// 100 Hz ± 5 %; shown, not judged, in lockstep.
fn rate_row(o: &Observed, lockstep: bool) -> Check {
    let n = o.frames.len();
    let rate = n as f64 / o.elapsed_s;
    if lockstep {
        return Check {
            name: "frame rate".into(),
            pass: None,
            measured: format!("{rate:.0} Hz"),
            expected: "lockstep: not real time".into(),
        };
    }
    check("frame rate", (95.0..=105.0).contains(&rate), format!("{rate:.1} Hz ({n} frames)"), "100 Hz ± 5 %")
}

/// Sequence numbers increasing, at most 1 % missing. `frames` is not empty.
fn sequence_row(frames: &[(SensorFrame, u64)]) -> Check {
    let n = frames.len();
    let seqs: Vec<u64> = frames.iter().map(|(f, _)| f.seq).collect();
    let increasing = seqs.windows(2).all(|w| w[1] > w[0]);
    let lost: u64 = seqs.windows(2).map(|w| w[1].saturating_sub(w[0]).saturating_sub(1)).sum();
    check(
        "seq strictly increasing, none lost",
        increasing && lost as f64 <= 0.01 * n as f64,
        format!("{lost} missing of {}", seqs[n - 1].saturating_sub(seqs[0]) + 1),
        "increasing, ≤ 1 % missing",
    )
}

/// Each frame's shape, units, Cp and Cd, and its clock against this host's. `frames`
/// is not empty.
fn frame_rows(frames: &[(SensorFrame, u64)]) -> Vec<Check> {
    let rig_geo = RigGeometry::default();
    let (mut bad_shape, mut bad_units, mut bad_cp, mut bad_cd) = (0, 0, 0, 0);
    let mut cds = Vec::new();
    for (f, _) in frames {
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
    let f0 = &frames[0].0;
    let mean_cd = cds.iter().sum::<f32>() / cds.len().max(1) as f32;
    let skew_ms =
        frames.iter().map(|(f, recv)| (*recv as f64 - f.t_ns as f64) / 1e6).fold(0.0f64, |a, b| a.max(b.abs()));
    vec![
        check("64 finite taps and drag", bad_shape == 0, format!("{bad_shape} bad frames"), "every frame"),
        check(
            "flow conditions (U, ρ, ν)",
            bad_units == 0,
            format!("U {:.2} m/s, ρ {:.3}, ν {:.2e}; {bad_units} bad", f0.u_inf_mps, f0.rho_kgm3, f0.nu_m2s),
            "U 1–60 m/s, ρ 0.9–1.4, ν 1–2.5e-5",
        ),
        check(
            "base pressures as Cp",
            bad_cp == 0,
            format!("{bad_cp} frames outside"),
            "Cp in [-3, 1.5] (gauge Pa, q from U)",
        ),
        check(
            "drag positive, plausible Cd",
            bad_cd == 0,
            format!("mean Cd {mean_cd:.3}; {bad_cd} frames outside"),
            "Cd in [0.05, 2] (drag sign and units)",
        ),
        check("frame clock vs this host", skew_ms < 1000.0, format!("max |recv − t_ns| {skew_ms:.1} ms"), "< 1 s"),
    ]
}

/// The actuator bridge and the policy server among the live nodes.
fn alive_rows(alive: &[String]) -> Vec<Check> {
    [("actuator-bridge", "actuator bridge alive"), ("policy-server", "policy server alive")]
        .into_iter()
        .map(|(node, name)| {
            let live = alive.iter().any(|a| a == node);
            check(name, live, live.to_string(), "true")
        })
        .collect()
}

/// From the actuator status on either side of the window: one write per frame, the
/// envelope's limits, not e-stopped.
fn actuator_rows(before: Option<&ActuatorStatus>, after: Option<&ActuatorStatus>, frames: usize) -> Vec<Check> {
    let (Some(b), Some(a)) = (before, after) else {
        return vec![check("actuator bridge status", false, "no answer on actuator/status".into(), "an answer")];
    };
    let writes = a.writes.saturating_sub(b.writes);
    let errors = a.write_errors.saturating_sub(b.write_errors);
    let ratio = writes as f64 / frames.max(1) as f64;
    let env: serde_json::Value = serde_json::from_str(&a.envelope_json).unwrap_or_default();
    let within =
        |k: &str| env[k].as_array().is_some_and(|v| v.iter().all(|x| x.as_f64().is_some_and(|x| x.abs() <= 1.0)));
    let envelope_ok =
        within("min") && within("max") && a.ticks_to_neutral <= 10 && env["max_step"].as_f64().is_some_and(|s| s > 0.0);
    vec![
        check(
            "commands reach the actuators",
            ratio >= 0.95 && errors == 0,
            format!(
                "{writes} writes for {frames} frames, {errors} errors ({})",
                a.backend.split(" (").next().unwrap_or("")
            ),
            "one write per frame, no errors",
        ),
        check(
            "safety envelope configured",
            envelope_ok,
            format!(
                "min {} max {} max_step {} neutral within {} ticks",
                env["min"], env["max"], env["max_step"], a.ticks_to_neutral
            ),
            "limits in [-1, 1], neutral within 10 ticks",
        ),
        check("not e-stopped", !a.estopped, a.estopped.to_string(), "false"),
    ]
}

/// Where the graph has a PIV trigger (a live node named `piv-trigger…`, or one answering):
/// its status answers, and its instrument answered its last contact. None otherwise: not
/// every rig has PIV.
fn piv_rows(alive: &[String], piv: Option<&PivStatus>) -> Vec<Check> {
    let live = alive.iter().any(|a| a.starts_with("piv-trigger"));
    match piv {
        None if live => vec![check("PIV trigger status", false, "no answer on piv/status".into(), "an answer")],
        None => Vec::new(),
        Some(p) => {
            let measured = match p.instrument_answers {
                None => format!("{} (the simulator renders the frames)", p.backend),
                Some(true) => format!("{}: answers", p.backend),
                Some(false) => format!("{}: {}", p.backend, p.last_error),
            };
            vec![check("PIV instrument answers", p.instrument_answers != Some(false), measured, "an answer")]
        }
    }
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

    /// 100 frames of a plausible rig: Cd 0.3, Cp −0.2, received 2 ms after their stamp.
    fn good_frames() -> Vec<(SensorFrame, u64)> {
        let area = RigGeometry::default().frontal_area_m2();
        (0..100u64)
            .map(|k| {
                let mut f = SensorFrame::zeroed(k, k * 10_000_000, 15.0, 1.225, 1.5e-5);
                let q = f.dynamic_pressure_pa();
                f.drag_n = 0.3 * q * area;
                f.pressure_pa = [-0.2 * q; react_messages::N_TAPS];
                let recv = f.t_ns + 2_000_000;
                (f, recv)
            })
            .collect()
    }

    fn passes(rows: &[Check]) -> Vec<(String, Option<bool>)> {
        rows.iter().map(|r| (r.name.clone(), r.pass)).collect()
    }

    fn failing(rows: &[Check]) -> Vec<&str> {
        rows.iter().filter(|r| r.pass == Some(false)).map(|r| r.name.as_str()).collect()
    }

    #[test]
    fn each_frame_check_fails_on_its_own_fault() {
        let good = good_frames();
        assert_eq!(failing(&frame_rows(&good)), Vec::<&str>::new(), "{:?}", passes(&frame_rows(&good)));
        let with = |edit: fn(&mut SensorFrame, &mut u64)| {
            let mut frames = good_frames();
            let (f, recv) = &mut frames[50];
            edit(f, recv);
            failing(&frame_rows(&frames)).into_iter().map(str::to_string).collect::<Vec<_>>()
        };
        assert_eq!(with(|f, _| f.pressure_pa[7] = f32::NAN), ["64 finite taps and drag"]);
        assert_eq!(
            with(|f, _| f.rho_kgm3 = 12.25),
            // q from ρ: ten times the density, a tenth of the Cd (and of the Cp, still in range).
            ["flow conditions (U, ρ, ν)", "drag positive, plausible Cd"]
        );
        assert_eq!(with(|f, _| f.pressure_pa[0] = 500.0), ["base pressures as Cp"]);
        assert_eq!(with(|f, _| f.drag_n = -f.drag_n), ["drag positive, plausible Cd"]);
        assert_eq!(with(|_, recv| *recv += 2_000_000_000), ["frame clock vs this host"]);
        // Sequence: 2 of 100 missing fails, a step back fails, and neither panics.
        let mut frames = good_frames();
        frames.remove(10);
        frames.remove(20);
        assert_eq!(sequence_row(&frames).pass, Some(false));
        assert_eq!(sequence_row(&good).pass, Some(true));
        let mut back = good_frames();
        back.swap(0, 99);
        assert_eq!(sequence_row(&back).pass, Some(false));
    }

    #[test]
    fn the_actuator_rows_need_a_write_per_frame_an_envelope_and_no_estop() {
        let status = |writes: u64, errors: u64, min: f64, estopped: bool| ActuatorStatus {
            t_ns: 0,
            backend: "pxi-udp 10.0.0.2:5001 (stand-in)".into(),
            envelope_json: json!({ "min": [min, min], "max": [1.0, 1.0], "max_step": 0.2 }).to_string(),
            ticks_to_neutral: 5,
            estopped,
            latch: None,
            latch_unsaved: false,
            resets_refused: 0,
            frames_refused: 0,
            writes,
            write_errors: errors,
            neutral_between_ticks: 0,
        };
        let before = status(1000, 0, -1.0, false);
        let rows = |after: ActuatorStatus| actuator_rows(Some(&before), Some(&after), 100);
        let good = rows(status(1100, 0, -1.0, false));
        assert_eq!((good.len(), failing(&good)), (3, vec![]), "{:?}", passes(&good));
        assert!(good[0].measured.contains("pxi-udp 10.0.0.2:5001") && !good[0].measured.contains("stand-in"));
        assert_eq!(failing(&rows(status(1090, 0, -1.0, false))), ["commands reach the actuators"]);
        assert_eq!(failing(&rows(status(1100, 1, -1.0, false))), ["commands reach the actuators"]);
        assert_eq!(failing(&rows(status(1100, 0, -1.5, false))), ["safety envelope configured"]);
        assert_eq!(failing(&rows(status(1100, 0, -1.0, true))), ["not e-stopped"]);
        assert_eq!(failing(&actuator_rows(None, Some(&before), 100)), ["actuator bridge status"]);
        let alive = alive_rows(&["policy-server".to_string()]);
        assert_eq!(failing(&alive), ["actuator bridge alive"]);
    }

    #[test]
    fn the_piv_rows_appear_with_a_piv_trigger_and_fail_on_a_silent_one_or_its_instrument() {
        let st = |answers| PivStatus {
            t_ns: 1,
            backend: "tcp 10.0.0.9:5025".into(),
            bursts_left: 0,
            acquisitions: 0,
            bursts_triggered: 0,
            bursts_failed: 0,
            instrument_answers: answers,
            last_error: if answers == Some(false) { "no answer to *OPC? within 1s".into() } else { String::new() },
        };
        let live = vec!["piv-trigger".to_string()];
        assert!(piv_rows(&[], None).is_empty(), "no PIV trigger: no row");
        assert_eq!(failing(&piv_rows(&live, None)), ["PIV trigger status"]);
        assert_eq!(
            passes(&piv_rows(&live, Some(&st(Some(true))))),
            [("PIV instrument answers".to_string(), Some(true))]
        );
        assert_eq!(passes(&piv_rows(&[], Some(&st(None)))), [("PIV instrument answers".to_string(), Some(true))]);
        let silent = piv_rows(&live, Some(&st(Some(false))));
        assert_eq!(failing(&silent), ["PIV instrument answers"]);
        assert!(silent[0].measured.contains("*OPC?"), "{:?}", silent[0]);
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
