//! `react up` with real child processes: start, restart policies, Ctrl-C, manifest errors,
//! and `react tap --json` (and `--field`) reading what a node publishes through the
//! in-process router.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::process::Command;
use std::time::{Duration, Instant};

use nix::sys::signal::Signal;
use support::*;

const T: Duration = Duration::from_secs(30);

fn up(manifest: &std::path::Path, endpoint: &str) -> Proc {
    Proc::spawn(
        Command::new(react_bin()).arg("up").arg(manifest).arg("--endpoint").arg(endpoint).env("RUST_LOG", "info"),
    )
}

#[test]
fn clean_start_data_flows_and_ctrl_c_stops_everything() {
    let dir = tempfile::tempdir().unwrap();
    let ep = free_endpoint();
    let pidfile = dir.path().join("worker.pid");
    let manifest = write_manifest(
        dir.path(),
        &format!(
            r#"
name = "test-graph"
[bus]
router = {{ host = "local" }}
[hosts.local]
[supervisor]
grace_ms = 3000

[[node]]
name = "flow-source"
bin = "react"
args = ["pub", "react/t0/tunnel/flow", '{{"u_inf_mps": 12.5, "rho_kgm3": 1.2, "nu_m2s": 1.5e-5}}', "--count", "100000", "--rate", "50"]

[[node]]
name = "worker"
command = ["sh", "-c", "echo $$ > {pid}; trap 'echo worker got SIGINT; exit 0' INT; while :; do sleep 0.05; done"]
"#,
            pid = pidfile.display()
        ),
    );
    let mut graph = up(&manifest, &ep);
    graph.wait_for_line("bus router up", T);
    graph.wait_for_line("node=flow-source", T);
    graph.wait_for_line("node=worker", T);

    // A tool reads what the node publishes, through the router, as JSON lines.
    let out = Command::new(react_bin())
        .args(["tap", "react/t0/**", "--json", "--count", "3", "--timeout", "20", "--connect", &ep])
        .output()
        .unwrap();
    assert!(out.status.success(), "tap failed: {}", String::from_utf8_lossy(&out.stderr));
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("one JSON object per line"))
        .collect();
    assert_eq!(lines.len(), 3);
    for v in &lines {
        assert_eq!(v["key"], "react/t0/tunnel/flow");
        assert_eq!(v["type"], "FlowConditions");
        assert_eq!(v["msg"]["u_inf_mps"], 12.5);
        assert!(v["msg"]["t_ns"].as_u64().unwrap() > 0);
        assert!(v["size"].as_u64().unwrap() > 0);
    }
    // One field of each sample, as ros2 topic echo --field prints it; a wrong name says
    // which names exist.
    let field = |f: &str| {
        Command::new(react_bin())
            .args(["tap", "react/t0/tunnel/flow", "--field", f, "--count", "2", "--timeout", "20", "--connect", &ep])
            .output()
            .unwrap()
    };
    let out = field("msg.u_inf_mps");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(String::from_utf8_lossy(&out.stdout), "12.5\n12.5\n");
    let out = field("msg.speed");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("no field \"speed\" in msg") && err.contains("u_inf_mps"), "{err}");

    let worker_pid: i32 = std::fs::read_to_string(&pidfile).unwrap().trim().parse().unwrap();
    assert!(alive(worker_pid));
    let t0 = Instant::now();
    graph.signal(Signal::SIGINT);
    let status = graph.wait_exit(T);
    assert!(status.success(), "clean stop exits 0:\n{}", graph.output());
    assert!(t0.elapsed() < Duration::from_secs(3), "well-behaved nodes stop well within the grace period");
    assert!(
        graph.output().contains("worker | worker got SIGINT"),
        "logs are forwarded with the node prefix:\n{}",
        graph.output()
    );
    assert!(!alive(worker_pid), "no child left behind");
}

