//! `react faults`: the fault-injection suite. Real processes (a `react up` of sensor
//! bridge, policy server and actuator bridge on the PXI backend), this process as the
//! bus router and as the PXI; each fault is injected for real (SIGKILL, the router closed,
//! the supervisor killed, e-stops and forged resets on the bus) and its outcome read off
//! the action datagrams the PXI received and the setpoints the bridge published. Prints a
//! table (fault, expected, measured, result); `--no-timing` shows the millisecond rows
//! without judging them (CI, debug builds), as `react check-rig` does.

mod measure;
mod rig;
mod soak;

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use react_messages::{now_ns, topics, EStop, EStopReset, SetpointReason};
use serde_json::json;

use crate::checks::{check, Check, Judging};
use measure::*;
use rig::{Harness, NODES, OPERATOR, PXI_WATCHDOG_MS};

const MS: u64 = 1_000_000;
/// The bridge's defaults the bounds come from (nodes/actuator-bridge): a stale tick holds
/// 3 ticks then ramps 3; no frame for 50 ms is a lost source, then neutral every 10 ms.
const HOLD_AND_RAMP_TICKS: u64 = 6;
const SOURCE_TIMEOUT_MS: u64 = 50;
const NEUTRAL_REPEAT_MS: u64 = 10;
/// Wall-clock bound on "away from neutral without a fresh command": the last command's
/// tick, hold and ramp (70 ms), or a dead bridge's last datagram plus the PXI watchdog.
const AWAY_BOUND_MS: u64 = 100;
/// Restart and reconnection are judged by whether they happen within this (start-up of a
/// debug build on a loaded machine included), not by how fast.
const RECOVERY: Duration = Duration::from_secs(60);

#[derive(Debug, Clone)]
pub struct FaultsOptions {
    /// Seconds of random node kills at the end (0: none).
    pub soak_seconds: f64,
    pub seed: u64,
    pub judging: Judging,
    pub json: bool,
    /// Also write the table as Markdown here.
    pub markdown: Option<PathBuf>,
    /// Write the soak's worst hold with what surrounded it here (JSON lines).
    pub trace: Option<PathBuf>,
}

/// Runs every fault; returns whether no row failed.
pub async fn faults(opts: FaultsOptions) -> anyhow::Result<bool> {
    anyhow::ensure!(
        opts.soak_seconds.is_finite() && (0.0..=86_400.0).contains(&opts.soak_seconds),
        "--soak-seconds must be 0 to 86400, got {}",
        opts.soak_seconds
    );
    let mut h = Harness::start().await?;
    let rows = match run_all(&mut h, &opts).await {
        Ok(rows) => rows,
        Err(e) => {
            // The graph's own account of what went wrong, before its folder is removed.
            eprintln!("react faults: {e:#}; the graph's log ended:\n{}", h.log_tail(40));
            return Err(e);
        }
    };
    if let Some(p) = &opts.markdown {
        std::fs::write(p, crate::checks::markdown(&rows)).with_context(|| format!("writing {}", p.display()))?;
    }
    let mut context = serde_json::Map::new();
    context.insert("suite".into(), json!("faults"));
    Ok(crate::checks::print("react faults", &rows, &context, opts.json))
}

async fn run_all(h: &mut Harness, opts: &FaultsOptions) -> anyhow::Result<Vec<Check>> {
    h.steady(0, 50, RECOVERY).await.context("the graph never reached steady control")?;
    let j = opts.judging;
    let mut rows = Vec::new();
    rows.extend(estop(h, opts.judging).await.context("e-stop")?);
    for node in NODES {
        rows.extend(node_killed(h, node, j).await.with_context(|| format!("{node} SIGKILL"))?);
    }
    rows.extend(router_restarted(h, j).await.context("router restart")?);
    rows.extend(lossy_pxi_link(h, j).await.context("lossy PXI link")?);
    rows.extend(logger_disk_full(h).await.context("logger disk full")?);
    if opts.soak_seconds > 0.0 {
        rows.extend(soak::soak(h, opts, j).await.context("soak")?);
    }
    rows.push(check(
        "PXI datagrams well-formed",
        h.malformed_datagrams() == 0,
        format!("{} malformed of {}", h.malformed_datagrams(), h.datagrams().len()),
        "0",
    ));
    rows.extend(supervisor_killed(h, j).await.context("supervisor SIGKILL")?);
    Ok(rows)
}

