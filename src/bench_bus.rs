//! `react bench bus`: the bus hop between two processes on loopback. A sink process
//! (this binary, `react bench bus-sink`) timestamps every SensorFrame in the zenoh
//! callback; latency is callback time minus the publisher's `t_ns` (same machine clock).
//! Besides peer to peer (an open bus), the hop through a router (client → router →
//! client), the only topology of an authenticated bus, open, with passwords and with
//! mutual TLS, so that the cost of authentication is measured in the same run; and the
//! hop inside one process on one session (a process group's members, `react-process`),
//! where zenoh hands the sample to the local subscriber without a socket.

use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use hdrhistogram::Histogram;
use react_messages::{decode, encode, now_ns, topics, NodeName, RigName, SensorFrame};
use react_runtime::{
    ensure_certificates, ensure_identities, write_policy, Bus, BusArgs, Mode, Proof, Publisher, Rights,
    SubscribeOptions,
};
use serde_json::json;
use tokio::io::AsyncReadExt;

/// Frames from this seq on belong to the throughput phase.
const THROUGHPUT_BASE: u64 = 1 << 40;
/// The end-of-run marker.
const END: u64 = u64::MAX;

#[derive(Debug, Clone)]
pub struct BenchBusOptions {
    /// zenoh's low-latency transport on both ends.
    pub low_latency: bool,
    pub count: u64,
    pub rate_hz: f64,
    pub throughput_count: u64,
    pub topology: Topology,
}

/// How the two processes meet.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Topology {
    /// Directly, as the nodes of an open bus do.
    Peer,
    /// Both clients of a router in the benchmarking process; `None`: an open router.
    Routed(Option<Proof>),
    /// Publisher and subscriber on one session in this process (a process group).
    InProcess,
}

impl Topology {
    fn describe(self) -> &'static str {
        match self {
            Self::Peer => "peer to peer",
            Self::Routed(None) => "client -> router -> client, open",
            Self::Routed(Some(Proof::Password)) => "client -> router -> client, passwords and access control",
            Self::Routed(Some(Proof::Certificate)) => "client -> router -> client, mutual TLS and access control",
            Self::InProcess => "one session, local delivery (a process group)",
        }
    }
}

/// p50 and p99 of a hop, µs.
pub type HopLatency = (f64, f64);

const PUBLISHER: &str = "bench-pub";
const SINK: &str = "bench-sink";

/// An access directory for the two benchmark identities, checked with `proof`: the
/// publisher may put the rig's frames, the sink may announce itself.
fn bench_access(rig: &RigName, proof: Proof) -> anyhow::Result<tempfile::TempDir> {
    let dir = tempfile::Builder::new().prefix("react-bench-access-").tempdir()?;
    let users = [PUBLISHER.to_string(), SINK.to_string()];
    ensure_identities(dir.path(), &users)?;
    ensure_certificates(dir.path(), &users, &["127.0.0.1".to_string()])?;
    let sink_node = NodeName::new(format!("{SINK}-{rig}"))?;
    let rights = [
        Rights { user: PUBLISHER.into(), publish: vec![topics::sensors(rig)], ..Rights::default() },
        Rights { user: SINK.into(), alive: vec![topics::alive(&sink_node)], ..Rights::default() },
    ];
    write_policy(dir.path(), &rights, proof)?;
    Ok(dir)
}

fn frame() -> SensorFrame {
    let mut f = SensorFrame::zeroed(0, 0, 15.0, 1.225, 1.5e-5);
    for (k, p) in f.pressure_pa.iter_mut().enumerate() {
        *p = -13.7 - 0.01 * k as f32;
    }
    f.drag_n = 1.357;
    f.flap_angle_rad = Some([0.0, 0.0]);
    f
}