#[test]
fn crashing_node_is_restarted_by_policy_then_fails_the_graph() {
    let dir = tempfile::tempdir().unwrap();
    let marker = dir.path().join("runs");
    let manifest = write_manifest(
        dir.path(),
        &format!(
            r#"
[[node]]
name = "flaky"
command = ["sh", "-c", "echo run >> {m}; echo crashing >&2; exit 3"]
restart = "on-failure"
max_restarts = 2
backoff_ms = 50
"#,
            m = marker.display()
        ),
    );
    let mut graph = up(&manifest, &free_endpoint());
    let status = graph.wait_exit(T);
    assert_eq!(status.code(), Some(1), "a required node that fails exits non-zero:\n{}", graph.output());
    let runs = std::fs::read_to_string(&marker).unwrap().lines().count();
    assert_eq!(runs, 3, "first run plus two restarts");
    let out = graph.output();
    assert!(out.contains("restart 1/2") && out.contains("restart 2/2"), "{out}");
    assert!(out.contains("exited with status 3 (after 2 restarts)"), "{out}");
    assert!(out.contains("flaky | crashing"), "stderr forwarded with prefix: {out}");
}

#[test]
fn the_back_off_doubles_for_quick_crashes_and_starts_over_after_a_healthy_run() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = write_manifest(
        dir.path(),
        r#"
[[node]]
name = "quick"
command = ["sh", "-c", "exit 3"]
restart = "on-failure"
max_restarts = 2
backoff_ms = 50
required = false

[[node]]
name = "healthy"
command = ["sh", "-c", "sleep 1.2; exit 3"]
restart = "on-failure"
max_restarts = 2
backoff_ms = 50
required = false
"#,
    );
    let mut graph = up(&manifest, &free_endpoint());
    // Quick crashes double the back-off; each run of the healthy node (1.2 s) is longer
    // than 10 back-offs and 1 s, so each of its failures is a new incident.
    graph.wait_for_line("restart 2/2 in 100ms node=quick", T);
    graph.wait_for_line("restart 2/2 in 50ms node=healthy", T);
    graph.signal(Signal::SIGINT);
    graph.wait_exit(T);
}

#[test]
fn a_node_whose_supervisor_is_gone_still_stops_on_sigterm() {
    // The supervisor's death closes the node's stdout and stderr; its next log line must
    // not take down the task that listens for signals.
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("ps.toml");
    std::fs::write(&cfg, "rig = \"orphan\"\n").unwrap();
    let mut node = Command::new(workspace_bin("react-policy-server"))
        .arg("--node-config")
        .arg(&cfg)
        .args(["--connect", &free_endpoint()])
        .env("RUST_LOG", "info")
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(node.stdout.take());
    let mut err = std::io::BufReader::new(node.stderr.take().unwrap());
    let mut line = String::new();
    while std::io::BufRead::read_line(&mut err, &mut line).unwrap() > 0 && !line.contains("policy server ready") {
        line.clear();
    }
    assert!(line.contains("policy server ready"), "the node never got ready");
    // Close our end of its stderr: its next write fails with EPIPE.
    drop(err);
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(node.id() as i32), Signal::SIGTERM).unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    while node.try_wait().unwrap().is_none() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    let stopped = node.try_wait().unwrap().is_some();
    let _ = node.kill();
    let _ = node.wait();
    assert!(stopped, "the node ignored SIGTERM once its stderr was closed");
}

#[test]
fn optional_node_failure_does_not_stop_the_graph() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = write_manifest(
        dir.path(),
        r#"
[[node]]
name = "optional"
command = ["sh", "-c", "exit 4"]
required = false

[[node]]
name = "steady"
command = ["sh", "-c", "trap 'exit 0' INT; while :; do sleep 0.05; done"]
"#,
    );
    let mut graph = up(&manifest, &free_endpoint());
    graph.wait_for_line("optional node failed: exited with status 4", T);
    assert!(graph.child.try_wait().unwrap().is_none(), "graph still running");
    graph.signal(Signal::SIGINT);
    assert!(graph.wait_exit(T).success());
}

