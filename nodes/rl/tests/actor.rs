//! The actor: log-prob against a numeric reference, the fused per-tick path against the
//! training network, checkpoints round-tripping and refusing bad ones. Small preset, CPU.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use react_rl::actor::{squashed_from_noise, Actor, ActorConfig};
use react_rl::{ActorStep, BatchRow, Checkpoint, CheckpointError, ObservationSpec, Precision, Provenance};
use tch::{Device, Kind, Tensor};

fn actor(seed: i64) -> Actor {
    tch::manual_seed(seed);
    Actor::new(ActorConfig::small(), Device::Cpu).unwrap()
}

fn values(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.to_kind(Kind::Float).flatten(0, -1)).unwrap()
}

/// log density of a = tanh(u), u ~ N(μ, σ), from the CDF by central differences.
fn numeric_log_density(a: f64, mu: f64, sigma: f64) -> f64 {
    let cdf = |x: f64| {
        let z = (x.atanh() - mu) / sigma;
        0.5 * (1.0 + erf(z / std::f64::consts::SQRT_2))
    };
    let h = 1e-5;
    ((cdf(a + h) - cdf(a - h)) / (2.0 * h)).ln()
}

/// Abramowitz–Stegun 7.1.26 is too coarse here; use the series/continued fraction.
fn erf(x: f64) -> f64 {
    // erf via the complementary error function's Chebyshev fit (Numerical Recipes erfc).
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let r = t
        * (-z * z - 1.265_512_23
            + t * (1.000_023_68
                + t * (0.374_091_96
                    + t * (0.096_784_18
                        + t * (-0.186_288_06
                            + t * (0.278_868_07
                                + t * (-1.135_203_98
                                    + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77)))))))))
            .exp();
    if x >= 0.0 {
        1.0 - r
    } else {
        r - 1.0
    }
}

#[test]
fn log_prob_with_the_tanh_correction_matches_a_numeric_density() {
    let cases = [(0.0, 0.0, 0.3), (0.4, -0.5, 1.0), (-1.0, 0.2, 0.5), (0.1, -1.2, -0.2), (1.5, 0.3, 0.8)];
    for (mu, log_std, eps) in cases {
        let m = Tensor::from_slice(&[mu as f32]).to_kind(Kind::Double);
        let ls = Tensor::from_slice(&[log_std as f32]).to_kind(Kind::Double);
        let e = Tensor::from_slice(&[eps as f32]).to_kind(Kind::Double);
        let s = squashed_from_noise(&m, &ls, &e);
        let a = s.action.double_value(&[0]);
        let lp = s.log_prob.double_value(&[0]);
        let reference = numeric_log_density(a, mu, (log_std as f32 as f64).exp());
        assert!((lp - reference).abs() < 2e-3, "μ {mu} logσ {log_std} ε {eps}: {lp} vs numeric {reference}");
    }
}

#[test]
fn log_prob_sums_over_action_dimensions() {
    let m = Tensor::from_slice(&[0.1f32, -0.3]).reshape([1, 2]);
    let ls = Tensor::from_slice(&[-0.5f32, 0.2]).reshape([1, 2]);
    let e = Tensor::from_slice(&[0.7f32, -0.4]).reshape([1, 2]);
    let both = squashed_from_noise(&m, &ls, &e).log_prob.double_value(&[0, 0]);
    let one = |i: i64| squashed_from_noise(&m.narrow(1, i, 1), &ls.narrow(1, i, 1), &e.narrow(1, i, 1));
    let sum = one(0).log_prob.double_value(&[0, 0]) + one(1).log_prob.double_value(&[0, 0]);
    assert!((both - sum).abs() < 1e-5);
}

/// Tap-like observations: Cp ≈ −0.2 ± 0.02 per tap with a per-tap offset, context 2.16.
fn cp_obs(seed: i64, len: i64) -> Tensor {
    tch::manual_seed(seed);
    let taps = Tensor::randn([len, 64], (Kind::Float, Device::Cpu)) * 0.02 - 0.2
        + Tensor::arange(64, (Kind::Float, Device::Cpu)) * 0.001;
    Tensor::cat(&[taps, Tensor::full([len, 1], 2.16, (Kind::Float, Device::Cpu))], 1)
}

/// An actor whose normaliser has seen 500 ticks of [`cp_obs`].
fn normalised_actor(seed: i64) -> Actor {
    let mut a = actor(seed);
    a.merge_obs_stats(&cp_obs(seed + 100, 500), 0..64).unwrap();
    a
}

