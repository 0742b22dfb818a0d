//! Critics: strict causality, configs (presets, serde, validation naming the field),
//! target copies and safetensors round trips. Small preset, CPU.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use react_rl::critic::{copy_of, CriticConfig, CriticKind};
use react_rl::mamba::ScanImpl;
use react_rl::store;
use tch::{Device, Kind, Tensor};

fn inputs(b: i64, l: i64) -> (Tensor, Tensor, Tensor) {
    let o = (Kind::Float, Device::Cpu);
    (Tensor::randn([b, l, 65], o), Tensor::rand([b, l, 2], o) * 2 - 1, Tensor::rand([b, l, 2], o) * 2 - 1)
}

fn max_abs(a: &Tensor) -> f64 {
    a.abs().max().double_value(&[])
}

/// Perturbing every input after τ leaves Q at 0..=τ unchanged; perturbing the input at τ
/// changes Q at τ (the test would pass vacuously for a constant network otherwise).
fn check_causal(cfg: &CriticConfig) {
    tch::manual_seed(3);
    let critic = cfg.build(Device::Cpu).unwrap();
    let (l, tau) = (150, 97);
    let (obs, act, prev) = inputs(2, l);
    let q = critic.forward(&obs, &act, &prev);
    assert_eq!(q.size(), [2, l, 1]);
    let bump = |x: &Tensor, from: i64| {
        let y = x.copy();
        let _ = y
            .narrow(1, from, l - from)
            .g_add_(&(Tensor::randn([2, l - from, x.size()[2]], (Kind::Float, Device::Cpu)) * 3.0));
        y
    };
    let q2 = critic.forward(&bump(&obs, tau + 1), &bump(&act, tau + 1), &bump(&prev, tau + 1));
    let before = max_abs(&(q2.narrow(1, 0, tau + 1) - q.narrow(1, 0, tau + 1)));
    assert!(before == 0.0, "{:?}: Q before τ moved by {before}", cfg.kind());
    let after = max_abs(&(q2.narrow(1, tau + 1, l - tau - 1) - q.narrow(1, tau + 1, l - tau - 1)));
    assert!(after > 1e-4, "{:?}: Q after τ did not move ({after})", cfg.kind());
    // The previous action at τ + 1 reaches Q at τ + 1 through the sequence branch only.
    let q3 = critic.forward(&obs, &act, &bump(&prev, tau + 1));
    let seq = max_abs(&(q3.narrow(1, tau + 1, 1) - q.narrow(1, tau + 1, 1)));
    assert!(seq > 1e-5, "{:?}: a_prev does not reach Q ({seq})", cfg.kind());
}

#[test]
fn mamba_critic_is_strictly_causal() {
    // L = 150 with chunk 64: three chunks, the last one partial.
    check_causal(&CriticConfig::small(CriticKind::Mamba));
}

#[test]
fn lstm_critic_is_strictly_causal() {
    check_causal(&CriticConfig::small(CriticKind::Lstm));
}

#[test]
fn mlp_critic_ignores_the_sequence() {
    tch::manual_seed(4);
    let c = CriticConfig::small(CriticKind::Mlp).build(Device::Cpu).unwrap();
    let (obs, act, prev) = inputs(2, 20);
    let q = c.forward(&obs, &act, &prev);
    let q_shifted = c.forward(&obs.narrow(1, 10, 10), &act.narrow(1, 10, 10), &prev.narrow(1, 10, 10));
    assert!(max_abs(&(q.narrow(1, 10, 10) - q_shifted)) < 1e-6);
}

