//! The SAC update: temperature direction, the behaviour-cloning value, configs, and the
//! learner state's round trip (a resumed learner continues exactly). Small preset, CPU.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use react_rl::actor::{Actor, ActorConfig};
use react_rl::critic::{CriticConfig, CriticKind};
use react_rl::sac::RewardStandardisation;
use react_rl::{Episode, EpisodeMeta, Provenance, ReplayBuffer, Sac, SacConfig, SacError};
use tch::{Device, Kind, Tensor};

fn replay(episodes: u64, l: usize, seed: i64) -> ReplayBuffer {
    tch::manual_seed(seed);
    let mut buf = ReplayBuffer::new(1 << 26);
    for id in 0..episodes {
        let obs = Vec::<f32>::try_from(Tensor::randn([(l as i64 + 1) * 65], (Kind::Float, Device::Cpu))).unwrap();
        let act = Vec::<f32>::try_from(Tensor::rand([l as i64 * 2], (Kind::Float, Device::Cpu)) * 2 - 1).unwrap();
        let rew = Vec::<f32>::try_from(Tensor::randn([l as i64], (Kind::Float, Device::Cpu))).unwrap();
        let meta = EpisodeMeta { id, speed_mps: 15.0, policy_version: 0, source: "test".into(), terminal: false };
        buf.push(Episode::new(&obs, &act, &rew, (65, 2), meta).unwrap()).unwrap();
    }
    buf
}

/// libtorch's RNG is global and the tests of a file run on parallel threads: every test
/// that draws holds this, so each sees only its own draws.
static RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    let guard = RNG.lock().unwrap_or_else(|e| e.into_inner());
    // Small tensors: one libtorch thread is faster than two (and far faster on a busy
    // machine).
    tch::set_num_threads(1);
    guard
}

fn small_sac(cfg: SacConfig, kind: CriticKind) -> Sac {
    tch::manual_seed(11);
    Sac::new(&ActorConfig::small(), &CriticConfig::small(kind), cfg, Device::Cpu).unwrap()
}

fn config() -> SacConfig {
    SacConfig { batch: 3, seq_len: Some(24), burn_in: 4, ..SacConfig::small() }
}

/// Sets the actor's heads to constants: mean `mu`, log-std `log_std`, everywhere.
fn pin_policy(actor: &Actor, mu: f64, log_std: f64) {
    tch::no_grad(|| {
        for (lin, v) in [(&actor.mean, mu), (&actor.log_std, log_std)] {
            let _ = lin.ws.shallow_clone().zero_();
            let _ = lin.bs.as_ref().unwrap().shallow_clone().fill_(v);
        }
    });
}

#[test]
fn temperature_rises_when_entropy_is_below_target_and_falls_above() {
    let _serial = serial();
    let buf = replay(2, 30, 1);
    // log σ = −6: entropy ≈ 2·(−6 + 1.42) ≈ −9.2, below the target (−6 on the small preset).
    let mut sac = small_sac(config(), CriticKind::Mlp);
    let target = sac.target_entropy();
    assert!(target > -9.0 && target < 1.0, "{target}");
    pin_policy(&sac.actor, 0.0, -6.0);
    let a0 = sac.alpha();
    let s = sac.update_from(&buf, 1).unwrap().remove(0);
    assert!(s.entropy < target, "{s:?}");
    assert!(sac.alpha() > a0, "α {a0} → {}", sac.alpha());
    // σ = 1, μ = 0: a tanh-Gaussian close to uniform, entropy ≈ 2·0.7, above the target.
    let mut sac = small_sac(config(), CriticKind::Mlp);
    pin_policy(&sac.actor, 0.0, 0.0);
    let s = sac.update_from(&buf, 1).unwrap().remove(0);
    assert!(s.entropy > target, "{s:?}");
    assert!(sac.alpha() < a0, "α {a0} → {}", sac.alpha());
    // Fixed α does not move.
    let mut sac = small_sac(config().offline(AREA), CriticKind::Mlp);
    sac.update_from(&buf, 2).unwrap();
    assert_eq!(sac.alpha(), 0.1);
}

/// The Ahmed body's frontal area, m² (the lab's offline reward unit).
const AREA: f64 = 0.216 * 0.160;

