//! `react`: start, supervise and inspect the REACT-rs node graph.
//!
//! The CLI is a thin layer: manifests and supervision (`up`), experiments (`run`, the
//! conductor, and `report`), live monitoring (`tap`, `topics`, `nodes`, `pub`),
//! recordings (`info`, `export`) and benchmarks (`bench`). It never links libtorch.

mod bench_bus;
mod bench_farm;
mod bench_serve;
mod bench_tunnel;
mod check_rig;
mod checks;
mod cli;
mod commands;
mod faults;
mod inspect;
mod play;
mod reproduce;

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = cli::Cli::parse();
    react_runtime::init_tracing("react");
    react_runtime::block_on_tool("react", 2, cli::run(cli))
}
