//! The simulator node: the stand-in for the tunnel's clock source.
//!
//! The tick loop runs on its own thread (absolute `clock_nanosleep` deadlines in real
//! time, bounded waits in lockstep) and talks to the async side through channels:
//! setpoints and PIV triggers in, control requests with replies. It publishes `sensors`
//! with the PXI's semantics: the setpoint answering frame n is applied during tick n+1;
//! one that misses its tick is never applied late (the flaps hold their last command).

use std::sync::mpsc as std_mpsc;
use std::time::{Duration, Instant};

use anyhow::Context;
use react_messages::rig::{Air, RigGeometry};
use react_messages::{
    now_ns, topics, FlapSetpoint, PivFrame, PivTrigger, RigName, SensorFrame, SimControlReply, SimControlRequest,
};
use react_runtime::{
    Bus, FieldError, IncomingQuery, NodeConfig, Publisher, Queryable, RateLimited, Shutdown, StatsRecorder, Subscriber,
};
use react_wake_model::model::{FlowSetting, WakeModel, TICK_S};
use react_wake_model::params::WakeParams;
use serde::{Deserialize, Serialize};
use tokio::sync::oneshot;
use tracing::{info, warn};

use crate::piv::{PivConfig, PivSynth};
use crate::pxi::{PxiEmulation, PxiLink};
use crate::realtime::RealtimeClock;

/// How the simulator keeps time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Clock {
    /// 100 Hz against the wall clock, like the PXI.
    Realtime,
    /// Advance when the setpoint for the current tick arrives (bounded wait, then hold).
    Lockstep,
}

/// The node's configuration (TOML). Every field has a default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WakeSimConfig {
    /// Rig name in the topic keys (`react/<rig>/...`).
    pub rig: String,
    pub clock: Clock,
    /// Lockstep: how long to wait for a tick's setpoint before holding and counting a miss.
    pub lockstep_timeout_ms: u64,
    pub u_inf_mps: f64,
    pub seed: u64,
    pub no_flaps: bool,
    /// Stop after this many ticks (0: run until shutdown).
    pub max_ticks: u64,
    pub air: Air,
    pub geometry: RigGeometry,
    pub model: WakeParams,
    pub piv: PivConfig,
    /// Speak the tunnel's UDP protocol instead of the bus for frames and setpoints.
    pub pxi: Option<PxiEmulation>,
    /// Nodes that must be alive before the first tick (e.g. the logger, so that a run is
    /// recorded from frame 1); waited for up to `start_timeout_ms`.
    pub start_after: Vec<String>,
    pub start_timeout_ms: u64,
}

impl Default for WakeSimConfig {
    fn default() -> Self {
        Self {
            rig: "sim0".into(),
            clock: Clock::Realtime,
            lockstep_timeout_ms: 1_000,
            u_inf_mps: 15.0,
            seed: 1,
            no_flaps: false,
            max_ticks: 0,
            air: Air::default(),
            geometry: RigGeometry::default(),
            model: WakeParams::default(),
            piv: PivConfig::default(),
            pxi: None,
            start_after: Vec::new(),
            start_timeout_ms: 60_000,
        }
    }
}

