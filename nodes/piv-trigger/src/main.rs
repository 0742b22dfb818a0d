//! `react-piv-trigger`: PIV acquisition bursts aligned with rig ticks.

use std::process::ExitCode;

use clap::Parser;
use react_runtime::NodeArgs;

#[derive(Debug, Parser)]
#[command(name = "react-piv-trigger", version, about = "PIV acquisition triggers aligned with rig ticks")]
struct Cli {
    #[command(flatten)]
    node: NodeArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    react_runtime::run_node("piv-trigger", cli.node, react_piv_trigger::run)
}