/// One topology's run; prints its JSON lines and returns its hop latency, with ratios to
/// `reference` (the peer-to-peer hop of the same run) when given.
pub async fn bench_bus(opts: BenchBusOptions, reference: Option<HopLatency>) -> anyhow::Result<HopLatency> {
    if opts.count == 0 || opts.rate_hz.is_nan() || opts.rate_hz <= 0.0 {
        bail!("--count must be > 0 and --rate > 0 Hz");
    }
    let rig = RigName::new(format!("bench{}", std::process::id()))?;
    let tcp = react_runtime::free_loopback_endpoint()?;
    let endpoint =
        if opts.topology == Topology::Routed(Some(Proof::Certificate)) { tcp.replace("tcp/", "tls/") } else { tcp };
    let access = match opts.topology {
        Topology::Routed(Some(proof)) => Some(bench_access(&rig, proof)?),
        _ => None,
    };
    let access_dir = access.as_ref().map(|d| d.path().to_path_buf());
    let (bus, _router) = open_publisher_side(&opts, &endpoint, access_dir.as_deref()).await?;
    let publisher = bus.publisher::<SensorFrame>(&topics::sensors(&rig)).await?;
    let sink = if opts.topology == Topology::InProcess {
        let (local, sink_rig) = (bus.clone(), rig.clone());
        let task = tokio::spawn(async move { sink_report(&local, &sink_rig).await });
        bus.wait_for_node(&format!("{SINK}-{rig}"), Duration::from_secs(20)).await?;
        let sent = publish_frames(&publisher, &opts).await?;
        let report = tokio::time::timeout(Duration::from_secs(60), task)
            .await
            .context("the sink did not report within 60 s")???;
        (report, sent)
    } else {
        let mut child = spawn_sink(&opts, &rig, &endpoint, access_dir.as_deref())?;
        // The sink declares its subscriber before its liveliness token, on the same link:
        // once the token is visible, the subscription is too.
        bus.wait_for_node(&format!("{SINK}-{rig}"), Duration::from_secs(20)).await?;
        let sent = publish_frames(&publisher, &opts).await?;
        let mut out = String::new();
        let mut stdout = child.stdout.take().context("sink stdout")?;
        tokio::time::timeout(Duration::from_secs(60), stdout.read_to_string(&mut out))
            .await
            .context("the sink did not report within 60 s")??;
        let _ = child.wait().await;
        (serde_json::from_str(out.trim()).with_context(|| format!("sink report: {out:?}"))?, sent)
    };
    bus.close(Duration::from_secs(2)).await.ok();
    print_results(&opts, &endpoint, &sink.0, sink.1, reference)
}

/// The publishing process's bus: a peer listening on `endpoint`, or a client of a router
/// this process starts there (as the benchmark's publisher on an authenticated bus).
async fn open_publisher_side(
    opts: &BenchBusOptions,
    endpoint: &str,
    access_dir: Option<&Path>,
) -> anyhow::Result<(Bus, Option<Bus>)> {
    let access = access_dir.map(Path::to_path_buf);
    Ok(match opts.topology {
        Topology::Peer | Topology::InProcess => {
            let args = BusArgs {
                mode: Some(Mode::Peer),
                listen: vec![endpoint.to_string()],
                low_latency: opts.low_latency,
                ..BusArgs::default()
            };
            (Bus::open(&args).await?, None)
        }
        Topology::Routed(_) => {
            let router = BusArgs {
                mode: Some(Mode::Router),
                listen: vec![endpoint.to_string()],
                low_latency: opts.low_latency,
                access: access.clone(),
                ..BusArgs::default()
            };
            let router = Bus::open(&router).await.context("the benchmark's router")?;
            let client = BusArgs {
                low_latency: opts.low_latency,
                user: access.as_ref().map(|_| PUBLISHER.to_string()),
                access,
                ..BusArgs::connect_to(endpoint.to_string(), Mode::Client)
            };
            (Bus::open(&client).await?, Some(router))
        }
    })
}

/// `react bench bus-sink` as a child process reporting on its stdout.
fn spawn_sink(
    opts: &BenchBusOptions,
    rig: &RigName,
    endpoint: &str,
    access_dir: Option<&Path>,
) -> anyhow::Result<tokio::process::Child> {
    let exe = std::env::current_exe().context("locating the react binary")?;
    let mut sink_args = vec!["bench", "bus-sink", "--rig", rig.as_str(), "--connect", endpoint];
    if opts.low_latency {
        sink_args.push("--low-latency");
    }
    if matches!(opts.topology, Topology::Routed(_)) {
        sink_args.push("--client");
    }
    let dir_arg = access_dir.map(|d| d.display().to_string());
    if let Some(d) = &dir_arg {
        sink_args.extend(["--bus-access", d, "--bus-user", SINK]);
    }
    tokio::process::Command::new(exe)
        .args(&sink_args)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .kill_on_drop(true)
        .spawn()
        .context("starting the sink process")
}

/// What the publisher sent: the frame's size and how long the throughput burst took.
struct Sent {
    size: usize,
    burst_secs: f64,
}

