//! `react-process`: several nodes as tasks of one process (manifest `process = "..."`).

use clap::Parser;
use react_runtime::NodeArgs;

#[derive(Debug, Parser)]
#[command(name = "react-process", version, about = "Runs several nodes of one host as tasks of one process")]
struct Cli {
    #[command(flatten)]
    node: NodeArgs,
}

fn main() -> std::process::ExitCode {
    react_process::main(Cli::parse().node)
}
