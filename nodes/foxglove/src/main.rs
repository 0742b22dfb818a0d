//! `react-foxglove`: the bus, live, in Foxglove (ws://host:8765).

use std::process::ExitCode;

use clap::Parser;
use react_runtime::NodeArgs;

#[derive(Debug, Parser)]
#[command(
    name = "react-foxglove",
    version,
    about = "Every bus topic and the derived plots, live over the Foxglove WebSocket protocol"
)]
struct Cli {
    #[command(flatten)]
    node: NodeArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    react_runtime::run_node("foxglove", cli.node, react_foxglove::run)
}