/// The paced latency frames, the unpaced throughput burst, then the end marker.
async fn publish_frames(publisher: &Publisher<SensorFrame>, opts: &BenchBusOptions) -> anyhow::Result<Sent> {
    let mut f = frame();
    let mut every = tokio::time::interval(Duration::from_secs_f64(1.0 / opts.rate_hz));
    every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
    let size = encode(&f)?.len();
    for i in 0..opts.count {
        every.tick().await;
        f.seq = i;
        f.t_ns = now_ns();
        publisher.put_encoded(encode(&f)?).await?;
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let t0 = Instant::now();
    for i in 0..opts.throughput_count {
        f.seq = THROUGHPUT_BASE + i;
        f.t_ns = now_ns();
        publisher.put_encoded(encode(&f)?).await?;
    }
    let burst_secs = t0.elapsed().as_secs_f64();
    tokio::time::sleep(Duration::from_millis(200)).await;
    f.seq = END;
    publisher.put(&f).await?;
    Ok(Sent { size, burst_secs })
}

/// The JSON lines (the TCP floor first where it applies) and the hop's p50 and p99.
fn print_results(
    opts: &BenchBusOptions,
    endpoint: &str,
    sink: &serde_json::Value,
    sent: Sent,
    reference: Option<HopLatency>,
) -> anyhow::Result<HopLatency> {
    let size = sent.size;
    let lat = &sink["latency"];
    let with_floor = !opts.low_latency && opts.topology == Topology::Peer;
    let floor = if with_floor { Some(tcp_floor(opts.count, opts.rate_hz, size)?) } else { None };
    if let Some(f) = &floor {
        println!(
            "{}",
            json!({
                "bench": "bus_hop_floor_tcp",
                "transport": "plain blocking TCP loopback, two processes, same bytes and pacing",
                "bytes": size, "rate_hz": opts.rate_hz, "sent": opts.count, "received": f["count"],
                "p50_us": f["p50_us"], "p90_us": f["p90_us"], "p99_us": f["p99_us"], "max_us": f["max_us"],
            })
        );
    }
    let ratio = |k: &str| floor.as_ref().and_then(|f| Some(lat[k].as_f64()? / f[k].as_f64()?));
    let hop = (lat["p50_us"].as_f64().unwrap_or(f64::NAN), lat["p99_us"].as_f64().unwrap_or(f64::NAN));
    println!(
        "{}",
        json!({
            "bench": "bus_hop_latency",
            "transport": match opts.topology {
                Topology::InProcess => format!("zenoh 1.10, {}, no socket", opts.topology.describe()),
                t => format!(
                    "zenoh 1.10 {} loopback, two processes, {}",
                    endpoint.split_once('/').map_or("", |(scheme, _)| scheme),
                    t.describe()
                ),
            },
            "p50_over_peer": reference.map(|r| hop.0 / r.0), "p99_over_peer": reference.map(|r| hop.1 / r.1),
            "zenoh_transport": if opts.low_latency { "lowlatency" } else { "default (express, QoS)" },
            "message": "SensorFrame", "bytes": size,
            "rate_hz": opts.rate_hz, "sent": opts.count, "received": lat["count"],
            "p50_us": lat["p50_us"], "p90_us": lat["p90_us"], "p99_us": lat["p99_us"], "max_us": lat["max_us"],
            "goal_p99_us": 200.0,
            "p50_over_tcp_floor": ratio("p50_us"), "p99_over_tcp_floor": ratio("p99_us"),
        })
    );
    let thr = &sink["throughput"];
    println!(
        "{}",
        json!({
            "bench": "bus_throughput",
            "zenoh_transport": if opts.low_latency { "lowlatency" } else { "default (express, QoS)" },
            "message": "SensorFrame", "bytes": size,
            "sent": opts.throughput_count, "received": thr["count"],
            "publish_msgs_per_s": opts.throughput_count as f64 / sent.burst_secs.max(1e-9),
            "receive_msgs_per_s": thr["msgs_per_s"],
            "receive_mib_per_s": thr["msgs_per_s"].as_f64().map(|r| r * size as f64 / (1024.0 * 1024.0)),
            "topology": opts.topology.describe(),
        })
    );
    Ok(hop)
}

/// The receiving side, run as a separate process by `bench_bus`.
pub async fn bench_sink(rig: &str, args: &BusArgs) -> anyhow::Result<()> {
    let rig = RigName::new(rig)?;
    let bus = Bus::open(args).await?;
    let report = sink_report(&bus, &rig).await?;
    println!("{report}");
    bus.close(Duration::from_secs(2)).await.ok();
    Ok(())
}

/// Receives until the end marker: the latency histogram and the throughput, as JSON.
async fn sink_report(bus: &Bus, rig: &RigName) -> anyhow::Result<serde_json::Value> {
    let mut sub = bus.subscribe_raw(&topics::sensors(rig), SubscribeOptions { capacity: 1 << 20 }).await?;
    let _token = bus.declare_alive(&NodeName::new(format!("{SINK}-{rig}"))?).await?;
    let mut hist = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3)?;
    let (mut n_thr, mut first, mut last) = (0u64, 0u64, 0u64);
    let deadline = tokio::time::Instant::now() + Duration::from_secs(600);
    while let Ok(Some(s)) = tokio::time::timeout_at(deadline, sub.recv()).await {
        let Ok(f) = decode::<SensorFrame>(&s.payload) else {
            continue;
        };
        if f.seq == END {
            break;
        }
        if f.seq >= THROUGHPUT_BASE {
            if n_thr == 0 {
                first = s.recv_ns;
            }
            last = s.recv_ns;
            n_thr += 1;
        } else {
            hist.saturating_record(s.recv_ns.saturating_sub(f.t_ns).max(1));
        }
    }
    let us = |q: f64| hist.value_at_quantile(q) as f64 / 1000.0;
    let secs = (last.saturating_sub(first)) as f64 / 1e9;
    Ok(json!({
        "latency": {"count": hist.len(), "p50_us": us(0.5), "p90_us": us(0.9), "p99_us": us(0.99), "max_us": hist.max() as f64 / 1000.0},
        "throughput": {"count": n_thr, "msgs_per_s": if secs > 0.0 { (n_thr.saturating_sub(1)) as f64 / secs } else { 0.0 }},
    }))
}

