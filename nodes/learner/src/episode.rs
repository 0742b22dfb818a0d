//! Episodes from the message stream, the same way live (bus) and offline (MCAP): the
//! baseline phase gives ⟨|C_d0|⟩, the interaction phase gives observations (the shared
//! pipeline), the commands the policy sent and the reward of LEARNING.md, all joined by
//! `seq`. Missing frames or commands are flagged (and held over); an episode with too
//! many is dropped with a reason, never silently used.
//!
//! Alignment: frames s_0..s_L of the interaction (L+1 observations), action a_t = the
//! command answering frame t, reward r_t computed from frame t+1 (the consequence of a_t).

use react_messages::reward::{PowerReward, RewardConfig, RewardInput};
use react_messages::{aero, EpisodeEvent, EpisodePhase, FlapCommand, PhaseEvent, SensorFrame};
use react_rl::obs::{ObservationSpec, OBS_DIM};

/// One interaction phase, ready for the replay buffer.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedEpisode {
    pub episode: u64,
    /// L+1 observations.
    pub obs: Vec<[f32; OBS_DIM]>,
    /// L actions (the policy's commands, before the safety envelope).
    pub actions: Vec<[f32; 2]>,
    /// L rewards r̃ (nondimensional).
    pub rewards: Vec<f32>,
    /// Ticks held over because a frame or a command was missing.
    pub gaps: usize,
    pub baseline_abs_cd: f64,
    pub u_inf_mps: f32,
    /// Mean drag over the interaction relative to the baseline's, %.
    pub drag_change_pct: f64,
    pub first_seq: u64,
    /// Where it was recorded (`rig sim1`; empty when the reader does not say), kept in the
    /// replay buffer's episode metadata.
    pub source: String,
}

impl RecordedEpisode {
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    pub fn episode_return(&self) -> f64 {
        self.rewards.iter().map(|r| f64::from(*r)).sum()
    }
}

/// Why an episode was not kept.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EpisodeError {
    #[error("episode {episode}: no baseline phase before the interaction (the reward needs ⟨|C_d0|⟩)")]
    NoBaseline { episode: u64 },
    #[error("episode {episode}: {gaps} of {ticks} ticks missing a frame or a command (limit {limit:.1} %)")]
    Gaps { episode: u64, gaps: usize, ticks: usize, limit: f64 },
    #[error("episode {episode}: only {ticks} ticks (need at least 2)")]
    TooShort { episode: u64, ticks: usize },
}

/// Settings of the assembly.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AssemblyConfig {
    pub reward: RewardConfig,
    /// Largest share of ticks that may be held over, 0–1.
    pub max_gap_fraction: f64,
    pub area_m2: f32,
    /// Also learn from benchmark `evaluation` phases (each against the baseline phase just
    /// before it): offline, any recorded controller becomes training data.
    pub include_evaluation: bool,
}

/// A baseline phase: frames with `start ≤ seq < end` count (frames can arrive after
/// the events that bound them, and stale ones before).
#[derive(Debug, Default)]
struct Baseline {
    episode: u64,
    start: u64,
    end: Option<u64>,
    sum_abs_cd: f64,
    sum_drag: f64,
    n: u64,
}

#[derive(Debug)]
struct Interaction {
    episode: u64,
    /// The baseline phase before it, taken when it starts (the next baseline may begin
    /// before this interaction's last frames are in, as in a paired benchmark).
    baseline: Option<Baseline>,
    start: u64,
    end: Option<u64>,
    frames: Vec<Option<SensorFrame>>,
    commands: Vec<Option<[f32; 2]>>,
}

/// Assembles episodes from events, frames and commands in any interleaving.
#[derive(Debug)]
pub struct Assembler {
    spec: ObservationSpec,
    config: AssemblyConfig,
    /// The latest baseline phase; it serves the next interaction of its episode.
    baseline: Option<Baseline>,
    current: Option<Interaction>,
    /// Interaction phases longer than this are cut (a lost End event must not eat memory).
    max_ticks: usize,
}

/// Ticks after an interaction's end to wait for its last frames and commands.
pub const SETTLE_TICKS: u64 = 5;

impl Assembler {
    pub fn new(spec: ObservationSpec, config: AssemblyConfig) -> Self {
        Self { spec, config, baseline: None, current: None, max_ticks: 1_000_000 }
    }

