//! Ensemble targets against hand-computed values, seeded subset draws, soft updates.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;
use react_rl::ensemble::{pessimism_weights, soft_update, TargetAggregation};
use tch::nn::{Init, VarStore};
use tch::{Device, Kind, Tensor};

fn q(values: &[f32]) -> Tensor {
    Tensor::from_slice(values).reshape([1, values.len() as i64, 1])
}

fn vals(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.flatten(0, -1)).unwrap()
}

/// Three critics over three positions; critic means 1, 2, 3.
fn qs() -> Vec<Tensor> {
    vec![q(&[0.0, 2.0, 1.0]), q(&[3.0, 1.0, 2.0]), q(&[2.0, 4.0, 3.0])]
}

#[test]
fn full_min_is_the_elementwise_minimum() {
    let mask = Tensor::ones([1, 3, 1], (Kind::Float, Device::Cpu));
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
    let (y, used) = TargetAggregation::Min.aggregate(&qs(), &mask, &mut rng);
    assert_eq!(vals(&y), vec![0.0, 1.0, 1.0]);
    assert_eq!(used, vec![0, 1, 2]);
}

#[test]
fn redq_takes_the_min_over_a_seeded_random_subset() {
    let mask = Tensor::ones([1, 3, 1], (Kind::Float, Device::Cpu));
    let agg = TargetAggregation::Redq { subset: 2 };
    let mut seen = std::collections::BTreeSet::new();
    for seed in 0..40 {
        let (y, used) = agg.aggregate(&qs(), &mask, &mut Xoshiro256PlusPlus::seed_from_u64(seed));
        assert_eq!(used.len(), 2);
        assert!(used[0] < used[1]);
        let (a, b) = (vals(&qs()[used[0]]), vals(&qs()[used[1]]));
        let want: Vec<f32> = a.iter().zip(&b).map(|(x, y)| x.min(*y)).collect();
        assert_eq!(vals(&y), want, "subset {used:?}");
        // Same seed, same draw.
        let (_, again) = agg.aggregate(&qs(), &mask, &mut Xoshiro256PlusPlus::seed_from_u64(seed));
        assert_eq!(used, again);
        seen.insert(used);
    }
    assert_eq!(seen.len(), 3, "every pair is drawn: {seen:?}");
    // Subset N is the full min.
    let (y, _) =
        TargetAggregation::Redq { subset: 3 }.aggregate(&qs(), &mask, &mut Xoshiro256PlusPlus::seed_from_u64(0));
    assert_eq!(vals(&y), vec![0.0, 1.0, 1.0]);
}

#[test]
fn pessimism_weights_favour_critics_below_the_mean() {
    // Means 1, 2, 3: mean 2, [mean − Q̄]_+ = 1, 0, 0.
    let w = pessimism_weights(&[1.0, 2.0, 3.0], 1.0);
    let e = std::f64::consts::E;
    let want = [e / (e + 2.0), 1.0 / (e + 2.0), 1.0 / (e + 2.0)];
    for (a, b) in w.iter().zip(want) {
        assert!((a - b).abs() < 1e-12, "{w:?}");
    }
    // β = 0: uniform.
    assert!(pessimism_weights(&[1.0, 2.0, 3.0], 0.0).iter().all(|x| (x - 1.0 / 3.0).abs() < 1e-12));
}

#[test]
fn pessimism_sampling_follows_the_weights_without_replacement() {
    let mask = Tensor::ones([1, 3, 1], (Kind::Float, Device::Cpu));
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(9);
    // One critic, β = 1: critic 0 with probability e/(e+2) ≈ 0.576.
    let agg = TargetAggregation::Pessimism { subset: 1, beta: 1.0 };
    let n = 20_000;
    let zeros = (0..n).filter(|_| agg.select(&[1.0, 2.0, 3.0], &mut rng) == vec![0]).count();
    let e = std::f64::consts::E;
    let p = zeros as f64 / n as f64;
    assert!((p - e / (e + 2.0)).abs() < 0.015, "{p}");
    // β large: always the most pessimistic critic, whose values are the target.
    let agg = TargetAggregation::Pessimism { subset: 1, beta: 100.0 };
    let (y, used) = agg.aggregate(&qs(), &mask, &mut rng);
    assert_eq!(used, vec![0]);
    assert_eq!(vals(&y), vec![0.0, 2.0, 1.0]);
    // Two of three without replacement: distinct, and the min over them.
    let agg = TargetAggregation::Pessimism { subset: 2, beta: 1.0 };
    for _ in 0..50 {
        let (y, used) = agg.aggregate(&qs(), &mask, &mut rng);
        assert_eq!(used.len(), 2);
        assert_ne!(used[0], used[1]);
        let (a, b) = (vals(&qs()[used[0]]), vals(&qs()[used[1]]));
        assert_eq!(vals(&y), a.iter().zip(&b).map(|(x, y)| x.min(*y)).collect::<Vec<_>>());
    }
    // Same seed, same draws.
    let draws = |seed| {
        let mut r = Xoshiro256PlusPlus::seed_from_u64(seed);
        (0..20).map(|_| agg.select(&[1.0, 2.0, 3.0], &mut r)).collect::<Vec<_>>()
    };
    assert_eq!(draws(5), draws(5));
}

#[test]
fn soft_update_moves_the_target_by_tau() {
    let (src, mut dst) = (VarStore::new(Device::Cpu), VarStore::new(Device::Cpu));
    let _ = src.root().var("w", &[2], Init::Const(3.0));
    let _ = dst.root().var("w", &[2], Init::Const(1.0));
    soft_update(&mut dst, &src, 0.05);
    let w = vals(&dst.variables()["w"]);
    assert!(w.iter().all(|x| (x - 1.1).abs() < 1e-6), "{w:?}"); // 0.05·3 + 0.95·1
    soft_update(&mut dst, &src, 1.0);
    assert_eq!(vals(&dst.variables()["w"]), vec![3.0, 3.0]);
}

#[test]
fn aggregation_configs_are_validated() {
    assert!(TargetAggregation::Redq { subset: 3 }.validate(2).is_err());
    assert!(TargetAggregation::Pessimism { subset: 1, beta: f64::NAN }.validate(2).is_err());
    let json = r#"{"kind":"pessimism","subset":2,"beta":0.5}"#;
    let a: TargetAggregation = serde_json::from_str(json).unwrap();
    assert_eq!(a, TargetAggregation::Pessimism { subset: 2, beta: 0.5 });
    assert!(serde_json::from_str::<TargetAggregation>(r#"{"kind":"redq","subset":2,"m":1}"#).is_err());
}

#[test]
fn aggregations_parse_from_their_command_line_form() {
    assert_eq!("min".parse::<TargetAggregation>().unwrap(), TargetAggregation::Min);
    assert_eq!("redq:2".parse::<TargetAggregation>().unwrap(), TargetAggregation::Redq { subset: 2 });
    assert_eq!(
        "pessimism:3:0.5".parse::<TargetAggregation>().unwrap(),
        TargetAggregation::Pessimism { subset: 3, beta: 0.5 }
    );
    for bad in ["max", "redq", "redq:x", "pessimism:2", "pessimism:2:b", "min:1"] {
        let e = bad.parse::<TargetAggregation>().unwrap_err();
        assert!(e.contains(bad), "{bad}: {e}");
    }
}