fn ms(ns: u64) -> String {
    format!("{:.1} ms", ns as f64 / 1e6)
}

fn ms_or_never(ns: Option<u64>) -> String {
    ns.map_or_else(|| "never".into(), ms)
}

/// The longest time away from neutral without a fresh command among the datagrams since
/// `from_ns` (each fault is read on its own window).
fn away_since(dg: &[Received], heard: &[Heard], from_ns: u64) -> Away {
    let window: Vec<Received> = dg.iter().copied().filter(|d| d.t_ns >= from_ns).collect();
    longest_away_without_fresh(&window, heard, from_ns, PXI_WATCHDOG_MS * MS, 2 * MS)
}

/// Lets the last setpoints and datagrams of a window arrive.
async fn settle() {
    tokio::time::sleep(Duration::from_millis(200)).await;
}

/// The e-stop: neutral from the next tick, latched against `engage: false` and against a
/// reset by someone who is not an operator, released by the operator's reset.
async fn estop(h: &Harness, j: Judging) -> anyhow::Result<Vec<Check>> {
    let bus = h.bus();
    let t = now_ns();
    let latched = react_runtime::estop::engage(bus, &h.rig, "react faults", "fault suite").await?;
    let latch = latched.latch.context("engaged but no latch")?.id;
    settle().await;
    let heard = h.heard();
    let before_stop = heard.iter().filter(|s| s.t_ns >= t && s.reason != SetpointReason::Estop).count();
    // How many ticks close before the stop takes effect is the bus's delivery time.
    let mut rows = vec![j.timed(
        "e-stop: neutral from the next tick",
        before_stop <= 2 && first_after(&h.datagrams(), t, is_neutral).is_some(),
        format!("{before_stop} setpoints after the stop before the first e-stop one"),
        "≤ 2 (the ticks in flight)",
    )];
    // Forgeries: `engage: false` (what older tools sent) and a reset by a non-operator.
    let t_forged = now_ns();
    bus.publisher::<EStop>(&topics::estop(&h.rig))
        .await?
        .put(&EStop { t_ns: now_ns(), engage: false, source: "faults".into(), reason: "forged release".into() })
        .await?;
    let reset = EStopReset { t_ns: now_ns(), operator: "intruder".into(), latch_id: latch, reason: "forged".into() };
    bus.publisher::<EStopReset>(&topics::estop_reset(&h.rig)).await?.put(&reset).await?;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let status = react_runtime::estop::status(bus, &h.rig).await?;
    let moved = not_neutral_between(&h.datagrams(), t_forged, now_ns());
    rows.push(check(
        "e-stop: engage=false and a non-operator's reset refused",
        moved == 0 && status.latch.as_ref().is_some_and(|l| l.id == latch) && status.resets_refused >= 1,
        format!(
            "latched {}, {moved} non-neutral datagrams, {} resets refused",
            status.latch.is_some(),
            status.resets_refused
        ),
        "still latched, 0 moved, ≥ 1 refused",
    ));
    let t_reset = now_ns();
    react_runtime::estop::reset(bus, &h.rig, OPERATOR, latch, "fault suite done").await?;
    let back = h.steady(t_reset, 20, RECOVERY).await;
    rows.push(check(
        "e-stop: the operator's reset releases it",
        back.is_ok(),
        back.map_or_else(|e| e.to_string(), |t| format!("control back {}", ms(t.saturating_sub(t_reset)))),
        "control resumes",
    ));
    Ok(rows)
}