/// The floor under the bus hop: the same bytes, the same pacing and the same clocks over
/// a plain blocking TCP socket between two processes (no zenoh, no async runtime).
pub fn tcp_floor(count: u64, rate_hz: f64, bytes: usize) -> anyhow::Result<serde_json::Value> {
    use std::io::Write;
    let listener = std::net::TcpListener::bind("127.0.0.1:0")?;
    let port = listener.local_addr()?.port().to_string();
    let exe = std::env::current_exe()?;
    let child = std::process::Command::new(exe)
        .args(["bench", "tcp-sink", "--port", &port, "--bytes", &bytes.to_string(), "--count", &count.to_string()])
        .stdout(Stdio::piped())
        .spawn()
        .context("starting the TCP sink")?;
    let (mut stream, _) = listener.accept()?;
    stream.set_nodelay(true)?;
    let mut msg = vec![0u8; bytes.max(8)];
    let period = Duration::from_secs_f64(1.0 / rate_hz);
    let start = Instant::now();
    for i in 0..count {
        let due = start + period * i as u32;
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        msg[..8].copy_from_slice(&now_ns().to_le_bytes());
        stream.write_all(&msg)?;
    }
    let out = child.wait_with_output()?;
    serde_json::from_slice(&out.stdout)
        .with_context(|| format!("TCP sink report: {:?}", String::from_utf8_lossy(&out.stdout)))
}

/// The receiving side of [`tcp_floor`].
pub fn tcp_sink(port: u16, bytes: usize, count: u64) -> anyhow::Result<()> {
    use std::io::Read;
    let mut stream = std::net::TcpStream::connect(("127.0.0.1", port))?;
    stream.set_nodelay(true)?;
    let mut msg = vec![0u8; bytes.max(8)];
    let mut hist = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3)?;
    for _ in 0..count {
        stream.read_exact(&mut msg)?;
        let recv = now_ns();
        let mut t = [0u8; 8];
        t.copy_from_slice(&msg[..8]);
        hist.saturating_record(recv.saturating_sub(u64::from_le_bytes(t)).max(1));
    }
    let us = |q: f64| hist.value_at_quantile(q) as f64 / 1000.0;
    println!(
        "{}",
        json!({"count": hist.len(), "p50_us": us(0.5), "p90_us": us(0.9), "p99_us": us(0.99), "max_us": hist.max() as f64 / 1000.0})
    );
    Ok(())
}