#[test]
fn offline_behaviour_cloning_term_is_on_sampled_actions() {
    let _serial = serial();
    let buf = replay(1, 2000, 2);
    let mut sac = small_sac(SacConfig { batch: 1, seq_len: None, ..config().offline(AREA) }, CriticKind::Mlp);
    // μ = 0.5, σ = 1: the sampled ã = tanh(0.5 + ε) spreads, so E[(ã − a)²] is
    // E[t²] − 2a·E[t] + a² with t = tanh(0.5 + ε), about 0.3 above (tanh 0.5 − a)².
    pin_policy(&sac.actor, 0.5, 0.0);
    let s = sac.update_from(&buf, 1).unwrap().remove(0);
    let t = (Tensor::randn([1_000_000], (Kind::Double, Device::Cpu)) + 0.5).tanh();
    let (et, et2) = (t.mean(Kind::Double), t.square().mean(Kind::Double));
    let a = buf.episodes().next().unwrap().action.to_kind(Kind::Double);
    let want = (et2 - &a * et * 2.0 + a.square()).mean(Kind::Double).double_value(&[]);
    let at_mean = (&a - 0.5f64.tanh()).square().mean(Kind::Double).double_value(&[]);
    let got = s.bc_loss.expect("bc on offline");
    // 4000 squared errors of spread ≈ 0.5: standard error ≈ 0.008.
    assert!((got - want).abs() < 0.03, "bc {got}, expected {want} (at tanh μ: {at_mean})");
    assert!(want - at_mean > 0.2, "the test separates the two: {want} vs {at_mean}");
    assert_eq!(s.alpha, 0.1);
    // Online: no BC term.
    let mut online = small_sac(config(), CriticKind::Mlp);
    assert!(online.update_from(&buf, 1).unwrap()[0].bc_loss.is_none());
}

#[test]
fn updates_report_finite_stats_for_every_critic_kind_and_aggregation() {
    let _serial = serial();
    let buf = replay(3, 40, 3);
    for kind in [CriticKind::Mamba, CriticKind::Lstm, CriticKind::Mlp] {
        let mut cfg = config();
        cfg.ensemble.critics = 3;
        cfg.ensemble.target = react_rl::TargetAggregation::Redq { subset: 2 };
        let mut sac = small_sac(cfg, kind);
        let stats = sac.update_from(&buf, 2).unwrap();
        let s = &stats[1];
        assert_eq!(s.update, 2);
        assert_eq!(s.target_critics.len(), 2);
        assert!(s.q_std > 0.0, "{kind:?}: independently initialised critics disagree");
        // 3 windows of 24 transitions, 4 of burn-in unless a window starts at step 0.
        assert!([60, 64, 68, 72].contains(&s.transitions), "{}", s.transitions);
        for v in [s.critic_loss, s.actor_loss, s.alpha, s.entropy, s.mean_q, s.q_std, s.target_mean] {
            assert!(v.is_finite(), "{kind:?}: {s:?}");
        }
    }
}

