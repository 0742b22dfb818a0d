//! Engage, inspect and deliberately reset a rig's e-stop from any tool on the bus
//! (`react estop`, `react faults`, the monitoring page).
//!
//! Engaging needs nothing but the bus. A reset names the operator and the latch id that
//! `react estop status` shows, so it releases only the stop its operator has looked at; the
//! command then waits (bounded) until the bridge reports the latch released.

use std::time::{Duration, Instant};

use crate::Bus;
use anyhow::{bail, Context};
use react_messages::{decode, now_ns, topics, ActuatorStatus, EStop, EStopReset, RigName};

/// How long the bridge may take to answer a status query or record a reset.
const ANSWER: Duration = Duration::from_secs(3);

/// The actuator bridge's status, asking for up to 3 s.
pub async fn status(bus: &Bus, rig: &RigName) -> anyhow::Result<ActuatorStatus> {
    status_within(bus, rig, ANSWER).await
}

/// The actuator bridge's status, asking for up to `answer`.
pub async fn status_within(bus: &Bus, rig: &RigName, answer: Duration) -> anyhow::Result<ActuatorStatus> {
    let key = topics::actuator_status(rig);
    let deadline = Instant::now() + answer;
    let mut problems = Vec::new();
    // A session that has just joined may not know the bridge's queryable yet (its query
    // then ends at once without replies): ask again until the deadline.
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        for r in bus.query(&key, None, left.max(Duration::from_millis(100))).await? {
            match r.result.map(|b| decode::<ActuatorStatus>(&b).map_err(|e| e.to_string())) {
                Ok(Ok(s)) => return Ok(s),
                Ok(Err(e)) | Err(e) => problems.push(e),
            }
        }
        if Instant::now() + Duration::from_millis(200) >= deadline {
            break;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    bail!("no actuator bridge answered on {key} within {answer:?} {problems:?} (is the rig's graph running?)")
}

/// Engages and waits (bounded) until the bridge reports the latch.
pub async fn engage(bus: &Bus, rig: &RigName, source: &str, reason: &str) -> anyhow::Result<ActuatorStatus> {
    let p = bus.publisher::<EStop>(&topics::estop(rig)).await?;
    let msg = EStop { t_ns: now_ns(), engage: true, source: source.into(), reason: reason.into() };
    p.put(&msg).await.context("publishing the e-stop")?;
    let deadline = Instant::now() + ANSWER;
    loop {
        let s = status(bus, rig).await?;
        if s.latch.is_some() || Instant::now() >= deadline {
            if s.latch.is_none() {
                bail!("rig {rig}: the bridge does not report the e-stop latched {ANSWER:?} after it was sent");
            }
            return Ok(s);
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Sends the reset and waits until the bridge reports latch `latch_id` released.
pub async fn reset(bus: &Bus, rig: &RigName, operator: &str, latch_id: u64, reason: &str) -> anyhow::Result<()> {
    let before = status(bus, rig).await?;
    match &before.latch {
        None => bail!("rig {rig}: no e-stop is latched"),
        Some(l) if l.id != latch_id => {
            bail!("rig {rig}: the latched e-stop is {} (by {:?}: {:?}), not {latch_id}", l.id, l.source, l.reason)
        }
        Some(_) => {}
    }
    let p = bus.publisher::<EStopReset>(&topics::estop_reset(rig)).await?;
    let msg = EStopReset { t_ns: now_ns(), operator: operator.into(), latch_id, reason: reason.into() };
    p.put(&msg).await.context("publishing the reset")?;
    let deadline = Instant::now() + ANSWER;
    loop {
        let s = status(bus, rig).await?;
        if s.latch.as_ref().is_none_or(|l| l.id != latch_id) {
            return Ok(());
        }
        if Instant::now() >= deadline {
            bail!(
                "rig {rig}: latch {latch_id} still engaged after {ANSWER:?} ({} resets refused so far: \
                 is {operator:?} in the bridge's `operators`, and on an authenticated bus may this identity \
                 publish resets (`react access show`)? see the bridge's log)",
                s.resets_refused
            );
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// One line (or one JSON object) describing the e-stop of a status.
pub fn describe(rig: &RigName, s: &ActuatorStatus, json: bool) -> String {
    if json {
        return serde_json::json!({
            "rig": rig.as_str(), "estopped": s.estopped, "latch": s.latch,
            "latch_unsaved": s.latch_unsaved, "resets_refused": s.resets_refused,
        })
        .to_string();
    }
    match &s.latch {
        None => format!("rig {rig}: e-stop clear ({} resets refused since start)", s.resets_refused),
        Some(l) => format!(
            "rig {rig}: E-STOP LATCHED, latch {} since {} by {:?}: {:?}{}\n  reset: react estop reset --rig {rig} --operator <you> --latch {}",
            l.id,
            l.since_ns,
            l.source,
            l.reason,
            if s.latch_unsaved { " (NOT saved: a restart would forget it)" } else { "" },
            l.id
        ),
    }
}