#[test]
fn node_ignoring_sigint_is_killed_after_the_grace_period() {
    let dir = tempfile::tempdir().unwrap();
    let pidfile = dir.path().join("stubborn.pid");
    let manifest = write_manifest(
        dir.path(),
        &format!(
            r#"
[supervisor]
grace_ms = 700

[[node]]
name = "stubborn"
command = ["sh", "-c", "echo $$ > {p}; trap '' INT; while :; do sleep 0.05; done"]
"#,
            p = pidfile.display()
        ),
    );
    let mut graph = up(&manifest, &free_endpoint());
    graph.wait_for_line("node=stubborn", T);
    let deadline = Instant::now() + T;
    while !pidfile.exists() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    let pid: i32 = std::fs::read_to_string(&pidfile).unwrap().trim().parse().unwrap();
    let t0 = Instant::now();
    graph.signal(Signal::SIGINT);
    let status = graph.wait_exit(T);
    let took = t0.elapsed();
    assert!(status.success());
    assert!(took >= Duration::from_millis(600), "waited for the grace period ({took:?})");
    assert!(took < Duration::from_secs(5), "then killed ({took:?})");
    assert!(graph.output().contains("SIGKILL"), "{}", graph.output());
    assert!(!alive(pid), "stubborn node is gone");
}

#[test]
fn manifest_errors_are_reported_before_anything_starts() {
    let dir = tempfile::tempdir().unwrap();
    let marker = dir.path().join("started");
    let cases = [
        ("restat = \"never\"", "unknown field `restat`"),
        ("[[node]]\nname = \"a\"\ncommand = [\"sh\"]", "node[1].name: duplicate node name \"a\""),
        ("bin = \"react-does-not-exist\"", "react-does-not-exist"),
    ];
    for (extra, want) in cases {
        let text =
            format!("[[node]]\nname = \"a\"\ncommand = [\"sh\", \"-c\", \"touch {}\"]\n{extra}\n", marker.display());
        // The `bin` case replaces the command.
        let text = if extra.starts_with("bin") { format!("[[node]]\nname = \"a\"\n{extra}\n") } else { text };
        let manifest = write_manifest(dir.path(), &text);
        let out = Command::new(react_bin()).arg("up").arg(&manifest).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{extra}: {err}");
        assert!(err.contains(want), "{extra}: {err}");
        assert!(err.contains("graph.toml"), "names the file: {err}");
        assert!(!marker.exists(), "nothing started for {extra}");
    }
    let bad_ep = write_manifest(dir.path(), "[bus]\nconnect = [\"tcp:127.0.0.1\"]\n");
    let out = Command::new(react_bin()).arg("up").arg(&bad_ep).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bus.connect[0]") && err.contains("tcp:127.0.0.1"), "{err}");
}

#[test]
fn check_prints_the_plan_of_each_shipped_manifest() {
    for entry in std::fs::read_dir(repo_root().join("deploy")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "toml") {
            continue;
        }
        let text = std::fs::read_to_string(&path).unwrap();
        let hosts: Vec<String> = text
            .lines()
            .filter_map(|l| l.strip_prefix("[hosts.").and_then(|r| r.strip_suffix(']')).map(str::to_string))
            .collect();
        let hosts = if hosts.len() > 1 { hosts } else { vec![String::new()] };
        for host in hosts {
            let mut cmd = Command::new(react_bin());
            cmd.arg("up").arg(&path).arg("--check");
            if !host.is_empty() {
                cmd.args(["--host", &host]);
            }
            let out = cmd.output().unwrap();
            assert!(out.status.success(), "{} --host {host}: {}", path.display(), String::from_utf8_lossy(&out.stderr));
            assert!(String::from_utf8_lossy(&out.stdout).contains("is valid"));
        }
    }
}

#[test]
fn check_validates_every_nodes_config_before_anything_starts() {
    let dir = tempfile::tempdir().unwrap();
    let m = write_manifest(
        dir.path(),
        r#"
[[node]]
name = "actuator-bridge"
bin = "react-actuator-bridge"
[node.config]
rig = "t9"
[node.config.envelope]
max_step = 1.0
hold_tics = 3
[[node]]
name = "wake-sim"
bin = "react-wake-sim"
[node.config]
u_inf_mps = 500.0
"#,
    );
    let out = Command::new(react_bin()).arg("up").arg(&m).arg("--check").output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(2), "{text}");
    assert!(text.contains("node actuator-bridge: CONFIG ERROR") && text.contains("hold_tics"), "{text}");
    assert!(text.contains("node wake-sim: CONFIG ERROR") && text.contains("u_inf_mps"), "{text}");
}