#[test]
fn configs_validate_with_the_field_named() {
    let _serial = serial();
    SacConfig::paper().validate().unwrap();
    SacConfig::small().validate().unwrap();
    let p = SacConfig::paper();
    assert_eq!((p.batch, p.seq_len, p.updates_per_episode, p.gamma, p.tau), (6, None, 40, 0.99, 0.05));
    assert_eq!((p.lr_actor, p.reward_scale, p.ensemble.critics), (3e-4, 10.0, 2));
    let e = SacConfig { tau: 1.5, ..SacConfig::paper() }.validate().unwrap_err();
    assert_eq!(e.field, "tau");
    let mut c = SacConfig::paper();
    c.ensemble.critics = 11;
    assert_eq!(c.validate().unwrap_err().field, "ensemble.critics");
    let e = Sac::new(&ActorConfig::small(), &CriticConfig::small(CriticKind::Mlp), c, Device::Cpu).unwrap_err();
    assert!(e.to_string().contains("sac.ensemble.critics"), "{e}");
    let mut critic = CriticConfig::small(CriticKind::Lstm);
    if let CriticConfig::Lstm(l) = &mut critic {
        l.obs_dim = 64;
    }
    let e = Sac::new(&ActorConfig::small(), &critic, SacConfig::small(), Device::Cpu).unwrap_err();
    assert!(matches!(e, SacError::Config(_)) && e.to_string().contains("obs_dim"), "{e}");
    // The lab's settings in our action units (LEARNING.md).
    assert!((react_rl::sac::lab_target_entropy(2) - (-2.0 - 2.0 * 2.5f64.ln())).abs() < 1e-12);
    let sac = small_sac(SacConfig { target_entropy: None, ..config() }, CriticKind::Mlp);
    assert!((sac.target_entropy() + 3.8326).abs() < 1e-4, "{}", sac.target_entropy());
    assert_eq!(p.reward_standardisation, RewardStandardisation::PerTimeIndex);
    let off = SacConfig::paper().offline(AREA);
    assert_eq!((off.bc_weight, off.reward_scale, off.fixed_alpha), (15.625, AREA, Some(0.1)));
    assert_eq!(off.reward_standardisation, RewardStandardisation::Off);
    // The lab's update-to-data ratio: 40 updates of 6 whole episodes per 4096-tick one.
    assert_eq!(SacConfig::paper().update_to_data_ratio(4096, 4096), 240.0);
    assert_eq!(SacConfig::preset("medium").unwrap(), SacConfig::paper());
    // Small: 4 updates of 4 windows of 224 loss positions, two envs' episodes.
    assert_eq!(SacConfig::small().update_to_data_ratio(4096, 8192), 4.0 * 4.0 * 224.0 / 8192.0);
    // Per time index needs whole episodes and two of them.
    let e = SacConfig { seq_len: Some(256), ..SacConfig::paper() }.validate().unwrap_err();
    assert!(e.field == "reward_standardisation" && e.problem.contains("whole episodes"), "{e}");
    let e = SacConfig { batch: 1, ..SacConfig::paper() }.validate().unwrap_err();
    assert!(e.field == "reward_standardisation" && e.problem.contains("at least 2"), "{e}");
    let json = serde_json::to_string(&SacConfig::small().offline(AREA)).unwrap();
    assert_eq!(serde_json::from_str::<SacConfig>(&json).unwrap(), SacConfig::small().offline(AREA));
    assert!(serde_json::from_str::<SacConfig>(&json.replace("\"gamma\"", "\"gama\"")).is_err());
}

#[test]
fn learner_state_round_trips_and_resumes_exactly() {
    let _serial = serial();
    let buf = replay(3, 40, 4);
    let dir = tempfile::tempdir().unwrap();
    let mut sac = small_sac(config(), CriticKind::Mamba);
    // Observation statistics: carried by the state, untouched by gradient steps.
    sac.actor.merge_obs_stats(&buf.episodes().next().unwrap().obs, 0..64).unwrap();
    let stats = sac.actor.obs_norm.var.copy();
    sac.update_from(&buf, 3).unwrap();
    assert_eq!((&sac.actor.obs_norm.var - &stats).abs().max().double_value(&[]), 0.0);
    assert_ne!(stats.double_value(&[0]), 1.0);
    sac.episodes = 7;
    sac.save(dir.path(), 3, Provenance { source: "test".into(), ..Default::default() }).unwrap();
    let mut back = Sac::load(dir.path(), Device::Cpu).unwrap();
    assert_eq!((back.updates, back.episodes, back.alpha()), (3, 7, sac.alpha()));
    let same = |a: &tch::nn::VarStore, b: &tch::nn::VarStore| {
        let (a, b) = (a.variables(), b.variables());
        assert_eq!(a.len(), b.len());
        for (k, v) in &a {
            assert_eq!((v - &b[k]).abs().max().double_value(&[]), 0.0, "{k}");
        }
    };
    same(&sac.actor.vs, &back.actor.vs);
    for i in 0..2 {
        same(sac.ensemble.critics[i].var_store(), back.ensemble.critics[i].var_store());
        same(sac.ensemble.targets[i].var_store(), back.ensemble.targets[i].var_store());
    }
    // The actor is a policy checkpoint the policy server loads as it is.
    let ckpt = react_rl::Checkpoint::load(&dir.path().join("actor")).unwrap();
    assert_eq!(ckpt.sidecar.version, 3);
    // Same RNG, moments and weights: the next updates are identical.
    tch::manual_seed(99);
    let a = sac.update_from(&buf, 2).unwrap();
    tch::manual_seed(99);
    let b = back.update_from(&buf, 2).unwrap();
    assert_eq!(a, b);
    // A missing file is an error naming it.
    std::fs::remove_file(dir.path().join("target1.safetensors")).unwrap();
    let e = Sac::load(dir.path(), Device::Cpu).unwrap_err().to_string();
    assert!(e.contains("target1"), "{e}");
}

