//! `react-learner`: the learner node (default) and its training tools; arguments in `cli`.

mod cli;

fn main() -> std::process::ExitCode {
    cli::run()
}