/// The same critic with each scan: equal Q values, and equal gradients of every
/// parameter (the fused scan's derivative enters through `scan::backward`).
#[test]
fn mamba_critic_with_fused_chunked_and_naive_scans_agree_in_values_and_gradients() {
    tch::manual_seed(5);
    let (obs, act, prev) = inputs(2, 130);
    let mut reference: Option<(Tensor, Vec<(String, Tensor)>)> = None;
    // The first critic's weights are copied into the others: other tests of this binary
    // draw from libtorch's global generator in parallel, so re-seeding would not give
    // every critic the same initial weights.
    let mut weights: Option<std::collections::HashMap<String, Tensor>> = None;
    for scan in [ScanImpl::Naive, ScanImpl::Chunked, ScanImpl::Fused] {
        let mut cfg = CriticConfig::small(CriticKind::Mamba);
        if let CriticConfig::Mamba(m) = &mut cfg {
            m.mamba.scan = scan;
        }
        let critic = cfg.build(Device::Cpu).unwrap();
        match &weights {
            None => {
                weights =
                    Some(critic.var_store().variables().into_iter().map(|(k, v)| (k, v.detach().copy())).collect())
            }
            Some(w) => tch::no_grad(|| {
                for (name, mut v) in critic.var_store().variables() {
                    v.copy_(&w[&name]);
                }
            }),
        }
        let q = critic.forward(&obs, &act, &prev);
        react_rl::scan::backward(&q.square().mean(tch::Kind::Float));
        let mut grads: Vec<(String, Tensor)> =
            critic.var_store().variables().into_iter().map(|(name, v)| (name, v.grad().copy())).collect();
        grads.sort_by(|a, b| a.0.cmp(&b.0));
        match &reference {
            None => reference = Some((q.detach(), grads)),
            Some((q0, g0)) => {
                let d = max_abs(&(q.detach() - q0));
                assert!(d < 1e-4, "{scan:?}: Q differs by {d}");
                for ((name, g), (_, g_ref)) in grads.iter().zip(g0) {
                    assert!(g.defined(), "{scan:?}: {name} has no gradient");
                    let scale = max_abs(g_ref).max(1e-6);
                    let d = max_abs(&(g - g_ref)) / scale;
                    assert!(d < 2e-3, "{scan:?}: gradient of {name} differs by {d} (relative)");
                }
            }
        }
    }
}

#[test]
fn presets_have_the_papers_sizes_and_configs_round_trip_through_json() {
    let paper = CriticConfig::paper(CriticKind::Mamba);
    let CriticConfig::Mamba(m) = &paper else { panic!() };
    assert_eq!((m.hidden, m.mamba.d_model, m.mamba.d_state, m.mamba.d_conv, m.mamba.expand), (512, 512, 64, 4, 2));
    assert_eq!((m.obs_dim, m.act_dim), (65, 2));
    for kind in [CriticKind::Mamba, CriticKind::Lstm, CriticKind::Mlp] {
        for cfg in [CriticConfig::paper(kind), CriticConfig::small(kind)] {
            cfg.validate().unwrap();
            let json = serde_json::to_string(&cfg).unwrap();
            assert_eq!(serde_json::from_str::<CriticConfig>(&json).unwrap(), cfg, "{json}");
        }
    }
    let json = serde_json::to_string(&CriticConfig::small(CriticKind::Mamba)).unwrap();
    assert!(json.contains(r#""kind":"mamba""#), "{json}");
}

#[test]
fn unknown_fields_are_refused_and_validation_names_the_field() {
    let bad = r#"{"kind":"lstm","obs_dim":65,"act_dim":2,"hidden":64,"lstm_hidden":32,"dropout":0.1}"#;
    let e = serde_json::from_str::<CriticConfig>(bad).unwrap_err().to_string();
    assert!(e.contains("dropout"), "{e}");
    let bad = r#"{"kind":"mamba","obs_dim":65,"act_dim":2,"hidden":64,"mamba":{"d_model":32,"d_state":8,"d_conv":4,"expand":2,"d_stat":3}}"#;
    let e = serde_json::from_str::<CriticConfig>(bad).unwrap_err().to_string();
    assert!(e.contains("d_stat"), "{e}");
    let mut cfg = CriticConfig::small(CriticKind::Mamba);
    if let CriticConfig::Mamba(m) = &mut cfg {
        m.mamba.d_state = 0;
    }
    let e = cfg.validate().unwrap_err();
    assert_eq!(e.field, "mamba.d_state", "{e}");
    assert!(cfg.build(Device::Cpu).is_err());
}

#[test]
fn target_copies_and_safetensors_files_reproduce_the_critic() {
    let dir = tempfile::tempdir().unwrap();
    for kind in [CriticKind::Mamba, CriticKind::Lstm, CriticKind::Mlp] {
        tch::manual_seed(6);
        let cfg = CriticConfig::small(kind);
        let c = cfg.build(Device::Cpu).unwrap();
        let (obs, act, prev) = inputs(1, 30);
        let q = c.forward(&obs, &act, &prev);
        let t = copy_of(c.as_ref()).unwrap();
        assert_eq!(max_abs(&(t.forward(&obs, &act, &prev) - &q)), 0.0);
        let path = dir.path().join(format!("{kind:?}.safetensors"));
        store::save_vars(c.var_store(), &path).unwrap();
        let mut fresh = cfg.build(Device::Cpu).unwrap();
        assert!(max_abs(&(fresh.forward(&obs, &act, &prev) - &q)) > 0.0);
        store::load_vars(fresh.var_store_mut(), &path).unwrap();
        assert_eq!(max_abs(&(fresh.forward(&obs, &act, &prev) - &q)), 0.0);
        // Another architecture's file is refused by name, and changes nothing.
        let mut other = CriticConfig::small(if kind == CriticKind::Mlp { CriticKind::Lstm } else { CriticKind::Mlp })
            .build(Device::Cpu)
            .unwrap();
        let before = other.forward(&obs, &act, &prev);
        let e = store::load_vars(other.var_store_mut(), &path).unwrap_err().to_string();
        assert!(e.contains("tensor"), "{e}");
        assert_eq!(max_abs(&(other.forward(&obs, &act, &prev) - before)), 0.0);
    }
}

/// Which branch a critic parameter belongs to: the advantage head's state value, the
/// action head (instant branch and merge, or the MLP's layers), or the sequence branch.
fn branch(name: &str) -> &'static str {
    if name.starts_with("value.") {
        "value"
    } else if ["instant", "merge", "out", "fc"].iter().any(|p| name.starts_with(p)) {
        "head"
    } else {
        "sequence"
    }
}

/// The largest |gradient| per branch after back-propagating `loss` from zeroed grads.
fn grads_by_branch(c: &dyn react_rl::Critic, loss: &Tensor) -> std::collections::BTreeMap<&'static str, f64> {
    for mut v in c.var_store().trainable_variables() {
        v.zero_grad();
    }
    react_rl::scan::backward(loss);
    let mut out = std::collections::BTreeMap::new();
    for (name, v) in c.var_store().variables() {
        let g = v.grad();
        let m = if g.defined() { max_abs(&g) } else { 0.0 };
        let e = out.entry(branch(&name)).or_insert(0.0_f64);
        *e = e.max(m);
    }
    out
}

