//! Shutdown as an event: SIGINT/SIGTERM (or a caller) trigger it, loops select on it.

use tokio_util::sync::CancellationToken;
use tracing::{info, warn};

/// A cloneable shutdown signal.
#[derive(Debug, Clone, Default)]
pub struct Shutdown {
    token: CancellationToken,
}

impl Shutdown {
    pub fn new() -> Self {
        Self::default()
    }

    /// Requests shutdown (idempotent).
    pub fn trigger(&self) {
        self.token.cancel();
    }

    pub fn is_triggered(&self) -> bool {
        self.token.is_cancelled()
    }

    /// Completes once shutdown is requested. Cancel-safe, for `select!`.
    pub async fn wait(&self) {
        self.token.cancelled().await
    }

    /// Triggers on the first SIGINT or SIGTERM; a second one exits the process at once
    /// (status 130) for a node stuck in its drain. Must be called inside a tokio runtime.
    pub fn listen_for_signals(&self) -> std::io::Result<()> {
        use tokio::signal::unix::{signal, SignalKind};
        let mut int = signal(SignalKind::interrupt())?;
        let mut term = signal(SignalKind::terminate())?;
        let this = self.clone();
        tokio::spawn(async move {
            let name = tokio::select! {
                _ = int.recv() => "SIGINT",
                _ = term.recv() => "SIGTERM",
            };
            info!(signal = name, "shutting down");
            this.trigger();
            tokio::select! {
                _ = int.recv() => {},
                _ = term.recv() => {},
            }
            warn!("second signal: exiting without drain");
            std::process::exit(130);
        });
        Ok(())
    }
}
