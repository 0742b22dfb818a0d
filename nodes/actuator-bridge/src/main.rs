//! `react-actuator-bridge`: the safety envelope node.

use std::process::ExitCode;

use clap::Parser;
use react_runtime::NodeArgs;

#[derive(Debug, Parser)]
#[command(name = "react-actuator-bridge", version, about = "Safety envelope between the controller and the flaps")]
struct Cli {
    #[command(flatten)]
    node: NodeArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    react_runtime::run_node("actuator-bridge", cli.node, react_actuator_bridge::run)
}
