//! The soak: random SIGKILLs of the loop's three nodes for a while, judged on the longest
//! time the PXI saw anything but a fresh or neutral command; its worst hold written as a
//! trace with what surrounded it.

use std::time::Duration;

use anyhow::Context;
use rand::{Rng, SeedableRng};
use react_messages::now_ns;

use super::measure::*;
use super::rig::{Harness, NODES};
use super::{away_since, ms, settle, FaultsOptions, AWAY_BOUND_MS, MS, RECOVERY};
use crate::checks::{check, Check, Judging};

/// Random SIGKILLs of the three nodes (one every 2–6 s, seeded) for `seconds`.
pub(super) async fn soak(h: &Harness, opts: &FaultsOptions, j: Judging) -> anyhow::Result<Vec<Check>> {
    let seconds = opts.soak_seconds;
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(opts.seed);
    let (t0, sent0, dg0) = (now_ns(), h.observations_sent(), h.datagrams().len());
    let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(seconds);
    let mut kills = [0u32; 3];
    let mut log: Vec<(u64, &str)> = Vec::new();
    while tokio::time::Instant::now() < deadline {
        tokio::time::sleep(Duration::from_secs_f64(rng.gen_range(2.0..6.0))).await;
        let i = rng.gen_range(0..NODES.len());
        // A node still starting up from its last kill is left alone this time.
        if let Ok((pid, t)) = h.kill_node(NODES[i]) {
            kills[i] += 1;
            log.push((t, NODES[i]));
            h.restarted(NODES[i], pid, RECOVERY).await?;
        }
    }
    let back = h.steady(now_ns(), 20, RECOVERY).await;
    settle().await;
    let (dg, heard) = (h.datagrams(), h.heard());
    let away = away_since(&dg, &heard, t0);
    if let Some(path) = &opts.trace {
        write_trace(path, &trace_around(away, TRACE_MARGIN_MS * MS, &dg, &heard, &log))?;
    }
    let ticks = h.observations_sent() - sent0;
    let summary = format!(
        "{:.0} s, {} kills (sensor bridge {}, policy server {}, actuator bridge {}); {ticks} ticks, {} datagrams",
        seconds,
        kills.iter().sum::<u32>(),
        kills[0],
        kills[1],
        kills[2],
        dg.len() - dg0
    );
    Ok(vec![
        check(
            "soak: control resumes after every kill",
            back.is_ok(),
            match &back {
                Ok(_) => summary,
                Err(e) => format!("{summary}; {e}"),
            },
            "in control at the end",
        ),
        j.timed(
            "soak: longest time away from neutral without a fresh command",
            away.ns <= AWAY_BOUND_MS * MS,
            worst_away(away, t0, &log, &heard),
            &format!("≤ {AWAY_BOUND_MS} ms"),
        ),
    ])
}

/// How far either side of the soak's worst hold its trace reaches.
const TRACE_MARGIN_MS: u64 = 200;

fn write_trace(path: &std::path::Path, events: &[TraceEvent]) -> anyhow::Result<()> {
    let mut text = String::new();
    for e in events {
        text.push_str(&serde_json::to_string(e)?);
        text.push('\n');
    }
    std::fs::write(path, text).with_context(|| format!("writing the soak's trace to {}", path.display()))
}

/// The soak's worst hold with what surrounded it: when, the kill before it, and whether
/// the tap heard the bridge then (missed setpoints make the figure an upper bound).
fn worst_away(away: Away, t0: u64, kills: &[(u64, &str)], heard: &[Heard]) -> String {
    if away.ns == 0 {
        return ms(0);
    }
    let start = away.end_ns.saturating_sub(away.ns);
    let kill = kills.iter().rev().find(|(t, _)| *t <= away.end_ns).map_or_else(
        || "before any kill".to_string(),
        |(t, node)| format!("{} after the {node} SIGKILL", ms(away.end_ns - t)),
    );
    let missed = setpoints_missed(heard, start.saturating_sub(100 * MS), away.end_ns + 100 * MS);
    format!(
        "{}, ending {:.1} s into the soak, {kill}; the tap missed {missed} setpoints around it",
        ms(away.ns),
        away.end_ns.saturating_sub(t0) as f64 / 1e9
    )
}

#[cfg(test)]
mod tests {
    use react_messages::SetpointReason;

    use super::*;

    #[test]
    fn the_soak_names_its_worst_hold_by_time_the_kill_before_it_and_the_taps_misses() {
        let sp = |t_ms: u64, seq| Heard { t_ns: t_ms * MS, seq, reason: SetpointReason::Ok, action: [0.8, -0.8] };
        let heard = [sp(4_900, 490), sp(4_910, 491), sp(4_960, 496), sp(5_200, 510)];
        let kills = [(1_000 * MS, "sensor-bridge"), (5_000 * MS, "policy-server"), (9_000 * MS, "actuator-bridge")];
        let away = Away { ns: 70 * MS, end_ns: 5_060 * MS };
        let said = worst_away(away, 0, &kills, &heard);
        assert_eq!(
            said,
            "70.0 ms, ending 5.1 s into the soak, 60.0 ms after the policy-server SIGKILL; \
             the tap missed 4 setpoints around it"
        );
        assert_eq!(worst_away(Away::default(), 0, &kills, &heard), "0.0 ms");
    }
}
