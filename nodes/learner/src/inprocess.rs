//! `react-learner train --in-process`: N simulator instances (the wake-sim library,
//! different seeds and speeds) stepped in this process with the actor, no bus, the same
//! episode protocol as the tunnel (baseline with neutral flaps, interaction with the
//! stochastic policy, update) and the same episode assembly and reward code as the node.
//! For CPU-only users who want a policy quickly.

use std::io::Write as _;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use react_messages::{EpisodeEvent, EpisodePhase, FlapCommand, PhaseEvent, SensorFrame};
use react_rl::checkpoint::Provenance;
use react_rl::obs::{ObservationSpec, OBS_DIM};
use react_rl::{Actor, Exploration, LstmState, NoiseProcess};
use react_wake_model::WakeModel;
use serde::Serialize;
use tch::{Kind, Tensor};
use tracing::info;

use crate::episode::{Assembler, AssemblyConfig, RecordedEpisode};
use crate::trainer::{Trainer, TrainerConfig};

/// Options of an in-process training run.
#[derive(Debug, Clone)]
pub struct InProcessOptions {
    pub trainer: TrainerConfig,
    pub envs: usize,
    /// Speeds, m/s: env i runs at `speeds[i % len]`.
    pub speeds: Vec<f64>,
    pub seed: u64,
    pub episodes: usize,
    /// Stop after this much wall time (whichever comes first with `episodes`).
    pub max_minutes: Option<f64>,
    pub baseline_ticks: u64,
    pub interaction_ticks: u64,
    pub updates_per_episode: usize,
    /// Output folder: curve.jsonl, learning-curve.png, checkpoints.
    pub out: PathBuf,
    /// Save the learner state and a policy every this many episodes.
    pub checkpoint_every: usize,
    /// How the behaviour policy's noise is correlated in time while collecting.
    pub exploration: Exploration,
    /// Half-width W of a symmetric offset drawn per episode and env from U(−W, W) and added
    /// to both flaps' commands (then clamped to [−1, 1]); what is applied is what is
    /// recorded. 0 = off (the lab's). Varies the held deflection between the episodes a
    /// batch compares, which per-tick noise around a slowly moving mean cannot.
    pub offset_exploration: f64,
    /// Explore with noise of this fixed spread added to the deterministic action tanh(μ)
    /// (after the offset), instead of SAC's sampled action; the mean and offset are held
    /// within ±(1 − 3σ), so the applied spread is the same at every held level (near the
    /// bounds the squash and the clamp shrink SAC's, and the critics credit the level
    /// with the dither it no longer pays for). `None`: SAC's (the lab's).
    pub action_noise: Option<f64>,
}

/// One point of the learning curve (curve.jsonl).
#[derive(Debug, Clone, Serialize)]
pub struct CurvePoint {
    pub episode: usize,
    pub wall_s: f64,
    /// Mean over the envs of the episode return Σ r̃.
    pub episode_return: f64,
    /// Mean over the envs of the interaction's drag change against its baseline, %.
    pub drag_change_pct: f64,
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub alpha: f64,
    /// The policy's entropy `−E[log π]` over the update batches.
    pub entropy: f64,
    /// Std of Q across the ensemble (critic disagreement).
    pub disagreement: f64,
    pub updates: u64,
    /// Mean over the envs of the interaction's mean symmetric command `(a_l + a_r)/2`
    /// (where the policy holds the flaps: near ±1 is near saturation).
    pub sym_mean: f64,
    /// Mean over the envs of the std of the antisymmetric command `(a_l − a_r)/2`.
    pub anti_std: f64,
}