#[test]
fn the_observation_normaliser_merges_episodes_into_the_statistics_of_all_ticks() {
    let mut a = actor(21);
    let (x1, x2) = (cp_obs(22, 300), cp_obs(23, 701));
    a.merge_obs_stats(&x1, 0..64).unwrap();
    a.merge_obs_stats(&x2, 0..64).unwrap();
    let all = Tensor::cat(&[x1, x2], 0).to_kind(Kind::Double);
    let mean = values(&all.mean_dim(0, false, Kind::Double));
    let var = values(&all.var_dim(0, false, false));
    let (got_mean, got_var) = (values(&a.obs_norm.mean), values(&a.obs_norm.var));
    for k in 0..64 {
        assert!((got_mean[k] - mean[k]).abs() < 1e-6, "tap {k}: mean {} vs {}", got_mean[k], mean[k]);
        assert!((got_var[k] / var[k] - 1.0).abs() < 1e-4, "tap {k}: var {} vs {}", got_var[k], var[k]);
    }
    // The context channel is left alone; the count is every tick.
    assert_eq!((got_mean[64], got_var[64]), (0.0, 1.0));
    assert_eq!(values(&a.obs_norm.count), vec![1001.0]);
    // Normalised taps are z-scores.
    let z = a.normalise(&cp_obs(24, 2000));
    let z_taps = z.narrow(1, 0, 64);
    assert!(z_taps.mean(Kind::Double).double_value(&[]).abs() < 0.05);
    assert!((z_taps.std(true).double_value(&[]) - 1.0).abs() < 0.05);
    // What cannot be merged is refused.
    assert!(a.merge_obs_stats(&cp_obs(25, 10).unsqueeze(0), 0..64).is_err(), "[1, N, D]");
    assert!(a.merge_obs_stats(&cp_obs(25, 10), 0..66).is_err(), "channels past obs_dim");
}

#[test]
fn the_fused_tick_path_computes_the_training_network() {
    let a = normalised_actor(3);
    let obs = cp_obs(4, 40).unsqueeze(0);
    let mut step = ActorStep::new(&a, Precision::F32, 0).unwrap();
    let mut prev = vec![0f32; 2];
    let mut prev_seq = Vec::new();
    let mut means = Vec::new();
    for t in 0..40 {
        prev_seq.extend_from_slice(&prev);
        let o = values(&obs.narrow(1, t, 1));
        let out = step.step(&o, true).unwrap();
        means.extend_from_slice(&out.mean);
        prev = out.action.to_vec();
    }
    let prev_t = Tensor::from_slice(&prev_seq).reshape([1, 40, 2]);
    let (mean, log_std, _) = tch::no_grad(|| a.forward(&obs, &prev_t, &a.zero_state(1)));
    let reference = values(&mean);
    for (k, (x, y)) in means.iter().zip(&reference).enumerate() {
        assert!((x - y).abs() < 1e-4, "tick {} dim {}: fused {x} vs network {y}", k / 2, k % 2);
    }
    assert!(values(&log_std).iter().all(|v| (-20.0..=2.0).contains(v)));

    // bf16 halves the bytes and stays close.
    let mut bf = ActorStep::new(&a, Precision::Bf16, 0).unwrap();
    assert!(bf.weight_bytes() < step.weight_bytes() * 6 / 10);
    let o = values(&obs.narrow(1, 0, 1));
    let x = bf.step(&o, true).unwrap().mean;
    assert!((x[0] - reference[0]).abs() < 0.05 && (x[1] - reference[1]).abs() < 0.05, "{x:?} vs {reference:?}");

    // int8 weights: a quarter of the bytes, still close over a whole sequence.
    let mut q = ActorStep::new(&a, Precision::Int8, 0).unwrap();
    assert!(q.weight_bytes() < step.weight_bytes() * 35 / 100, "{} vs {}", q.weight_bytes(), step.weight_bytes());
    let mut worst = 0f32;
    for t in 0..40 {
        let o = values(&obs.narrow(1, t, 1));
        let m = q.step(&o, true).unwrap().mean;
        for i in 0..2 {
            worst = worst.max((m[i] - means[t as usize * 2 + i]).abs());
        }
    }
    assert!(worst < 0.05, "int8 path within 0.05 of f32 over 40 ticks: worst {worst}");
}

