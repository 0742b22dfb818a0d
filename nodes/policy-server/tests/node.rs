//! The policy server on the in-memory bus: one command per frame, mode switches between
//! ticks, episode resets, policy releases swapped in (and bad ones refused). No network.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use react_messages::*;
use react_policy_server::{run, PolicyServerConfig};
use react_rl::actor::{Actor, ActorConfig};
use react_rl::{Checkpoint, Provenance};
use react_runtime::{Bus, Publisher, Subscriber};
use react_testkit::{eventually, spawn_node, NodeTask};
use tch::Device;

const WAIT: Duration = Duration::from_secs(20);

fn rig() -> RigName {
    RigName::new("sim0").unwrap()
}

struct Harness {
    bus: Bus,
    frames: Publisher<SensorFrame>,
    modes: Publisher<ControlMode>,
    releases: Publisher<PolicyRelease>,
    cmds: Subscriber<FlapCommand>,
    node: NodeTask,
    seq: u64,
}

async fn start(config: PolicyServerConfig) -> Harness {
    let bus = Bus::memory();
    let cmds = bus.subscribe::<FlapCommand>(&topics::cmd(&rig())).await.unwrap();
    let frames = bus.publisher::<SensorFrame>(&topics::sensors(&rig())).await.unwrap();
    let modes = bus.publisher::<ControlMode>(&topics::mode(&rig())).await.unwrap();
    let releases = bus.publisher::<PolicyRelease>(&topics::learner_policy()).await.unwrap();
    let node = spawn_node(&bus, "policy-server", move |b, s| run(config, b, s));
    // Its command publisher is declared after all its subscribers.
    node.publishing(&[topics::cmd(&rig())], WAIT).await;
    Harness { bus, frames, modes, releases, cmds, node, seq: 0 }
}

fn frame(seq: u64) -> SensorFrame {
    let mut f = SensorFrame::zeroed(seq, now_ns(), 15.0, 1.225, 1.5e-5);
    for (k, p) in f.pressure_pa.iter_mut().enumerate() {
        *p = -40.0 - 5.0 * ((k % 8) as f32 - 3.5) + (seq as f32 * 0.1).sin();
    }
    f
}

impl Harness {
    /// Publishes the next frame and returns its command.
    async fn tick(&mut self) -> FlapCommand {
        self.seq += 1;
        self.frames.put(&frame(self.seq)).await.unwrap();
        let c = tokio::time::timeout(WAIT, self.cmds.recv()).await.expect("command in time").unwrap().msg;
        assert_eq!(c.seq, self.seq, "the command answers the frame");
        c
    }

