//! The command line of `react-policy-server`: the node (default) and its tools.

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use react_runtime::NodeArgs;

#[derive(Debug, Parser)]
#[command(name = "react-policy-server", version, about = "Answers every sensor frame with a flap command")]
struct Cli {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    #[command(flatten)]
    node: NodeArgs,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Per-tick latency of the controllers, the memory floor and the PyTorch reference (JSON lines).
    Bench {
        #[arg(long, default_value = "paper", value_parser = ["paper", "small"])]
        preset: String,
        #[arg(long, default_value_t = 1)]
        threads: usize,
        #[arg(long, default_value_t = 5000)]
        ticks: usize,
        /// Skip the PyTorch eager reference.
        #[arg(long)]
        no_pytorch: bool,
    },
    /// Write a freshly initialised actor checkpoint (safetensors + JSON sidecar): a policy
    /// to test the plumbing with before the learner has produced one.
    InitCheckpoint {
        #[arg(long, default_value = "small", value_parser = ["paper", "small"])]
        preset: String,
        #[arg(long, default_value_t = 1)]
        seed: i64,
        #[arg(long, default_value_t = 0)]
        version: u64,
        /// Output path (`.safetensors`; the sidecar goes next to it as `.json`).
        #[arg(long)]
        out: std::path::PathBuf,
    },
}

pub fn run() -> ExitCode {
    let cli = Cli::parse();
    match cli.cmd {
        None => react_runtime::run_node("policy-server", cli.node, react_policy_server::run),
        Some(Cmd::Bench { preset, threads, ticks, no_pytorch }) => {
            let args = react_policy_server::bench::BenchArgs { preset, threads, ticks, pytorch: !no_pytorch };
            react_runtime::exit_status("bench", react_policy_server::bench::run(&args))
        }
        Some(Cmd::InitCheckpoint { preset, seed, version, out }) => react_runtime::exit_status(
            "init-checkpoint",
            react_policy_server::policy::init_checkpoint(&preset, seed, version, &out),
        ),
    }
}
