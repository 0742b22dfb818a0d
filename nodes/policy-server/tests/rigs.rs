//! One policy server answering several rigs on the in-memory bus: each rig's frames get
//! its own rig's commands, the policy rigs of one tick share one batched inference, and
//! each rig keeps its own controller, LSTM state and episode resets.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;

use react_messages::*;
use react_policy_server::policy::{load_file, PolicyController};
use react_policy_server::{run, Controller, PolicyServerConfig};
use react_rl::actor::{Actor, ActorConfig};
use react_rl::{Checkpoint, Precision, Provenance};
use react_runtime::{Bus, Publisher, Subscriber};
use react_testkit::{spawn_node, NodeTask};
use tch::Device;

const WAIT: Duration = Duration::from_secs(20);

fn rig(k: usize) -> RigName {
    RigName::new(format!("sim{k}")).unwrap()
}

/// Rig `k`'s frame `seq`: each rig sees a different flow.
fn frame(k: usize, seq: u64) -> SensorFrame {
    let mut f = SensorFrame::zeroed(seq, now_ns(), 15.0, 1.225, 1.5e-5);
    for (i, p) in f.pressure_pa.iter_mut().enumerate() {
        *p = -40.0 - 5.0 * ((i % 8) as f32 - 3.5) * (1.0 + k as f32) + (seq as f32 * 0.1 + k as f32).sin();
    }
    f
}

struct Rigs {
    bus: Bus,
    frames: Vec<Publisher<SensorFrame>>,
    modes: Vec<Publisher<ControlMode>>,
    episodes: Vec<Publisher<EpisodeEvent>>,
    cmds: Vec<Subscriber<FlapCommand>>,
    node: NodeTask,
}

async fn start(n: usize, config: PolicyServerConfig) -> Rigs {
    let bus = Bus::memory();
    let (mut frames, mut modes, mut episodes, mut cmds) = (vec![], vec![], vec![], vec![]);
    for k in 0..n {
        cmds.push(bus.subscribe::<FlapCommand>(&topics::cmd(&rig(k))).await.unwrap());
        frames.push(bus.publisher::<SensorFrame>(&topics::sensors(&rig(k))).await.unwrap());
        modes.push(bus.publisher::<ControlMode>(&topics::mode(&rig(k))).await.unwrap());
        episodes.push(bus.publisher::<EpisodeEvent>(&topics::episode(&rig(k))).await.unwrap());
    }
    let node = spawn_node(&bus, "policy-server", move |b, s| run(config, b, s));
    let keys: Vec<String> = (0..n).map(|k| topics::cmd(&rig(k))).collect();
    node.publishing(&keys, WAIT).await;
    Rigs { bus, frames, modes, episodes, cmds, node }
}

impl Rigs {
    /// Frame `seq` on each of `rigs` back to back, then their commands.
    async fn tick(&mut self, rigs: &[usize], seq: u64) -> Vec<FlapCommand> {
        for &k in rigs {
            self.frames[k].put(&frame(k, seq)).await.unwrap();
        }
        let mut out = Vec::new();
        for &k in rigs {
            let c = tokio::time::timeout(WAIT, self.cmds[k].recv()).await.expect("command in time").unwrap().msg;
            assert_eq!(c.seq, seq, "rig {k}: the command answers its frame");
            out.push(c);
        }
        out
    }

    async fn mode(&self, k: usize, controller: &str) {
        let m = ControlMode {
            t_ns: now_ns(),
            controller: controller.into(),
            deterministic: true,
            params: Default::default(),
            source: String::new(),
        };
        self.modes[k].put(&m).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
    }

