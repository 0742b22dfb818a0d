//! `react-monitor`: the monitoring page (http://host:8080/).

use std::process::ExitCode;

use clap::Parser;
use react_runtime::NodeArgs;

#[derive(Debug, Parser)]
#[command(
    name = "react-monitor",
    version,
    about = "The monitoring page: live plots, tap map, node health and the e-stop, over HTTP"
)]
struct Cli {
    #[command(flatten)]
    node: NodeArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    react_runtime::run_node("monitor", cli.node, react_monitor::run)
}
