//! `react play`: a recording published back onto the bus with its original timing, so a
//! tunnel run re-drives a policy server, a monitor or a new controller.
//!
//! Messages go out in the order the logger received them, each at its receive time
//! relative to the first one played (divided by `--rate`), on absolute deadlines so the
//! pace does not drift. Payloads are the recorded bytes, unchanged. Messages that make the
//! graph act (flap commands and setpoints, mode switches, e-stops and their resets, PIV
//! triggers and commands, policy releases) are left out unless `--allow-actuation` is
//! given: replaying a run next to a live rig must not move its flaps or fire its lasers.
//!
//! `--lockstep` paces the playback by the graph instead: each sensor frame goes out, then
//! the player waits for the command answering it (its rig's `cmd`, the same seq) before
//! anything after it, so a slow controller sees every frame and a fast one gets them as
//! fast as it answers. A frame nobody answers within the timeout is counted and the
//! playback goes on.

use std::collections::BTreeMap;
use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

use anyhow::{bail, Context};
use react_messages::topics::{self, key_matches, MessageKind, RigName};
use react_messages::{FlapCommand, SensorFrame};
use react_recording::Contents;
use react_runtime::{Bus, Shutdown};
use serde_json::json;
use tokio::time::Instant;

/// `FROM=TO`: keys starting with the chunks `FROM` are published under `TO` instead
/// (`react/t2=react/sim1` plays rig t2's run as rig sim1).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Remap {
    from: String,
    to: String,
}

impl FromStr for Remap {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let (from, to) = s.split_once('=').ok_or_else(|| format!("{s:?}: expected FROM=TO"))?;
        let (from, to) = (from.trim_end_matches('/'), to.trim_end_matches('/'));
        for (what, v) in [("FROM", from), ("TO", to)] {
            if v.is_empty() || v.contains(['*', '$', '?', '#']) {
                return Err(format!("{s:?}: {what} must be a key prefix without wildcards"));
            }
        }
        Ok(Self { from: from.to_string(), to: to.to_string() })
    }
}

impl Remap {
    /// `key` under the new prefix, when `FROM` is a whole-chunk prefix of it.
    fn apply(&self, key: &str) -> Option<String> {
        let rest = key.strip_prefix(&self.from)?;
        (rest.is_empty() || rest.starts_with('/')).then(|| format!("{}{rest}", self.to))
    }
}

/// What to play and how to choose it.
#[derive(Debug, Clone, Default)]
pub struct Selection {
    /// Keys to play (key expressions); empty: every key.
    pub topics: Vec<String>,
    /// Keys to leave out (key expressions), after `topics`.
    pub exclude: Vec<String>,
    pub remaps: Vec<Remap>,
    /// Skip the first seconds of the recording.
    pub start_s: f64,
    pub allow_actuation: bool,
}

/// One message to publish, `offset_ns` after the first.
#[derive(Debug, Clone, PartialEq)]
pub struct Item {
    pub offset_ns: u64,
    pub key: String,
    pub payload: Vec<u8>,
}

/// The messages to publish in order, and what was left out and why.
#[derive(Debug, Clone, Default)]
pub struct Schedule {
    pub items: Vec<Item>,
    /// Counts per reason ("before --start", "not in --topics", "--exclude", "acts (…)").
    pub left_out: BTreeMap<String, u64>,
}

/// Chooses and orders the recording's messages.
pub fn schedule(c: &Contents, sel: &Selection) -> Schedule {
    let mut msgs: Vec<_> = c.messages.iter().collect();
    msgs.sort_by_key(|m| m.log_time);
    let first = msgs.first().map_or(0, |m| m.log_time);
    let from = first.saturating_add((sel.start_s * 1e9) as u64);
    let mut s = Schedule::default();
    let mut t0 = None;
    for m in msgs {
        let why = if m.log_time < from {
            Some("before --start".to_string())
        } else if !sel.topics.is_empty() && !sel.topics.iter().any(|e| key_matches(e, &m.topic)) {
            Some("not in --topics".to_string())
        } else if sel.exclude.iter().any(|e| key_matches(e, &m.topic)) {
            Some("--exclude".to_string())
        } else {
            acting(&m.topic).filter(|_| !sel.allow_actuation).map(|k| format!("acts ({k}; --allow-actuation)"))
        };
        if let Some(why) = why {
            *s.left_out.entry(why).or_default() += 1;
            continue;
        }
        let t0 = *t0.get_or_insert(m.log_time);
        let key = sel.remaps.iter().find_map(|r| r.apply(&m.topic)).unwrap_or_else(|| m.topic.to_string());
        s.items.push(Item { offset_ns: m.log_time - t0, key, payload: m.data.clone() });
    }
    s
}

