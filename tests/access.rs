//! An authenticated graph as `react up` starts it: the loop runs with every node joined as
//! itself; a command from an identity that may not publish `cmd`, and from a process with
//! no credentials, never reaches the flaps; any identity can engage the e-stop, but only an
//! operator can release it (an observer claiming the operator's name cannot).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use nix::sys::signal::Signal;
use react_messages::topics::Endpoint;
use react_messages::*;
use react_runtime::{Bus, BusArgs, Mode, SubscribeOptions, Subscriber};
use support::*;

const HOLD: [f32; 2] = [0.8, -0.8];
const ROGUE: [f32; 2] = [0.1, 0.1];

fn manifest(dir: &Path, replay: &Path) -> PathBuf {
    write_manifest(
        dir,
        &format!(
            r#"
name = "access-test"
[bus]
router = {{ host = "local" }}
[bus.access]
dir = "access"
operators = ["ada"]
[hosts.local]

[[node]]
name = "policy-server"
bin = "react-policy-server"
[node.config]
rig = "sim0"
controller = "replay"
[node.config.baselines.replay]
path = {replay:?}

[[node]]
name = "actuator-bridge"
bin = "react-actuator-bridge"
[node.config]
rig = "sim0"
operators = ["ada"]

[[node]]
name = "wake-sim"
bin = "react-wake-sim"
[node.config]
rig = "sim0"
clock = "realtime"
"#,
            replay = replay.display().to_string()
        ),
    )
}

fn as_user(ep: &str, dir: &Path, user: &str) -> BusArgs {
    BusArgs { access: Some(dir.join("access")), user: Some(user.into()), ..BusArgs::connect_to(ep, Mode::Client) }
}

async fn next(sp: &mut Subscriber<FlapSetpoint>) -> [f32; 2] {
    tokio::time::timeout(Duration::from_secs(10), sp.recv()).await.expect("setpoint within 10 s").unwrap().msg.action
}

/// Waits (bounded) until the flaps hold `want`.
async fn until_setpoint(sp: &mut Subscriber<FlapSetpoint>, want: [f32; 2], what: &str) {
    for _ in 0..3000 {
        if next(sp).await == want {
            return;
        }
    }
    panic!("{what}: the setpoint never became {want:?}");
}

/// Answers 200 ticks with `ROGUE` before they open (on an open bus that wins every tick,
/// see tests/safety.rs) and returns how many commanded setpoints left the controller's hold.
async fn rogue_commands(rogue: &Bus, sp: &mut Subscriber<FlapSetpoint>) -> usize {
    let rig = RigName::new("sim0").unwrap();
    let p = rogue.publisher::<FlapCommand>(&topics::cmd(&rig)).await.unwrap();
    let mut frames = rogue.subscribe::<SensorFrame>(&topics::sensors(&rig)).await.unwrap();
    let mut moved = 0;
    for _ in 0..200 {
        let f = tokio::time::timeout(Duration::from_secs(5), frames.recv())
            .await
            .expect("frames reach the rogue")
            .unwrap()
            .msg;
        let c = FlapCommand {
            seq: f.seq + 1,
            t_ns: now_ns(),
            action: ROGUE,
            controller: "rogue".into(),
            policy_version: 0,
            compute_us: 0.0,
        };
        p.put(&c).await.unwrap();
        // A command other than the controller's hold that the envelope passed (ok, slew,
        // clamped): the rogue's. A stale hold or ramp of a late tick is not a command.
        while let Some(s) = sp.try_recv() {
            let commanded = matches!(s.msg.reason, SetpointReason::Ok | SetpointReason::Slew | SetpointReason::Clamped);
            moved += usize::from(commanded && s.msg.action != HOLD);
        }
    }
    moved
}