impl NodeConfig for WakeSimConfig {
    fn validate(&self) -> Result<(), FieldError> {
        RigName::new(self.rig.clone()).map_err(|e| FieldError::new("rig", e.to_string()))?;
        if !(self.u_inf_mps.is_finite() && (1.0..=60.0).contains(&self.u_inf_mps)) {
            return Err(FieldError::new("u_inf_mps", format!("expected 1 to 60 m/s, got {}", self.u_inf_mps)));
        }
        if self.lockstep_timeout_ms == 0 || self.lockstep_timeout_ms > 60_000 {
            return Err(FieldError::new(
                "lockstep_timeout_ms",
                format!("expected 1 to 60000, got {}", self.lockstep_timeout_ms),
            ));
        }
        self.model.validate().map_err(|e| FieldError::new(format!("model.{}", e.field), e.problem))?;
        self.geometry.clone().validated().map_err(|e| FieldError::new(format!("geometry.{}", e.field), e.problem))?;
        if self.piv.nx == 0 || self.piv.nz == 0 || self.piv.nx * self.piv.nz > 100_000 {
            return Err(FieldError::new("piv.nx", "grid must have 1 to 100000 cells"));
        }
        if let Some((i, n)) =
            self.start_after.iter().enumerate().find(|(_, n)| react_messages::NodeName::new(n.as_str()).is_err())
        {
            return Err(FieldError::new(format!("start_after[{i}]"), format!("{n:?} is not a node name")));
        }
        if let Some(p) = &self.pxi {
            p.validate().map_err(|(f, e)| FieldError::new(format!("pxi.{f}"), e))?;
            if self.clock != Clock::Realtime {
                return Err(FieldError::new(
                    "clock",
                    "PXI emulation runs on the real-time clock (the PXI has no lockstep)",
                ));
            }
        }
        Ok(())
    }
}

/// A control request with its reply channel.
type ControlMsg = (SimControlRequest, oneshot::Sender<SimControlReply>);

/// Runs the node until shutdown (or `max_ticks`).
pub async fn run(config: WakeSimConfig, bus: Bus, shutdown: Shutdown) -> anyhow::Result<()> {
    let rig = RigName::new(config.rig.clone())?;
    let flow = FlowSetting { u_inf_mps: config.u_inf_mps, air: config.air, no_flaps: config.no_flaps };
    let model = WakeModel::new(config.model.clone(), config.geometry.clone(), flow, config.seed)?;

    let (sp_tx, sp_rx) = std_mpsc::sync_channel::<FlapSetpoint>(1024);
    let (trig_tx, trig_rx) = std_mpsc::sync_channel::<PivTrigger>(64);
    let (ctl_tx, ctl_rx) = std_mpsc::sync_channel::<ControlMsg>(16);

    // The emulated PXI takes its actions over UDP only, like the real one.
    let setpoints = match config.pxi {
        None => Some(bus.subscribe::<FlapSetpoint>(&topics::setpoint(&rig)).await?),
        Some(_) => None,
    };
    let triggers = bus.subscribe::<PivTrigger>(&topics::piv_trigger(&rig)).await?;
    let control = bus.queryable(&topics::sim_control(&rig)).await?;
    let sensors = bus.publisher::<SensorFrame>(&topics::sensors(&rig)).await?;
    let piv = bus.publisher::<PivFrame>(&topics::piv_frame(&rig)).await?;
    let pxi = match &config.pxi {
        Some(p) => Some(PxiLink::open(p).with_context(|| "opening the PXI emulation sockets")?),
        None => None,
    };
    wait_for_start(&bus, &config).await?;
    info!(rig = %rig, clock = ?config.clock, u = config.u_inf_mps, seed = config.seed, pxi = config.pxi.is_some(), "wake simulator ready");

    // Async side: forward setpoints and triggers to the tick thread, serve control queries.
    let forward = tokio::spawn(forward_inputs(shutdown.clone(), setpoints, triggers, control, sp_tx, trig_tx, ctl_tx));

    let ctx = TickLoop {
        model,
        clock: config.clock,
        lockstep_timeout: Duration::from_millis(config.lockstep_timeout_ms),
        max_ticks: config.max_ticks,
        sensors,
        piv,
        piv_synth: PivSynth::new(config.piv.clone(), f64::from(config.geometry.width_m), config.seed),
        max_piv_frames: config.piv.max_frames,
        pxi,
        stats: bus.stats().clone(),
        shutdown: shutdown.clone(),
        sp_rx,
        trig_rx,
        ctl_rx,
    };
    let ticker = std::thread::Builder::new().name("wake-sim-tick".into()).spawn(move || ctx.run())?;
    // Wait for the tick thread without blocking the async runtime.
    let result = tokio::task::spawn_blocking(move || ticker.join()).await;
    shutdown.trigger();
    let _ = forward.await;
    match result {
        Ok(Ok(r)) => r,
        Ok(Err(_)) => anyhow::bail!("the tick thread panicked"),
        Err(e) => anyhow::bail!("joining the tick thread: {e}"),
    }
}

