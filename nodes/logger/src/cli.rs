//! The command line of `react-logger`: the node (default) and its tools.

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use react_runtime::NodeArgs;

#[derive(Debug, Parser)]
#[command(name = "react-logger", version, about = "Records every topic to MCAP")]
struct Cli {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    #[command(flatten)]
    node: NodeArgs,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Sustained write rate and CPU per 100 Hz rig recorded (JSON lines).
    Bench {
        #[arg(long, default_value_t = 10)]
        rigs: usize,
        /// Rig time to record, s.
        #[arg(long, default_value_t = 60)]
        seconds: u64,
    },
}

pub fn run() -> ExitCode {
    let cli = Cli::parse();
    match cli.cmd {
        None => react_runtime::run_node("logger", cli.node, react_logger::run),
        Some(Cmd::Bench { rigs, seconds }) => {
            react_runtime::exit_status("bench", react_logger::bench::run(rigs, seconds))
        }
    }
}