    pub fn on_event(&mut self, e: &EpisodeEvent) {
        match (e.phase, e.event) {
            (EpisodePhase::Baseline, PhaseEvent::Start) => {
                self.baseline = Some(Baseline { episode: e.episode, start: e.seq, ..Baseline::default() });
            }
            (EpisodePhase::Baseline, PhaseEvent::End) => {
                if let Some(b) = &mut self.baseline {
                    b.end = Some(e.seq);
                }
            }
            (EpisodePhase::Interaction, PhaseEvent::Start) | (EpisodePhase::Evaluation, PhaseEvent::Start)
                if e.phase == EpisodePhase::Interaction || self.config.include_evaluation =>
            {
                self.current = Some(Interaction {
                    episode: e.episode,
                    baseline: self.baseline.take(),
                    start: e.seq,
                    end: None,
                    frames: Vec::with_capacity(e.phase_ticks as usize + 1),
                    commands: Vec::with_capacity(e.phase_ticks as usize + 1),
                });
            }
            (EpisodePhase::Interaction, PhaseEvent::End) | (EpisodePhase::Evaluation, PhaseEvent::End) => {
                if let Some(c) = &mut self.current {
                    c.end = Some(e.seq);
                }
            }
            _ => {}
        }
    }

    pub fn on_frame(&mut self, f: &SensorFrame) {
        if let Some(b) = self.baseline.as_mut().filter(|b| f.seq >= b.start && b.end.is_none_or(|e| f.seq < e)) {
            let q = aero::dynamic_pressure(f.rho_kgm3, f.u_inf_mps);
            if let Some(cd) = aero::drag_coefficient(f.drag_n, q, self.config.area_m2) {
                b.sum_abs_cd += f64::from(cd.abs());
                b.sum_drag += f64::from(f.drag_n.abs());
                b.n += 1;
            }
        }
        if let Some(c) = &mut self.current {
            if let Some(i) = slot(c, f.seq, self.max_ticks) {
                if c.frames.len() <= i {
                    c.frames.resize(i + 1, None);
                }
                c.frames[i] = Some(f.clone());
            }
        }
    }

    pub fn on_command(&mut self, cmd: &FlapCommand) {
        if let Some(c) = &mut self.current {
            if let Some(i) = slot(c, cmd.seq, self.max_ticks) {
                if c.commands.len() <= i {
                    c.commands.resize(i + 1, None);
                }
                if cmd.action.iter().all(|a| a.is_finite()) {
                    c.commands[i] = Some(cmd.action);
                }
            }
        }
    }

    /// An interaction is open or waiting to be taken.
    pub fn pending(&self) -> bool {
        self.current.is_some()
    }

    /// The finished episode once its end is known and `latest_seq` is past it by
    /// [`SETTLE_TICKS`] (or at once with `force`, e.g. at the end of a recording).
    pub fn take_ready(&mut self, latest_seq: u64, force: bool) -> Option<Result<RecordedEpisode, EpisodeError>> {
        let end = self.current.as_ref()?.end?;
        if !force && latest_seq < end + SETTLE_TICKS {
            return None;
        }
        let c = self.current.take()?;
        Some(self.build(c, end))
    }

    fn build(&mut self, c: Interaction, end: u64) -> Result<RecordedEpisode, EpisodeError> {
        let episode = c.episode;
        // A baseline serves the one interaction after it.
        let (baseline_abs_cd, baseline_drag) = match &c.baseline {
            Some(b) if b.episode == episode && b.n > 0 && b.start < c.start => {
                (b.sum_abs_cd / b.n as f64, b.sum_drag / b.n as f64)
            }
            _ => return Err(EpisodeError::NoBaseline { episode }),
        };
        // Frames start..end-1 are the phase's; frame `end` (if recorded) closes the last step.
        let n_frames = ((end - c.start) as usize + 1).min(c.frames.len().max(1));
        let ticks = n_frames.saturating_sub(1);
        if ticks < 2 {
            return Err(EpisodeError::TooShort { episode, ticks });
        }
        let gaps_error =
            |gaps| EpisodeError::Gaps { episode, gaps, ticks, limit: 100.0 * self.config.max_gap_fraction };
        let (obs, inputs, frame_gaps) = self.observations(&c, n_frames).ok_or_else(|| gaps_error(ticks))?;
        let (actions, command_gaps) = held_actions(&c, ticks);
        let gaps = frame_gaps + command_gaps;
        if gaps as f64 > self.config.max_gap_fraction * ticks as f64 {
            return Err(gaps_error(gaps));
        }
        let mut reward = PowerReward::new(baseline_abs_cd, self.config.area_m2, self.config.reward);
        let mut rewards = Vec::with_capacity(ticks);
        let mut drag_sum = 0.0;
        for x in &inputs[1..] {
            rewards.push(reward.push(*x).unwrap_or(0.0));
            drag_sum += f64::from(x.drag_n.abs());
        }
        let u = inputs.iter().map(|x| x.u_inf_mps).sum::<f32>() / inputs.len() as f32;
        Ok(RecordedEpisode {
            episode,
            obs,
            actions,
            rewards,
            gaps,
            baseline_abs_cd,
            u_inf_mps: u,
            drag_change_pct: 100.0 * (drag_sum / ticks as f64 / baseline_drag - 1.0),
            first_seq: c.start,
            source: String::new(),
        })
    }

