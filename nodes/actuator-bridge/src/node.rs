//! The actuator-bridge node: one setpoint per rig tick, through the envelope, to the backend.

use std::time::{Duration, Instant};

use react_messages::{
    now_ns, topics, ActuatorStatus, EStop, FlapCommand, FlapSetpoint, RigName, SensorFrame, SetpointReason,
};
use react_runtime::{Bus, FieldError, NodeConfig, Publisher, RateLimited, Shutdown, StatsRecorder};
use serde::{Deserialize, Serialize};
use tracing::{error, info, warn};

use crate::backend::{Backend, BackendKind, PxiOutput};
use crate::envelope::{Decision, Envelope, EnvelopeConfig, TickInput};
use crate::ticks::{Closed, Refused, TickMatcher};

/// The node's configuration (TOML). Every field has a default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BridgeConfig {
    /// Rig name in the topic keys.
    pub rig: String,
    /// `bus` (simulated tunnel) or `pxi-udp` (the lab's PXI).
    pub backend: BackendKind,
    /// How long after a frame arrives its command may still be applied, ms. In real time it
    /// must leave the actuator path time before the next 10 ms tick; in lockstep it only
    /// bounds how long a silent controller can stall the simulator.
    pub deadline_ms: u64,
    /// No frame for this long: the source or the bus is gone, go to neutral now, ms.
    pub source_timeout_ms: u64,
    pub envelope: EnvelopeConfig,
    /// Used by the `pxi-udp` backend.
    pub pxi: PxiOutput,
}

impl Default for BridgeConfig {
    fn default() -> Self {
        Self {
            rig: "sim0".into(),
            backend: BackendKind::Bus,
            deadline_ms: 8,
            source_timeout_ms: 50,
            envelope: EnvelopeConfig::default(),
            pxi: PxiOutput::default(),
        }
    }
}

impl NodeConfig for BridgeConfig {
    fn validate(&self) -> Result<(), FieldError> {
        RigName::new(self.rig.clone()).map_err(|e| FieldError::new("rig", e.to_string()))?;
        if !(1..=60_000).contains(&self.deadline_ms) {
            return Err(FieldError::new("deadline_ms", format!("expected 1 to 60000, got {}", self.deadline_ms)));
        }
        if self.source_timeout_ms < 10 || self.source_timeout_ms > 600_000 {
            return Err(FieldError::new(
                "source_timeout_ms",
                format!("expected 10 to 600000, got {}", self.source_timeout_ms),
            ));
        }
        self.envelope.validate().map_err(|e| FieldError::new(format!("envelope.{}", e.field), e.problem))?;
        if self.backend == BackendKind::PxiUdp {
            self.pxi.validate()?;
        }
        Ok(())
    }
}

/// Runs the bridge until shutdown. On the way out (and whenever the source goes quiet)
/// the backend is driven to neutral.
pub async fn run(config: BridgeConfig, bus: Bus, shutdown: Shutdown) -> anyhow::Result<()> {
    let rig = RigName::new(config.rig.clone())?;
    let backend = Backend::open(config.backend, &config.pxi)?;
    let mut frames = bus.subscribe::<SensorFrame>(&topics::sensors(&rig)).await?;
    let mut commands = bus.subscribe::<FlapCommand>(&topics::cmd(&rig)).await?;
    let mut estops = bus.subscribe::<EStop>(&topics::estop(&rig)).await?;
    let setpoints = bus.publisher::<FlapSetpoint>(&topics::setpoint(&rig)).await?;
    let mut status_queries = bus.queryable(&topics::actuator_status(&rig)).await?;
    let envelope = Envelope::new(config.envelope.clone());
    info!(
        rig = %rig,
        backend = %backend.describe(),
        deadline_ms = config.deadline_ms,
        ticks_to_neutral = envelope.config().ticks_to_neutral(),
        "actuator bridge ready"
    );
    let mut bridge = Bridge {
        envelope,
        backend,
        setpoints,
        matcher: TickMatcher::new(Duration::from_millis(config.deadline_ms)),
        stats: bus.stats().clone(),
        log: RateLimited::per_second(),
        source_lost: true,
        writes: 0,
        write_errors: 0,
    };
    // Whatever the flaps did before this process started, they start at neutral.
    bridge.drive_neutral("start-up");
    let source_timeout = Duration::from_millis(config.source_timeout_ms);
    let mut last_frame_at = Instant::now();

    loop {
        let deadline = bridge.matcher.open_tick().map(|t| t.deadline);
        let quiet_at = last_frame_at + source_timeout;
        tokio::select! {
            biased;
            _ = shutdown.wait() => break,
            Some(e) = estops.recv() => bridge.on_estop(&e.msg),
            Some(q) = status_queries.recv() => {
                let _ = q.reply_message(&bridge.status()).await;
            }
            Some(f) = frames.recv() => {
                last_frame_at = Instant::now();
                bridge.on_frame(f.msg.seq, last_frame_at).await;
            }
            Some(c) = commands.recv() => bridge.on_command(c.msg).await,
            _ = sleep_until_opt(deadline) => {
                if let Some(closed) = bridge.matcher.expire(Instant::now()) {
                    bridge.close(closed).await;
                }
            }
            _ = tokio::time::sleep_until(quiet_at.into()), if !bridge.source_lost => {
                warn!(
                    last_seq = bridge.matcher.last_frame(),
                    timeout_ms = config.source_timeout_ms,
                    "no sensor frame: source or bus lost, flaps to neutral"
                );
                bridge.drive_neutral("source lost");
            }
            else => break,
        }
    }
    bridge.drive_neutral("shutdown");
    info!(estopped = bridge.envelope.estopped(), "actuator bridge stopped at neutral");
    Ok(())
}