#[test]
fn an_advantage_head_learns_the_action_only_from_deviations_from_the_policy() {
    for kind in [CriticKind::Mamba, CriticKind::Lstm, CriticKind::Mlp] {
        tch::manual_seed(8);
        let c = CriticConfig::small(kind).with_advantage(true).build(Device::Cpu).unwrap();
        let (obs, act, prev) = inputs(2, 40);
        let loss = |centre: &Tensor| {
            let q = react_rl::action_value(c.as_ref(), &obs, &act, centre, &c.context(&obs, &prev));
            (q - 1.0).square().mean(Kind::Float)
        };
        // Every action as the policy's mean: the action head learns nothing, the value all.
        let at = grads_by_branch(c.as_ref(), &loss(&act));
        assert!(at["value"] > 1e-4, "{kind:?}: {at:?}");
        assert!(at["head"] <= 1e-9 * at["value"], "{kind:?}: the head learnt at the centre: {at:?}");
        // Actions off the policy's: the head learns from the deviation.
        let off = grads_by_branch(c.as_ref(), &loss(&(&act * 0.5)));
        assert!(off["head"] > 1e-4, "{kind:?}: {off:?}");
        if kind != CriticKind::Mlp {
            assert!(at["sequence"] > 1e-4, "{kind:?}: the context reaches the value: {at:?}");
        }
        // The action's gradient is the head's: the centre is a constant even when it is
        // the same tensor (the actor's loss differentiates through the action alone).
        let a = act.copy().set_requires_grad(true);
        let ctx = c.context(&obs, &prev).detach();
        react_rl::action_value(c.as_ref(), &obs, &a, &a, &ctx).sum(Kind::Float).backward();
        let b = act.copy().set_requires_grad(true);
        c.head(&obs, &b, &ctx).sum(Kind::Float).backward();
        let (ga, gb) = (a.grad(), b.grad());
        assert!(max_abs(&gb) > 1e-4, "{kind:?}");
        assert!(max_abs(&(ga - gb)) < 1e-6, "{kind:?}: the centre took part of the action's gradient");
    }
}

#[test]
fn critic_configs_from_before_the_advantage_head_load_without_one() {
    let old = r#"{"kind":"mlp","obs_dim":65,"act_dim":2,"hidden":64,"layers":2}"#;
    let cfg: CriticConfig = serde_json::from_str(old).unwrap();
    assert!(!cfg.advantage());
    assert_eq!(serde_json::to_string(&cfg).unwrap(), old, "a config without the head is written as before");
    let on = cfg.with_advantage(true);
    let json = serde_json::to_string(&on).unwrap();
    assert!(serde_json::from_str::<CriticConfig>(&json).unwrap().advantage(), "{json}");
    let c = on.build(Device::Cpu).unwrap();
    assert!(c.var_store().variables().keys().any(|k| k.starts_with("value.")), "the value branch is in the store");
}
