//! The PIV-trigger node: starts acquisitions on a command or a scenario phase and fires
//! each burst at a rig tick.

use std::sync::Arc;

use react_messages::{
    now_ns, topics, EpisodeEvent, EpisodePhase, PhaseEvent, PivCommand, PivStatus, PivTrigger, RigName, SensorFrame,
};
use react_runtime::{Bus, FieldError, NodeConfig, Shutdown, StatsRecorder};
use serde::{Deserialize, Serialize};
use tracing::{error, info, warn};

use crate::backend::{BackendKind, DelayGenerator, TcpConfig, TriggerError};
use crate::schedule::Schedule;

/// An acquisition started by a scenario phase.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PhaseAcquisition {
    /// Phases whose Start begins an acquisition (e.g. `["evaluation"]`). Empty: none.
    pub phases: Vec<EpisodePhase>,
    pub frames: u32,
    pub rate_hz: f32,
    pub bursts: u32,
    pub interval_s: f32,
}

impl Default for PhaseAcquisition {
    fn default() -> Self {
        // The lab's time-resolved PIV: 15 Hz double frames.
        Self { phases: Vec::new(), frames: 100, rate_hz: 15.0, bursts: 1, interval_s: 0.0 }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PivTriggerConfig {
    pub rig: String,
    pub backend: BackendKind,
    pub tcp: TcpConfig,
    pub on_phase: PhaseAcquisition,
}

impl Default for PivTriggerConfig {
    fn default() -> Self {
        Self {
            rig: "sim0".into(),
            backend: BackendKind::Bus,
            tcp: TcpConfig::default(),
            on_phase: PhaseAcquisition::default(),
        }
    }
}

impl NodeConfig for PivTriggerConfig {
    fn validate(&self) -> Result<(), FieldError> {
        RigName::new(self.rig.clone()).map_err(|e| FieldError::new("rig", e.to_string()))?;
        if self.backend == BackendKind::Tcp {
            self.tcp.validate()?;
        }
        let p = &self.on_phase;
        let c =
            PivCommand { t_ns: 0, frames: p.frames, rate_hz: p.rate_hz, bursts: p.bursts, interval_s: p.interval_s };
        react_messages::Message::validate(&c).map_err(|e| FieldError::new("on_phase", e))?;
        Ok(())
    }
}

pub async fn run(config: PivTriggerConfig, bus: Bus, shutdown: Shutdown) -> anyhow::Result<()> {
    let rig = RigName::new(config.rig.clone())?;
    let mut frames = bus.subscribe::<SensorFrame>(&topics::sensors(&rig)).await?;
    let mut commands = bus.subscribe::<PivCommand>(&topics::piv_command(&rig)).await?;
    let mut episodes = bus.subscribe::<EpisodeEvent>(&topics::episode(&rig)).await?;
    let triggers = bus.publisher::<PivTrigger>(&topics::piv_trigger(&rig)).await?;
    // Declared last and polled last: an answered status query means that every command,
    // phase and frame that reached the node before it has been handled.
    let mut status_queries = bus.queryable(&topics::piv_status(&rig)).await?;
    let mut trigger = Trigger::start(&config, bus.stats().clone()).await;
    info!(rig = %rig, backend = %trigger.backend, "PIV trigger ready");
    loop {
        tokio::select! {
            biased;
            _ = shutdown.wait() => break,
            Some(c) = commands.recv() => trigger.arm(&c.msg, "requested"),
            Some(e) = episodes.recv() => trigger.on_episode(&e.msg, &config.on_phase),
            Some(f) = frames.recv() => {
                let Some(t) = trigger.on_frame(f.msg.seq).await else { continue };
                if let Err(e) = triggers.put(&t).await {
                    warn!("publishing the PIV trigger: {e}");
                }
            }
            Some(q) = status_queries.recv() => {
                let status = trigger.status();
                tokio::spawn(async move { q.reply_message(&status).await });
            }
            else => break,
        }
    }
    Ok(())
}

/// The acquisition in progress and what the node has done since start.
struct Trigger {
    generator: Option<DelayGenerator>,
    backend: String,
    schedule: Option<Schedule>,
    stats: Arc<StatsRecorder>,
    acquisitions: u64,
    bursts_triggered: u64,
    bursts_failed: u64,
    instrument_answers: Option<bool>,
    last_error: String,
}

impl Trigger {
    async fn start(config: &PivTriggerConfig, stats: Arc<StatsRecorder>) -> Self {
        let mut t = Trigger {
            generator: None,
            backend: "bus".into(),
            schedule: None,
            stats,
            acquisitions: 0,
            bursts_triggered: 0,
            bursts_failed: 0,
            instrument_answers: None,
            last_error: String::new(),
        };
        if config.backend == BackendKind::Tcp {
            t.backend = format!("tcp {}", config.tcp.addr);
            let mut g = DelayGenerator::new(config.tcp.clone());
            // Say at once if the instrument is not there; triggers retry the connection.
            let answered = g.connect().await;
            match &answered {
                Ok(()) => info!(addr = %config.tcp.addr, "delay generator answers"),
                Err(e) => error!("{e}"),
            }
            t.contact(answered);
            t.generator = Some(g);
        }
        t
    }

    fn arm(&mut self, c: &PivCommand, why: &str) {
        info!(
            frames = c.frames,
            rate_hz = c.rate_hz,
            bursts = c.bursts,
            interval_s = c.interval_s,
            "acquisition {why}"
        );
        if self.schedule.as_ref().is_some_and(|s| !s.done()) {
            warn!("a new acquisition replaces the one in progress");
        }
        self.schedule = Some(Schedule::new(c));
        self.acquisitions += 1;
    }

    fn on_episode(&mut self, e: &EpisodeEvent, p: &PhaseAcquisition) {
        if e.event == PhaseEvent::Start && p.phases.contains(&e.phase) {
            let c = PivCommand {
                t_ns: now_ns(),
                frames: p.frames,
                rate_hz: p.rate_hz,
                bursts: p.bursts,
                interval_s: p.interval_s,
            };
            self.arm(&c, &format!("on the start of phase {:?} of episode {}", e.phase, e.episode));
        }
    }

    /// Fires the burst due at frame `seq`, if any: the trigger to announce.
    async fn on_frame(&mut self, seq: u64) -> Option<PivTrigger> {
        let due = self.schedule.as_mut()?.on_frame(seq)?;
        if let Some(g) = self.generator.as_mut() {
            let fired = g.trigger().await;
            let failed = fired.is_err();
            self.contact(fired);
            if failed {
                self.bursts_failed += 1;
                self.stats.rejected();
                error!(seq = due.seq, "PIV burst NOT triggered: {}", self.last_error);
                return None;
            }
        }
        self.bursts_triggered += 1;
        info!(burst = self.bursts_triggered, seq = due.seq, frames = due.frames, "PIV burst triggered");
        Some(PivTrigger {
            t_ns: now_ns(),
            seq: due.seq,
            burst: self.bursts_triggered,
            frames: due.frames,
            rate_hz: due.rate_hz,
        })
    }

    /// Records how the instrument answered a contact.
    fn contact(&mut self, r: Result<(), TriggerError>) {
        self.instrument_answers = Some(r.is_ok());
        if let Err(e) = r {
            self.last_error = e.to_string();
        }
    }

    fn status(&self) -> PivStatus {
        PivStatus {
            t_ns: now_ns(),
            backend: self.backend.clone(),
            bursts_left: self.schedule.as_ref().map_or(0, Schedule::remaining),
            acquisitions: self.acquisitions,
            bursts_triggered: self.bursts_triggered,
            bursts_failed: self.bursts_failed,
            instrument_answers: self.instrument_answers,
            last_error: self.last_error.clone(),
        }
    }
}