    /// The observation and reward input of each of the first `n_frames` frames, a missing or
    /// unusable one holding the last (before the first usable one, the first usable one
    /// stands in), and how many were held; `None` when no frame is usable.
    fn observations(&self, c: &Interaction, n_frames: usize) -> Option<(Vec<[f32; OBS_DIM]>, Vec<RewardInput>, usize)> {
        let observe = |i: usize| {
            c.frames.get(i).and_then(Option::as_ref).and_then(|f| {
                let o = self.spec.observe(f).ok()?;
                Some((o, RewardInput::from_frame(f)))
            })
        };
        let mut gaps = 0usize;
        let mut obs = Vec::with_capacity(n_frames);
        let mut inputs = Vec::with_capacity(n_frames);
        let mut last: Option<([f32; OBS_DIM], RewardInput)> = None;
        for i in 0..n_frames {
            let v = match (observe(i), last) {
                (Some(v), _) => v,
                (None, Some(prev)) => {
                    gaps += 1;
                    prev
                }
                (None, None) => {
                    gaps += 1;
                    (0..n_frames).find_map(observe)?
                }
            };
            last = Some(v);
            obs.push(v.0);
            inputs.push(v.1);
        }
        Some((obs, inputs, gaps))
    }
}

/// The command of each of the `ticks` steps, a missing one holding the last (zero before
/// the first), and how many were held.
fn held_actions(c: &Interaction, ticks: usize) -> (Vec<[f32; 2]>, usize) {
    let mut actions = Vec::with_capacity(ticks);
    let mut prev = [0.0f32; 2];
    let mut gaps = 0;
    for i in 0..ticks {
        match c.commands.get(i).copied().flatten() {
            Some(a) => prev = a,
            None => gaps += 1,
        }
        actions.push(prev);
    }
    (actions, gaps)
}

