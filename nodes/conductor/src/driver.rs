//! One rig through the run's phases: its bus handles ([`Links`]) and the [`Driver`] that
//! switches its controller, sets its flow, announces each phase on its `episode` topic and
//! follows its frames and commands (for an update, until the learner reports ready).
//! `react run` drives every rig of the graph with one driver each, at once.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use react_messages::{
    now_ns, topics, ControlMode, EpisodeEvent, EpisodePhase, FlapCommand, PhaseEvent, PivCommand, RigName, SensorFrame,
    SimControlReply, SimControlRequest,
};
use react_runtime::{Bus, Publisher, Subscriber};
use tracing::{info, warn};

use crate::derive::{self, Derived, RIG_SEED_STRIDE};
use crate::plan::{Phase, PhaseOutcome};
use crate::progress::Progress;
use crate::scenario::{PhaseKind, Scenario};
use react_runtime::Shutdown;

/// Frames a controller switch may take before the mode is sent again.
const SWITCH_RETRY_TICKS: u64 = 50;

/// One rig's bus handles.
pub struct Links {
    pub bus: Bus,
    pub rig: RigName,
    frames: Subscriber<SensorFrame>,
    cmds: Subscriber<FlapCommand>,
    episodes: Subscriber<EpisodeEvent>,
    mode: Publisher<ControlMode>,
    episode: Publisher<EpisodeEvent>,
    piv: Publisher<PivCommand>,
}

impl Links {
    pub async fn open(bus: &Bus, rig: &str) -> anyhow::Result<Links> {
        let rig = RigName::new(rig).map_err(|e| anyhow::anyhow!("rig: {e}"))?;
        Ok(Links {
            frames: bus.subscribe(&topics::sensors(&rig)).await?,
            cmds: bus.subscribe(&topics::cmd(&rig)).await?,
            episodes: bus.subscribe(&topics::episode(&rig)).await?,
            mode: bus.publisher(&topics::mode(&rig)).await?,
            episode: bus.publisher(&topics::episode(&rig)).await?,
            piv: bus.publisher(&topics::piv_command(&rig)).await?,
            rig,
            bus: bus.clone(),
        })
    }
}

/// What a rig's files in the run folder add to their name: nothing for the first rig (a
/// one-rig run's folder is as it always was), `-<rig>` for the others.
pub fn rig_suffix(k: usize, rig: &RigName) -> String {
    if k == 0 {
        String::new()
    } else {
        format!("-{rig}")
    }
}

pub fn neutral() -> ControlMode {
    ControlMode {
        t_ns: 0,
        controller: "neutral".into(),
        deterministic: true,
        params: BTreeMap::new(),
        source: String::new(),
    }
}

fn episode_phase(kind: PhaseKind) -> EpisodePhase {
    match kind {
        PhaseKind::Reference | PhaseKind::Baseline => EpisodePhase::Baseline,
        PhaseKind::Control | PhaseKind::Replay => EpisodePhase::Evaluation,
        PhaseKind::Interaction => EpisodePhase::Interaction,
        PhaseKind::Update => EpisodePhase::Update,
    }
}

/// Does a command's controller label say `controller` answered it?
fn answered_by(label: &str, controller: &str) -> bool {
    match controller {
        "policy" => label.starts_with("react:"),
        c => label == c,
    }
}

pub struct Driver<'a> {
    /// Owned: a rig done drops its subscriptions while the others go on.
    pub links: Links,
    pub derived: &'a Derived,
    /// The rig's place in the run: its seeds are moved by k × [`RIG_SEED_STRIDE`].
    pub k: usize,
    pub last_seq: Option<u64>,
    /// The first rig's driver draws the progress bar.
    pub progress: Option<&'a Progress>,
    pub shutdown: &'a Shutdown,
    pub run_dir: &'a Path,
    /// The policy version the learner's last `Ready` announced (label `v<N>`): the next
    /// interaction waits until the policy server runs it.
    pub expected_policy: Option<u64>,
}

