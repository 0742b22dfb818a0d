//! A seeded learning test: SAC with the Mamba critic and the LSTM actor solves a small
//! partially observed task that needs memory, clearly beyond the best memoryless policy.
//!
//! The task ("cue recall"): each episode draws a cue `c = ±1`, visible in the observation
//! at step 0 only. Steps 1..DELAY are a delay (no reward), then during ANSWER steps the
//! reward is `c · a_t` (one action in [−1, 1]). The observation after step 0 carries no
//! information about `c` (it is the same for both cues), so any policy of the current
//! observation alone earns `E[c · a(o_t)] = 0` per answer step: the memoryless bound is 0,
//! exactly. Remembering the cue earns up to ANSWER (one per answer step).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use react_rl::actor::{squashed_sample, Actor, ActorConfig};
use react_rl::critic::{CriticConfig, MambaCriticConfig, MlpCriticConfig};
use react_rl::mamba::MambaConfig;
use react_rl::{Episode, EpisodeMeta, ReplayBuffer, Sac, SacConfig};
use tch::{Device, Kind, Tensor};

const DELAY: usize = 5;
const ANSWER: usize = 6;
const L: usize = 1 + DELAY + ANSWER;
/// [cue (step 0 only), answer-phase flag, t / L].
const OBS: usize = 3;

fn observation(cue: f32, t: usize) -> [f32; OBS] {
    [if t == 0 { cue } else { 0.0 }, if t > DELAY { 1.0 } else { 0.0 }, t as f32 / L as f32]
}

fn reward(cue: f32, t: usize, a: f32) -> f32 {
    if t > DELAY {
        cue * a
    } else {
        0.0
    }
}

/// Runs `cues.len()` episodes at once; returns them and their returns.
fn rollout(actor: &Actor, cues: &[f32], stochastic: bool, first_id: u64) -> (Vec<Episode>, Vec<f32>) {
    let _g = tch::no_grad_guard();
    let b = cues.len();
    let mut state = actor.zero_state(b as i64);
    let mut prev = Tensor::zeros([b as i64, 1, 1], (Kind::Float, Device::Cpu));
    let (mut obs, mut act, mut rew) = (vec![Vec::new(); b], vec![Vec::new(); b], vec![Vec::new(); b]);
    for t in 0..=L {
        let o: Vec<f32> = cues.iter().flat_map(|&c| observation(c, t)).collect();
        for (i, ob) in obs.iter_mut().enumerate() {
            ob.extend_from_slice(&o[i * OBS..(i + 1) * OBS]);
        }
        if t == L {
            break;
        }
        let x = Tensor::from_slice(&o).reshape([b as i64, 1, OBS as i64]);
        let (mean, log_std, next) = actor.forward(&x, &prev, &state);
        state = next;
        let a = if stochastic { squashed_sample(&mean, &log_std).action } else { mean.tanh() };
        let av = Vec::<f32>::try_from(a.flatten(0, -1)).unwrap();
        for i in 0..b {
            act[i].push(av[i]);
            rew[i].push(reward(cues[i], t, av[i]));
        }
        prev = a;
    }
    let returns = rew.iter().map(|r| r.iter().sum()).collect();
    let eps = (0..b)
        .map(|i| {
            let meta = EpisodeMeta {
                id: first_id + i as u64,
                speed_mps: 0.0,
                policy_version: 0,
                source: "cue-recall".into(),
                terminal: true,
            };
            Episode::new(&obs[i], &act[i], &rew[i], (OBS, 1), meta).unwrap()
        })
        .collect();
    (eps, returns)
}

fn mean(v: &[f32]) -> f32 {
    v.iter().sum::<f32>() / v.len() as f32
}

/// Trains SAC with `critic` for 40 rounds (16 stochastic episodes, then 16 updates on
/// batches of 16 whole episodes each) and returns the deterministic policy's mean return
/// over 128 episodes of each cue, before and after.
fn train(critic: CriticConfig, seed: u64) -> (f32, f32) {
    // libtorch's RNG is global: one training at a time, or the tests' draws interleave.
    static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let t0 = std::time::Instant::now();
    // Tiny tensors: one libtorch thread is several times faster than two here (and on a
    // busy CI machine two can be ten times slower).
    tch::set_num_threads(1);
    tch::manual_seed(seed as i64);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let actor = ActorConfig { obs_dim: OBS, act_dim: 1, hidden: 32, lstm_hidden: 32, ..ActorConfig::small() };
    let cfg = SacConfig {
        batch: 16,
        seq_len: None,
        lr_actor: 1e-3,
        lr_critic: 1e-3,
        lr_alpha: 1e-3,
        seed,
        ..SacConfig::paper()
    };
    let mut sac = Sac::new(&actor, &critic, cfg, Device::Cpu).unwrap();
    let mut replay = ReplayBuffer::new(1 << 24);
    let eval_cues: Vec<f32> = (0..256).map(|i| if i % 2 == 0 { 1.0 } else { -1.0 }).collect();
    let (_, before) = rollout(&sac.actor, &eval_cues, false, 0);
    let mut id = 0;
    for round in 0..40 {
        let cues: Vec<f32> = (0..16).map(|_| if rng.gen::<bool>() { 1.0 } else { -1.0 }).collect();
        let (eps, _) = rollout(&sac.actor, &cues, true, id);
        id += eps.len() as u64;
        for e in eps {
            replay.push(e).unwrap();
        }
        let stats = sac.update_from(&replay, 16).unwrap();
        if round % 10 == 9 {
            let (_, r) = rollout(&sac.actor, &eval_cues, false, 0);
            let s = stats.last().unwrap();
            eprintln!(
                "{:?} round {round}: eval return {:.2}, α {:.3}, H {:.2}, Q {:.2}, critic loss {:.2}, {:.1?}",
                critic.kind(),
                mean(&r),
                s.alpha,
                s.entropy,
                s.mean_q,
                s.critic_loss,
                t0.elapsed()
            );
        }
    }
    let (_, after) = rollout(&sac.actor, &eval_cues, false, 0);
    (mean(&before), mean(&after))
}

fn small_critic(mamba: bool) -> CriticConfig {
    if mamba {
        CriticConfig::Mamba(MambaCriticConfig {
            obs_dim: OBS,
            act_dim: 1,
            hidden: 32,
            mamba: MambaConfig { d_model: 16, d_state: 8, ..MambaConfig::small() },
            advantage: false,
        })
    } else {
        CriticConfig::Mlp(MlpCriticConfig { obs_dim: OBS, act_dim: 1, hidden: 32, layers: 2, advantage: false })
    }
}

#[test]
fn sac_with_the_mamba_critic_learns_to_remember_a_cue() {
    // In development runs seeds 0–3 all reached 4.9–5.6 of 6 (the turn comes at rounds
    // 20–25); the MLP control stays at 0.
    let (before, after) = train(small_critic(true), 0);
    eprintln!("Mamba critic: return {before:.2} → {after:.2} (memoryless bound 0, best {ANSWER})");
    assert!(after > 0.5 * ANSWER as f32, "mean return {after} is not clearly above the memoryless bound 0");
}

#[test]
fn the_memoryless_critic_does_not_learn_it() {
    // The control: with the MLP critic (no sequence context) SAC stays at the memoryless
    // bound, so the task does need the critic's memory.
    let (before, after) = train(small_critic(false), 0);
    eprintln!("MLP critic: return {before:.2} → {after:.2} (memoryless bound 0)");
    assert!(after.abs() < 0.1 * ANSWER as f32, "{after}");
}