/// SIGKILL one node; read the way to neutral, the silences and the recovery.
async fn node_killed(h: &Harness, name: &'static str, j: Judging) -> anyhow::Result<Vec<Check>> {
    let t_start = now_ns();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (pid, t) = h.kill_node(name)?;
    let restarted = h.restarted(name, pid, RECOVERY).await;
    let back = h.steady(t, 20, RECOVERY).await;
    settle().await;
    let (dg, heard) = (h.datagrams(), h.heard());
    let end = back.as_ref().map_or_else(|_| now_ns(), |&b| b);
    let away = away_since(&dg, &heard, t_start).ns;
    let label = |what: &str| format!("{name} SIGKILL: {what}");
    let killed = Killed { t, dg: &dg, heard: &heard, end, to_neutral: first_after(&dg, t, is_neutral) };
    let mut rows = match name {
        "policy-server" => killed.policy_server_rows(j, &label),
        "sensor-bridge" => killed.sensor_bridge_rows(j, &label),
        _ => killed.actuator_bridge_rows(restarted.is_ok(), &label),
    };
    rows.push(j.timed(
        label("longest time away from neutral without a fresh command"),
        away <= AWAY_BOUND_MS * MS,
        ms(away),
        &format!("≤ {AWAY_BOUND_MS} ms (PXI watchdog {PXI_WATCHDOG_MS} ms)"),
    ));
    rows.push(check(
        label("restarted by the supervisor, control resumes"),
        restarted.is_ok() && back.is_ok(),
        match (&restarted, &back) {
            (Ok(_), Ok(b)) => format!("in control {:.1} s after the kill", (b - t) as f64 / 1e9),
            (Err(e), _) | (_, Err(e)) => e.to_string(),
        },
        &format!("within {} s", RECOVERY.as_secs()),
    ));
    Ok(rows)
}

/// What the logs say about one node's SIGKILL at `t` (until control was back at `end`).
struct Killed<'a> {
    t: u64,
    dg: &'a [Received],
    heard: &'a [Heard],
    end: u64,
    /// From the kill to the first neutral datagram.
    to_neutral: Option<u64>,
}

impl Killed<'_> {
    fn policy_server_rows(&self, j: Judging, label: &dyn Fn(&str) -> String) -> Vec<Check> {
        let ticks = ticks_stale_to_neutral(self.heard, self.t);
        vec![
            check(
                label("hold, then ramp to neutral"),
                ticks.is_some_and(|n| n <= HOLD_AND_RAMP_TICKS),
                ticks.map_or_else(
                    || "never neutral".into(),
                    |n| format!("{n} ticks from the first stale one of the run"),
                ),
                "≤ 6 ticks (hold 3, ramp 3)",
            ),
            j.timed(
                label("neutral at the PXI"),
                self.to_neutral.is_some_and(|n| n <= 75 * MS),
                ms_or_never(self.to_neutral),
                "≤ 75 ms (a tick to notice, hold 3 + ramp 3 ticks, 5 ms jitter)",
            ),
        ]
    }

    fn sensor_bridge_rows(&self, j: Judging, label: &dyn Fn(&str) -> String) -> Vec<Check> {
        let bound = SOURCE_TIMEOUT_MS + NEUTRAL_REPEAT_MS + 10;
        let silence = self.to_neutral.map(|n| longest_silence(self.dg, self.t + n, self.end));
        vec![
            j.timed(
                label("source lost, neutral at the PXI"),
                self.to_neutral.is_some_and(|n| n <= bound * MS),
                ms_or_never(self.to_neutral),
                &format!("≤ {bound} ms (source timeout {SOURCE_TIMEOUT_MS} ms, repeat {NEUTRAL_REPEAT_MS} ms)"),
            ),
            j.timed(
                label("neutral repeated while lost"),
                silence.is_some_and(|s| s <= 3 * NEUTRAL_REPEAT_MS * MS),
                silence.map_or_else(|| "never neutral".into(), |s| format!("longest silence {}", ms(s))),
                "every 10 ms (longest silence ≤ 30 ms)",
            ),
        ]
    }

    /// The bridge is the PXI's only voice: silence until the restart, then it starts at
    /// neutral before it follows commands again. (What a SIGKILLed process had sent
    /// arrives within a millisecond of the kill; the new process is seen in /proc up to a
    /// poll later than its first datagram, so the first datagram after the kill is read.)
    fn actuator_bridge_rows(&self, restarted: bool, label: &dyn Fn(&str) -> String) -> Vec<Check> {
        let first_new = self.dg.iter().find(|d| d.t_ns > self.t + 5 * MS).filter(|_| restarted);
        vec![check(
            label("the restarted bridge starts at neutral"),
            first_new.is_some_and(|d| is_neutral(d.action)),
            first_new.map_or_else(|| "no datagram after the restart".into(), |d| format!("{:?}", d.action)),
            "[0, 0] (the PXI watchdog holds neutral while it is down)",
        )]
    }
}