fn estop(ep: &str, dir: &Path, args: &[&str]) -> (bool, String) {
    let out = Command::new(react_bin())
        .current_dir(dir)
        .arg("estop")
        .args(args)
        .args(["--rig", "sim0", "--connect", ep, "--bus-access", "access"])
        .output()
        .unwrap();
    (out.status.success(), format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
}

fn latch_id(status: &str) -> String {
    let v: serde_json::Value =
        serde_json::from_str(status.trim()).unwrap_or_else(|e| panic!("status JSON: {e}: {status}"));
    v["latch"]["id"].as_u64().unwrap_or_else(|| panic!("no latch in {status}")).to_string()
}

/// Two graphs of processes at once on two cores would only slow each other down.
static ONE_GRAPH_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_passwords_only_the_graph_drives_the_flaps_and_only_an_operator_releases_the_estop() {
    let _turn = ONE_GRAPH_AT_A_TIME.lock().await;
    authenticated_graph(&free_endpoint(), |_, _| async {}).await;
}

/// The same on `tls/` endpoints, where each identity shows its own certificate; besides,
/// a process with a certificate from another CA, or with none, gets no frame.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_certificates_only_the_graph_drives_the_flaps_and_only_an_operator_releases_the_estop() {
    let _turn = ONE_GRAPH_AT_A_TIME.lock().await;
    let ep = free_endpoint().replace("tcp/", "tls/");
    authenticated_graph(&ep, |ep, graph_dir| async move {
        let other = tempfile::tempdir().unwrap();
        let m = manifest(other.path(), &other.path().join("none.csv"));
        let init = Command::new(react_bin()).current_dir(other.path()).args(["access", "init"]).arg(&m).output();
        assert!(init.unwrap().status.success());
        // Both trust this graph's CA (so they reach the router); one shows a certificate
        // named "observer" from the other CA, one shows none.
        let ca = graph_dir.join("access/certs/ca.pem");
        let certs = other.path().join("access/certs");
        let impostor =
            tls_client(other.path(), "impostor", &ca, Some((&certs.join("observer.pem"), &certs.join("observer.key"))));
        let anonymous = tls_client(other.path(), "anonymous", &ca, None);
        for (who, zenoh_config) in
            [("another CA's \"observer\"", impostor), ("a client without a certificate", anonymous)]
        {
            let args = BusArgs { zenoh_config: Some(zenoh_config), ..BusArgs::connect_to(ep.clone(), Mode::Client) };
            assert_eq!(frames_within(&args, Duration::from_secs(2)).await, 0, "{who} received frames");
        }
    })
    .await;
}

/// A zenoh config file for a TLS client that trusts `ca` and shows `identity` (certificate,
/// key) or nothing.
fn tls_client(dir: &Path, name: &str, ca: &Path, identity: Option<(&Path, &Path)>) -> PathBuf {
    let mut tls = serde_json::json!({ "root_ca_certificate": ca, "enable_mtls": identity.is_some() });
    if let Some((cert, key)) = identity {
        tls["connect_certificate"] = serde_json::json!(cert);
        tls["connect_private_key"] = serde_json::json!(key);
    }
    let path = dir.join(format!("{name}.json5"));
    let config = serde_json::json!({ "transport": { "link": { "tls": tls } } });
    std::fs::write(&path, config.to_string()).unwrap();
    path
}

/// Frames `args` receives in `wait` (0 when it cannot even open a session).
async fn frames_within(args: &BusArgs, wait: Duration) -> usize {
    let Ok(bus) = Bus::open(args).await else { return 0 };
    let mut frames = bus.subscribe_raw("react/**", SubscribeOptions::default()).await.unwrap();
    let mut got = 0;
    while tokio::time::timeout(wait, frames.recv()).await.is_ok_and(|m| m.is_some()) {
        got += 1;
        if got > 10 {
            break;
        }
    }
    bus.close(Duration::from_secs(1)).await.ok();
    got
}

