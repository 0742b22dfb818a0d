//! `react-policy-server`: the node (default) and its tools; arguments in `cli`.

mod cli;

fn main() -> std::process::ExitCode {
    cli::run()
}