impl Driver<'_> {
    pub async fn switch(&self, mode: &ControlMode) -> anyhow::Result<()> {
        self.links.mode.put(mode).await.context("publishing mode")
    }

    async fn sim_control(&self, req: &SimControlRequest) -> anyhow::Result<SimControlReply> {
        let key = topics::sim_control(&self.links.rig);
        let replies = self.links.bus.query_typed::<_, SimControlReply>(&key, req, Duration::from_secs(10)).await?;
        match replies.into_iter().next() {
            Some(Ok(r)) if r.ok => Ok(r),
            Some(Ok(r)) => bail!("simulator refused {req:?}: {}", r.message),
            Some(Err(e)) => bail!("simulator control reply: {e}"),
            None => bail!("the simulator did not answer {key} within 10 s"),
        }
    }

    /// The next frame, waiting as long as the rig needs (bounded in wall time).
    async fn next_frame(&mut self) -> anyhow::Result<SensorFrame> {
        let limit = if self.derived.lockstep { Duration::from_secs(30) } else { Duration::from_secs(5) };
        loop {
            tokio::select! {
                _ = self.shutdown.wait() => bail!("interrupted"),
                f = tokio::time::timeout(limit, self.links.frames.recv()) => match f {
                    Ok(Some(f)) => {
                        if self.last_seq.is_some_and(|s| f.msg.seq <= s) {
                            continue;
                        }
                        self.last_seq = Some(f.msg.seq);
                        return Ok(f.msg);
                    }
                    Ok(None) => bail!("the sensor subscription closed"),
                    Err(_) => bail!("no frame from rig {} for {limit:?}", self.links.rig),
                },
            }
        }
    }

    pub async fn phase(&mut self, s: &Scenario, p: &Phase, done: &[PhaseOutcome]) -> anyhow::Result<PhaseOutcome> {
        let t0 = Instant::now();
        let floor = self.set_flow(p).await?;
        let mode = mode_for(p, done)?;
        self.switch(&mode).await?;
        let start_seq = self.first_tick(p, s, &mode, floor).await?;
        self.links.episode.put(&phase_event(p, PhaseEvent::Start, start_seq)).await?;
        if let (true, Some(piv)) = (p.piv, &s.piv) {
            let cmd = PivCommand {
                t_ns: now_ns(),
                frames: piv.frames,
                rate_hz: piv.rate_hz,
                bursts: piv.bursts,
                interval_s: piv.interval_s,
            };
            self.links.piv.put(&cmd).await?;
        }
        if let Some(progress) = self.progress {
            progress.start_phase(p);
        }
        let (watch, end) = self.follow(p, s, &mode, start_seq).await?;
        self.links.episode.put(&phase_event(p, PhaseEvent::End, end)).await?;
        if watch.switched.is_none() {
            warn!(phase = %p.name, controller = %p.controller, "the requested controller never answered in this phase (refused mode? see graph.log)");
        }
        let measured_from_seq = (start_seq + p.settle_ticks).max(watch.switched.unwrap_or(start_seq));
        let commands_file = if p.record_commands { Some(self.write_commands(p, &watch.commands)?) } else { None };
        let wall_s = t0.elapsed().as_secs_f64();
        info!(rig = %self.links.rig, phase = %p.name, start_seq, end_seq = end, wall_s = format!("{wall_s:.2}"), "phase done");
        Ok(PhaseOutcome {
            phase: p.clone(),
            start_seq,
            end_seq: end,
            switched_seq: watch.switched,
            measured_from_seq,
            wall_s,
            commands_file,
            policy_version: watch.policy_version,
        })
    }

    /// The phase's flow: the simulator's speed, seed and flaps (returns the last tick
    /// before the change), or the tunnel's speed reached.
    async fn set_flow(&mut self, p: &Phase) -> anyhow::Result<u64> {
        let floor = self.last_seq.unwrap_or(0);
        if !self.derived.simulated {
            self.wait_for_speed(p.u_inf_mps).await?;
            return Ok(floor);
        }
        let req = SimControlRequest {
            u_inf_mps: Some(p.u_inf_mps as f32),
            seed: p.reset_seed.map(|s| s + self.k as u64 * RIG_SEED_STRIDE),
            no_flaps: Some(p.no_flaps),
            reset: p.reset_seed.is_some(),
        };
        let r = self.sim_control(&req).await.with_context(|| format!("phase {}", p.name))?;
        // Frames up to the reply's seq were produced before the change.
        Ok(floor.max(r.seq))
    }

    /// The phase's first tick: the first frame after `floor`; for an interaction, the
    /// first the policy answers.
    async fn first_tick(&mut self, p: &Phase, s: &Scenario, mode: &ControlMode, floor: u64) -> anyhow::Result<u64> {
        let mut frame = self.next_frame().await?;
        while frame.seq <= floor {
            frame = self.next_frame().await?;
        }
        if p.kind == PhaseKind::Interaction {
            // Training data must come from the policy: the interaction starts once it
            // answers (its first version may still be on its way to the policy server).
            frame = self.wait_for_controller(mode, s.update_timeout_s).await?;
        }
        Ok(frame.seq)
    }

    /// Ticks through the phase (and, for an update, until the learner is ready),
    /// watching the commands and episode events; returns what it saw and the end tick.
    async fn follow(
        &mut self,
        p: &Phase,
        s: &Scenario,
        mode: &ControlMode,
        start_seq: u64,
    ) -> anyhow::Result<(Watch, u64)> {
        let end_seq = start_seq + p.ticks;
        let mut w =
            Watch { switched: None, commands: BTreeMap::new(), policy_version: 0, ready: p.kind != PhaseKind::Update };
        let mut retried = false;
        let ready_deadline = Instant::now() + Duration::from_secs_f64(s.update_timeout_s);
        let mut seq = start_seq;
        loop {
            while let Some(c) = self.links.cmds.try_recv() {
                w.command(&c.msg, p, start_seq);
            }
            while let Some(e) = self.links.episodes.try_recv() {
                if let Some(v) = w.event(&e.msg, p) {
                    self.expected_policy = Some(v);
                }
            }
            if w.switched.is_none() && !retried && seq >= start_seq + SWITCH_RETRY_TICKS {
                warn!(phase = %p.name, controller = %p.controller, "no command from the requested controller yet; sending the mode again");
                self.switch(&ControlMode { t_ns: now_ns(), ..mode.clone() }).await?;
                retried = true;
            }
            if seq + 1 >= end_seq && w.ready {
                break;
            }
            if p.kind == PhaseKind::Update && seq + 1 >= end_seq && Instant::now() > ready_deadline {
                bail!("phase {}: the learner did not report ready within {} s", p.name, s.update_timeout_s);
            }
            seq = self.next_frame().await?.seq;
            if let Some(progress) = self.progress {
                progress.tick(seq - start_seq + 1);
            }
        }
        Ok((w, seq + 1))
    }

    fn write_commands(&self, p: &Phase, commands: &BTreeMap<u64, [f32; 2]>) -> anyhow::Result<String> {
        if commands.is_empty() {
            bail!("phase {}: no commands of {} were recorded to replay", p.name, p.controller);
        }
        let name = format!("commands{}-{:03}.csv", rig_suffix(self.k, &self.links.rig), p.index);
        let path = derive::absolute(&self.run_dir.join(name));
        let (rows, filled) = consecutive_commands(commands);
        if filled > 0 {
            warn!(
                phase = %p.name, filled, ticks = rows.len(),
                "commands of some ticks were not received (control data may be dropped on a busy bus): the replay holds the previous command there"
            );
        }
        let mut f = std::io::BufWriter::new(std::fs::File::create(&path)?);
        writeln!(f, "tick,left,right")?;
        for (seq, a) in rows {
            writeln!(f, "{seq},{},{}", a[0], a[1])?;
        }
        f.flush()?;
        Ok(path.to_string_lossy().into_owned())
    }

    /// Frames until a command from `mode`'s controller appears (for `policy`: running the
    /// version the learner last announced), the mode re-sent every [`SWITCH_RETRY_TICKS`];
    /// returns the first frame after it.
    async fn wait_for_controller(&mut self, mode: &ControlMode, timeout_s: f64) -> anyhow::Result<SensorFrame> {
        let t0 = Instant::now();
        let mut since_sent = 0u64;
        loop {
            let frame = self.next_frame().await?;
            while let Some(c) = self.links.cmds.try_recv() {
                let current =
                    mode.controller != "policy" || self.expected_policy.is_none_or(|v| c.msg.policy_version >= v);
                if answered_by(&c.msg.controller, &mode.controller) && current {
                    return self.next_frame().await;
                }
            }
            since_sent += 1;
            if since_sent >= SWITCH_RETRY_TICKS {
                self.switch(&ControlMode { t_ns: now_ns(), ..mode.clone() }).await?;
                since_sent = 0;
            }
            if t0.elapsed().as_secs_f64() > timeout_s {
                bail!(
                    "controller {} did not take over within {timeout_s} s (seq {}); see graph.log",
                    mode.controller,
                    frame.seq
                );
            }
        }
    }

    /// In the tunnel the operator sets the speed: wait until the frames report it.
    async fn wait_for_speed(&mut self, u: f64) -> anyhow::Result<()> {
        let mut announced = false;
        let t0 = Instant::now();
        loop {
            let f = self.next_frame().await?;
            if (f64::from(f.u_inf_mps) - u).abs() <= 0.02 * u {
                return Ok(());
            }
            if !announced {
                warn!(target_mps = u, measured_mps = f.u_inf_mps, "set the tunnel to the phase's speed; waiting");
                announced = true;
            }
            if t0.elapsed() > Duration::from_secs(900) {
                bail!("the tunnel did not reach U = {u} m/s within 15 minutes (measured {} m/s)", f.u_inf_mps);
            }
        }
    }
}

