//! The PIV-trigger node: starts acquisitions on a command or a scenario phase and fires
//! each burst at a rig tick.

use react_messages::{
    now_ns, topics, EpisodeEvent, EpisodePhase, PhaseEvent, PivCommand, PivTrigger, RigName, SensorFrame,
};
use react_runtime::{Bus, FieldError, NodeConfig, Shutdown};
use serde::{Deserialize, Serialize};
use tracing::{error, info, warn};

use crate::backend::{BackendKind, DelayGenerator, TcpConfig};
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
    let stats = bus.stats().clone();
    let mut generator = match config.backend {
        BackendKind::Bus => None,
        BackendKind::Tcp => {
            let mut g = DelayGenerator::new(config.tcp.clone());
            // Say at once if the instrument is not there; triggers retry the connection.
            if let Err(e) = g.connect().await {
                error!("{e}");
            } else {
                info!(addr = %config.tcp.addr, "delay generator answers");
            }
            Some(g)
        }
    };
    let mut schedule: Option<Schedule> = None;
    let mut burst_id = 0u64;
    info!(rig = %rig, backend = ?config.backend, "PIV trigger ready");
    loop {
        tokio::select! {
            biased;
            _ = shutdown.wait() => break,
            Some(c) = commands.recv() => {
                let c = c.msg;
                info!(frames = c.frames, rate_hz = c.rate_hz, bursts = c.bursts, interval_s = c.interval_s, "acquisition requested");
                if schedule.as_ref().is_some_and(|s| !s.done()) {
                    warn!("a new acquisition replaces the one in progress");
                }
                schedule = Some(Schedule::new(&c));
            }
            Some(e) = episodes.recv() => {
                let e = e.msg;
                let p = &config.on_phase;
                if e.event == PhaseEvent::Start && p.phases.contains(&e.phase) {
                    info!(phase = ?e.phase, episode = e.episode, "acquisition on phase start");
                    let c = PivCommand { t_ns: now_ns(), frames: p.frames, rate_hz: p.rate_hz, bursts: p.bursts, interval_s: p.interval_s };
                    schedule = Some(Schedule::new(&c));
                }
            }
            Some(f) = frames.recv() => {
                let Some(s) = schedule.as_mut() else { continue };
                let Some(due) = s.on_frame(f.msg.seq) else { continue };
                if let Some(g) = generator.as_mut() {
                    if let Err(e) = g.trigger().await {
                        stats.rejected();
                        error!(seq = due.seq, "PIV burst NOT triggered: {e}");
                        continue;
                    }
                }
                burst_id += 1;
                let t = PivTrigger { t_ns: now_ns(), seq: due.seq, burst: burst_id, frames: due.frames, rate_hz: due.rate_hz };
                if let Err(e) = triggers.put(&t).await {
                    warn!("publishing the PIV trigger: {e}");
                }
                info!(burst = burst_id, seq = due.seq, frames = due.frames, "PIV burst triggered");
            }
            else => break,
        }
    }
    Ok(())
}