/// The authenticated graph on `ep`: the observer sees the loop, cannot drive the flaps or
/// release the e-stop; a stranger gets nothing; `more` runs once the loop runs.
async fn authenticated_graph<F, Fut>(ep: &str, more: F)
where
    F: FnOnce(String, PathBuf) -> Fut,
    Fut: std::future::Future<Output = ()>,
{
    let ep = ep.to_string();
    let dir = tempfile::tempdir().unwrap();
    let replay = dir.path().join("hold.csv");
    std::fs::write(&replay, (0..100_000).map(|i| format!("{i},{},{}\n", HOLD[0], HOLD[1])).collect::<String>())
        .unwrap();
    let m = manifest(dir.path(), &replay);
    let init = Command::new(react_bin()).current_dir(dir.path()).args(["access", "init"]).arg(&m).output().unwrap();
    let said = String::from_utf8_lossy(&init.stdout);
    assert!(init.status.success(), "access init: {said}{}", String::from_utf8_lossy(&init.stderr));
    assert!(said.contains("actuator-bridge: publish") && said.contains("react/sim0/setpoint"), "{said}");

    let mut graph = Proc::spawn(
        Command::new(react_bin())
            .current_dir(dir.path())
            .arg("up")
            .arg(&m)
            .args(["--endpoint", &ep])
            .env("RUST_LOG", "info"),
    );
    graph.wait_for_line("bus router up", Duration::from_secs(30));
    let observer = Bus::open(&as_user(&ep, dir.path(), "observer")).await.unwrap();
    let mut sp = observer.subscribe::<FlapSetpoint>(&topics::setpoint(&RigName::new("sim0").unwrap())).await.unwrap();
    until_setpoint(&mut sp, HOLD, "the authenticated loop").await;

    // An identity without the right to publish `cmd`, and a process with no credentials.
    assert_eq!(rogue_commands(&observer, &mut sp).await, 0, "an observer's commands reached the flaps");
    // ... and the router counted and logged them (named by certificate on TLS).
    let refused = graph.wait_for_line("bus access refused", Duration::from_secs(10));
    assert!(refused.contains("kind=put") && refused.contains("direction=rx"), "{refused}");
    assert!(!ep.starts_with("tls/") || refused.contains("from=observer"), "{refused}");
    // Without credentials there is no link at all (open fails, or nothing arrives).
    let stranger = BusArgs::connect_to(ep.clone(), Mode::Client);
    assert_eq!(frames_within(&stranger, Duration::from_secs(2)).await, 0, "an unauthenticated process receives frames");
    // Graph tokens pass the rules: the observer sees who publishes the setpoints.
    let declared = observer.graph(Duration::from_secs(1)).await.unwrap();
    let setpoint =
        (String::from("actuator-bridge"), Endpoint::Publisher, topics::setpoint(&RigName::new("sim0").unwrap()));
    assert!(declared.contains(&setpoint), "{declared:?}");
    more(ep.clone(), dir.path().to_path_buf()).await;

    // Anyone authenticated engages; the observer cannot release it by naming the operator.
    let (ok, out) = estop(&ep, dir.path(), &["engage", "--bus-user", "observer", "--reason", "test"]);
    assert!(ok, "engage: {out}");
    until_setpoint(&mut sp, [0.0, 0.0], "the e-stop").await;
    let (ok, status) = estop(&ep, dir.path(), &["status", "--json", "--bus-user", "observer"]);
    assert!(ok, "status: {status}");
    let latch = latch_id(&status);
    let (ok, out) =
        estop(&ep, dir.path(), &["reset", "--operator", "ada", "--latch", &latch, "--bus-user", "observer"]);
    assert!(!ok, "an observer released the e-stop: {out}");
    let (_, status) = estop(&ep, dir.path(), &["status", "--json", "--bus-user", "observer"]);
    assert_eq!(latch_id(&status), latch, "still latched after the observer's attempt");
    let (ok, out) = estop(&ep, dir.path(), &["reset", "--operator", "ada", "--latch", &latch]);
    assert!(ok, "the operator's reset: {out}");
    until_setpoint(&mut sp, HOLD, "control after the operator's reset").await;

    observer.close(Duration::from_secs(1)).await.ok();
    graph.signal(Signal::SIGINT);
    assert!(graph.wait_exit(Duration::from_secs(30)).success(), "{}", graph.output());
}

/// `react run` on an authenticated manifest: the conductor joins as `conductor`, the logger
/// the run adds gets its identity, and every phase is answered by its controller.
#[test]
fn a_scenario_runs_on_an_authenticated_bus() {
    let _turn = ONE_GRAPH_AT_A_TIME.blocking_lock();
    let dir = tempfile::tempdir().unwrap();
    let replay = dir.path().join("hold.csv");
    std::fs::write(&replay, "0,0,0\n").unwrap();
    let m = manifest(dir.path(), &replay);
    let init = Command::new(react_bin()).current_dir(dir.path()).args(["access", "init"]).arg(&m).output().unwrap();
    assert!(init.status.success(), "{}", String::from_utf8_lossy(&init.stderr));
    let out = dir.path().join("run");
    let mut cmd = Command::new(react_bin());
    cmd.current_dir(dir.path())
        .arg("run")
        .arg(repo_root().join("scenarios/paired-benchmark.toml"))
        .arg("--deploy")
        .arg(&m)
        .args(["--endpoint", &free_endpoint(), "--out"])
        .arg(&out)
        .args(["--set", "phase_seconds=12", "--set", "settle_seconds=1", "--set", "repeats=1", "--no-report"])
        .env("RUST_LOG", "info");
    let mut p = Proc::spawn(&mut cmd);
    let status = p.wait_exit(Duration::from_secs(240));
    let output = p.output();
    let graph = std::fs::read_to_string(out.join("graph.log")).unwrap_or_default();
    assert!(status.success(), "react run failed: {status}\n{output}\n{graph}");
    let log: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("phases.json")).unwrap()).unwrap();
    let phases = log["phases"].as_array().unwrap();
    assert!(!phases.is_empty());
    for ph in phases {
        assert!(ph["switched_seq"].is_u64(), "not answered by its controller: {ph}");
    }
    assert!(output.contains("new identities logger"), "{output}");
}