/// The recorded commands on consecutive ticks (what a replay file must hold): a tick whose
/// command the conductor did not receive (commands travel with drop-on-congestion) holds the
/// previous one. Returns the rows and how many were filled.
fn consecutive_commands(commands: &BTreeMap<u64, [f32; 2]>) -> (Vec<(u64, [f32; 2])>, usize) {
    let mut rows: Vec<(u64, [f32; 2])> = Vec::with_capacity(commands.len());
    let mut filled = 0;
    for (&seq, &a) in commands {
        while let Some(&(last, held)) = rows.last().filter(|(last, _)| last + 1 < seq) {
            rows.push((last + 1, held));
            filled += 1;
        }
        rows.push((seq, a));
    }
    (rows, filled)
}

/// What the conductor saw of a phase's commands and events.
struct Watch {
    /// First tick the requested controller answered.
    switched: Option<u64>,
    /// The commands to record for a later replay, by tick.
    commands: BTreeMap<u64, [f32; 2]>,
    /// The newest policy version seen answering.
    policy_version: u64,
    /// The learner reported ready (always, outside update phases).
    ready: bool,
}

impl Watch {
    fn command(&mut self, c: &FlapCommand, p: &Phase, start_seq: u64) {
        if c.seq < start_seq {
            return;
        }
        if self.switched.is_none() && answered_by(&c.controller, &p.controller) {
            self.switched = Some(c.seq);
        }
        if c.controller.starts_with("react:") {
            self.policy_version = self.policy_version.max(c.policy_version);
        }
        if p.record_commands && self.switched.is_some() {
            self.commands.entry(c.seq).or_insert(c.action);
        }
    }