/// The type name of a key's messages when they make the graph act.
fn acting(key: &str) -> Option<&'static str> {
    use MessageKind::*;
    let kind = MessageKind::of_key(key)?;
    matches!(
        kind,
        FlapCommand | FlapSetpoint | ControlMode | EStop | EStopReset | PivTrigger | PivCommand | PolicyRelease
    )
    .then(|| kind.name())
}

/// How a playback is paced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pace {
    /// Each message at its recorded time divided by `rate`.
    Recorded { rate: f64 },
    /// Each sensor frame waits, at most `timeout`, for the command answering it.
    Lockstep { timeout: Duration },
}

/// What a playback did.
#[derive(Debug, Clone, Default)]
pub struct PlayReport {
    pub published: BTreeMap<String, u64>,
    pub passes: u64,
    /// The latest any message went out after its deadline, ms (a slow bus or host).
    pub max_late_ms: f64,
    /// Lockstep: frames answered by a command with their seq, frames that were not
    /// within the timeout, and frames whose payload did not decode (not waited for).
    pub answered: u64,
    pub unanswered: u64,
    pub undecodable: u64,
    pub stopped: bool,
}

/// The commands a lockstep playback waits for.
struct Answers(react_runtime::Subscriber<FlapCommand>);

impl Answers {
    /// Waits until `rig` answers frame `seq` (older answers are passed over); false when
    /// `timeout` passes first.
    async fn wait(&mut self, rig: &RigName, seq: u64, timeout: Duration) -> bool {
        let want = topics::cmd(rig);
        let answered = async {
            while let Some(c) = self.0.recv().await {
                if c.key == want && c.msg.seq == seq {
                    return true;
                }
            }
            false
        };
        tokio::time::timeout(timeout, answered).await.unwrap_or(false)
    }
}

/// Publishes `s` paced by `pace`, `passes` times (0: until shutdown).
pub async fn play(bus: &Bus, s: &Schedule, pace: Pace, passes: u64, shutdown: &Shutdown) -> anyhow::Result<PlayReport> {
    let mut report = PlayReport::default();
    let mut answers = match pace {
        Pace::Lockstep { .. } => Some(Answers(bus.subscribe(&topics::cmd(&RigName::every())).await?)),
        Pace::Recorded { .. } => None,
    };
    let span = s.items.last().map_or(0, |i| i.offset_ns);
    // The next pass starts one mean interval after the last message of this one.
    let gap = if s.items.len() > 1 { span / (s.items.len() as u64 - 1) } else { 10_000_000 };
    let start = Instant::now();
    let mut pass_start_ns = 0u64;
    while passes == 0 || report.passes < passes {
        for item in &s.items {
            if let Pace::Recorded { rate } = pace {
                let deadline = start + Duration::from_nanos(((pass_start_ns + item.offset_ns) as f64 / rate) as u64);
                if !sleep_or_stop(deadline, shutdown).await {
                    report.stopped = true;
                    return Ok(report);
                }
                let late = Instant::now().saturating_duration_since(deadline).as_secs_f64() * 1e3;
                report.max_late_ms = report.max_late_ms.max(late);
            }
            bus.put_raw(&item.key, item.payload.clone())
                .await
                .with_context(|| format!("publishing on {}", item.key))?;
            *report.published.entry(item.key.clone()).or_default() += 1;
            if let (Some(answers), Pace::Lockstep { timeout }) = (answers.as_mut(), pace) {
                if !await_answer(answers, item, timeout, shutdown, &mut report).await {
                    report.stopped = true;
                    return Ok(report);
                }
            }
        }
        report.passes += 1;
        pass_start_ns += span + gap;
    }
    Ok(report)
}