/// The router closed for a second and served again. The graph's nodes are peers with
/// direct links to each other (the open bus's default), so the loop runs through; every
/// node rejoins the router by itself.
async fn router_restarted(h: &mut Harness, j: Judging) -> anyhow::Result<Vec<Check>> {
    let pids: Vec<Option<i32>> = NODES.iter().map(|n| h.node_pid(n)).collect();
    let t_start = now_ns();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (t_down, t_up) = h.restart_router(Duration::from_secs(1)).await?;
    let mut rejoined = Ok(());
    for n in NODES {
        if let Err(e) = h.router()?.wait_for_node(n, RECOVERY).await {
            rejoined = Err(format!("{n}: {e}"));
            break;
        }
    }
    settle().await;
    let dg = h.datagrams();
    let silence = longest_silence(&dg, t_down, t_up);
    let moved_to_neutral = dg.iter().filter(|d| d.t_ns >= t_down && d.t_ns <= t_up && is_neutral(d.action)).count();
    let same = NODES.iter().map(|n| h.node_pid(n)).collect::<Vec<_>>() == pids;
    let away = away_since(&dg, &h.heard(), t_start).ns;
    Ok(vec![
        j.timed(
            "router restarted: the loop runs through the outage",
            silence <= 3 * NEUTRAL_REPEAT_MS * MS && moved_to_neutral == 0,
            format!("longest PXI silence {}, {moved_to_neutral} neutral datagrams", ms(silence)),
            "a command every tick (silence ≤ 30 ms, none neutral)",
        ),
        j.timed(
            "router restarted: longest time away from neutral without a fresh command",
            away <= AWAY_BOUND_MS * MS,
            ms(away),
            &format!("≤ {AWAY_BOUND_MS} ms"),
        ),
        check(
            "router restarted: every node rejoins it, none restarted",
            rejoined.is_ok() && same,
            match &rejoined {
                Ok(()) => format!("all 3 back on the router; pids {}", if same { "unchanged" } else { "CHANGED" }),
                Err(e) => e.clone(),
            },
            &format!("within {} s, same processes", RECOVERY.as_secs()),
        ),
    ])
}

/// 5 % of the PXI's observations lost on their way for 10 s (a lossy link to the rig PC):
/// every observation that arrives is answered exactly once, the lost ones leave the PXI
/// holding (no tick, no datagram), and sporadic losses never trip the source timeout
/// (that takes 5 in a row).
async fn lossy_pxi_link(h: &Harness, j: Judging) -> anyhow::Result<Vec<Check>> {
    const LOSS: f64 = 0.05;
    let (sent0, lost0) = (h.observations_sent(), h.observations_lost());
    let t_on = now_ns();
    h.set_observation_loss(LOSS);
    tokio::time::sleep(Duration::from_secs(10)).await;
    h.set_observation_loss(0.0);
    // The answer to the last observation of the window arrives within its tick.
    let t_off = now_ns() + 10 * MS;
    let (delivered, lost) = (h.observations_sent() - sent0, h.observations_lost() - lost0);
    settle().await;
    let dg = h.datagrams();
    let answers = dg.iter().filter(|d| d.t_ns >= t_on && d.t_ns < t_off).count() as i64;
    let neutral = dg.iter().filter(|d| d.t_ns >= t_on && d.t_ns < t_off && is_neutral(d.action)).count();
    let measured = format!("{lost} lost, {delivered} delivered, {answers} action datagrams, {neutral} neutral");
    Ok(vec![
        check(
            "lossy PXI link (5 %): never two answers to one observation",
            lost > 0 && answers <= delivered as i64 + 2,
            measured.clone(),
            "datagrams ≤ delivered + 2 (window edges)",
        ),
        // A host that falls behind skips to the newest frame, and one that stalls for the
        // source timeout goes to neutral: both are the machine's speed.
        j.timed(
            "lossy PXI link (5 %): every observation that arrives answered, none neutral",
            lost > 0 && answers + 2 >= delivered as i64 && neutral == 0,
            measured,
            "datagrams ≥ delivered − 2, none neutral",
        ),
    ])
}

