//! What the fault suite reads off its logs: the action datagrams the stand-in PXI received
//! (wall clock) and the setpoints the bridge published. Pure functions, unit-tested on
//! synthetic logs.

use react_messages::SetpointReason;

/// An action datagram as the PXI received it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Received {
    pub t_ns: u64,
    pub action: [f32; 2],
}

/// A setpoint as the suite heard it on the bus (stamped by the bridge).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Heard {
    pub t_ns: u64,
    pub seq: u64,
    pub reason: SetpointReason,
    pub action: [f32; 2],
}

impl Heard {
    /// Whether the setpoint came from a command for its own tick (possibly limited).
    pub fn fresh(&self) -> bool {
        self.reason.fresh()
    }
}

pub fn is_neutral(a: [f32; 2]) -> bool {
    a.iter().all(|v| v.abs() < 1e-4)
}

pub fn is_near(a: [f32; 2], b: [f32; 2]) -> bool {
    a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-4)
}

/// Nanoseconds from `from_ns` to the first datagram at or after it that satisfies `f`.
pub fn first_after(dg: &[Received], from_ns: u64, f: impl Fn([f32; 2]) -> bool) -> Option<u64> {
    dg.iter().find(|d| d.t_ns >= from_ns && f(d.action)).map(|d| d.t_ns - from_ns)
}

/// The longest interval between consecutive datagrams in `[from_ns, to_ns]` (the bounds
/// count as the ends), ns: how long the PXI went without being told anything.
pub fn longest_silence(dg: &[Received], from_ns: u64, to_ns: u64) -> u64 {
    let mut last = from_ns;
    let mut longest = 0;
    for d in dg.iter().filter(|d| d.t_ns >= from_ns && d.t_ns <= to_ns) {
        longest = longest.max(d.t_ns - last);
        last = d.t_ns;
    }
    longest.max(to_ns.saturating_sub(last))
}

/// Datagrams in `[from_ns, to_ns]` that are not neutral.
pub fn not_neutral_between(dg: &[Received], from_ns: u64, to_ns: u64) -> usize {
    dg.iter().filter(|d| d.t_ns >= from_ns && d.t_ns <= to_ns && !is_neutral(d.action)).count()
}

/// The envelope's hold and ramp, in ticks: the first stale neutral setpoint stamped at or
/// after `from_ns` and the unbroken run of stale ones that led to it, both ends counted
/// (ticks the tap missed inside the run count too, from the seq). A stale tick before a
/// fresh one (a late command on a loaded machine) belongs to no run.
pub fn ticks_stale_to_neutral(heard: &[Heard], from_ns: u64) -> Option<u64> {
    let stale = |h: &Heard| h.reason == SetpointReason::Stale;
    let end = heard.iter().position(|h| h.t_ns >= from_ns && stale(h) && is_neutral(h.action))?;
    let start = heard[..end].iter().rposition(|h| !stale(h)).map_or(0, |i| i + 1);
    Some(heard[end].seq - heard[start].seq + 1)
}

/// The worst time a flap was away from neutral without a fresh command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Away {
    /// How long, ns (0 when no flap was ever away).
    pub ns: u64,
    /// When that hold ended (the next datagram or the PXI watchdog), wall clock ns.
    pub end_ns: u64,
}

/// The longest time a flap was away from neutral without a fresh command.
///
/// The PXI holds each datagram's action until the next datagram or until its watchdog
/// (`watchdog_ns` without a datagram: neutral), whichever comes first. For every held
/// action that is not neutral, the time from the newest fresh setpoint stamped before
/// it (`tolerance_ns` allows for the stamp being taken just after the send) to the end
/// of the hold. A non-neutral action before any fresh setpoint counts from `start_ns`.
pub fn longest_away_without_fresh(
    dg: &[Received],
    heard: &[Heard],
    start_ns: u64,
    watchdog_ns: u64,
    tolerance_ns: u64,
) -> Away {
    let mut fresh: Vec<u64> = heard.iter().filter(|h| h.fresh()).map(|h| h.t_ns).collect();
    fresh.sort_unstable();
    let mut worst = Away::default();
    for (i, d) in dg.iter().enumerate() {
        if is_neutral(d.action) {
            continue;
        }
        let held_until = dg.get(i + 1).map_or(d.t_ns + watchdog_ns, |n| n.t_ns.min(d.t_ns + watchdog_ns));
        let newest = match fresh.partition_point(|&t| t <= d.t_ns + tolerance_ns) {
            0 => start_ns,
            k => fresh[k - 1],
        };
        let ns = held_until.saturating_sub(newest);
        if ns > worst.ns {
            worst = Away { ns, end_ns: held_until };
        }
    }
    worst
}