#[test]
fn the_learner_can_move_to_another_thread() {
    fn send<T: Send>() {}
    send::<Sac>();
    send::<ReplayBuffer>();
    send::<Box<dyn react_rl::Critic>>();
}

#[test]
fn the_mean_penalty_pulls_a_saturated_policy_back_towards_the_centre() {
    let _serial = serial();
    let buf = replay(2, 30, 4);
    // μ = 2 everywhere (tanh 2 = 0.96, where the critics' gradient is attenuated 14×).
    let mean_after = |penalty: f64| {
        let mut sac = small_sac(SacConfig { mean_penalty: penalty, ..config() }, CriticKind::Mlp);
        pin_policy(&sac.actor, 2.0, -2.0);
        let first = sac.update_from(&buf, 1).unwrap().remove(0);
        sac.update_from(&buf, 300).unwrap();
        let b = buf
            .sample(
                &sac.sample_spec(),
                &mut <rand_xoshiro::Xoshiro256PlusPlus as rand::SeedableRng>::seed_from_u64(0),
                Device::Cpu,
            )
            .unwrap();
        let (mu, _, _) = sac.actor.forward(&b.obs, &b.prev_action, &sac.actor.zero_state(b.dims().0));
        (first.mean_penalty, mu.abs().mean(Kind::Double).double_value(&[]))
    };
    let (off_stat, off_mu) = mean_after(0.0);
    let (on_stat, on_mu) = mean_after(1.0);
    assert!(off_stat.is_none());
    // E[Σ μ²] at the pinned policy: 2 flaps × 2².
    let on_stat = on_stat.expect("reported when on");
    assert!((on_stat - 8.0).abs() < 1e-4, "{on_stat}");
    assert!(on_mu < 0.7 * off_mu, "penalised mean {on_mu} against unpenalised {off_mu}");
}

#[test]
fn the_mean_target_takes_the_actors_mean_and_leaves_the_entropy_out() {
    let _serial = serial();
    let buf = replay(2, 30, 6);
    let target_mean = |mean_target: bool, alpha: f64, log_std: f64| {
        let mut sac = small_sac(SacConfig { mean_target, fixed_alpha: Some(alpha), ..config() }, CriticKind::Mlp);
        pin_policy(&sac.actor, 1.5, log_std);
        sac.update_from(&buf, 1).unwrap().remove(0).target_mean
    };
    // SAC's soft target moves with α (−γ α log π) and with the spread of the sampled
    // action; the mean target with neither.
    let soft = [target_mean(false, 1.0, -1.0), target_mean(false, 100.0, -1.0), target_mean(false, 1.0, 0.5)];
    let mean = [target_mean(true, 1.0, -1.0), target_mean(true, 100.0, -1.0), target_mean(true, 1.0, 0.5)];
    assert!((soft[1] - soft[0]).abs() > 1.0 && (soft[2] - soft[0]).abs() > 1e-3, "soft: {soft:?}");
    assert!((mean[1] - mean[0]).abs() < 1e-9 && (mean[2] - mean[0]).abs() < 1e-9, "mean: {mean:?}");
}

#[test]
fn the_mean_actor_values_the_mean_action_whatever_the_spread() {
    let _serial = serial();
    let buf = replay(2, 30, 7);
    // α = 0 and the mean target: the critics' update does not see the spread, so the
    // actor loss is −min Q at tanh μ with the mean actor, at the sample without it.
    let actor_loss = |mean_actor: bool, log_std: f64| {
        let cfg = SacConfig { mean_actor, mean_target: true, fixed_alpha: Some(0.0), ..config() };
        let mut sac = small_sac(cfg, CriticKind::Mlp);
        pin_policy(&sac.actor, 0.3, log_std);
        sac.update_from(&buf, 1).unwrap().remove(0).actor_loss
    };
    let sampled = [actor_loss(false, -3.0), actor_loss(false, 0.5)];
    let at_mean = [actor_loss(true, -3.0), actor_loss(true, 0.5)];
    assert!((sampled[1] - sampled[0]).abs() > 1e-3, "sampled: {sampled:?}");
    assert!((at_mean[1] - at_mean[0]).abs() < 1e-9, "at the mean: {at_mean:?}");
}