/// The logger's disk full (a 96 KB tmpfs, filled by the frames within seconds of the
/// start): recording stops loudly, what was flushed before is readable without a hole,
/// and the loop is not the logger's.
async fn logger_disk_full(h: &Harness) -> anyhow::Result<Vec<Check>> {
    const NAME: &str = "logger disk full";
    if let Err(why) = &h.disk {
        let measured = format!("not run: cannot mount a tmpfs ({why}); needs root");
        return Ok(vec![Check { name: NAME.into(), pass: None, measured, expected: "recording stops loudly".into() }]);
    }
    let deadline = tokio::time::Instant::now() + RECOVERY;
    let stopped = loop {
        if let Some(l) = h.log().lines().find(|l| l.contains("RECORDING STOPPED")) {
            break Some(l.to_string());
        }
        if tokio::time::Instant::now() >= deadline {
            break None;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let loud = stopped.as_deref().is_some_and(|l| l.contains("No space left") || l.contains("os error 28"));
    let on = h.steady(now_ns(), 100, Duration::from_secs(10)).await;
    let (frames, bad) = match react_recording::read_run(&h.run_dir()) {
        Ok(c) => c.typed::<react_messages::SensorFrame>(&topics::sensors(&h.rig)),
        Err(_) => (Vec::new(), 0),
    };
    // Seq restarts (the sensor bridge was killed before) and PXI gaps are the data's, so
    // holes are shown, not judged (tests/logger.rs judges them on a clean stream).
    let holes = frames.windows(2).filter(|w| w[1].seq > w[0].seq + 1).count();
    Ok(vec![
        check(
            format!("{NAME}: recording stops loudly"),
            loud,
            stopped.map_or_else(
                || "no RECORDING STOPPED line".into(),
                |l| {
                    // The cause is at the end of the line (path: library: cause lost=n).
                    let n = l.chars().count();
                    l.chars().skip(n.saturating_sub(60)).collect()
                },
            ),
            "a RECORDING STOPPED line naming ENOSPC",
        ),
        check(
            format!("{NAME}: what was recorded before is readable"),
            frames.len() > 50 && bad == 0,
            format!("{} frames, {bad} undecodable ({holes} seq gaps)", frames.len()),
            "> 50 frames, none undecodable",
        ),
        check(
            format!("{NAME}: the loop runs on"),
            on.is_ok(),
            on.map_or_else(|e| e.to_string(), |_| "100 ticks in a row in control".into()),
            "in control",
        ),
    ])
}

/// SIGKILL `react up`: the nodes get the parent-death signal and stop cleanly, the
/// bridge's last word to the PXI is neutral, nothing is left running.
async fn supervisor_killed(h: &mut Harness, j: Judging) -> anyhow::Result<Vec<Check>> {
    let (t, pids) = h.kill_supervisor()?;
    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    while pids.iter().any(|&p| rig::alive(p)) && tokio::time::Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let left = pids.iter().filter(|&&p| rig::alive(p)).count();
    let gone_after = now_ns() - t;
    settle().await;
    let dg = h.datagrams();
    let last = dg.last().filter(|d| d.t_ns >= t);
    let to_neutral = first_after(&dg, t, is_neutral);
    Ok(vec![
        check(
            "supervisor SIGKILL: every node stops (parent-death signal)",
            left == 0 && pids.len() == NODES.len(),
            format!("{left} of {} running {:.1} s later", pids.len(), gone_after as f64 / 1e9),
            "0 within 10 s",
        ),
        check(
            "supervisor SIGKILL: the bridge's last datagram is neutral",
            last.is_some_and(|d| is_neutral(d.action)),
            last.map_or_else(|| "no datagram after the kill".into(), |d| format!("{:?}", d.action)),
            "[0, 0]",
        ),
        j.timed(
            "supervisor SIGKILL: neutral at the PXI",
            to_neutral.is_some_and(|n| n <= 70 * MS),
            ms_or_never(to_neutral),
            "≤ 70 ms",
        ),
    ])
}
