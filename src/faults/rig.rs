//! The graph under test and the instruments around it: this process serves the bus router
//! (so it can kill and restart it), plays the PXI on UDP (an observation every 10 ms, every
//! action datagram logged with the wall clock) and listens to the bridge's setpoints; the
//! nodes run under a real `react up` (so restarts and the parent-death signal are the
//! supervisor's own).

use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use rand::{Rng, SeedableRng};
use react_messages::pxi::{decode_action, OutputMap, ACTION_BYTES};
use react_messages::{now_ns, topics, FlapSetpoint, RigName};
use react_runtime::{Bus, BusArgs, Mode};

use super::measure::{is_near, Heard, Received};

/// What the controller commands throughout (a replay of one row, repeated): far from
/// neutral, so every fault's way to neutral is visible.
pub const HOLD: [f32; 2] = [0.8, -0.8];
/// The PXI-side watchdog the README tells the lab to configure (and the simulator's PXI
/// emulation has): no action datagram for this long, flaps to neutral.
pub const PXI_WATCHDOG_MS: u64 = 50;
/// The operator named in the bridge's `operators` (the only one who may reset).
pub const OPERATOR: &str = "faults";
pub const NODES: [&str; 3] = ["sensor-bridge", "policy-server", "actuator-bridge"];

type Log<T> = Arc<Mutex<Vec<T>>>;

fn snapshot<T: Clone>(log: &Log<T>) -> Vec<T> {
    log.lock().map(|l| l.clone()).unwrap_or_default()
}

/// The stand-in PXI: a sender thread (observations at 100 Hz to the sensor bridge) and a
/// receiver thread (action datagrams from the actuator bridge).
struct Pxi {
    stop: Arc<AtomicBool>,
    received: Log<Received>,
    sent: Arc<AtomicU64>,
    /// Probability that an observation is lost on the way (f64 bits), and the count lost.
    loss: Arc<AtomicU64>,
    lost: Arc<AtomicU64>,
    malformed: Arc<AtomicU64>,
    threads: Vec<std::thread::JoinHandle<()>>,
    action_addr: SocketAddr,
}

