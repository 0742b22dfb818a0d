//! The actuator-bridge node: one setpoint per rig tick, through the envelope, to the backend.

use std::time::{Duration, Instant};

use react_messages::{
    now_ns, topics, ActuatorStatus, EStop, EStopReset, FlapCommand, FlapSetpoint, RigName, SensorFrame, SetpointReason,
};
use react_runtime::{Bus, Outbox, RateLimited, Shutdown, StatsRecorder, Subscriber};
use tracing::{error, info, warn};

use crate::backend::Backend;
use crate::config::ActuatorBridgeConfig;
use crate::envelope::{Decision, Envelope, TickInput};
use crate::gate::FrameGate;
use crate::latch::{Latch, LatchFile, LatchRecord, Persisted, Persister};
use crate::ticks::{Closed, Refused, TickMatcher};

/// Setpoints queued for the bus, at most (100 ms at 100 Hz).
const SETPOINT_QUEUE: usize = 10;

/// Runs the bridge until shutdown. On the way out (and whenever the source goes quiet)
/// the backend is driven to neutral.
pub async fn run(config: ActuatorBridgeConfig, bus: Bus, shutdown: Shutdown) -> anyhow::Result<()> {
    let rig = RigName::new(config.rig.clone())?;
    let backend = Backend::open(config.backend, &config.pxi)?;
    let mut frames = bus.subscribe::<SensorFrame>(&topics::sensors(&rig)).await?;
    let mut commands = bus.subscribe::<FlapCommand>(&topics::cmd(&rig)).await?;
    let mut estops = bus.subscribe::<EStop>(&topics::estop(&rig)).await?;
    let mut resets = bus.subscribe::<EStopReset>(&topics::estop_reset(&rig)).await?;
    // Nothing on the tick path awaits the network: setpoints leave through a bounded queue.
    let setpoints = bus.publisher::<FlapSetpoint>(&topics::setpoint(&rig)).await?.into_outbox(SETPOINT_QUEUE);
    let mut status_queries = bus.queryable(&topics::actuator_status(&rig)).await?;
    let mut bridge = Bridge::start(&config, backend, setpoints, bus.stats().clone());
    info!(
        rig = %rig,
        backend = %bridge.backend.describe(),
        deadline_ms = config.deadline_ms,
        ticks_to_neutral = bridge.envelope.config().ticks_to_neutral(),
        neutral_within_ms = bridge.envelope.config().neutral_within_ms,
        latch_file = %config.latch_path().display(),
        "actuator bridge ready"
    );
    // Whatever the flaps did before this process started, they start at neutral.
    bridge.drive_neutral("start-up");
    let source_timeout = Duration::from_millis(config.source_timeout_ms);
    let mut last_frame_at = Instant::now();
    let mut neutral_repeat = tokio::time::interval(Duration::from_millis(config.neutral_repeat_ms));
    neutral_repeat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);

    loop {
        let deadline = bridge.matcher.open_tick().map(|t| t.deadline);
        let neutral_due = bridge.envelope.neutral_due();
        let quiet_at = last_frame_at + source_timeout;
        tokio::select! {
            biased;
            _ = shutdown.wait() => break,
            Some(e) = estops.recv() => bridge.on_estop(&e.msg),
            Some(r) = resets.recv() => bridge.on_reset(&r.msg),
            Some(p) = bridge.persister.done.recv() => bridge.on_persisted(p),
            Some(q) = status_queries.recv() => {
                let status = bridge.status();
                tokio::spawn(async move { q.reply_message(&status).await });
            }
            Some(f) = frames.recv() => {
                let now = Instant::now();
                if bridge.on_frames(f.msg.seq, &mut frames, now) {
                    last_frame_at = now;
                }
            }
            Some(c) = commands.recv() => bridge.on_command(c.msg),
            _ = sleep_until_opt(deadline) => {
                if let Some(closed) = bridge.matcher.expire(Instant::now()) {
                    bridge.close(closed);
                }
            }
            _ = sleep_until_opt(neutral_due) => bridge.neutral_bound_expired(),
            _ = neutral_repeat.tick(), if bridge.source_lost => bridge.repeat_neutral(),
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
    let estopped = bridge.envelope.estopped();
    // Off the tick path (the loop has ended): the latch file as the bridge last held it.
    let persister = bridge.persister;
    let written = tokio::task::spawn_blocking(move || persister.finish(Duration::from_secs(2))).await.unwrap_or(false);
    if !written {
        warn!("the latch file's last record was not confirmed written within 2 s");
    }
    info!(estopped, "actuator bridge stopped at neutral");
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
    setpoints: Outbox<FlapSetpoint>,
    matcher: TickMatcher,
    gate: FrameGate,
    frames_refused: u64,
    stats: std::sync::Arc<StatsRecorder>,
    log: RateLimited,
    source_lost: bool,
    writes: u64,
    write_errors: u64,
    latch: Latch,
    persister: Persister,
    latch_unsaved: bool,
    resets_refused: u64,
    /// Times the wall-clock bound drove neutral between ticks (`neutral_within_ms`).
    neutral_between_ticks: u64,
}

/// The latch as the file left it; a file that cannot be read starts the bridge stopped.
fn start_latch(file: &LatchFile, operators: Vec<String>) -> Latch {
    match file.load() {
        Ok(record) => {
            if let Some(l) = &record.engaged {
                warn!(
                    id = l.id, source = %l.source, reason = %l.reason, file = %file.path().display(),
                    "starting with the e-stop latched (it was engaged before this restart): \
                     reset it with `react estop reset`"
                );
            }
            Latch::new(record, operators)
        }
        Err(e) => {
            error!("{e}: starting with the e-stop latched");
            let mut latch = Latch::new(LatchRecord::default(), operators);
            let cause = EStop { t_ns: now_ns(), engage: true, source: "actuator-bridge".into(), reason: e.to_string() };
            latch.engage(&cause, now_ns());
            latch
        }
    }
}

impl Bridge {
    /// The bridge in the state the latch file records (a fresh or unreadable file is
    /// rewritten as a valid record of it), the flaps not yet driven.
    fn start(
        config: &ActuatorBridgeConfig,
        backend: Backend,
        setpoints: Outbox<FlapSetpoint>,
        stats: std::sync::Arc<StatsRecorder>,
    ) -> Bridge {
        let mut envelope = Envelope::new(config.envelope.clone());
        let latch_file = LatchFile::new(config.latch_path());
        let latch = start_latch(&latch_file, config.operators.clone());
        if latch.engaged().is_some() {
            envelope.engage_estop();
        }
        let persister = Persister::spawn(latch_file);
        let bridge = Bridge {
            envelope,
            backend,
            setpoints,
            matcher: TickMatcher::new(Duration::from_millis(config.deadline_ms)),
            gate: FrameGate::new(config.max_frame_rate_hz, Duration::from_millis(config.source_timeout_ms)),
            frames_refused: 0,
            stats,
            log: RateLimited::per_second(),
            source_lost: true,
            writes: 0,
            write_errors: 0,
            latch,
            persister,
            latch_unsaved: false,
            resets_refused: 0,
            neutral_between_ticks: 0,
        };
        bridge.persister.save(bridge.latch.record().clone(), None);
        bridge
    }

    /// A frame and whatever queued behind it (the bridge or its link stalled): each passes
    /// the gate, the newest admitted one is served and the other admitted ones are
    /// skipped. Whether one was served.
    fn on_frames(&mut self, first: u64, frames: &mut Subscriber<SensorFrame>, now: Instant) -> bool {
        let (mut newest, mut skipped) = (None, 0u64);
        let burst = std::iter::once(first).chain(std::iter::from_fn(|| frames.try_recv().map(|r| r.msg.seq)));
        for seq in burst {
            if self.admit(seq, now) && newest.replace(seq).is_some() {
                skipped += 1;
            }
        }
        let Some(seq) = newest else { return false };
        self.on_frame(seq, skipped, now);
        true
    }

    fn status(&self) -> ActuatorStatus {
        ActuatorStatus {
            t_ns: now_ns(),
            backend: self.backend.describe(),
            envelope_json: serde_json::to_string(self.envelope.config()).unwrap_or_default(),
            ticks_to_neutral: self.envelope.config().ticks_to_neutral(),
            estopped: self.envelope.estopped(),
            latch: self.latch.engaged().cloned(),
            latch_unsaved: self.latch_unsaved,
            resets_refused: self.resets_refused,
            frames_refused: self.frames_refused,
            writes: self.writes,
            write_errors: self.write_errors,
            neutral_between_ticks: self.neutral_between_ticks,
        }
    }

    fn on_estop(&mut self, e: &EStop) {
        if !e.engage {
            self.stats.rejected();
            warn!(
                source = %e.source,
                "EStop with engage = false ignored: only an EStopReset from an operator releases the e-stop"
            );
            return;
        }
        self.envelope.engage_estop();
        if self.latch.engage(e, now_ns()) {
            warn!(source = %e.source, reason = %e.reason, "E-STOP engaged: flaps latched at neutral");
            self.persister.save(self.latch.record().clone(), None);
        }
    }

    fn on_reset(&mut self, r: &EStopReset) {
        match self.latch.check_reset(r) {
            Ok(record) => {
                info!(operator = %r.operator, latch = r.latch_id, "e-stop reset accepted: releasing once it is recorded");
                self.persister.save(record, Some(r.latch_id));
            }
            Err(why) => {
                self.resets_refused += 1;
                self.stats.rejected();
                warn!(operator = %r.operator, latch = r.latch_id, "e-stop reset refused: {why}");
            }
        }
    }

    fn on_persisted(&mut self, p: Persisted) {
        match (p.result, p.release) {
            (Ok(()), Some(id)) => {
                if self.latch.release(id) {
                    info!(latch = id, "e-stop released: control resumes within the slew limit");
                    self.envelope.reset_estop();
                }
            }
            (Ok(()), None) => self.latch_unsaved = false,
            (Err(e), Some(id)) => error!(latch = id, "e-stop reset not recorded, the e-stop stays engaged: {e}"),
            (Err(e), None) => {
                self.latch_unsaved = self.latch.engaged().is_some();
                error!("e-stop latch not recorded (a restart would not remember it): {e}");
            }
        }
    }

    /// Whether frame `seq` may open a tick; a refused one is counted and alarmed.
    fn admit(&mut self, seq: u64, now: Instant) -> bool {
        match self.gate.admit(seq, now) {
            Ok(()) => true,
            Err(why) => {
                self.frames_refused += 1;
                self.stats.rejected();
                if let Some(suppressed) = self.log.allow() {
                    error!(seq, suppressed, refused = self.frames_refused, "sensor frame refused: {why}");
                }
                false
            }
        }
    }

    fn on_frame(&mut self, seq: u64, skipped: u64, now: Instant) {
        if self.source_lost {
            info!(seq, "sensor frames arriving");
            self.source_lost = false;
        }
        if skipped > 0 {
            // Each skipped frame is a tick without a command: the watchdog ages by as many.
            for _ in 0..skipped {
                self.stats.deadline_miss();
                self.envelope.tick(TickInput::Missing, now);
            }
            if let Some(suppressed) = self.log.allow() {
                warn!(seq, skipped, suppressed, "frames arrived in a burst: the backlog is skipped, the newest served");
            }
        }
        let out = self.matcher.frame(seq, now);
        if out.restarted {
            warn!(seq, "frame seq went backwards: the source restarted, treating it as a new run");
        }
        self.refused(out.refused);
        for c in out.closed {
            self.close(c);
        }
    }

    fn on_command(&mut self, cmd: FlapCommand) {
        let out = self.matcher.command(cmd);
        self.refused(out.refused);
        for c in out.closed {
            self.close(c);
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
    fn close(&mut self, closed: Closed) {
        let now = Instant::now();
        let (tick, decision) = match &closed {
            Closed::Answered(t, cmd) => (*t, self.envelope.tick(TickInput::Command(cmd), now)),
            Closed::Missing(t) => {
                self.stats.deadline_miss();
                (*t, self.envelope.tick(TickInput::Missing, now))
            }
        };
        if decision.reason == SetpointReason::Nan {
            self.stats.rejected();
            if let Some(suppressed) = self.log.allow() {
                warn!(seq = tick.seq, suppressed, "non-finite command refused; holding the last setpoint");
            }
        }
        self.emit(tick.seq, decision);
        self.stats.record_step(tick.opened.elapsed());
    }

    fn emit(&mut self, seq: u64, d: Decision) {
        self.writes += 1;
        // Stamped before the write: a setpoint's time never follows the action it reports
        // (a tick preempted between the two makes a fresh command look old to whoever
        // compares the times: the likely cause of the 1.1 s in the hour-long soak).
        let t_ns = now_ns();
        if let Err(e) = self.backend.apply(d.action) {
            self.write_errors += 1;
            if let Some(suppressed) = self.log.allow() {
                error!(seq, suppressed, "driving the actuators: {e}");
            }
        }
        let sp = FlapSetpoint {
            seq,
            t_ns,
            action: d.action,
            angle_rad: self.envelope.angle_rad(d.action),
            limited: d.limited(),
            reason: d.reason,
        };
        self.setpoints.offer(sp);
    }

    /// No valid command for `neutral_within_ms`, and no tick came to say so: neutral now.
    /// The next tick's setpoint records it (stale, neutral); this is counted in the status.
    fn neutral_bound_expired(&mut self) {
        if !self.envelope.expire(Instant::now()) {
            return;
        }
        self.neutral_between_ticks += 1;
        if let Some(suppressed) = self.log.allow() {
            warn!(
                within_ms = self.envelope.config().neutral_within_ms,
                suppressed, "no valid command within the bound and no tick to ramp on: flaps to neutral between ticks"
            );
        }
        if let Err(e) = self.backend.apply(self.envelope.config().neutral) {
            self.write_errors += 1;
            if let Some(suppressed) = self.log.allow() {
                error!(suppressed, "driving neutral at the bound: {e}");
            }
        }
    }

    /// Neutral again while the source is lost (the PXI must not hold an old action).
    fn repeat_neutral(&mut self) {
        if let Err(e) = self.backend.apply(self.envelope.config().neutral) {
            self.write_errors += 1;
            if let Some(suppressed) = self.log.allow() {
                error!(suppressed, "repeating neutral: {e}");
            }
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