async fn sleep_until_opt(at: Option<Instant>) {
    match at {
        Some(t) => tokio::time::sleep_until(t.into()).await,
        None => std::future::pending().await,
    }
}

struct Bridge {
    envelope: Envelope,
    backend: Backend,
    setpoints: Publisher<FlapSetpoint>,
    matcher: TickMatcher,
    stats: std::sync::Arc<StatsRecorder>,
    log: RateLimited,
    source_lost: bool,
    writes: u64,
    write_errors: u64,
}

impl Bridge {
    fn status(&self) -> ActuatorStatus {
        ActuatorStatus {
            t_ns: now_ns(),
            backend: self.backend.describe(),
            envelope_json: serde_json::to_string(self.envelope.config()).unwrap_or_default(),
            ticks_to_neutral: self.envelope.config().ticks_to_neutral(),
            estopped: self.envelope.estopped(),
            writes: self.writes,
            write_errors: self.write_errors,
        }
    }

    fn on_estop(&mut self, e: &EStop) {
        if e.engage {
            if !self.envelope.estopped() {
                warn!(source = %e.source, reason = %e.reason, "E-STOP engaged: flaps latched at neutral");
            }
            self.envelope.engage_estop();
        } else if self.envelope.estopped() {
            info!(source = %e.source, "e-stop reset: control resumes within the slew limit");
            self.envelope.reset_estop();
        }
    }

    async fn on_frame(&mut self, seq: u64, now: Instant) {
        if self.source_lost {
            info!(seq, "sensor frames arriving");
            self.source_lost = false;
        }
        let out = self.matcher.frame(seq, now);
        if out.restarted {
            warn!(seq, "frame seq went backwards: the source restarted, treating it as a new run");
        }
        self.refused(out.refused);
        for c in out.closed {
            self.close(c).await;
        }
    }

    async fn on_command(&mut self, cmd: FlapCommand) {
        let out = self.matcher.command(cmd);
        self.refused(out.refused);
        for c in out.closed {
            self.close(c).await;
        }
    }

    fn refused(&self, r: Option<Refused>) {
        let Some(r) = r else { return };
        self.stats.rejected();
        if let Some(suppressed) = self.log.allow() {
            match r {
                Refused::LateCommand { seq, open } => warn!(
                    seq,
                    open_tick = open,
                    suppressed,
                    "command refused: its tick is already closed (late, or a second controller is answering)"
                ),
                Refused::DuplicateFrame { seq } => warn!(seq, suppressed, "duplicate sensor frame ignored"),
                Refused::EarlyOverflow { seq } => {
                    warn!(seq, suppressed, "command far ahead of the sensor frames dropped")
                }
            }
        }
    }

    /// Applies the envelope to a closed tick, drives the backend and publishes the setpoint.
    async fn close(&mut self, closed: Closed) {
        let (tick, decision) = match &closed {
            Closed::Answered(t, cmd) => (*t, self.envelope.tick(TickInput::Command(cmd))),
            Closed::Missing(t) => {
                self.stats.deadline_miss();
                (*t, self.envelope.tick(TickInput::Missing))
            }
        };
        if decision.reason == SetpointReason::Nan {
            self.stats.rejected();
            if let Some(suppressed) = self.log.allow() {
                warn!(seq = tick.seq, suppressed, "non-finite command refused; holding the last setpoint");
            }
        }
        self.emit(tick.seq, decision).await;
        self.stats.record_step(tick.opened.elapsed());
    }

    async fn emit(&mut self, seq: u64, d: Decision) {
        self.writes += 1;
        if let Err(e) = self.backend.apply(d.action) {
            self.write_errors += 1;
            if let Some(suppressed) = self.log.allow() {
                error!(seq, suppressed, "driving the actuators: {e}");
            }
        }
        let sp = FlapSetpoint {
            seq,
            t_ns: now_ns(),
            action: d.action,
            angle_rad: self.envelope.angle_rad(d.action),
            limited: d.limited(),
            reason: d.reason,
        };
        if let Err(e) = self.setpoints.put(&sp).await {
            warn!(seq, "publishing setpoint: {e}");
        }
    }

    /// Neutral now, outside the tick rhythm (start-up, lost source, shutdown).
    fn drive_neutral(&mut self, why: &str) {
        self.envelope.force_neutral();
        self.source_lost = true;
        if let Err(e) = self.backend.apply(self.envelope.config().neutral) {
            error!("driving the actuators to neutral ({why}): {e}");
        }
    }
}