    /// Ticks until a command from `controller` (a mode takes effect between ticks, once
    /// the server has read it), at most 400 ticks 5 ms apart.
    async fn tick_until(&mut self, controller: &str) -> FlapCommand {
        for _ in 0..400 {
            let c = self.tick().await;
            if c.controller == controller {
                return c;
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        panic!("no command from {controller} within 400 ticks");
    }
    async fn mode(&self, controller: &str, params: &[(&str, f64)]) {
        let m = ControlMode {
            t_ns: now_ns(),
            controller: controller.into(),
            deterministic: true,
            params: params.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
            source: String::new(),
        };
        self.modes.put(&m).await.unwrap();
    }
    async fn stop(self) {
        self.node.stop(WAIT).await.unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_frame_is_answered_and_modes_switch_between_ticks() {
    let mut h = start(PolicyServerConfig::default()).await;
    for _ in 0..20 {
        let c = h.tick().await;
        assert_eq!((c.controller.as_str(), c.action), ("neutral", [0.0, 0.0]));
    }
    h.mode("proportional", &[("gain", 20.0)]).await;
    let c = h.tick_until("proportional").await;
    assert!(c.action[0] != 0.0 && c.action[0] == -c.action[1]);
    assert!(c.compute_us >= 0.0 && c.compute_us < 10_000.0);
    // A bad mode is refused and the running controller stays.
    h.mode("loop-shaped", &[("pole1_hz", 90.0)]).await;
    h.mode("magic", &[]).await;
    // Nothing loaded yet. An absence has no event to wait for: give the refusals time to act.
    h.mode("policy", &[]).await;
    tokio::time::sleep(Duration::from_millis(50)).await;
    assert_eq!(h.tick().await.controller, "proportional");
    h.mode("filtered", &[("corner_hz", 3.0)]).await;
    h.tick_until("filtered").await;
    assert_eq!(h.node.stats.counts().4, 0, "no frame skipped");
    h.stop().await;
}

fn checkpoint(seed: i64, version: u64) -> Checkpoint {
    tch::manual_seed(seed);
    let a = Actor::new(ActorConfig::small(), Device::Cpu).unwrap();
    Checkpoint::from_actor(&a, version, Provenance { source: "test".into(), ..Default::default() }).unwrap()
}

/// Serves checkpoints like the learner does, on `react/learner/checkpoint/<version>`.
fn serve(bus: &Bus, ck: Checkpoint, tamper: bool) -> tokio::task::JoinHandle<()> {
    let bus = bus.clone();
    tokio::spawn(async move {
        let mut q = bus.queryable(&topics::learner_checkpoint(ck.sidecar.version)).await.unwrap();
        let mut msg = ck.to_message().unwrap();
        if tamper {
            let n = msg.weights.len();
            msg.weights[n - 1] ^= 1;
        }
        while let Some(query) = q.recv().await {
            query.reply_message(&msg).await.unwrap();
        }
    })
}

fn release(ck: &Checkpoint) -> PolicyRelease {
    PolicyRelease {
        t_ns: now_ns(),
        version: ck.sidecar.version,
        checkpoint_key: topics::learner_checkpoint(ck.sidecar.version),
        sha256: ck.sidecar.sha256.clone(),
        bytes: ck.weights.len() as u64,
        episode: 1,
        config: "small".into(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn releases_swap_in_between_ticks_and_bad_ones_keep_the_old_policy() {
    let dir = tempfile::tempdir().unwrap();
    let v1 = checkpoint(1, 1);
    let path = dir.path().join("v1.safetensors");
    v1.save(&path).unwrap();
    let cfg =
        PolicyServerConfig { controller: "policy".into(), checkpoint: Some(path), ..PolicyServerConfig::default() };
    let mut h = start(cfg).await;
    for _ in 0..10 {
        let c = h.tick().await;
        assert_eq!((c.controller.as_str(), c.policy_version), ("react:v1", 1));
        assert!(c.action.iter().all(|a| a.is_finite() && a.abs() < 1.0));
    }

    // Version 2 is released while frames keep coming: no tick is missed.
    let v2 = checkpoint(2, 2);
    let _srv = serve(&h.bus, v2.clone(), false);
    tokio::time::sleep(Duration::from_millis(50)).await;
    h.releases.put(&release(&v2)).await.unwrap();
    let mut versions = Vec::new();
    for _ in 0..200 {
        versions.push(h.tick().await.policy_version);
        if versions.last() == Some(&2) {
            break;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert_eq!(versions.last(), Some(&2), "version 2 swapped in");
    // An older (valid, served) release must not roll the policy back.
    let _s1 = serve(&h.bus, v1.clone(), false);
    tokio::time::sleep(Duration::from_millis(50)).await;
    let rejected = h.node.stats.rejected_count();
    h.releases.put(&release(&v1)).await.unwrap();
    for _ in 0..40 {
        assert_eq!(h.tick().await.policy_version, 2, "versions only move forward");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert_eq!(h.node.stats.rejected_count(), rejected + 1, "the old release is refused and counted");

    // Version 3 with NaN weights, version 4 whose bytes do not match the announced hash.
    tch::manual_seed(3);
    let a = Actor::new(ActorConfig::small(), Device::Cpu).unwrap();
    let _ = tch::no_grad(|| a.fc2.ws.narrow(0, 0, 1).fill_(f64::NAN));
    let v3 = Checkpoint::from_actor(&a, 3, Provenance::default()).unwrap();
    let v4 = checkpoint(4, 4);
    let _s3 = serve(&h.bus, v3.clone(), false);
    let _s4 = serve(&h.bus, v4.clone(), true);
    tokio::time::sleep(Duration::from_millis(50)).await;
    h.releases.put(&release(&v3)).await.unwrap();
    h.releases.put(&release(&v4)).await.unwrap();
    // A release whose queryable never answers.
    let ghost = PolicyRelease { version: 5, checkpoint_key: topics::learner_checkpoint(5), ..release(&v4) };
    h.releases.put(&ghost).await.unwrap();
    for _ in 0..100 {
        assert_eq!(h.tick().await.policy_version, 2, "the old policy keeps running");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert_eq!(h.node.stats.counts().4, 0, "no frame skipped during the swaps");
    h.stop().await;
}

/// Serves `ck` like [`serve`] and counts the queries it answers.
fn serve_counting(bus: &Bus, ck: Checkpoint) -> Arc<AtomicUsize> {
    let (bus, count) = (bus.clone(), Arc::new(AtomicUsize::new(0)));
    let counted = count.clone();
    tokio::spawn(async move {
        let mut q = bus.queryable(&topics::learner_checkpoint(ck.sidecar.version)).await.unwrap();
        let msg = ck.to_message().unwrap();
        while let Some(query) = q.recv().await {
            counted.fetch_add(1, Ordering::SeqCst);
            query.reply_message(&msg).await.unwrap();
        }
    });
    count
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_release_announced_again_while_it_is_fetched_is_fetched_once_and_not_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v1.safetensors");
    checkpoint(1, 1).save(&path).unwrap();
    let cfg =
        PolicyServerConfig { controller: "policy".into(), checkpoint: Some(path), ..PolicyServerConfig::default() };
    let mut h = start(cfg).await;
    assert_eq!(h.tick().await.policy_version, 1);
    let v2 = checkpoint(2, 2);
    let queries = serve_counting(&h.bus, v2.clone());
    eventually(WAIT, "the checkpoint served", || async {
        h.bus
            .query(&topics::learner_checkpoint(2), None, Duration::from_millis(200))
            .await
            .ok()
            .filter(|r| !r.is_empty())
    })
    .await;
    let served_before = queries.load(Ordering::SeqCst);
    // Learners re-announce their newest version; three announcements arrive at once.
    for _ in 0..3 {
        h.releases.put(&release(&v2)).await.unwrap();
    }
    let mut version = 1;
    for _ in 0..200 {
        version = h.tick().await.policy_version;
        if version == 2 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert_eq!(version, 2, "version 2 swapped in");
    h.releases.put(&release(&v2)).await.unwrap();
    for _ in 0..20 {
        assert_eq!(h.tick().await.policy_version, 2);
    }
    assert_eq!(queries.load(Ordering::SeqCst) - served_before, 1, "one fetch for one version");
    assert_eq!(h.node.stats.rejected_count(), 0, "a repeated announcement is not a refusal");
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_episode_start_resets_the_controller_state() {
    let mut h = start(PolicyServerConfig::default()).await;
    h.mode("filtered", &[("corner_hz", 0.5), ("gain", 10.0)]).await;
    let first = h.tick_until("filtered").await.action;
    let later = {
        for _ in 0..30 {
            h.tick().await;
        }
        h.tick().await.action
    };
    assert!(later[0].abs() > first[0].abs() * 3.0, "the low-pass charges up: {first:?} → {later:?}");
    let episodes = h.bus.publisher::<EpisodeEvent>(&topics::episode(&rig())).await.unwrap();
    let ev = EpisodeEvent {
        t_ns: now_ns(),
        seq: h.seq,
        episode: 2,
        phase: EpisodePhase::Baseline,
        event: PhaseEvent::Start,
        phase_ticks: 100,
        label: String::new(),
    };
    episodes.put(&ev).await.unwrap();
    tokio::time::sleep(Duration::from_millis(50)).await;
    let after = h.tick().await.action;
    assert!(after[0].abs() < later[0].abs() / 3.0, "state cleared: {after:?} vs {later:?}");
    h.stop().await;
}

/// A replay's recording is read while the running controller keeps answering, and a mode
/// that arrives meanwhile wins over it. The recording is a FIFO, so the test decides when
/// the read ends.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replay_is_read_off_the_tick_path_and_a_later_mode_supersedes_it() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("slow.csv");
    assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    std::fs::write(dir.path().join("quick.csv"), "0,0.5,-0.5\n1,0.5,-0.5\n").unwrap();
    let mut config = PolicyServerConfig::default();
    config.baselines.replay.dir = dir.path().display().to_string();
    let mut h = start(config).await;
    let replay = |source: &str| ControlMode {
        t_ns: now_ns(),
        controller: "replay".into(),
        deterministic: true,
        params: Default::default(),
        source: source.into(),
    };
    h.modes.put(&replay("slow.csv")).await.unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    for _ in 0..5 {
        assert_eq!(h.tick().await.controller, "neutral", "ticks go on while the recording is read");
    }
    h.mode("proportional", &[("gain", 20.0)]).await;
    h.tick_until("proportional").await;
    // The read ends; the later mode stays.
    let writer = std::thread::spawn(move || std::fs::write(&fifo, "0,0.9,0.9\n1,0.9,0.9\n").unwrap());
    writer.join().unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    for _ in 0..3 {
        assert_eq!(h.tick().await.controller, "proportional", "a superseded replay does not take over");
    }
    // Outside the directory: refused; inside: plays.
    h.modes.put(&replay("../etc/hostname")).await.unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert_eq!(h.tick().await.controller, "proportional");
    h.modes.put(&replay("quick.csv")).await.unwrap();
    let c = h.tick_until("replay").await;
    assert_eq!(c.action, [0.5, -0.5]);
    h.stop().await;
}
