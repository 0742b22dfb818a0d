//! The shipped two-host graph (`deploy/two-host.toml`, mutual TLS) across two network
//! namespaces joined by a veth pair, as a rig PC and a workstation on a lab network: the
//! workstation taps the rig's setpoints through the rig PC's router; cutting the link
//! leaves the rig's loop running untouched (its nodes are all on the rig PC) while the
//! workstation sees nothing; once the link is back the workstation receives again. Then
//! the link congested (a token bucket at a tenth of the stream's rate): the loop runs on.
//!
//! Needs the right to create network namespaces (root, as on the CI machine); where that is
//! refused the test says so on stderr and passes without running (netem is not used: the
//! development kernel has no `sch_netem`).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::path::Path;
use std::process::{Command, Output};
use std::time::Duration;

use nix::sys::signal::Signal;
use support::*;

/// Two namespaces and the veth pair between them, removed on drop.
struct Network {
    rig: String,
    station: String,
    rig_link: String,
    rig_addr: String,
}

fn ip(args: &[&str]) -> Output {
    Command::new("ip").args(args).output().expect("the ip command (iproute2)")
}

fn ip_ok(args: &[&str]) {
    let out = ip(args);
    assert!(out.status.success(), "ip {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr));
}

impl Network {
    /// None where namespaces cannot be created here.
    fn new() -> Option<Self> {
        let id = std::process::id() % 100_000;
        let (rig, station) = (format!("react-rig-{id}"), format!("react-ws-{id}"));
        let why = match Command::new("ip").args(["netns", "add", &rig]).output() {
            Ok(out) if out.status.success() => None,
            Ok(out) => Some(String::from_utf8_lossy(&out.stderr).trim().to_string()),
            Err(e) => Some(format!("no ip command (iproute2): {e}")),
        };
        if let Some(why) = why {
            eprintln!("SKIPPED: cannot create network namespaces here ({why})");
            return None;
        }
        let subnet = format!("10.{}.{}", 100 + id / 250 % 100, id % 250);
        let net = Self { rig, station, rig_link: format!("rv{id}a"), rig_addr: format!("{subnet}.1") };
        let station_link = format!("rv{id}b");
        let station_addr = format!("{subnet}.2");
        // A kernel without veth is a machine this test cannot run on either (net's drop
        // removes what was made).
        let veth = ip(&["link", "add", &net.rig_link, "type", "veth", "peer", "name", &station_link]);
        if !veth.status.success() {
            eprintln!("SKIPPED: cannot create a veth pair here ({})", String::from_utf8_lossy(&veth.stderr).trim());
            return None;
        }
        ip_ok(&["netns", "add", &net.station]);
        for (ns, link, addr) in [(&net.rig, &net.rig_link, &net.rig_addr), (&net.station, &station_link, &station_addr)]
        {
            ip_ok(&["link", "set", link, "netns", ns]);
            ip_ok(&["-n", ns, "addr", "add", &format!("{addr}/24"), "dev", link]);
            ip_ok(&["-n", ns, "link", "set", link, "up"]);
            ip_ok(&["-n", ns, "link", "set", "lo", "up"]);
        }
        Some(net)
    }

    /// A token-bucket filter (64 kbit/s, 100 ms of queue) on the rig PC's side of the
    /// link, or none; false where `tc` cannot add one here.
    fn congest(&self, on: bool) -> bool {
        let dev = self.rig_link.as_str();
        let args: Vec<&str> = if on {
            vec!["qdisc", "add", "dev", dev, "root", "tbf", "rate", "64kbit", "burst", "4kb", "latency", "100ms"]
        } else {
            vec!["qdisc", "del", "dev", dev, "root"]
        };
        let out = Command::new("ip").args(["netns", "exec", &self.rig, "tc"]).args(&args).output();
        match out {
            Ok(o) if o.status.success() => true,
            Ok(o) => {
                eprintln!(
                    "SKIPPED the congested link: tc {}: {}",
                    args.join(" "),
                    String::from_utf8_lossy(&o.stderr).trim()
                );
                false
            }
            Err(e) => {
                eprintln!("SKIPPED the congested link: no tc command ({e})");
                false
            }
        }
    }

    fn link(&self, up: bool) {
        ip_ok(&["-n", &self.rig, "link", "set", &self.rig_link, if up { "up" } else { "down" }]);
    }
}

impl Drop for Network {
    fn drop(&mut self) {
        // Deleting a namespace removes its end of the veth pair, and with it the other.
        let _ = ip(&["netns", "del", &self.rig]);
        let _ = ip(&["netns", "del", &self.station]);
    }
}

/// `react` inside namespace `ns`.
fn in_ns(ns: &str, dir: &Path) -> Command {
    let mut c = Command::new("ip");
    c.current_dir(dir).args(["netns", "exec", ns]).arg(react_bin());
    c
}

/// A tap of rig t2's setpoints in `ns`, ending after `count` or `seconds`.
fn spawn_tap(ns: &str, dir: &Path, endpoint: &str, count: usize, seconds: u64) -> std::process::Child {
    in_ns(ns, dir)
        .args(["tap", "react/t2/setpoint", "--json", "--count", &count.to_string()])
        .args(["--timeout", &seconds.to_string(), "--connect", endpoint])
        .args(["--bus-access", "access", "--bus-user", "observer"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap()
}

/// The setpoints a tap printed, and how many had the envelope's reason "ok"; (0, 0) when
/// more than 100 consecutive ticks (1 s) are missing: the loop stopped while the tap
/// listened (shorter gaps and stale ticks come from a loaded two-core machine running
/// debug builds with TLS too, and are printed, not judged).
fn setpoints_of(ns: &str, tap: std::process::Child) -> (usize, usize) {
    let out = tap.wait_with_output().unwrap();
    let lines: Vec<serde_json::Value> =
        String::from_utf8_lossy(&out.stdout).lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
    let seqs: Vec<u64> = lines.iter().filter_map(|l| l["msg"]["seq"].as_u64()).collect();
    if let Some(gap) = seqs.windows(2).map(|w| w[1].saturating_sub(w[0])).max().filter(|&g| g > 100) {
        eprintln!("setpoints in {ns}: a gap of {gap} ticks");
        return (0, 0);
    }
    let reason = |l: &serde_json::Value| l["msg"]["reason"].as_str().unwrap_or("?").to_string();
    let ok = lines.iter().filter(|l| reason(l).eq_ignore_ascii_case("ok")).count();
    if ok < lines.len() {
        let mut by: std::collections::BTreeMap<String, Vec<u64>> = Default::default();
        for l in &lines {
            by.entry(reason(l)).or_default().push(l["msg"]["seq"].as_u64().unwrap_or(0));
        }
        eprintln!("setpoints in {ns} by reason (seqs): {by:?}");
    }
    (lines.len(), ok)
}

fn tap_setpoints(ns: &str, dir: &Path, endpoint: &str, count: usize, seconds: u64) -> (usize, usize) {
    setpoints_of(ns, spawn_tap(ns, dir, endpoint, count, seconds))
}

#[test]
fn the_two_host_graph_runs_across_namespaces_on_tls_and_survives_a_cut_link() {
    let Some(net) = Network::new() else { return };
    let dir = tempfile::tempdir().unwrap();
    let port = 7447;
    let endpoint = format!("tls/{}:{port}", net.rig_addr);
    let text = std::fs::read_to_string(repo_root().join("deploy/two-host.toml"))
        .unwrap()
        .replace("tls/rig-pc.local:7447", &endpoint)
        .replace("dir = \"../state/bus-access\"", "dir = \"access\"");
    let manifest = write_manifest(dir.path(), &text);
    let init = Command::new(react_bin()).current_dir(dir.path()).args(["access", "init"]).arg(&manifest).output();
    let init = init.unwrap();
    assert!(init.status.success(), "access init: {}", String::from_utf8_lossy(&init.stderr));

    let mut rig_pc = Proc::spawn(
        in_ns(&net.rig, dir.path()).arg("up").arg(&manifest).args(["--host", "rig-pc"]).env("RUST_LOG", "info"),
    );
    rig_pc.wait_for_line("policy server ready", Duration::from_secs(60));
    let mut station = Proc::spawn(
        in_ns(&net.station, dir.path())
            .arg("up")
            .arg(&manifest)
            .args(["--host", "workstation"])
            .env("RUST_LOG", "info"),
    );
    station.wait_for_line("logger", Duration::from_secs(60));

    // Across the link, through the rig PC's router, on TLS.
    // (Ticks may be stale while clients join: TLS handshakes on two loaded cores.)
    let (n, _) = tap_setpoints(&net.station, dir.path(), &endpoint, 100, 30);
    assert_eq!(n, 100, "the workstation taps the rig's setpoints\n{}", rig_pc.output());

    // The link cut, watched by a tap on the rig PC that joined before: the loop runs on;
    // the workstation gets nothing. A message that waits on the dead link holds the
    // router's forwarding for at most BLOCKED_LINK_CLOSE_US (50 ms) before the link is
    // closed (zenoh's default, 5 s, froze the rig here for 923–960 ticks).
    let local = format!("tls/127.0.0.1:{port}");
    // 8 s of ticks: 1.5 s before the cut and the seconds after it in which the dead
    // link's send buffer fills and its first blocked message comes.
    let watch = spawn_tap(&net.rig, dir.path(), &local, 800, 40);
    std::thread::sleep(Duration::from_millis(1500));
    net.link(false);
    let (n, ok) = setpoints_of(&net.rig, watch);
    assert_eq!(n, 800, "the loop runs on while the workstation is cut off");
    eprintln!("{}", serde_json::json!({"cut_link_rig_setpoints": n, "ok": ok}));
    let (n, _) = tap_setpoints(&net.station, dir.path(), &endpoint, 10, 3);
    assert_eq!(n, 0, "the link is really cut");

    // The link back: the workstation receives again.
    net.link(true);
    let (n, _) = tap_setpoints(&net.station, dir.path(), &endpoint, 100, 40);
    assert_eq!(n, 100, "the workstation receives again after the link is restored");

    // A congested link instead of a cut one (netem is missing here; a token bucket is not):
    // the rig PC sends at most 64 kbit/s to the workstation, a tenth of what the
    // workstation subscribes to, and queues at most 100 ms. The loop runs on.
    if net.congest(true) {
        let watch = spawn_tap(&net.rig, dir.path(), &local, 800, 40);
        // Meanwhile the workstation gets a trickle: the link really is the bottleneck.
        let (remote, _) = tap_setpoints(&net.station, dir.path(), &endpoint, 300, 3);
        let (n, ok) = setpoints_of(&net.rig, watch);
        assert_eq!(n, 800, "the loop runs on while the link to the workstation is congested");
        eprintln!("{}", serde_json::json!({"congested_link_rig_setpoints": n, "ok": ok, "workstation_in_3_s": remote}));
        assert!(remote < 300, "the workstation got {remote} setpoints in 3 s: the link was not congested");
        net.congest(false);
        let (n, _) = tap_setpoints(&net.station, dir.path(), &endpoint, 100, 40);
        assert_eq!(n, 100, "the workstation receives again once the congestion is gone");
    }

    for p in [&mut station, &mut rig_pc] {
        p.signal(Signal::SIGINT);
        let status = p.wait_exit(Duration::from_secs(30));
        assert!(status.success(), "{}", p.output());
    }
}
