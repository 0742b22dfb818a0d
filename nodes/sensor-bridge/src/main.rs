//! `react-sensor-bridge`: PXI observation datagrams to SensorFrames.

use std::process::ExitCode;

use clap::Parser;
use react_runtime::NodeArgs;

#[derive(Debug, Parser)]
#[command(
    name = "react-sensor-bridge",
    version,
    about = "The tunnel PXI's UDP observations to sensor frames on the bus"
)]
struct Cli {
    #[command(flatten)]
    node: NodeArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    react_runtime::run_node("sensor-bridge", cli.node, react_sensor_bridge::run)
}