fn slot(c: &Interaction, seq: u64, max: usize) -> Option<usize> {
    if seq < c.start {
        return None;
    }
    let i = (seq - c.start) as usize;
    let last = c.end.map_or(max, |e| ((e - c.start) as usize).min(max));
    (i <= last).then_some(i)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn frame(seq: u64, drag: f32) -> SensorFrame {
        let mut f = SensorFrame::zeroed(seq, 0, 15.0, 1.2, 1.5e-5);
        f.pressure_pa = [-13.0; 64];
        f.drag_n = drag;
        f
    }

    fn event(episode: u64, phase: EpisodePhase, event: PhaseEvent, seq: u64) -> EpisodeEvent {
        EpisodeEvent { t_ns: 0, seq, episode, phase, event, phase_ticks: 10, label: String::new() }
    }

    fn cmd(seq: u64, a: f32) -> FlapCommand {
        FlapCommand { seq, t_ns: 0, action: [a, -a], controller: "react:v0".into(), policy_version: 0, compute_us: 1.0 }
    }

    fn assembler() -> Assembler {
        let cfg = AssemblyConfig {
            reward: RewardConfig { window_ticks: 1 },
            max_gap_fraction: 0.2,
            area_m2: 0.03456,
            include_evaluation: false,
        };
        Assembler::new(ObservationSpec::default(), cfg)
    }

    #[test]
    fn aligns_actions_with_frames_and_rewards_with_the_next_frame() {
        let mut a = assembler();
        a.on_event(&event(1, EpisodePhase::Baseline, PhaseEvent::Start, 0));
        for s in 0..10 {
            a.on_frame(&frame(s, 1.4));
        }
        a.on_event(&event(1, EpisodePhase::Baseline, PhaseEvent::End, 10));
        a.on_event(&event(1, EpisodePhase::Interaction, PhaseEvent::Start, 10));
        for s in 10..=20 {
            // Drag falls after the first action.
            a.on_frame(&frame(s, if s == 10 { 1.4 } else { 1.3 }));
            a.on_command(&cmd(s, 0.1 * (s - 10) as f32));
        }
        a.on_event(&event(1, EpisodePhase::Interaction, PhaseEvent::End, 20));
        assert!(a.take_ready(21, false).is_none(), "waits for the settle ticks");
        let e = a.take_ready(20 + SETTLE_TICKS, false).unwrap().unwrap();
        assert_eq!((e.obs.len(), e.actions.len(), e.rewards.len(), e.gaps), (11, 10, 10, 0));
        assert!((e.actions[3][0] - 0.3).abs() < 1e-6);
        // r̃ = ⟨|Cd0|⟩ − |Cd| with zero flap power: (1.4 − 1.3)/(q A).
        let q = 0.5 * 1.2 * 15.0 * 15.0;
        let expect = 0.1 / (q * 0.03456);
        assert!((f64::from(e.rewards[0]) - expect).abs() < 1e-4, "{} vs {expect}", e.rewards[0]);
        assert!(e.drag_change_pct < -6.0);
    }

    #[test]
    fn gaps_are_held_over_and_counted_and_too_many_drop_the_episode() {
        let mut a = assembler();
        a.on_event(&event(2, EpisodePhase::Baseline, PhaseEvent::Start, 0));
        a.on_frame(&frame(0, 1.4));
        a.on_event(&event(2, EpisodePhase::Baseline, PhaseEvent::End, 1));
        a.on_event(&event(2, EpisodePhase::Interaction, PhaseEvent::Start, 1));
        for s in 1..=11 {
            if s != 5 {
                a.on_frame(&frame(s, 1.4));
            }
            if s != 7 {
                a.on_command(&cmd(s, 0.5));
            }
        }
        a.on_event(&event(2, EpisodePhase::Interaction, PhaseEvent::End, 11));
        let e = a.take_ready(0, true).unwrap().unwrap();
        assert_eq!(e.gaps, 2);
        assert_eq!(e.actions[6], [0.5, -0.5], "held over");

        // Interaction without its baseline: refused with the reason.
        a.on_event(&event(3, EpisodePhase::Interaction, PhaseEvent::Start, 20));
        for s in 20..=30 {
            a.on_frame(&frame(s, 1.4));
            a.on_command(&cmd(s, 0.1));
        }
        a.on_event(&event(3, EpisodePhase::Interaction, PhaseEvent::End, 30));
        assert_eq!(a.take_ready(40, false).unwrap().unwrap_err(), EpisodeError::NoBaseline { episode: 3 });

        // Half the commands lost: dropped.
        a.on_event(&event(4, EpisodePhase::Baseline, PhaseEvent::Start, 40));
        a.on_frame(&frame(40, 1.4));
        a.on_event(&event(4, EpisodePhase::Baseline, PhaseEvent::End, 41));
        a.on_event(&event(4, EpisodePhase::Interaction, PhaseEvent::Start, 41));
        for s in 41..=51 {
            a.on_frame(&frame(s, 1.4));
            if s % 2 == 0 {
                a.on_command(&cmd(s, 0.1));
            }
        }
        a.on_event(&event(4, EpisodePhase::Interaction, PhaseEvent::End, 51));
        assert!(matches!(a.take_ready(60, false).unwrap(), Err(EpisodeError::Gaps { episode: 4, .. })));
    }

    /// A paired benchmark: the next reference phase starts right after a controlled one,
    /// before that one's settle ticks have passed; each controlled phase keeps its own
    /// reference.
    #[test]
    fn back_to_back_reference_and_evaluation_phases_each_keep_their_baseline() {
        let mut a = assembler();
        a.config.include_evaluation = true;
        let mut built = Vec::new();
        for (k, drag) in [(0u64, 1.4f32), (1, 1.6)] {
            let t0 = k * 21;
            a.on_event(&event(0, EpisodePhase::Baseline, PhaseEvent::Start, t0));
            for s in t0..t0 + 10 {
                a.on_frame(&frame(s, drag));
                if let Some(e) = a.take_ready(s, false) {
                    built.push(e);
                }
            }
            a.on_event(&event(0, EpisodePhase::Baseline, PhaseEvent::End, t0 + 10));
            a.on_event(&event(0, EpisodePhase::Evaluation, PhaseEvent::Start, t0 + 10));
            for s in t0 + 10..=t0 + 20 {
                a.on_frame(&frame(s, drag));
                a.on_command(&cmd(s, 0.1));
            }
            a.on_event(&event(0, EpisodePhase::Evaluation, PhaseEvent::End, t0 + 20));
        }
        built.extend(a.take_ready(0, true));
        let episodes: Vec<RecordedEpisode> = built.into_iter().collect::<Result<_, _>>().unwrap();
        assert_eq!(episodes.len(), 2);
        let ratio = episodes[1].baseline_abs_cd / episodes[0].baseline_abs_cd;
        assert!((ratio - 1.6 / 1.4).abs() < 1e-4, "second reference's drag: ratio {ratio}");
        for e in &episodes {
            assert!(e.drag_change_pct.abs() < 1e-3, "each phase against its own reference: {}", e.drag_change_pct);
        }
    }
}
