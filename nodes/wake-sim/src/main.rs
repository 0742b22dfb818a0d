//! `react-wake-sim`: the simulator node (default), plus `calibrate` and `bench`.

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use react_runtime::NodeArgs;
use react_wake_sim::{bench, calibrate, node};

#[derive(Debug, Parser)]
#[command(name = "react-wake-sim", version, about = "Wake simulator: the stand-in for the tunnel")]
struct Cli {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    #[command(flatten)]
    node: NodeArgs,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Measure every SIMULATOR.md acceptance target and print pass/fail.
    Calibrate {
        /// Speeds, m/s (must include 15).
        #[arg(long, value_delimiter = ',', default_value = "6,15,36")]
        u: Vec<f64>,
        /// Simulated seconds per uncontrolled run.
        #[arg(long, default_value_t = 1200.0)]
        seconds: f64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// One JSON object per check.
        #[arg(long)]
        json: bool,
    },
    /// Print benchmark results as JSON lines.
    Bench {
        #[arg(long, default_value_t = 1_000_000)]
        ticks: u64,
        #[arg(long, default_value_t = 10_000)]
        closed_loop_ticks: u64,
        #[arg(long)]
        json: bool,
    },
    /// Draw the README figure: CoP_z time series, PSD vs St and PDF at two speeds.
    Plot {
        #[arg(long, default_value = "docs/wake-sim-copz.png")]
        out: String,
        #[arg(long, value_delimiter = ',', default_value = "6,36")]
        u: Vec<f64>,
        /// Simulated seconds per speed (the spectra use all of it).
        #[arg(long, default_value_t = 1200.0)]
        seconds: f64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// (internal) the zero controller of the closed-loop bench.
    #[command(hide = true)]
    BenchResponder {
        #[arg(long)]
        rig: String,
        #[arg(long)]
        connect: String,
    },
}

fn block_on<F: std::future::Future<Output = anyhow::Result<()>>>(f: F) -> ExitCode {
    match tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build() {
        Ok(rt) => match rt.block_on(f) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("react-wake-sim: {e:#}");
                ExitCode::FAILURE
            }
        },
        Err(e) => {
            eprintln!("react-wake-sim: {e}");
            ExitCode::FAILURE
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.cmd {
        None => react_runtime::run_node("wake-sim", cli.node, node::run),
        Some(Cmd::Calibrate { u, seconds, seed, json }) => {
            if !u.contains(&15.0) {
                eprintln!("react-wake-sim calibrate: --u must include 15 (the paper's reference speed)");
                return ExitCode::from(2);
            }
            let opts = calibrate::CalibrateOptions { speeds: u, seconds, control_seconds: seconds / 2.0, seed };
            let checks = match calibrate::calibrate(&react_wake_sim::WakeParams::default(), &opts) {
                Ok(c) => c,
                Err(e) => {
                    eprintln!("react-wake-sim calibrate: {e}");
                    return ExitCode::from(2);
                }
            };
            calibrate::print(&checks, json);
            if checks.iter().all(|c| c.pass) {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            }
        }
        Some(Cmd::Bench { ticks, closed_loop_ticks, json: _ }) => {
            react_runtime::init_tracing("wake-sim-bench");
            block_on(bench::bench(ticks, closed_loop_ticks))
        }
        Some(Cmd::Plot { out, u, seconds, seed }) => match react_wake_sim::figure::plot(&out, &u, seconds, seed) {
            Ok(()) => {
                println!("wrote {out}");
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("react-wake-sim plot: {e:#}");
                ExitCode::FAILURE
            }
        },
        Some(Cmd::BenchResponder { rig, connect }) => block_on(async move { bench::responder(&rig, &connect).await }),
    }
}
