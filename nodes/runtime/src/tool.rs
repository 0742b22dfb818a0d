//! The async runtime every binary runs on, and the one way a command-line tool turns its
//! result into an exit status.

use std::future::Future;
use std::process::ExitCode;

/// Two worker threads: the rig PC's cores belong to the 100 Hz loop, not to idle workers.
pub fn build_runtime() -> std::io::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()
}

/// Runs `f` on [`build_runtime`]. An error (or a runtime that cannot start) is printed as
/// `<tool>: <error with its causes>` and exits with `error_code`.
pub fn block_on_tool<F, E>(tool: &str, error_code: u8, f: F) -> ExitCode
where
    F: Future<Output = Result<ExitCode, E>>,
    E: std::fmt::Display,
{
    let runtime = match build_runtime() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("{tool}: cannot start the async runtime: {e}");
            return ExitCode::from(error_code);
        }
    };
    match runtime.block_on(f) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("{tool}: {e:#}");
            ExitCode::from(error_code)
        }
    }
}

/// The exit status of a command that ran without the runtime: success, or the error (with
/// its causes) printed as `<tool>: <error>` and status 1.
pub fn exit_status<E: std::fmt::Display>(tool: &str, r: Result<(), E>) -> ExitCode {
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{tool}: {e:#}");
            ExitCode::from(1)
        }
    }
}