/// Waits for the nodes of `start_after` before the first tick.
async fn wait_for_start(bus: &Bus, config: &WakeSimConfig) -> anyhow::Result<()> {
    for n in &config.start_after {
        let timeout = Duration::from_millis(config.start_timeout_ms);
        info!(node = %n, "waiting for a node before the first tick");
        bus.wait_for_node(n, timeout)
            .await
            .with_context(|| format!("start_after: {n} did not come up within {timeout:?}"))?;
    }
    if !config.start_after.is_empty() {
        // Liveliness comes first in a node's start; its subscriptions follow within moments.
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
    Ok(())
}

/// Forwards setpoints and PIV triggers to the tick thread and serves control queries
/// until shutdown.
async fn forward_inputs(
    shutdown: Shutdown,
    mut setpoints: Option<Subscriber<FlapSetpoint>>,
    mut triggers: Subscriber<PivTrigger>,
    mut control: Queryable,
    sp_tx: std_mpsc::SyncSender<FlapSetpoint>,
    trig_tx: std_mpsc::SyncSender<PivTrigger>,
    ctl_tx: std_mpsc::SyncSender<ControlMsg>,
) {
    loop {
        tokio::select! {
            _ = shutdown.wait() => break,
            Some(sp) = recv_opt(&mut setpoints) => { let _ = sp_tx.try_send(sp.msg); }
            Some(t) = triggers.recv() => { let _ = trig_tx.try_send(t.msg); }
            Some(q) = control.recv() => serve_control(q, &ctl_tx).await,
            else => break,
        }
    }
}

/// A control query applied by the tick thread between two ticks, answered within 5 s.
async fn serve_control(q: IncomingQuery, ctl_tx: &std_mpsc::SyncSender<ControlMsg>) {
    let req = match q.decode::<SimControlRequest>() {
        Ok(req) => req,
        Err(e) => {
            let _ = q.reply_err(&e).await;
            return;
        }
    };
    let (tx, rx) = oneshot::channel();
    if ctl_tx.try_send((req, tx)).is_err() {
        let _ = q.reply_err("simulator busy: too many pending control requests").await;
        return;
    }
    match tokio::time::timeout(Duration::from_secs(5), rx).await {
        Ok(Ok(reply)) => {
            let _ = q.reply_message(&reply).await;
        }
        _ => {
            let _ = q.reply_err("simulator did not apply the request within 5 s").await;
        }
    }
}

struct TickLoop {
    model: WakeModel,
    clock: Clock,
    lockstep_timeout: Duration,
    max_ticks: u64,
    sensors: Publisher<SensorFrame>,
    piv: Publisher<PivFrame>,
    piv_synth: PivSynth,
    max_piv_frames: u32,
    pxi: Option<PxiLink>,
    stats: std::sync::Arc<StatsRecorder>,
    shutdown: Shutdown,
    sp_rx: std_mpsc::Receiver<FlapSetpoint>,
    trig_rx: std_mpsc::Receiver<PivTrigger>,
    ctl_rx: std_mpsc::Receiver<ControlMsg>,
}

/// An active PIV burst.
struct Burst {
    trigger: PivTrigger,
    next_index: u32,
    start_tick: u64,
}

impl TickLoop {
    fn run(mut self) -> anyhow::Result<()> {
        let mut frame = SensorFrame::zeroed(0, 0, 0.0, 0.0, 0.0);
        let mut applied = [0.0f32; 2];
        let mut bursts: Vec<Burst> = Vec::new();
        let reject_log = RateLimited::per_second();
        let mut clock = RealtimeClock::new();
        let mut ticks_done: u64 = 0;
        self.wait_for_listener();
        // The first frame is measured with the flaps at rest.
        self.produce(applied, &mut frame)?;
        loop {
            if self.shutdown.is_triggered() || (self.max_ticks > 0 && ticks_done + 1 >= self.max_ticks) {
                break;
            }
            // Wait for the next tick, collecting what the controller sent for this frame.
            let chosen = match self.clock {
                Clock::Realtime => {
                    clock.wait(&self.stats);
                    self.collect_realtime(frame.seq, &reject_log)
                }
                Clock::Lockstep => self.collect_lockstep(frame.seq, &reject_log),
            };
            if let Some(a) = chosen {
                applied = a;
            }
            self.between_ticks(&mut applied, &mut bursts);
            if self.shutdown.is_triggered() {
                break;
            }
            let t0 = Instant::now();
            self.produce(applied, &mut frame)?;
            self.emit_piv(&mut bursts, &frame)?;
            self.stats.record_step(t0.elapsed());
            ticks_done += 1;
        }
        clock.flush_log();
        info!(ticks = self.model.seq(), rejected_actions = self.model.rejected_actions(), "wake simulator stopped");
        Ok(())
    }

    /// Lockstep starts when someone listens: a frame nobody receives would only become a
    /// missed tick.
    fn wait_for_listener(&self) {
        if self.clock != Clock::Lockstep || self.pxi.is_some() {
            return;
        }
        let mut waited = Duration::ZERO;
        while !self.sensors.has_subscribers_blocking() && !self.shutdown.is_triggered() {
            if waited == Duration::from_secs(5) {
                info!("lockstep: waiting for a subscriber of the sensor frames");
            }
            std::thread::sleep(Duration::from_millis(10));
            waited += Duration::from_millis(10);
        }
    }

    /// In real time, after the tick's wait: the newest action that answers `answered`
    /// (from the PXI link, or the setpoints that arrived meanwhile).
    fn collect_realtime(&mut self, answered: u64, log: &RateLimited) -> Option<[f32; 2]> {
        if let Some(link) = &mut self.pxi {
            return link.action(&self.stats, log);
        }
        let mut chosen = None;
        while let Ok(sp) = self.sp_rx.try_recv() {
            if let Some(a) = self.accept(&sp, answered, log) {
                chosen = Some(a);
            }
        }
        chosen
    }

    /// In lockstep: the first action that answers `answered`, waited for up to the
    /// lockstep timeout (a miss is counted).
    fn collect_lockstep(&mut self, answered: u64, log: &RateLimited) -> Option<[f32; 2]> {
        let deadline = Instant::now() + self.lockstep_timeout;
        let mut chosen = None;
        while chosen.is_none() && !self.shutdown.is_triggered() {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            // Short slices so shutdown is seen promptly.
            match self.sp_rx.recv_timeout(left.min(Duration::from_millis(50))) {
                Ok(sp) => chosen = self.accept(&sp, answered, log),
                Err(std_mpsc::RecvTimeoutError::Timeout) => {}
                Err(std_mpsc::RecvTimeoutError::Disconnected) => break,
            }
        }
        if chosen.is_none() && !self.shutdown.is_triggered() {
            self.stats.deadline_miss();
        }
        chosen
    }

    /// Between two ticks: control requests (a reset puts the flaps at rest) and PIV
    /// triggers (a frame count out of range is refused).
    fn between_ticks(&mut self, applied: &mut [f32; 2], bursts: &mut Vec<Burst>) {
        while let Ok((req, reply)) = self.ctl_rx.try_recv() {
            let r = self.apply_control(&req);
            if req.reset {
                *applied = [0.0; 2];
            }
            let _ = reply.send(r);
        }
        while let Ok(t) = self.trig_rx.try_recv() {
            if t.frames == 0 || t.frames > self.max_piv_frames {
                self.stats.rejected();
                warn!(
                    burst = t.burst,
                    frames = t.frames,
                    max = self.max_piv_frames,
                    "PIV trigger refused: frame count out of range"
                );
                continue;
            }
            bursts.push(Burst { start_tick: self.model.seq() + 1, trigger: t, next_index: 0 });
        }
    }

    /// Steps the model with `applied` and publishes the frame.
    fn produce(&mut self, applied: [f32; 2], frame: &mut SensorFrame) -> anyhow::Result<()> {
        self.model.step_into(applied, frame);
        frame.t_ns = now_ns();
        match &mut self.pxi {
            Some(link) => link.send_observation(frame, &self.stats),
            None => {
                if let Err(e) = self.sensors.put_blocking(frame) {
                    warn!("publishing sensors: {e}");
                }
            }
        }
        Ok(())
    }

    /// The action of a setpoint if it answers frame `answered`; others are refused.
    fn accept(&self, sp: &FlapSetpoint, answered: u64, log: &RateLimited) -> Option<[f32; 2]> {
        if sp.seq == answered {
            return Some(sp.action);
        }
        self.stats.rejected();
        if let Some(suppressed) = log.allow() {
            let why = if sp.seq < answered { "late" } else { "from the future" };
            warn!(seq = sp.seq, expected = answered, suppressed, "setpoint refused: {why}");
        }
        None
    }

    fn apply_control(&mut self, req: &SimControlRequest) -> SimControlReply {
        let mut message = Vec::new();
        let mut ok = true;
        if let Some(u) = req.u_inf_mps {
            match self.model.set_speed(f64::from(u)) {
                Ok(()) => message.push(format!("U = {u} m/s")),
                Err(e) => {
                    ok = false;
                    message.push(e.to_string());
                }
            }
        }
        if let Some(nf) = req.no_flaps {
            self.model.set_no_flaps(nf);
            message.push(format!("no_flaps = {nf}"));
        }
        if req.reset || req.seed.is_some() {
            let seed = req.seed.unwrap_or(self.model.seed());
            let seq = self.model.seq();
            self.model.reset(seed);
            // seq stays strictly increasing within a run: a reset continues the count.
            self.model.set_seq(seq);
            message.push(format!("reset with seed {seed}"));
        }
        info!(ok, "control: {}", message.join(", "));
        SimControlReply {
            ok,
            message: message.join(", "),
            seq: self.model.seq(),
            u_inf_mps: self.model.flow().u_inf_mps as f32,
            seed: self.model.seed(),
            no_flaps: self.model.flow().no_flaps,
        }
    }

    fn emit_piv(&mut self, bursts: &mut Vec<Burst>, frame: &SensorFrame) -> anyhow::Result<()> {
        let seq = frame.seq;
        let u = self.model.flow().u_inf_mps;
        let w = f64::from(self.model.rig().width_m);
        for b in bursts.iter_mut() {
            // Frame i of the burst belongs to the tick at which its time falls.
            let elapsed_s = (seq - b.start_tick) as f64 * TICK_S;
            while b.next_index < b.trigger.frames
                && f64::from(b.next_index) / f64::from(b.trigger.rate_hz) <= elapsed_s + 1e-9
            {
                let modal = self.model.modal();
                let f = self.piv_synth.frame(&modal, u, w, seq, frame.t_ns, b.trigger.burst, b.next_index);
                if let Err(e) = self.piv.put_blocking(&f) {
                    warn!("publishing PIV frame: {e}");
                }
                b.next_index += 1;
            }
        }
        bursts.retain(|b| b.next_index < b.trigger.frames);
        Ok(())
    }
}

/// The next message of an optional subscriber (pending forever without one).
async fn recv_opt<M: react_messages::Message>(
    s: &mut Option<react_runtime::Subscriber<M>>,
) -> Option<react_runtime::Received<M>> {
    match s {
        Some(s) => s.recv().await,
        None => std::future::pending().await,
    }
}