/// Sleeps until `deadline`; false when shutdown comes first.
async fn sleep_or_stop(deadline: Instant, shutdown: &Shutdown) -> bool {
    tokio::select! {
        _ = tokio::time::sleep_until(deadline) => true,
        _ = shutdown.wait() => false,
    }
}

/// Lockstep: after a sensor frame, waits for its answer and counts the outcome; false
/// when shutdown comes first. Other messages go on at once.
async fn await_answer(
    answers: &mut Answers,
    item: &Item,
    timeout: Duration,
    shutdown: &Shutdown,
    report: &mut PlayReport,
) -> bool {
    if MessageKind::of_key(&item.key) != Some(MessageKind::SensorFrame) {
        return true;
    }
    let (Some(rig), Ok(frame)) = (topics::rig_of_key(&item.key), react_messages::decode::<SensorFrame>(&item.payload))
    else {
        report.undecodable += 1;
        return true;
    };
    tokio::select! {
        answered = answers.wait(&rig, frame.seq, timeout) => {
            if answered { report.answered += 1 } else { report.unanswered += 1 }
            true
        }
        _ = shutdown.wait() => false,
    }
}

/// Options of `react play`, validated.
#[derive(Debug, Clone)]
pub struct PlayOptions {
    pub pace: Pace,
    pub repeat: bool,
    pub json: bool,
    pub selection: Selection,
}

/// Reads the run and chooses what to play; every option is checked here, before the bus.
pub fn prepare(recording: &Path, opts: &PlayOptions) -> anyhow::Result<Schedule> {
    match opts.pace {
        Pace::Recorded { rate } if !(rate.is_finite() && rate > 0.0) => {
            bail!("--rate must be a positive number (1 = as recorded), got {rate}")
        }
        Pace::Lockstep { timeout } if timeout.is_zero() => bail!("--lockstep-timeout-ms must be at least 1"),
        _ => {}
    }
    if !(opts.selection.start_s.is_finite() && opts.selection.start_s >= 0.0) {
        bail!("--start must be a non-negative number of seconds, got {}", opts.selection.start_s);
    }
    let c = react_recording::read_run(recording)?;
    for w in &c.warnings {
        eprintln!("warning: {w}");
    }
    let s = schedule(&c, &opts.selection);
    if s.items.is_empty() {
        bail!("nothing to play in {} (left out: {:?})", recording.display(), s.left_out);
    }
    if matches!(opts.pace, Pace::Lockstep { .. }) {
        check_lockstep(&s)?;
    }
    Ok(s)
}

/// A lockstep playback needs frames to wait on, and must not play recorded commands: the
/// player would hear its own and take them for the graph's answers.
fn check_lockstep(s: &Schedule) -> anyhow::Result<()> {
    let kinds: Vec<Option<MessageKind>> = s.items.iter().map(|i| MessageKind::of_key(&i.key)).collect();
    if !kinds.contains(&Some(MessageKind::SensorFrame)) {
        bail!("--lockstep waits on sensor frames, and none is selected to play");
    }
    if kinds.contains(&Some(MessageKind::FlapCommand)) {
        bail!("--lockstep waits for the graph's commands: leave the recorded ones out (--exclude 'react/*/cmd')");
    }
    Ok(())
}