/// Four slots stepped as batches (some ticks only some slots, one slot reset midway, two
/// of them sampling), each against its own one-slot step fed the same ticks.
fn batch_against_separate_steps(precision: Precision) -> f32 {
    let a = normalised_actor(8);
    let obs: Vec<Tensor> = (0..4).map(|k| cp_obs(30 + k, 30)).collect();
    let mut batch = ActorStep::with_slots(&a, precision, 10, 4).unwrap();
    // Slot k samples with seed + k: its one-slot twin is seeded so.
    let mut single: Vec<ActorStep> = (0..4).map(|k| ActorStep::new(&a, precision, 10 + k).unwrap()).collect();
    let mut worst = 0f32;
    for t in 0..30 {
        // Slot 3 skips every third tick; slot 1 restarts its episode at tick 15.
        let slots: Vec<usize> = (0..4).filter(|&k| k != 3 || t % 3 != 0).collect();
        if t == 15 {
            batch.reset_slot(1);
            single[1].reset();
        }
        let o: Vec<Vec<f32>> = slots.iter().map(|&k| values(&obs[k].get(t))).collect();
        let rows: Vec<BatchRow> =
            slots.iter().zip(&o).map(|(&slot, obs)| BatchRow { slot, obs, deterministic: slot < 2 }).collect();
        let got = batch.step_batch(&rows).unwrap();
        for ((&k, o), got) in slots.iter().zip(&o).zip(got) {
            let want = single[k].step(o, k < 2).unwrap();
            let got = got.unwrap();
            for i in 0..2 {
                worst = worst.max((got.mean[i] - want.mean[i]).abs()).max((got.action[i] - want.action[i]).abs());
            }
        }
    }
    worst
}

#[test]
fn a_batch_of_slots_computes_what_each_slot_alone_would() {
    let f32_worst = batch_against_separate_steps(Precision::F32);
    assert!(f32_worst < 1e-5, "f32: batched and one-slot steps differ by {f32_worst}");
    // bf16/int8 products accumulate in another order in a matrix product: close, not equal.
    for p in [Precision::Bf16, Precision::Int8] {
        let worst = batch_against_separate_steps(p);
        assert!(worst < 0.02, "{p:?}: batched and one-slot steps differ by {worst}");
    }
    // Malformed batches change nothing and say what was wrong.
    let a = actor(9);
    let mut s = ActorStep::with_slots(&a, Precision::F32, 0, 2).unwrap();
    let o = vec![0.1f32; 65];
    let row = |slot| BatchRow { slot, obs: &o, deterministic: true };
    let e = s.step_batch(&[row(0), row(0)]).unwrap_err();
    assert!(e.contains("twice"), "{e}");
    assert!(s.step_batch(&[row(0), row(2)]).unwrap_err().contains("slot 2 of 2"));
    assert!(s.step_batch(&[]).is_err());
    let short = [0.1f32; 64];
    assert!(s.step_batch(&[row(1), BatchRow { slot: 0, obs: &short, deterministic: true }]).is_err());
    let first = s.step_batch(&[row(0), row(1)]).unwrap();
    // The same batch on fresh slots: the same products in the same order (a one-row step
    // takes another kernel, equal only to ~1e-8).
    let mut fresh = ActorStep::with_slots(&a, Precision::F32, 0, 2).unwrap();
    let want = fresh.step_batch(&[row(0), row(1)]).unwrap();
    assert_eq!(
        first[0].as_ref().unwrap().mean,
        want[0].as_ref().unwrap().mean,
        "the refused batches left slot 0 at zero"
    );
    assert!(ActorStep::with_slots(&a, Precision::F32, 0, 0).is_err());
}

#[test]
fn reset_restarts_the_episode() {
    let a = actor(5);
    let mut s = ActorStep::new(&a, Precision::F32, 0).unwrap();
    let o = vec![0.1f32; 65];
    let first = s.step(&o, true).unwrap();
    let second = s.step(&o, true).unwrap();
    assert_ne!(first.mean, second.mean, "the LSTM state and previous action carry over");
    s.reset();
    assert_eq!(s.step(&o, true).unwrap().mean, first.mean);
    assert!(s.step(&[0.0; 64], true).is_err(), "wrong observation length");
}

#[test]
fn stochastic_actions_are_seeded_and_inside_the_range() {
    let a = actor(6);
    let o = vec![0.2f32; 65];
    let run = |seed| {
        let mut s = ActorStep::new(&a, Precision::F32, seed).unwrap();
        (0..50).map(|_| s.step(&o, false).unwrap().action).collect::<Vec<_>>()
    };
    assert_eq!(run(1), run(1));
    assert_ne!(run(1), run(2));
    assert!(run(3).iter().flatten().all(|x| x.abs() < 1.0));
}

/// The ε behind each stochastic action of 2000 ticks (flap 0), recovered from the output.
fn noise_of(a: &Actor, exploration: react_rl::Exploration) -> Vec<f64> {
    let mut s = ActorStep::new(a, Precision::F32, 4).unwrap();
    s.set_exploration(exploration);
    let o = vec![0.2f32; 65];
    (0..2000)
        .map(|_| {
            let out = s.step(&o, false).unwrap();
            let u = f64::from(out.action[0]).atanh();
            (u - f64::from(out.mean[0])) / f64::from(out.log_std[0]).exp()
        })
        .collect()
}