/// `(⟨u_s⟩, std u_a)` of the episodes' commands, averaged over the episodes.
fn command_moments(eps: &[RecordedEpisode]) -> (f64, f64) {
    let one = |e: &RecordedEpisode| {
        let n = e.actions.len().max(1) as f64;
        let sym = e.actions.iter().map(|a| f64::from(a[0] + a[1]) / 2.0).sum::<f64>() / n;
        let anti: Vec<f64> = e.actions.iter().map(|a| f64::from(a[0] - a[1]) / 2.0).collect();
        let m = anti.iter().sum::<f64>() / n;
        (sym, (anti.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt())
    };
    let n = eps.len().max(1) as f64;
    eps.iter().map(one).fold((0.0, 0.0), |(s, a), (s1, a1)| (s + s1 / n, a + a1 / n))
}

struct Env {
    model: WakeModel,
    frame: SensorFrame,
    assembler: Assembler,
}

fn event(episode: u64, phase: EpisodePhase, event: PhaseEvent, seq: u64, ticks: u64) -> EpisodeEvent {
    EpisodeEvent { t_ns: 0, seq, episode, phase, event, phase_ticks: ticks, label: String::new() }
}

/// Runs the loop; returns the curve.
pub fn train(opts: &InProcessOptions) -> anyhow::Result<Vec<CurvePoint>> {
    opts.validate()?;
    std::fs::create_dir_all(&opts.out).with_context(|| format!("creating {}", opts.out.display()))?;
    let mut trainer = Trainer::new(&opts.trainer)?;
    info!(
        device = %trainer.device_name(),
        config = %trainer.describe_with(opts.updates_per_episode),
        envs = opts.envs,
        exploration = %opts.exploration,
        offsets = opts.offset_exploration,
        action_noise = ?opts.action_noise,
        update_to_data = trainer.update_to_data_ratio(
            opts.updates_per_episode,
            opts.interaction_ticks as usize,
            opts.envs * opts.interaction_ticks as usize
        ),
        "in-process training"
    );
    let mut envs = new_envs(opts)?;
    let bar = ProgressBar::with_draw_target(Some(opts.episodes as u64), ProgressDrawTarget::stderr_with_hz(4));
    bar.set_style(
        ProgressStyle::with_template("episode {pos}/{len} {wide_bar} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut curve_file = std::fs::File::create(opts.out.join("curve.jsonl"))?;
    let mut curve = Vec::new();
    // Seeded apart from the simulators' seeds (opts.seed + env index).
    let mut noise = NoiseProcess::new(opts.exploration, 2 * opts.envs, opts.seed ^ 0x9e37_79b9_7f4a_7c15);
    let t_start = Instant::now();
    let deadline = opts.max_minutes.map(|m| t_start + Duration::from_secs_f64(m * 60.0));
    for episode in 1..=opts.episodes {
        if deadline.is_some_and(|d| Instant::now() >= d) {
            info!(episode, "wall-time budget reached");
            break;
        }
        let eps = run_episode(&mut envs, &trainer, &mut noise, episode as u64, opts)?;
        let p = learn_from(&mut trainer, &eps, episode, t_start, opts.updates_per_episode)?;
        writeln!(curve_file, "{}", serde_json::to_string(&p)?)?;
        bar.set_position(episode as u64);
        bar.set_message(format!(
            "return {:+.3}  ΔD {:+.2} %  u_s {:+.2}  critic disagreement {:.3}  α {:.3}  {:.0} s",
            p.episode_return, p.drag_change_pct, p.sym_mean, p.disagreement, p.alpha, p.wall_s
        ));
        info!(
            episode,
            ret = format!("{:.3}", p.episode_return),
            drag_change_pct = format!("{:+.2}", p.drag_change_pct),
            disagreement = format!("{:.4}", p.disagreement),
            "episode"
        );
        curve.push(p);
        if episode % opts.checkpoint_every.max(1) == 0 {
            checkpoint(&trainer, &opts.out, episode)?;
        }
    }
    bar.finish_and_clear();
    checkpoint(&trainer, &opts.out, curve.len())?;
    plot(&curve, &opts.out)?;
    Ok(curve)
}

impl InProcessOptions {
    fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(self.envs >= 1 && self.envs <= 64, "--envs must be 1 to 64, got {}", self.envs);
        anyhow::ensure!(!self.speeds.is_empty(), "give at least one speed");
        anyhow::ensure!(
            (0.0..=2.0).contains(&self.offset_exploration),
            "--offset-exploration must be 0 to 2, got {}",
            self.offset_exploration
        );
        if let Some(sigma) = self.action_noise {
            anyhow::ensure!(sigma > 0.0 && sigma <= 0.3, "--action-noise must be in (0, 0.3], got {sigma}");
        }
        Ok(())
    }
}

/// One simulator per env, env `i` seeded `seed + i` at speed `speeds[i % len]`, stepped
/// once at rest.
fn new_envs(opts: &InProcessOptions) -> anyhow::Result<Vec<Env>> {
    let spec = ObservationSpec::default();
    let mut envs = Vec::with_capacity(opts.envs);
    for i in 0..opts.envs {
        let mut model = WakeModel::paper(opts.seed + i as u64);
        model.set_speed(opts.speeds[i % opts.speeds.len()]).map_err(|e| anyhow::anyhow!("speed: {e}"))?;
        let area = model.rig().frontal_area_m2();
        let assembly = AssemblyConfig {
            reward: opts.trainer.reward,
            max_gap_fraction: 0.0,
            area_m2: area,
            include_evaluation: false,
        };
        let frame = model.step([0.0; 2]);
        envs.push(Env { model, frame, assembler: Assembler::new(spec.clone(), assembly) });
    }
    Ok(envs)
}

/// The loop's episodes into the replay, the updates, and the loop's curve point.
fn learn_from(
    trainer: &mut Trainer,
    eps: &[RecordedEpisode],
    episode: usize,
    t_start: Instant,
    updates: usize,
) -> anyhow::Result<CurvePoint> {
    let n = eps.len().max(1) as f64;
    let ret = eps.iter().map(RecordedEpisode::episode_return).sum::<f64>() / n;
    let dd = eps.iter().map(|e| e.drag_change_pct).sum::<f64>() / n;
    let (sym_mean, anti_std) = command_moments(eps);
    for e in eps {
        trainer.add(e)?;
    }
    let s = trainer.train(updates)?;
    Ok(CurvePoint {
        episode,
        wall_s: t_start.elapsed().as_secs_f64(),
        episode_return: ret,
        drag_change_pct: dd,
        critic_loss: s.critic_loss,
        actor_loss: s.actor_loss,
        alpha: s.alpha,
        entropy: s.entropy,
        disagreement: s.disagreement,
        updates: trainer.updates_done(),
        sym_mean,
        anti_std,
    })
}

fn run_episode(
    envs: &mut [Env],
    trainer: &Trainer,
    noise: &mut NoiseProcess,
    episode: u64,
    opts: &InProcessOptions,
) -> anyhow::Result<Vec<RecordedEpisode>> {
    for e in envs.iter_mut() {
        run_baseline(e, episode, opts);
    }
    // Interaction: the stochastic policy, all envs in one batch, LSTM state carried.
    let actor = trainer.actor();
    let mut state = actor.zero_state(envs.len() as i64);
    let mut prev = vec![0.0f32; 2 * envs.len()];
    let spec = ObservationSpec::default();
    let mut obs = vec![0.0f32; OBS_DIM * envs.len()];
    let mut eps = vec![0.0f32; 2 * envs.len()];
    noise.reset();
    for _ in 0..=opts.interaction_ticks {
        for (i, e) in envs.iter().enumerate() {
            let o = spec.observe(&e.frame).map_err(|err| anyhow::anyhow!("env {i}: {err}"))?;
            obs[i * OBS_DIM..(i + 1) * OBS_DIM].copy_from_slice(&o);
        }
        noise.next_into(&mut eps);
        let actions = policy_actions(actor, &mut state, &obs, &prev, &eps, opts.action_noise.is_some())?;
        let applied = behaviour_actions(&actions, &eps, opts, episode);
        for (i, e) in envs.iter_mut().enumerate() {
            let a = [applied[2 * i], applied[2 * i + 1]];
            let cmd = FlapCommand {
                seq: e.frame.seq,
                t_ns: 0,
                action: a,
                controller: "react".into(),
                policy_version: 0,
                compute_us: 0.0,
            };
            e.assembler.on_frame(&e.frame);
            e.assembler.on_command(&cmd);
            e.model.step_into(a, &mut e.frame);
        }
        prev.copy_from_slice(&applied);
    }
    let mut out = Vec::new();
    for (i, e) in envs.iter_mut().enumerate() {
        // The frame after the last action closes the last step.
        let end = e.frame.seq - 1;
        e.assembler.on_event(&event(episode, EpisodePhase::Interaction, PhaseEvent::End, end, 0));
        match e.assembler.take_ready(u64::MAX, true) {
            Some(Ok(ep)) => out.push(ep),
            Some(Err(err)) => anyhow::bail!("env {i}: {err}"),
            None => anyhow::bail!("env {i}: the interaction produced no episode"),
        }
    }
    Ok(out)
}

/// The episode's baseline phase, flaps neutral (its ⟨|C_d0|⟩ is the reward's reference),
/// then the interaction's start.
fn run_baseline(e: &mut Env, episode: u64, opts: &InProcessOptions) {
    let s0 = e.frame.seq;
    e.assembler.on_event(&event(episode, EpisodePhase::Baseline, PhaseEvent::Start, s0, opts.baseline_ticks));
    for _ in 0..opts.baseline_ticks {
        e.assembler.on_frame(&e.frame);
        e.model.step_into([0.0; 2], &mut e.frame);
    }
    e.assembler.on_event(&event(episode, EpisodePhase::Baseline, PhaseEvent::End, e.frame.seq, 0));
    let start = event(episode, EpisodePhase::Interaction, PhaseEvent::Start, e.frame.seq, opts.interaction_ticks);
    e.assembler.on_event(&start);
}

/// One tick of the actor for every env in one batch (the LSTM state carried in `state`):
/// the deterministic action `tanh μ` when a fixed-spread noise is added later, SAC's sample
/// `tanh(μ + σ·eps)` otherwise.
fn policy_actions(
    actor: &Actor,
    state: &mut LstmState,
    obs: &[f32],
    prev: &[f32],
    eps: &[f32],
    deterministic: bool,
) -> anyhow::Result<Vec<f32>> {
    let n = (prev.len() / 2) as i64;
    tch::no_grad(|| {
        let o = Tensor::from_slice(obs).reshape([n, 1, OBS_DIM as i64]).to_device(actor.device());
        let p = Tensor::from_slice(prev).reshape([n, 1, 2]).to_device(actor.device());
        let (mean, log_std, next) = actor.forward(&o, &p, state);
        *state = next;
        let a = if deterministic {
            mean.tanh()
        } else {
            let e = Tensor::from_slice(eps).reshape([n, 1, 2]).to_device(actor.device());
            react_rl::actor::squashed_from_noise(&mean, &log_std, &e).action
        };
        Ok(Vec::<f32>::try_from(a.to_kind(Kind::Float).to_device(tch::Device::Cpu).flatten(0, -1))?)
    })
}

/// The symmetric offset of env `env` in `episode`: `W·(2u − 1)`, `u` uniform from a hash of
/// the run's seed, the episode and the env (reproducible, independent of the noise stream).
fn episode_offset(opts: &InProcessOptions, episode: u64, env: usize) -> f32 {
    if opts.offset_exploration <= 0.0 {
        return 0.0;
    }
    let mut z =
        opts.seed ^ episode.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ (env as u64).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    // splitmix64's finaliser.
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^= z >> 31;
    let u = (z >> 11) as f64 / (1u64 << 53) as f64;
    (opts.offset_exploration * (2.0 * u - 1.0)) as f32
}

/// The commands applied (and recorded): the policy's, `[l0, r0, l1, r1, …]` per env,
/// shifted by each env's episode offset and clamped; with [`InProcessOptions::action_noise`]
/// σ, the policy's are its mean, held within ±(1 − 3σ) with the offset, plus σ·`noise`.
fn behaviour_actions(policy: &[f32], noise: &[f32], opts: &InProcessOptions, episode: u64) -> Vec<f32> {
    let sigma = opts.action_noise.unwrap_or(0.0) as f32;
    let inner = 1.0 - 3.0 * sigma;
    policy
        .chunks(2)
        .enumerate()
        .flat_map(|(i, a)| {
            let off = episode_offset(opts, episode, i);
            a.iter().zip(&noise[2 * i..2 * i + 2]).map(move |(x, n)| match opts.action_noise {
                Some(_) => ((x + off).clamp(-inner, inner) + sigma * n).clamp(-1.0, 1.0),
                None => (x + off).clamp(-1.0, 1.0),
            })
        })
        .collect()
}

fn checkpoint(trainer: &Trainer, out: &std::path::Path, episode: usize) -> anyhow::Result<()> {
    trainer.save(&out.join("learner"))?;
    let provenance = Provenance {
        source: "in-process".into(),
        episodes: episode as u64,
        updates: trainer.updates_done(),
        data: vec!["react-wake-sim (in-process)".into()],
        software: concat!("react-learner ", env!("CARGO_PKG_VERSION")).into(),
    };
    trainer.policy_checkpoint(episode as u64, provenance)?.save(&out.join("policy.safetensors"))?;
    Ok(())
}

fn plot(curve: &[CurvePoint], out: &std::path::Path) -> anyhow::Result<()> {
    if curve.is_empty() {
        return Ok(());
    }
    use react_analysis::figures::Series;
    use react_analysis::figures::{learning_curve_png, LearningCurve};
    let c = LearningCurve {
        title: "In-process training: return and drag change per episode".into(),
        x_label: "episode".into(),
        y_label: "return (Σ r̃, mean over envs)".into(),
        primary: Series {
            label: "return".into(),
            points: curve.iter().map(|p| (p.episode as f64, p.episode_return)).collect(),
        },
        secondary_y_label: "ΔD (%)".into(),
        secondary: Some(Series {
            label: "ΔD".into(),
            points: curve.iter().map(|p| (p.episode as f64, p.drag_change_pct)).collect(),
        }),
    };
    learning_curve_png(out.join("learning-curve.png"), &c)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(actions: Vec<[f32; 2]>) -> RecordedEpisode {
        RecordedEpisode {
            episode: 1,
            obs: Vec::new(),
            rewards: vec![0.0; actions.len()],
            actions,
            gaps: 0,
            baseline_abs_cd: 0.25,
            u_inf_mps: 15.0,
            drag_change_pct: 0.0,
            first_seq: 0,
            source: String::new(),
        }
    }

    #[test]
    fn command_moments_are_the_symmetric_mean_and_antisymmetric_std_over_envs() {
        // u_s = 0.75 throughout, u_a = ±0.25 (std 0.25); the second env holds neutral.
        let eps = [episode(vec![[1.0, 0.5], [0.5, 1.0]]), episode(vec![[0.0, 0.0], [0.0, 0.0]])];
        let (sym, anti) = command_moments(&eps);
        assert!((sym - 0.375).abs() < 1e-9, "{sym}");
        assert!((anti - 0.125).abs() < 1e-9, "{anti}");
    }

    fn options(w: f64) -> InProcessOptions {
        InProcessOptions {
            trainer: TrainerConfig::default(),
            envs: 2,
            speeds: vec![15.0],
            seed: 1,
            episodes: 1,
            max_minutes: None,
            baseline_ticks: 1,
            interaction_ticks: 1,
            updates_per_episode: 0,
            out: PathBuf::new(),
            checkpoint_every: 1,
            exploration: Exploration::White,
            offset_exploration: w,
            action_noise: None,
        }
    }

    #[test]
    fn episode_offsets_cover_the_band_reproducibly_and_differ_between_envs() {
        let o = options(0.5);
        let draws: Vec<f32> = (1..=200).flat_map(|ep| [episode_offset(&o, ep, 0), episode_offset(&o, ep, 1)]).collect();
        assert!(draws.iter().all(|d| d.abs() < 0.5), "inside ±W");
        let (lo, hi) = draws.iter().fold((1.0f32, -1.0f32), |(l, h), d| (l.min(*d), h.max(*d)));
        assert!(lo < -0.4 && hi > 0.4, "spread over the band: {lo}..{hi}");
        let mean = draws.iter().sum::<f32>() / draws.len() as f32;
        assert!(mean.abs() < 0.06, "centred: {mean}");
        assert_ne!(episode_offset(&o, 7, 0), episode_offset(&o, 7, 1));
        assert_eq!(episode_offset(&o, 7, 1), episode_offset(&options(0.5), 7, 1));
        assert_eq!(episode_offset(&options(0.0), 7, 1), 0.0);
    }

    #[test]
    fn behaviour_actions_shift_each_envs_flaps_by_its_offset_and_clamp() {
        let o = options(0.8);
        let policy = [0.1, -0.2, 0.95, 0.0];
        let (o0, o1) = (episode_offset(&o, 3, 0), episode_offset(&o, 3, 1));
        let expected = [(0.1 + o0).clamp(-1.0, 1.0), (-0.2 + o0).clamp(-1.0, 1.0), (0.95 + o1).clamp(-1.0, 1.0), o1];
        let noise = [0.3; 4];
        assert_eq!(behaviour_actions(&policy, &noise, &o, 3), expected, "SAC's sample: the noise is in it already");
        assert!(o0 != 0.0 && o1 != 0.0);
        assert_eq!(behaviour_actions(&policy, &noise, &options(0.0), 3), policy);
        // Offsets change between episodes.
        assert_ne!(behaviour_actions(&policy, &noise, &o, 4), behaviour_actions(&policy, &noise, &o, 3));
    }

    #[test]
    fn fixed_action_noise_keeps_its_spread_at_every_held_level() {
        let o = InProcessOptions { action_noise: Some(0.05), ..options(0.0) };
        // Means from the centre to the bound: the applied noise is σ·n at each, the mean
        // held within ±(1 − 3σ) = ±0.85.
        for mean in [0.0f32, 0.5, 0.84, 0.95, 1.0, -1.0] {
            let held = mean.clamp(-0.85, 0.85);
            for n in [-2.0f32, -1.0, 0.5, 2.9] {
                let a = behaviour_actions(&[mean, mean, 0.0, 0.0], &[n, -n, 0.0, 0.0], &o, 1);
                assert!((a[0] - (held + 0.05 * n)).abs() < 1e-6, "mean {mean}, noise {n}: {}", a[0]);
                assert!((a[1] - (held - 0.05 * n)).abs() < 1e-6, "mean {mean}, noise {}: {}", -n, a[1]);
            }
        }
        // Beyond 3σ the bound still holds.
        let a = behaviour_actions(&[1.0, 1.0, 0.0, 0.0], &[4.0, 0.0, 0.0, 0.0], &o, 1);
        assert_eq!(a[0], 1.0);
    }
}
