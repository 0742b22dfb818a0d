//! The one tracing set-up every binary uses.

use std::io::IsTerminal;

use tracing_subscriber::EnvFilter;

/// Logs to stderr, filtered by `RUST_LOG` (default `info`, zenoh at `warn`). Colour only
/// on a terminal, so `react up`'s prefixed forwarding stays plain text. Safe to call twice.
pub fn init_tracing(node: &str) {
    let filter = EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| EnvFilter::new("info,zenoh=warn,zenoh_transport=warn,zenoh_link_tcp=warn"));
    let result = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_target(false)
        // A failed write (stderr closed: the supervisor died) must not become an
        // `eprintln!`, which panics on a closed stderr and took down whichever task was
        // logging (the signal listener: SIGTERM then no longer stopped the node).
        .log_internal_errors(false)
        .try_init();
    if result.is_ok() {
        tracing::debug!(node, "tracing initialised");
    }
}