/// Setpoints the bridge published in `[from_ns, to_ns]` that the suite's tap did not hear,
/// from the gaps in their sequence numbers (a restarted sensor bridge starts its sequence
/// again: a step down is not a gap). Many missed means a long "away" may be the tap's
/// deafness, not the bridge's.
pub fn setpoints_missed(heard: &[Heard], from_ns: u64, to_ns: u64) -> u64 {
    let seqs: Vec<u64> = heard.iter().filter(|h| h.t_ns >= from_ns && h.t_ns <= to_ns).map(|h| h.seq).collect();
    seqs.windows(2).map(|w| w[1].saturating_sub(w[0]).saturating_sub(1)).sum()
}

/// One line of the trace around a hold: a datagram the PXI received, a setpoint the tap
/// heard, or a kill, with its time relative to the hold's end.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TraceEvent {
    pub t_ms: f64,
    pub event: &'static str,
    /// Setpoints: their seq; kills: none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seq: Option<u64>,
    /// Setpoints: the envelope's reason.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<SetpointReason>,
    /// Datagrams and setpoints: the action; kills: none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub action: Option<[f32; 2]>,
    /// Kills: which node.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub node: Option<String>,
}

/// Everything within `margin_ns` of a hold, in time order (a tie: kills, then setpoints,
/// then datagrams), so an outlier of the soak is read rather than inferred.
pub fn trace_around(
    away: Away,
    margin_ns: u64,
    dg: &[Received],
    heard: &[Heard],
    kills: &[(u64, &str)],
) -> Vec<TraceEvent> {
    let (from, to) = (away.end_ns.saturating_sub(away.ns + margin_ns), away.end_ns + margin_ns);
    let rel = |t: u64| (t as f64 - away.end_ns as f64) / 1e6;
    let inside = |t: u64| t >= from && t <= to;
    let mut events: Vec<(u64, u8, TraceEvent)> = Vec::new();
    let base = |t, event| TraceEvent { t_ms: rel(t), event, seq: None, reason: None, action: None, node: None };
    for &(t, node) in kills.iter().filter(|(t, _)| inside(*t)) {
        events.push((t, 0, TraceEvent { node: Some(node.to_string()), ..base(t, "kill") }));
    }
    for h in heard.iter().filter(|h| inside(h.t_ns)) {
        let e =
            TraceEvent { seq: Some(h.seq), reason: Some(h.reason), action: Some(h.action), ..base(h.t_ns, "setpoint") };
        events.push((h.t_ns, 1, e));
    }
    for d in dg.iter().filter(|d| inside(d.t_ns)) {
        events.push((d.t_ns, 2, TraceEvent { action: Some(d.action), ..base(d.t_ns, "datagram") }));
    }
    events.sort_by_key(|(t, order, _)| (*t, *order));
    events.into_iter().map(|(_, _, e)| e).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;
    const HOLD: [f32; 2] = [0.8, -0.8];

    fn dg(ms: &[(u64, [f32; 2])]) -> Vec<Received> {
        ms.iter().map(|&(t, action)| Received { t_ns: t * MS, action }).collect()
    }

    fn heard(ms: &[(u64, u64, SetpointReason, [f32; 2])]) -> Vec<Heard> {
        ms.iter().map(|&(t, seq, reason, action)| Heard { t_ns: t * MS, seq, reason, action }).collect()
    }

    fn away(d: &[Received], h: &[Heard], start: u64, watchdog: u64, tolerance: u64) -> u64 {
        longest_away_without_fresh(d, h, start, watchdog, tolerance).ns
    }

    #[test]
    fn the_time_away_from_neutral_counts_from_the_last_fresh_command_to_the_end_of_the_hold() {
        use SetpointReason::*;
        // Fresh at 0, 10, 20; then held (stale) at 30, 40, ramped to neutral at 50.
        let d = dg(&[(0, HOLD), (10, HOLD), (20, HOLD), (30, HOLD), (40, [0.4, -0.4]), (50, [0.0; 2])]);
        let h = heard(&[(0, 0, Ok, HOLD), (10, 1, Ok, HOLD), (20, 2, Ok, HOLD), (30, 3, Stale, HOLD)]);
        // The [0.4, -0.4] of 40 ms is held until 50 ms: 30 ms after the fresh one of 20.
        assert_eq!(away(&d, &h, 0, 50 * MS, MS), 30 * MS);
        // A bridge that dies after 40 ms: the PXI holds its last action for the watchdog.
        assert_eq!(away(&d[..5], &h, 0, 50 * MS, MS), 70 * MS);
        // A silence longer than the watchdog: the PXI is at neutral after 50 ms of it.
        let d = dg(&[(0, HOLD), (200, HOLD)]);
        let h = heard(&[(0, 0, Ok, HOLD), (200, 20, Ok, HOLD)]);
        assert_eq!(away(&d, &h, 0, 50 * MS, MS), 50 * MS);
        // Neutral datagrams never count; limited commands are fresh.
        let d = dg(&[(0, [0.0; 2]), (100, HOLD)]);
        let h = heard(&[(100, 7, Slew, HOLD)]);
        assert_eq!(away(&d, &h, 0, 50 * MS, MS), 50 * MS);
        // No fresh setpoint at all: from the start.
        assert_eq!(away(&d, &[], 0, 50 * MS, MS), 150 * MS);
        // The worst hold is named by its end.
        assert_eq!(longest_away_without_fresh(&d, &h, 0, 50 * MS, MS), Away { ns: 50 * MS, end_ns: 150 * MS });
    }

    #[test]
    fn the_trace_around_a_hold_is_the_window_in_time_order() {
        use SetpointReason::*;
        let d = dg(&[(0, HOLD), (100, HOLD), (250, HOLD), (400, [0.0; 2])]);
        let h = heard(&[(90, 9, Ok, HOLD), (100, 10, Stale, HOLD), (260, 11, Ok, HOLD), (500, 12, Ok, HOLD)]);
        let kills = [(100 * MS, "policy-server"), (900 * MS, "sensor-bridge")];
        // The hold: 150 ms ending at 250 ms; 50 ms either side is 50..300 ms.
        let away = Away { ns: 150 * MS, end_ns: 250 * MS };
        let trace = trace_around(away, 50 * MS, &d, &h, &kills);
        let said: Vec<(f64, &str)> = trace.iter().map(|e| (e.t_ms, e.event)).collect();
        assert_eq!(
            said,
            [
                (-160.0, "setpoint"),
                (-150.0, "kill"),
                (-150.0, "setpoint"),
                (-150.0, "datagram"),
                (0.0, "datagram"),
                (10.0, "setpoint")
            ]
        );
        assert_eq!(trace[1].node.as_deref(), Some("policy-server"));
        assert_eq!((trace[2].seq, trace[2].reason), (Some(10), Some(Stale)));
        assert_eq!(trace[3].action, Some(HOLD));
    }

    #[test]
    fn missed_setpoints_are_read_off_sequence_gaps_and_a_restart_is_not_a_gap() {
        use SetpointReason::*;
        let h =
            heard(&[(0, 10, Ok, HOLD), (10, 11, Ok, HOLD), (40, 14, Ok, HOLD), (50, 2, Ok, HOLD), (60, 3, Ok, HOLD)]);
        assert_eq!(setpoints_missed(&h, 0, 100 * MS), 2);
        assert_eq!(setpoints_missed(&h, 45 * MS, 100 * MS), 0);
        assert_eq!(setpoints_missed(&h, 0, 10 * MS), 0);
    }

    #[test]
    fn the_envelope_is_read_in_ticks_and_silences_in_time() {
        use SetpointReason::*;
        let h = heard(&[
            (0, 10, Ok, HOLD),
            (10, 11, Stale, HOLD),
            (20, 12, Stale, HOLD),
            (30, 13, Stale, [0.5, -0.5]),
            (40, 14, Stale, [0.0; 2]),
        ]);
        assert_eq!(ticks_stale_to_neutral(&h, 0), Some(4));
        assert_eq!(ticks_stale_to_neutral(&h[..4], 0), None);
        // A stale tick, then a fresh one, then the fault: the run starts after the fresh one.
        let late_then_fault = heard(&[
            (0, 9, Stale, HOLD),
            (10, 10, Ok, HOLD),
            (20, 11, Stale, HOLD),
            (30, 13, Stale, [0.5, -0.5]),
            (40, 14, Stale, [0.0; 2]),
        ]);
        assert_eq!(ticks_stale_to_neutral(&late_then_fault, 0), Some(4), "seq 12 unheard but counted");
        let d = dg(&[(0, HOLD), (10, HOLD), (90, [0.0; 2]), (100, [0.0; 2])]);
        assert_eq!(longest_silence(&d, 0, 100 * MS), 80 * MS);
        assert_eq!(longest_silence(&d, 0, 200 * MS), 100 * MS);
        assert_eq!(first_after(&d, 5 * MS, is_neutral), Some(85 * MS));
        assert_eq!(not_neutral_between(&d, 0, 100 * MS), 2);
    }
}
