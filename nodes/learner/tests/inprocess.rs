//! In-process training end to end on the small preset: simulators stepped with the actor,
//! the episode protocol, updates, the curve, the figure and the checkpoints.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use react_learner::inprocess::{train, InProcessOptions};
use react_learner::trainer::{Trainer, TrainerConfig};
use react_rl::Exploration;

#[test]
fn in_process_training_writes_curve_figure_and_resumable_state() {
    let dir = tempfile::tempdir().unwrap();
    let opts = InProcessOptions {
        trainer: TrainerConfig::preset("small", "mamba", 3).unwrap(),
        envs: 2,
        speeds: vec![12.0, 18.0],
        seed: 3,
        episodes: 2,
        max_minutes: None,
        baseline_ticks: 100,
        interaction_ticks: 300,
        updates_per_episode: 2,
        out: dir.path().to_path_buf(),
        checkpoint_every: 1,
        exploration: Exploration::White,
        offset_exploration: 0.0,
        action_noise: None,
    };
    let curve = train(&opts).unwrap();
    assert_eq!(curve.len(), 2);
    for p in &curve {
        assert!(p.episode_return.is_finite() && p.drag_change_pct.is_finite() && p.critic_loss.is_finite(), "{p:?}");
        assert!(p.disagreement.is_finite() && p.disagreement >= 0.0);
    }
    assert_eq!(curve[1].updates, 4);
    let lines = std::fs::read_to_string(dir.path().join("curve.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 2);
    let png = std::fs::read(dir.path().join("learning-curve.png")).unwrap();
    assert!(png.starts_with(b"\x89PNG") && png.len() > 5000);
    // Both envs' episodes are in the buffer of the saved state, and it resumes.
    let t = Trainer::load(&dir.path().join("learner")).unwrap();
    assert_eq!((t.updates_done(), t.buffered_episodes()), (4, 4));
    let ck = react_rl::Checkpoint::load(&dir.path().join("policy.safetensors")).unwrap();
    // The policy carries the normaliser of the taps it was trained on: the simulator's
    // base pressure (Cp ≈ −0.2, fluctuating by a few hundredths), not the identity.
    let actor = ck.to_actor(&react_rl::ObservationSpec::default(), tch::Device::Cpu).unwrap();
    let n = &actor.obs_norm;
    let (mean, var) = (Vec::<f32>::try_from(&n.mean).unwrap(), Vec::<f32>::try_from(&n.var).unwrap());
    assert!(n.count.double_value(&[0]) >= 301.0, "at least one episode merged");
    for k in 0..64 {
        assert!((-0.6..-0.02).contains(&mean[k]) && var[k] > 0.0 && var[k] < 0.01, "tap {k}: {} ± {}", mean[k], var[k]);
    }
    assert_eq!((mean[64], var[64]), (0.0, 1.0), "the Re context is not normalised");
}

#[test]
fn an_interrupted_save_is_resumed_from_its_predecessor_and_a_partial_state_refuses_a_fresh_start() {
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("learner");
    let mut t = Trainer::new(&TrainerConfig::preset("small", "mamba", 3).unwrap()).unwrap();
    assert!(Trainer::locate(&state).unwrap().is_none(), "nothing there: a fresh start is fine");
    t.set_policy_version(4);
    t.save(&state).unwrap();
    t.set_policy_version(5);
    t.save(&state).unwrap();
    assert_eq!(Trainer::locate(&state).unwrap().as_deref(), Some(state.as_path()));
    assert!(!dir.path().join("learner.old").exists() && !dir.path().join("learner.tmp").exists());
    // A crash between the two renames of a save: only the predecessor is complete.
    std::fs::rename(&state, dir.path().join("learner.old")).unwrap();
    let found = Trainer::locate(&state).unwrap().expect("the predecessor");
    assert_eq!(Trainer::load(&found).unwrap().policy_version(), 5);
    // A crash while writing the first state: a half-written folder and nothing complete.
    let other = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(other.path().join("learner.tmp")).unwrap();
    std::fs::write(other.path().join("learner.tmp/learner.json"), "{").unwrap();
    let e = Trainer::locate(&other.path().join("learner")).unwrap_err().to_string();
    assert!(e.contains("incomplete learner state") && e.contains("learner.tmp"), "{e}");
    // A state folder missing its trainer settings is not a state either.
    std::fs::create_dir_all(other.path().join("learner")).unwrap();
    std::fs::write(other.path().join("learner/learner.json"), "{}").unwrap();
    std::fs::remove_dir_all(other.path().join("learner.tmp")).unwrap();
    assert!(Trainer::locate(&other.path().join("learner")).is_err());
}

#[test]
fn without_the_normaliser_the_policy_sees_raw_cp() {
    let dir = tempfile::tempdir().unwrap();
    let trainer = TrainerConfig::preset("small", "mlp", 4).unwrap().with_obs_norm(false).unwrap();
    let opts = InProcessOptions {
        trainer,
        envs: 1,
        speeds: vec![15.0],
        seed: 4,
        episodes: 1,
        max_minutes: None,
        baseline_ticks: 50,
        interaction_ticks: 100,
        updates_per_episode: 1,
        out: dir.path().to_path_buf(),
        checkpoint_every: 1,
        exploration: Exploration::White,
        offset_exploration: 0.0,
        action_noise: None,
    };
    train(&opts).unwrap();
    let ck = react_rl::Checkpoint::load(&dir.path().join("policy.safetensors")).unwrap();
    let actor = ck.to_actor(&react_rl::ObservationSpec::default(), tch::Device::Cpu).unwrap();
    assert_eq!(actor.obs_norm.count.double_value(&[0]), 0.0, "nothing merged");
    assert_eq!(Vec::<f32>::try_from(&actor.obs_norm.mean).unwrap(), vec![0.0; 65]);
}

/// Lag-1 autocorrelation of flap 0's commands, pooled over the buffered episodes of a
/// one-episode run with `exploration`.
fn action_autocorrelation(exploration: Exploration) -> f64 {
    let dir = tempfile::tempdir().unwrap();
    let opts = InProcessOptions {
        trainer: TrainerConfig::preset("small", "mlp", 5).unwrap(),
        envs: 2,
        speeds: vec![15.0],
        seed: 5,
        episodes: 1,
        max_minutes: None,
        baseline_ticks: 50,
        interaction_ticks: 1000,
        updates_per_episode: 1,
        out: dir.path().to_path_buf(),
        checkpoint_every: 1,
        exploration,
        offset_exploration: 0.0,
        action_noise: None,
    };
    train(&opts).unwrap();
    let t = Trainer::load(&dir.path().join("learner")).unwrap();
    let (mut num, mut den, mut n) = (0.0, 0.0, 0);
    for ep in t.replay().episodes() {
        let a: Vec<f32> = Vec::try_from(ep.action.select(1, 0).contiguous()).unwrap();
        let m = a.iter().map(|&x| f64::from(x)).sum::<f64>() / a.len() as f64;
        num += a.windows(2).map(|w| (f64::from(w[0]) - m) * (f64::from(w[1]) - m)).sum::<f64>();
        den += a.iter().map(|&x| (f64::from(x) - m).powi(2)).sum::<f64>();
        n += 1;
    }
    assert_eq!(n, 2, "one episode per env");
    num / den
}

#[test]
fn pink_exploration_correlates_the_collected_actions_in_time_and_white_does_not() {
    let white = action_autocorrelation(Exploration::White);
    let pink = action_autocorrelation(Exploration::Pink);
    assert!(white < 0.3, "white: lag-1 autocorrelation {white:.2}");
    assert!(pink > 0.7, "pink: lag-1 autocorrelation {pink:.2}");
}

#[test]
fn a_replay_budget_is_validated_by_name_and_kept() {
    let small = || TrainerConfig::preset("small", "mamba", 3).unwrap();
    let e = small().with_replay_budget(Some(8)).unwrap_err();
    assert!(format!("{e:#}").contains("replay_budget_mib"), "{e:#}");
    assert_eq!(small().with_replay_budget(Some(64)).unwrap().replay_budget_mib, 64);
    assert_eq!(small().with_replay_budget(None).unwrap().replay_budget_mib, small().replay_budget_mib);
}

#[test]
fn a_saved_learner_keeps_its_critics_advantage_head() {
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("learner");
    let config = TrainerConfig::preset("small", "mlp", 3).unwrap().with_advantage_head(true).unwrap();
    let t = Trainer::new(&config).unwrap();
    assert!(t.describe().contains("advantage head"), "{}", t.describe());
    t.save(&state).unwrap();
    let back = Trainer::load(&state).unwrap();
    assert!(back.describe().contains("advantage head"), "{}", back.describe());
    let plain = Trainer::new(&TrainerConfig::preset("small", "mlp", 3).unwrap().with_advantage_head(false).unwrap());
    assert!(!plain.unwrap().describe().contains("advantage head"));
}