    async fn episode_start(&self, k: usize, seq: u64) {
        let ev = EpisodeEvent {
            t_ns: now_ns(),
            seq,
            episode: 2,
            phase: EpisodePhase::Baseline,
            event: PhaseEvent::Start,
            phase_ticks: 100,
            label: String::new(),
        };
        self.episodes[k].put(&ev).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn policy_file(dir: &std::path::Path) -> std::path::PathBuf {
    tch::manual_seed(5);
    let a = Actor::new(ActorConfig::small(), Device::Cpu).unwrap();
    let ck = Checkpoint::from_actor(&a, 1, Provenance { source: "test".into(), ..Default::default() }).unwrap();
    let path = dir.join("policy.safetensors");
    ck.save(&path).unwrap();
    path
}

fn close(a: [f32; 2], b: [f32; 2]) -> bool {
    a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5)
}

/// The served commands of `rigs` at tick `seq` against each rig's policy alone.
fn check(cmds: &[FlapCommand], rigs: &[usize], seq: u64, alone: &mut [PolicyController]) {
    for (c, &k) in cmds.iter().zip(rigs) {
        let want = alone[k].act(&frame(k, seq)).unwrap();
        assert!(close(c.action, want), "rig {k} tick {seq}: served {:?}, alone {want:?}", c.action);
        assert_eq!(c.controller, "react:v1");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_server_answers_each_rig_with_its_own_state_in_one_batched_inference() {
    let dir = tempfile::tempdir().unwrap();
    let path = policy_file(dir.path());
    let config = PolicyServerConfig {
        rigs: vec!["sim0".into(), "sim1".into(), "sim2".into()],
        controller: "policy".into(),
        checkpoint: Some(path.clone()),
        // Long enough that a loaded test machine still batches frames sent back to back.
        batch_wait_us: 5_000,
        ..PolicyServerConfig::default()
    };
    let mut h = start(3, config).await;
    // What each rig's policy alone would answer: one one-slot controller per rig.
    let mut alone: Vec<PolicyController> = (0..3)
        .map(|_| PolicyController::new(load_file(&path, Precision::F32, 1, 1).unwrap(), true, Default::default()))
        .collect();
    let (mut batched, mut seq) = (0, 0);
    for _ in 0..40 {
        seq += 1;
        let cmds = h.tick(&[0, 1, 2], seq).await;
        check(&cmds, &[0, 1, 2], seq, &mut alone);
        // One inference answered the three frames: the same compute time on each.
        batched += usize::from(cmds.iter().all(|c| c.compute_us == cmds[0].compute_us));
    }
    assert!(batched >= 32, "{batched} of 40 ticks answered by one batched inference");

    // An episode start on rig 1 resets rig 1's LSTM state only.
    h.episode_start(1, seq).await;
    alone[1].reset();
    for _ in 0..10 {
        seq += 1;
        let cmds = h.tick(&[0, 1, 2], seq).await;
        check(&cmds, &[0, 1, 2], seq, &mut alone);
    }

    // Rig 2 switches to a baseline; rigs 0 and 1 stay on the policy, still batched.
    h.mode(2, "proportional").await;
    for _ in 0..10 {
        seq += 1;
        let cmds = h.tick(&[0, 1, 2], seq).await;
        assert_eq!(cmds[2].controller, "proportional");
        check(&cmds[..2], &[0, 1], seq, &mut alone);
    }

    // Rig 1 stops ticking: rig 0 is answered every tick, without waiting for rig 1 once
    // rig 1 has been silent a while (only its first frames wait the batch window).
    let t0 = std::time::Instant::now();
    for _ in 0..60 {
        seq += 1;
        let cmds = h.tick(&[0], seq).await;
        check(&cmds, &[0], seq, &mut alone);
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let per_tick = t0.elapsed() / 60;
    assert!(per_tick < Duration::from_millis(200), "rig 0 answered at {per_tick:?} a tick");
    let misses = h.node.stats.counts().4;
    assert_eq!(misses, 0, "no frame skipped");
    h.node.stop(WAIT).await.unwrap();
    drop(h.bus);
}

#[test]
fn a_server_of_several_rigs_refuses_an_ambiguous_config() {
    use react_runtime::NodeConfig;
    let both = PolicyServerConfig { rig: Some("sim0".into()), rigs: vec!["sim1".into()], ..Default::default() };
    assert_eq!(both.validate().unwrap_err().field, "rig");
    let twice = PolicyServerConfig { rigs: vec!["sim1".into(), "sim1".into()], ..Default::default() };
    assert_eq!(twice.validate().unwrap_err().field, "rigs[1]");
    let bad = PolicyServerConfig { rigs: vec!["sim1".into(), "a/b".into()], ..Default::default() };
    assert_eq!(bad.validate().unwrap_err().field, "rigs[1]");
    let slow = PolicyServerConfig { batch_wait_us: 50_000, ..Default::default() };
    assert_eq!(slow.validate().unwrap_err().field, "batch_wait_us");
    let ok = PolicyServerConfig { rigs: vec!["sim1".into(), "sim0".into()], ..Default::default() };
    assert_eq!(ok.rig_names().unwrap(), vec![rig(1), rig(0)], "the listed order: rig k runs slot k");
    assert_eq!(PolicyServerConfig::default().rig_names().unwrap(), vec![rig(0)]);
}