/// `react play` once the bus is open: publishes `s`, prints what it did.
pub async fn run(bus: &Bus, s: &Schedule, opts: &PlayOptions, shutdown: &Shutdown) -> anyhow::Result<()> {
    let recorded_s = s.items.last().map_or(0, |i| i.offset_ns) as f64 / 1e9;
    let pace = match opts.pace {
        Pace::Recorded { rate } => format!("{:.1} s at {rate}x", recorded_s / rate),
        Pace::Lockstep { timeout } => {
            format!("{recorded_s:.1} s recorded, in lockstep with the commands, {} ms timeout", timeout.as_millis())
        }
    };
    eprintln!(
        "playing {} messages on {} keys ({pace}{}); left out: {:?}",
        s.items.len(),
        s.items.iter().map(|i| &i.key).collect::<std::collections::BTreeSet<_>>().len(),
        if opts.repeat { ", looping" } else { "" },
        s.left_out
    );
    let r = play(bus, s, opts.pace, if opts.repeat { 0 } else { 1 }, shutdown).await?;
    let total: u64 = r.published.values().sum();
    if opts.json {
        let mut v = json!({"published": r.published, "total": total, "passes": r.passes, "max_late_ms": r.max_late_ms,
                       "stopped": r.stopped, "left_out": s.left_out});
        if matches!(opts.pace, Pace::Lockstep { .. }) {
            v["lockstep"] = json!({"answered": r.answered, "unanswered": r.unanswered, "undecodable": r.undecodable});
        }
        println!("{v}");
    } else {
        let lockstep = match opts.pace {
            Pace::Lockstep { .. } => format!(
                "; {} frames answered, {} not within the timeout, {} undecodable",
                r.answered, r.unanswered, r.undecodable
            ),
            Pace::Recorded { .. } => format!("; latest {:.1} ms behind its time", r.max_late_ms),
        };
        println!(
            "published {total} messages in {} pass(es){}{lockstep}",
            r.passes,
            if r.stopped { " (stopped)" } else { "" }
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use react_recording::RecordedMessage;
    use std::sync::Arc;

    fn msg(topic: &str, log_ms: u64) -> RecordedMessage {
        RecordedMessage {
            topic: Arc::from(topic),
            type_name: Arc::from("x"),
            encoding: Arc::from("msgpack"),
            log_time: 1_000_000_000 + log_ms * 1_000_000,
            publish_time: 0,
            sequence: 0,
            data: log_ms.to_le_bytes().to_vec(),
        }
    }

    fn contents() -> Contents {
        // Out of receive order across segments, as a run folder can be.
        let messages = vec![
            msg("react/t2/sensors", 20),
            msg("react/t2/sensors", 0),
            msg("react/t2/cmd", 5),
            msg("react/t2/sensors", 10),
            msg("react/stats/logger", 15),
            msg("react/t2/estop", 30),
        ];
        Contents { messages, ..Contents::default() }
    }

    #[test]
    fn messages_play_in_receive_order_and_acting_ones_only_when_allowed() {
        let s = schedule(&contents(), &Selection::default());
        let got: Vec<(u64, &str)> = s.items.iter().map(|i| (i.offset_ns / 1_000_000, i.key.as_str())).collect();
        assert_eq!(
            got,
            [(0, "react/t2/sensors"), (10, "react/t2/sensors"), (15, "react/stats/logger"), (20, "react/t2/sensors")]
        );
        assert_eq!(s.left_out.get("acts (FlapCommand; --allow-actuation)"), Some(&1));
        assert_eq!(s.left_out.get("acts (EStop; --allow-actuation)"), Some(&1));
        let all = schedule(&contents(), &Selection { allow_actuation: true, ..Selection::default() });
        assert_eq!(all.items.len(), 6);
    }

    #[test]
    fn topics_exclude_start_and_remap_choose_and_rename() {
        let sel = Selection {
            topics: vec!["react/t2/**".into()],
            exclude: vec!["react/*/cmd".into()],
            remaps: vec!["react/t2=react/sim1".parse().unwrap()],
            start_s: 0.003,
            allow_actuation: true,
        };
        let s = schedule(&contents(), &sel);
        let got: Vec<(u64, &str)> = s.items.iter().map(|i| (i.offset_ns / 1_000_000, i.key.as_str())).collect();
        // Offsets count from the first message played (10 ms into the recording).
        assert_eq!(got, [(0, "react/sim1/sensors"), (10, "react/sim1/sensors"), (20, "react/sim1/estop")]);
        assert_eq!(s.left_out.get("before --start"), Some(&1));
        assert_eq!(s.left_out.get("not in --topics"), Some(&1));
        assert_eq!(s.left_out.get("--exclude"), Some(&1));
        assert_eq!(s.items[0].payload, 10u64.to_le_bytes());
    }

    #[test]
    fn a_remap_is_a_whole_chunk_prefix_and_bad_ones_are_named() {
        let r: Remap = "react/t2=react/sim1".parse().unwrap();
        assert_eq!(r.apply("react/t2/sensors").as_deref(), Some("react/sim1/sensors"));
        assert_eq!(r.apply("react/t20/sensors"), None);
        for bad in ["react/t2", "=react/x", "react/*=react/x", "react/t2="] {
            assert!(bad.parse::<Remap>().is_err(), "{bad}");
        }
    }
}