fn lag1(x: &[f64]) -> f64 {
    let m = x.iter().sum::<f64>() / x.len() as f64;
    let v: f64 = x.iter().map(|a| (a - m).powi(2)).sum();
    x.windows(2).map(|w| (w[0] - m) * (w[1] - m)).sum::<f64>() / v
}

#[test]
fn the_tick_path_samples_with_the_configured_noise_in_time() {
    let a = actor(8);
    let white = lag1(&noise_of(&a, react_rl::Exploration::White));
    let red = lag1(&noise_of(&a, react_rl::Exploration::Red { ticks: 20.0 }));
    assert!(white.abs() < 0.1, "white: {white:.2}");
    assert!((red - (-1.0f64 / 20.0).exp()).abs() < 0.05, "red:20: {red:.2}");
}

#[test]
fn a_checkpoint_round_trips_with_identical_outputs() {
    let a = normalised_actor(7);
    let ck = Checkpoint::from_actor(&a, 12, Provenance { source: "test".into(), ..Default::default() }).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("actor-v12.safetensors");
    ck.save(&path).unwrap();
    assert!(dir.path().join("actor-v12.json").is_file());
    let back = Checkpoint::load(&path).unwrap();
    assert_eq!(back, ck);
    let b = back.to_actor(&ObservationSpec::default(), Device::Cpu).unwrap();
    let obs = cp_obs(8, 10).unsqueeze(0);
    let prev = Tensor::zeros([1, 10, 2], (Kind::Float, Device::Cpu));
    let (m1, s1, _) = tch::no_grad(|| a.forward(&obs, &prev, &a.zero_state(1)));
    let (m2, s2, _) = tch::no_grad(|| b.forward(&obs, &prev, &b.zero_state(1)));
    assert_eq!(values(&m1), values(&m2));
    assert_eq!(values(&s1), values(&s2));
    // The normaliser travelled with the weights: the same weights without it differ.
    let raw = actor(7);
    let (m3, _, _) = tch::no_grad(|| raw.forward(&obs, &prev, &raw.zero_state(1)));
    assert_ne!(values(&m1), values(&m3));
    // And over the bus message.
    let msg = ck.to_message().unwrap();
    assert_eq!(Checkpoint::from_message(&msg).unwrap(), ck);
}

fn refused(ck: &Checkpoint) -> String {
    ck.to_actor(&ObservationSpec::default(), Device::Cpu).unwrap_err().to_string()
}

#[test]
fn bad_checkpoints_are_refused_with_a_clear_error() {
    let a = actor(9);
    let good = Checkpoint::from_actor(&a, 1, Provenance::default()).unwrap();

    // Wrong input size.
    tch::manual_seed(1);
    let wide = Actor::new(ActorConfig { obs_dim: 66, ..ActorConfig::small() }, Device::Cpu).unwrap();
    let mut ck = Checkpoint::from_actor(&wide, 2, Provenance::default()).unwrap();
    ck.sidecar.observation.dim = 66;
    assert!(refused(&ck).contains("66"), "{}", refused(&ck));
    let mut ck = Checkpoint::from_actor(&wide, 2, Provenance::default()).unwrap();
    assert!(refused(&ck).contains("network input is 66"), "{}", refused(&ck));
    // A sidecar that lies about the shapes.
    ck.sidecar.config.obs_dim = 65;
    assert!(refused(&ck).contains("shape"), "{}", refused(&ck));

    // NaN weights.
    let _ = tch::no_grad(|| a.fc1.ws.narrow(0, 0, 1).fill_(f64::NAN));
    let nan = Checkpoint::from_actor(&a, 3, Provenance::default()).unwrap();
    let msg = refused(&nan);
    assert!(msg.contains("fc1.weight") && msg.contains("non-finite"), "{msg}");

    // Tampered bytes.
    let mut bytes = good.weights.clone();
    let n = bytes.len();
    bytes[n - 1] ^= 0xff;
    let sidecar = serde_json::to_string(&good.sidecar).unwrap();
    assert!(matches!(Checkpoint::from_parts(&sidecar, bytes), Err(CheckpointError::Hash { .. })));
    // Another format.
    let other = sidecar.replace("react-actor/2", "react-critic/1");
    assert!(matches!(Checkpoint::from_parts(&other, good.weights.clone()), Err(CheckpointError::Format { .. })));
    // Missing files name the path.
    let e = Checkpoint::load(std::path::Path::new("/nonexistent/actor.safetensors")).unwrap_err().to_string();
    assert!(e.contains("/nonexistent/actor.json"), "{e}");
}
