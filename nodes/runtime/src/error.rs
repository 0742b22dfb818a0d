use react_messages::EncodeError;

/// Errors of the bus runtime.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// A bus setting that cannot be used (named, with what was expected).
    #[error("bus config: {field}: {problem}")]
    Config { field: String, problem: String },
    /// zenoh refused an operation.
    #[error("zenoh: {context}: {message}")]
    Zenoh { context: String, message: String },
    #[error(transparent)]
    Encode(#[from] EncodeError),
    /// The bus was closed (shutdown) while the operation waited.
    #[error("bus closed")]
    Closed,
    #[error("timed out after {0:?} waiting for {1}")]
    Timeout(std::time::Duration, String),
}

impl RuntimeError {
    pub(crate) fn zenoh(context: impl Into<String>, e: impl std::fmt::Display) -> Self {
        Self::Zenoh { context: context.into(), message: e.to_string() }
    }
    pub(crate) fn config(field: impl Into<String>, problem: impl Into<String>) -> Self {
        Self::Config { field: field.into(), problem: problem.into() }
    }
}
