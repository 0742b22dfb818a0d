//! Helpers for system tests: free ports, binaries, bounded waits, child processes that
//! are always reaped.
#![allow(clippy::unwrap_used, clippy::expect_used)]
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

pub fn free_endpoint() -> String {
    react_runtime::free_loopback_endpoint().unwrap()
}

/// The `react` binary built for this test run.
pub fn react_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_react"))
}

/// A workspace binary built next to `react` (`cargo build --workspace --bins` first;
/// `make test` does).
pub fn workspace_bin(name: &str) -> PathBuf {
    let p = react_bin().parent().unwrap().join(name);
    assert!(p.is_file(), "{} not built: run `cargo build --workspace --bins` (make test does)", p.display());
    p
}

/// The project's Python (the cached venv of scripts/setup.sh), or `REACT_PYTHON`.
pub fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("REACT_PYTHON") {
        return PathBuf::from(p);
    }
    let home = std::env::var_os("HOME").map(PathBuf::from).unwrap_or_default();
    let cache = std::env::var_os("REACT_CACHE_DIR").map(PathBuf::from).unwrap_or_else(|| home.join(".cache/react-rs"));
    let p = cache.join("venv-torch-2.13.0/bin/python");
    assert!(p.is_file(), "{} missing: run scripts/setup.sh (make test does)", p.display());
    p
}

pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A child process whose stdout and stderr lines are collected in the background; it is
/// killed when dropped, so a failing test leaves nothing running.
pub struct Proc {
    pub child: Child,
    lines: mpsc::Receiver<String>,
    pub seen: Vec<String>,
}

impl Proc {
    pub fn spawn(cmd: &mut Command) -> Proc {
        let mut child = cmd.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
        let (tx, rx) = mpsc::channel();
        for stream in [
            Box::new(child.stdout.take().unwrap()) as Box<dyn std::io::Read + Send>,
            Box::new(child.stderr.take().unwrap()),
        ] {
            let tx = tx.clone();
            std::thread::spawn(move || {
                for line in BufReader::new(stream).lines().map_while(Result::ok) {
                    if tx.send(line).is_err() {
                        break;
                    }
                }
            });
        }
        Proc { child, lines: rx, seen: Vec::new() }
    }

    pub fn pid(&self) -> i32 {
        self.child.id() as i32
    }

    /// Waits (bounded) for a line containing `needle`; panics with everything seen.
    pub fn wait_for_line(&mut self, needle: &str, timeout: Duration) -> String {
        let deadline = Instant::now() + timeout;
        if let Some(l) = self.seen.iter().find(|l| l.contains(needle)) {
            return l.clone();
        }
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(line) => {
                    self.seen.push(line.clone());
                    if line.contains(needle) {
                        return line;
                    }
                }
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    panic!("no line containing {needle:?} within {timeout:?}; output:\n{}", self.seen.join("\n"))
                }
                Err(mpsc::RecvTimeoutError::Disconnected) => panic!(
                    "no line containing {needle:?}: the process closed its output ({}); output:\n{}",
                    self.exit_status(),
                    self.seen.join("\n")
                ),
            }
        }
    }

    /// Whether the process has not exited yet.
    pub fn running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    /// How the process ended (a signal says who could have killed it), waiting up to 2 s.
    fn exit_status(&mut self) -> String {
        let deadline = Instant::now() + Duration::from_secs(2);
        loop {
            match self.child.try_wait() {
                Ok(Some(status)) => return format!("exited: {status}"),
                Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(20)),
                Ok(None) => return "still running 2 s later".into(),
                Err(e) => return format!("exit status unknown: {e}"),
            }
        }
    }

    /// Waits (bounded) for exit; collects the remaining output.
    pub fn wait_exit(&mut self, timeout: Duration) -> std::process::ExitStatus {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                // Give the reader threads a moment to drain.
                let drain_until = Instant::now() + Duration::from_millis(300);
                while let Ok(line) = self.lines.recv_timeout(drain_until.saturating_duration_since(Instant::now())) {
                    self.seen.push(line);
                }
                return status;
            }
            if Instant::now() > deadline {
                panic!("process did not exit within {timeout:?}; output:\n{}", self.seen.join("\n"));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    pub fn output(&self) -> String {
        self.seen.join("\n")
    }

    pub fn signal(&self, sig: nix::sys::signal::Signal) {
        nix::sys::signal::kill(nix::unistd::Pid::from_raw(self.pid()), sig).unwrap();
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        // A graceful stop first, so that a `react run` or `react up` dropped by a failing
        // test takes its graph down instead of leaving its nodes running (holding ports).
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(self.pid()), nix::sys::signal::Signal::SIGINT);
            let deadline = Instant::now() + Duration::from_secs(10);
            while Instant::now() < deadline && matches!(self.child.try_wait(), Ok(None)) {
                std::thread::sleep(Duration::from_millis(50));
            }
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Whether a process id is still running.
pub fn alive(pid: i32) -> bool {
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid), None).is_ok()
}

/// Writes a manifest into `dir` and returns its path.
pub fn write_manifest(dir: &Path, text: &str) -> PathBuf {
    let p = dir.join("graph.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// A zenoh router on `ep`, served by the test process (the graph's nodes connect to it).
pub async fn router(ep: &str) -> react_runtime::Bus {
    let args = react_runtime::BusArgs {
        mode: Some(react_runtime::Mode::Router),
        listen: vec![ep.to_string()],
        ..Default::default()
    };
    react_runtime::Bus::open(&args).await.unwrap()
}

/// Starts a workspace node binary as `name`, connected to `ep`, with `config` written to
/// `<dir>/<name>.toml`.
pub fn node(bin: &str, name: &str, dir: &Path, ep: &str, config: &str) -> Proc {
    let cfg = dir.join(format!("{name}.toml"));
    std::fs::write(&cfg, config).unwrap();
    // The node's working directory holds its state (the actuator bridge's e-stop latch).
    Proc::spawn(Command::new(workspace_bin(bin)).current_dir(dir).arg("--node-config").arg(&cfg).args([
        "--connect",
        ep,
        "--node-name",
        name,
    ]))
}

/// The pids of node `node` (its `REACT_NODE_NAME`) in the graph on `endpoint`, as
/// `react up` started it.
pub fn node_pids(node: &str, endpoint: &str) -> Vec<i32> {
    let name = format!("REACT_NODE_NAME={node}\0");
    let Ok(entries) = std::fs::read_dir("/proc") else { return Vec::new() };
    entries
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse::<i32>().ok())
        .filter(|pid| {
            let env = std::fs::read(format!("/proc/{pid}/environ")).unwrap_or_default();
            let env = String::from_utf8_lossy(&env);
            env.contains(&name) && env.contains(endpoint)
        })
        .collect()
}