#[test]
fn the_probe_finds_the_symmetric_command_the_reward_prefers() {
    let _serial = serial();
    // Uniform commands; the reward prefers both flaps at 0.5:
    // r = −(a_l − 0.5)² − (a_r − 0.5)². With γ = 0 a critic regresses r on (s, a).
    tch::manual_seed(5);
    let l = 200usize;
    let mut buf = ReplayBuffer::new(1 << 26);
    for id in 0..8 {
        // Constant states: the critic cannot tell transitions apart but by their command.
        let obs = vec![0.1f32; (l + 1) * 65];
        let act = Vec::<f32>::try_from(Tensor::rand([l as i64 * 2], (Kind::Float, Device::Cpu)) * 2 - 1).unwrap();
        let rew: Vec<f32> = act.chunks(2).map(|a| -(a[0] - 0.5).powi(2) - (a[1] - 0.5).powi(2)).collect();
        let meta = EpisodeMeta { id, speed_mps: 15.0, policy_version: 0, source: "test".into(), terminal: false };
        buf.push(Episode::new(&obs, &act, &rew, (65, 2), meta).unwrap()).unwrap();
    }
    let cfg = SacConfig { gamma: 0.0, lr_critic: 3e-3, ..config() };
    let mut sac = small_sac(cfg, CriticKind::Mlp);
    sac.update_from(&buf, 2000).unwrap();
    let probe = sac.probe_symmetric(&buf, 4, 21).unwrap();
    assert_eq!(probe.points.len(), 21);
    assert_eq!((probe.points[0].u_s, probe.points[20].u_s), (-1.0, 1.0));
    let best = probe.best().unwrap();
    assert!((best.u_s - 0.5).abs() <= 0.2, "critics peak at {best:?}: {:?}", probe.points);
    // The curve falls away from the peak on both sides.
    assert!(probe.points[0].q_min < best.q_min - 0.5 && probe.points[20].q_min < best.q_min - 0.1, "{probe:?}");
    assert!(probe.states > 0 && probe.policy_u_s.abs() < 1.0);
    assert!(sac.probe_symmetric(&buf, 4, 1).is_err());
}

/// `episodes` random episodes whose every action is `held` on both flaps.
fn replay_held(episodes: u64, l: usize, seed: i64, held: f32) -> ReplayBuffer {
    tch::manual_seed(seed);
    let mut buf = ReplayBuffer::new(1 << 26);
    for id in 0..episodes {
        let obs = Vec::<f32>::try_from(Tensor::randn([(l as i64 + 1) * 65], (Kind::Float, Device::Cpu))).unwrap();
        let rew = Vec::<f32>::try_from(Tensor::randn([l as i64], (Kind::Float, Device::Cpu))).unwrap();
        let meta = EpisodeMeta { id, speed_mps: 15.0, policy_version: 0, source: "test".into(), terminal: false };
        buf.push(Episode::new(&obs, &vec![held; l * 2], &rew, (65, 2), meta).unwrap()).unwrap();
    }
    buf
}

#[test]
fn an_advantage_head_is_centred_on_the_actors_mean_action() {
    let _serial = serial();
    let mu = 0.4_f64;
    // Every recorded action is the pinned policy's mean, so the critics' action heads have
    // nothing to learn from (only the state value and the context move); recorded actions
    // elsewhere teach them.
    let moved = |held: f32| {
        tch::manual_seed(11);
        let critic = CriticConfig::small(CriticKind::Mlp).with_advantage(true);
        let mut sac = Sac::new(&ActorConfig::small(), &critic, config(), Device::Cpu).unwrap();
        pin_policy(&sac.actor, mu, -1.0);
        let params = |sac: &Sac| -> Vec<(String, Tensor)> {
            let mut v: Vec<_> = sac.ensemble.critics[0].var_store().variables().into_iter().collect();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            v.into_iter().map(|(k, t)| (k, t.copy())).collect()
        };
        let before = params(&sac);
        sac.update_from(&replay_held(2, 30, 7, held), 1).unwrap();
        let mut change = (0.0_f64, 0.0_f64);
        for ((name, b), (_, a)) in before.iter().zip(params(&sac)) {
            let d = (a - b).abs().max().double_value(&[]);
            let slot = if name.starts_with("value.") { &mut change.0 } else { &mut change.1 };
            *slot = slot.max(d);
        }
        change
    };
    let (value, head) = moved(mu.tanh() as f32);
    assert!(value > 1e-5, "the state value did not learn: {value}");
    assert_eq!(head, 0.0, "the action head learnt from actions at the policy's mean");
    let (_, head) = moved(-0.5);
    assert!(head > 1e-5, "the action head did not learn from actions off the mean: {head}");
}