impl Pxi {
    fn start(obs_to: SocketAddr) -> anyhow::Result<Self> {
        let rx = UdpSocket::bind("127.0.0.1:0").context("binding the PXI's action socket")?;
        rx.set_read_timeout(Some(Duration::from_millis(100)))?;
        let tx = UdpSocket::bind("127.0.0.1:0").context("binding the PXI's observation socket")?;
        let action_addr = rx.local_addr()?;
        let stop = Arc::new(AtomicBool::new(false));
        let received: Log<Received> = Arc::default();
        let (sent, malformed) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
        let (loss, lost) = (Arc::new(AtomicU64::new(0f64.to_bits())), Arc::new(AtomicU64::new(0)));
        let mut threads = Vec::new();
        {
            let (stop, received, malformed) = (stop.clone(), received.clone(), malformed.clone());
            threads.push(std::thread::spawn(move || receive(&rx, &stop, &received, &malformed)));
        }
        {
            let (stop, sent, loss, lost) = (stop.clone(), sent.clone(), loss.clone(), lost.clone());
            threads.push(std::thread::spawn(move || {
                let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(7);
                let start = Instant::now();
                for k in 0u64.. {
                    if stop.load(Ordering::Relaxed) {
                        break;
                    }
                    let at = start + Duration::from_millis(10 * k);
                    std::thread::sleep(at.saturating_duration_since(Instant::now()));
                    if rng.gen::<f64>() < f64::from_bits(loss.load(Ordering::Relaxed)) {
                        lost.fetch_add(1, Ordering::Relaxed);
                        continue;
                    }
                    // Nobody bound (the sensor bridge is down) is one of the faults.
                    if tx.send_to(&crate::bench_tunnel::observation(k), obs_to).is_ok() {
                        sent.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }));
        }
        Ok(Self { stop, received, sent, loss, lost, malformed, threads, action_addr })
    }
}

fn receive(rx: &UdpSocket, stop: &AtomicBool, received: &Log<Received>, malformed: &AtomicU64) {
    let map = OutputMap::default();
    let mut buf = [0u8; 64];
    while !stop.load(Ordering::Relaxed) {
        let Ok(n) = rx.recv(&mut buf) else { continue };
        let t_ns = now_ns();
        let action = decode_action(&buf[..n]).ok().filter(|_| n == ACTION_BYTES).and_then(|o| map.to_action(&o));
        match action.filter(|a| a.iter().all(|v| v.is_finite())) {
            Some(action) => {
                if let Ok(mut l) = received.lock() {
                    l.push(Received { t_ns, action });
                }
            }
            None => {
                malformed.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

impl Drop for Pxi {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// The router this process serves (closed and served again by the router fault).
async fn serve_router(ep: &str) -> anyhow::Result<Bus> {
    let args = BusArgs { mode: Some(Mode::Router), listen: vec![ep.to_string()], ..BusArgs::default() };
    Bus::open(&args).await.with_context(|| format!("serving the router on {ep}"))
}

/// The setpoint listener: a peer of the graph (like its nodes), so it keeps hearing the
/// bridge while the router is down.
struct Tap {
    bus: Bus,
    listener: tokio::task::JoinHandle<()>,
}

impl Tap {
    async fn open(ep: &str, rig: &RigName, heard: Log<Heard>) -> anyhow::Result<Self> {
        let bus = Bus::open(&BusArgs::connect_to(ep, Mode::Peer)).await.context("joining the graph's bus")?;
        let mut sp = bus.subscribe::<FlapSetpoint>(&topics::setpoint(rig)).await?;
        let listener = tokio::spawn(async move {
            while let Some(r) = sp.recv().await {
                let s = r.msg;
                if let Ok(mut l) = heard.lock() {
                    l.push(Heard { t_ns: s.t_ns, seq: s.seq, reason: s.reason, action: s.action });
                }
            }
        });
        Ok(Self { bus, listener })
    }
}

impl Drop for Tap {
    fn drop(&mut self) {
        self.listener.abort();
    }
}

pub struct Harness {
    /// The logger's disk, or why none could be mounted (then it records to the real one).
    /// First, so that it is unmounted before the directory under it is removed.
    pub disk: Result<TinyDisk, String>,
    pub rig: RigName,
    pub ep: String,
    dir: tempfile::TempDir,
    router: Option<Bus>,
    tap: Tap,
    heard: Log<Heard>,
    pxi: Pxi,
    supervisor: Option<Child>,
}

impl Harness {
    /// Serves the router, starts the PXI, writes the manifest and starts `react up`.
    pub async fn start() -> anyhow::Result<Self> {
        let ep = react_runtime::free_loopback_endpoint()?;
        let rig = RigName::new(format!("faults{}", std::process::id())).map_err(anyhow::Error::msg)?;
        let dir = tempfile::Builder::new().prefix("react-faults-").tempdir()?;
        let heard: Log<Heard> = Arc::default();
        let router = serve_router(&ep).await?;
        let tap = Tap::open(&ep, &rig, heard.clone()).await?;
        let obs_addr: SocketAddr = UdpSocket::bind("127.0.0.1:0")?.local_addr()?;
        let pxi = Pxi::start(obs_addr)?;
        let manifest = write_manifest(dir.path(), &rig, obs_addr, pxi.action_addr)?;
        let disk = TinyDisk::mount(&dir.path().join("runs"));
        let log = std::fs::File::create(dir.path().join("up.log"))?;
        let mut up = Command::new(std::env::current_exe().context("locating the react binary")?);
        // This process killed (Ctrl-C twice, SIGKILL) must not leave the graph running.
        react_graph::supervisor::set_parent_death_signal(&mut up);
        let supervisor = up
            .arg("up")
            .arg(&manifest)
            .args(["--endpoint", &ep])
            .current_dir(dir.path())
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .context("starting react up")?;
        let h = Self { rig, ep, dir, router: Some(router), tap, heard, pxi, supervisor: Some(supervisor), disk };
        for n in NODES {
            h.router()?.wait_for_node(n, Duration::from_secs(60)).await.with_context(|| h.context(n))?;
        }
        Ok(h)
    }

    /// The error context of a wait: what for, and how the graph's log ends (its folder is
    /// removed when the suite exits).
    fn context(&self, what: &str) -> String {
        format!("waiting for {what}; the graph's log ended:\n{}", self.log_tail(20))
    }

    /// The router's session (tools and queries go through it).
    pub fn router(&self) -> anyhow::Result<&Bus> {
        self.router.as_ref().context("the router is down")
    }

    /// A peer session of the graph's bus (it survives the router's restart).
    pub fn bus(&self) -> &Bus {
        &self.tap.bus
    }

    /// The supervisor's log so far (every node's lines, prefixed).
    pub fn log(&self) -> String {
        std::fs::read_to_string(self.dir.path().join("up.log")).unwrap_or_default()
    }

    /// The last `n` lines of the graph's log, indented.
    pub fn log_tail(&self, n: usize) -> String {
        let log = self.log();
        let lines: Vec<&str> = log.lines().collect();
        lines[lines.len().saturating_sub(n)..].iter().map(|l| format!("  {l}")).collect::<Vec<_>>().join("\n")
    }

    /// The logger's run folder.
    pub fn run_dir(&self) -> PathBuf {
        self.dir.path().join("runs").join(RUN)
    }

    pub fn datagrams(&self) -> Vec<Received> {
        snapshot(&self.pxi.received)
    }

    /// The datagrams received at or after `t_ns` (the log is in arrival order: a soak's
    /// hour of it is not copied at every poll).
    fn datagrams_since(&self, t_ns: u64) -> Vec<Received> {
        self.pxi.received.lock().map(|l| l[l.partition_point(|d| d.t_ns < t_ns)..].to_vec()).unwrap_or_default()
    }

    pub fn heard(&self) -> Vec<Heard> {
        snapshot(&self.heard)
    }

    pub fn observations_sent(&self) -> u64 {
        self.pxi.sent.load(Ordering::Relaxed)
    }

    /// From now on, each observation is lost on its way with probability `p`.
    pub fn set_observation_loss(&self, p: f64) {
        self.pxi.loss.store(p.to_bits(), Ordering::Relaxed);
    }

    pub fn observations_lost(&self) -> u64 {
        self.pxi.lost.load(Ordering::Relaxed)
    }

    pub fn malformed_datagrams(&self) -> u64 {
        self.pxi.malformed.load(Ordering::Relaxed)
    }

    fn supervisor_pid(&self) -> anyhow::Result<u32> {
        self.supervisor.as_ref().map(Child::id).context("react up is not running")
    }

    /// The pid of the supervised node `name` (a child of `react up` with its name).
    pub fn node_pid(&self, name: &str) -> Option<i32> {
        node_pid(self.supervisor_pid().ok()?, name)
    }

    /// SIGKILLs node `name`; returns its pid and the wall clock of the kill.
    pub fn kill_node(&self, name: &str) -> anyhow::Result<(i32, u64)> {
        let pid = self.node_pid(name).with_context(|| format!("{name} is not running"))?;
        let t = now_ns();
        kill(Pid::from_raw(pid), Signal::SIGKILL).with_context(|| format!("killing {name}"))?;
        Ok((pid, t))
    }

    /// Waits (bounded) for the supervisor to have restarted `name` under a new pid.
    pub async fn restarted(&self, name: &str, old: i32, timeout: Duration) -> anyhow::Result<i32> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(pid) = self.node_pid(name).filter(|&p| p != old) {
                return Ok(pid);
            }
            if Instant::now() >= deadline {
                bail!("{name} not restarted within {timeout:?} ({})", self.context(name));
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// Waits (bounded) until `n` datagrams in a row carry the controller's command; returns
    /// the wall clock of the first of them.
    pub async fn steady(&self, since_ns: u64, n: usize, timeout: Duration) -> anyhow::Result<u64> {
        let deadline = Instant::now() + timeout;
        loop {
            let dg = self.datagrams_since(since_ns);
            let mut run = 0;
            for (i, d) in dg.iter().enumerate() {
                run = if is_near(d.action, HOLD) { run + 1 } else { 0 };
                if run == n {
                    return Ok(dg[i + 1 - n].t_ns);
                }
            }
            if Instant::now() >= deadline {
                bail!("the controller's command did not reach the PXI {n} ticks in a row within {timeout:?}");
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// Closes the router, waits `down`, serves it again on the same endpoint; returns the
    /// wall clock of the close and of the reopening.
    pub async fn restart_router(&mut self, down: Duration) -> anyhow::Result<(u64, u64)> {
        let r = self.router.take().context("the router is already down")?;
        let t_down = now_ns();
        r.close(Duration::from_secs(2)).await.ok();
        tokio::time::sleep(down).await;
        let t_up = now_ns();
        self.router = Some(serve_router(&self.ep).await?);
        Ok((t_down, t_up))
    }

    /// SIGKILLs `react up` itself; returns the wall clock and the nodes' pids before it.
    pub fn kill_supervisor(&mut self) -> anyhow::Result<(u64, Vec<i32>)> {
        let pids: Vec<i32> = NODES.iter().filter_map(|n| self.node_pid(n)).collect();
        let mut sup = self.supervisor.take().context("react up is not running")?;
        let t = now_ns();
        sup.kill().context("killing react up")?;
        sup.wait().context("reaping react up")?;
        Ok((t, pids))
    }
}

impl Drop for Harness {
    fn drop(&mut self) {
        // A clean stop: SIGTERM, the supervisor's grace (3 s), then SIGKILL.
        if let Some(mut sup) = self.supervisor.take() {
            let _ = kill(Pid::from_raw(sup.id() as i32), Signal::SIGTERM);
            let deadline = Instant::now() + Duration::from_secs(8);
            while Instant::now() < deadline && matches!(sup.try_wait(), Ok(None)) {
                std::thread::sleep(Duration::from_millis(50));
            }
            let _ = sup.kill();
            let _ = sup.wait();
        }
    }
}

/// Whether process `pid` exists (and is not a zombie).
pub fn alive(pid: i32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .ok()
        .and_then(|s| s.rsplit_once(')').map(|(_, rest)| !rest.trim_start().starts_with('Z')))
        .unwrap_or(false)
}

/// The child of `parent` started as node `name` (`REACT_NODE_NAME` in its environment).
fn node_pid(parent: u32, name: &str) -> Option<i32> {
    let want = format!("REACT_NODE_NAME={name}");
    std::fs::read_dir("/proc").ok()?.filter_map(Result::ok).find_map(|e| {
        let pid: i32 = e.file_name().to_str()?.parse().ok()?;
        let stat = std::fs::read_to_string(e.path().join("stat")).ok()?;
        // Fields after the command name: state, ppid, ...
        let ppid: u32 = stat.rsplit_once(')')?.1.split_whitespace().nth(1)?.parse().ok()?;
        if ppid != parent || !alive(pid) {
            return None;
        }
        let env = std::fs::read(e.path().join("environ")).ok()?;
        env.split(|&b| b == 0).any(|v| v == want.as_bytes()).then_some(pid)
    })
}

/// The logger's run folder (on the tiny disk where one could be mounted).
pub const RUN: &str = "faults-run";
/// The size of the logger's disk: full within seconds of frames.
const TINY_DISK_BYTES: u64 = 96 * 1024;

/// A tmpfs of [`TINY_DISK_BYTES`] mounted on `path` while it lives (root only).
pub struct TinyDisk(PathBuf);

impl TinyDisk {
    fn mount(path: &Path) -> Result<Self, String> {
        std::fs::create_dir_all(path).map_err(|e| e.to_string())?;
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={TINY_DISK_BYTES}"), "tmpfs"])
            .arg(path)
            .output()
            .map_err(|e| format!("mount: {e}"))?;
        if !out.status.success() {
            return Err(String::from_utf8_lossy(&out.stderr).trim().to_string());
        }
        Ok(Self(path.to_path_buf()))
    }
}

impl Drop for TinyDisk {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

fn write_manifest(dir: &Path, rig: &RigName, obs: SocketAddr, pxi: SocketAddr) -> anyhow::Result<PathBuf> {
    let replay = dir.join("hold.csv");
    std::fs::write(&replay, format!("0,{},{}\n", HOLD[0], HOLD[1]))?;
    let restart = "restart = \"on-failure\"\nmax_restarts = 10000\nbackoff_ms = 100\n";
    let text = format!(
        r#"name = "faults"
[bus]
connect = ["tcp/127.0.0.1:7447"]
[supervisor]
grace_ms = 3000
[hosts.local]

[[node]]
name = "sensor-bridge"
bin = "react-sensor-bridge"
{restart}[node.config]
rig = "{rig}"
bind_addr = "{obs}"
allow_from = ["127.0.0.1"]

[[node]]
name = "policy-server"
bin = "react-policy-server"
{restart}[node.config]
rig = "{rig}"
controller = "replay"
[node.config.baselines.replay]
path = {replay:?}
repeat = true

[[node]]
name = "logger"
bin = "react-logger"
restart = "never"
# Its disk fills on purpose: that must not stop the graph.
required = false
[node.config]
dir = {runs:?}
run = "{RUN}"
flush_ms = 200
keys = ["react/{rig}/**"]

[[node]]
name = "actuator-bridge"
bin = "react-actuator-bridge"
{restart}[node.config]
rig = "{rig}"
backend = "pxi-udp"
operators = ["{OPERATOR}"]
latch_file = {latch:?}
[node.config.pxi]
pxi_addr = "{pxi}"
bind_addr = "127.0.0.1:0"
"#,
        replay = replay.display().to_string(),
        latch = dir.join("estop.json").display().to_string(),
        runs = dir.join("runs").display().to_string(),
    );
    let path = dir.join("faults.toml");
    std::fs::write(&path, text)?;
    Ok(path)
}