    /// The learner's Ready for this phase's episode: the version it released, if named.
    fn event(&mut self, e: &EpisodeEvent, p: &Phase) -> Option<u64> {
        if e.event != PhaseEvent::Ready || e.episode != p.episode {
            return None;
        }
        self.ready = true;
        e.label.strip_prefix('v').and_then(|v| v.parse::<u64>().ok())
    }
}

/// The mode a phase asks for; a replay names the commands its phase recorded.
fn mode_for(p: &Phase, done: &[PhaseOutcome]) -> anyhow::Result<ControlMode> {
    let mut mode = ControlMode {
        t_ns: now_ns(),
        controller: p.controller.clone(),
        deterministic: p.deterministic,
        params: p.params.clone(),
        source: String::new(),
    };
    if p.kind == PhaseKind::Replay {
        let src = p.of.and_then(|o| done.get(o)).and_then(|o| o.commands_file.clone());
        mode.source = src.with_context(|| format!("phase {}: the phase to replay recorded no commands", p.name))?;
        mode.params.clear();
    }
    Ok(mode)
}

/// The phase's start or end on the `episode` topic.
fn phase_event(p: &Phase, event: PhaseEvent, seq: u64) -> EpisodeEvent {
    EpisodeEvent {
        t_ns: now_ns(),
        seq,
        episode: p.episode,
        phase: episode_phase(p.kind),
        event,
        phase_ticks: p.ticks,
        label: p.name.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_ticks_of_a_recording_hold_the_previous_command() {
        let commands: BTreeMap<u64, [f32; 2]> =
            [(10, [0.1, -0.1]), (11, [0.2, -0.2]), (14, [0.5, -0.5]), (15, [0.6, -0.6])].into_iter().collect();
        let (rows, filled) = consecutive_commands(&commands);
        let ticks: Vec<u64> = rows.iter().map(|r| r.0).collect();
        assert_eq!(ticks, [10, 11, 12, 13, 14, 15]);
        assert_eq!(filled, 2);
        assert_eq!(rows[2].1, [0.2, -0.2]);
        assert_eq!(rows[3].1, [0.2, -0.2]);
        assert_eq!(rows[4].1, [0.5, -0.5]);
        assert_eq!(consecutive_commands(&BTreeMap::new()).1, 0);
    }
}
