//! The configuration error shared by the learning modules: every check names the field it
//! refused (`critic.mamba.d_state`, `sac.tau`, ...), so a bad config file is fixed from
//! the message alone (STYLE.md).

/// A refused configuration value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {problem}")]
pub struct ConfigError {
    /// Dotted path of the field.
    pub field: String,
    pub problem: String,
}

impl ConfigError {
    pub fn new(field: impl Into<String>, problem: impl Into<String>) -> Self {
        Self { field: field.into(), problem: problem.into() }
    }

    /// The same error under a parent field (`mamba.d_state` → `critic.mamba.d_state`).
    pub fn within(self, parent: &str) -> Self {
        Self { field: format!("{parent}.{}", self.field), problem: self.problem }
    }
}

/// `lo ≤ v ≤ hi` for a count.
pub fn check_count(field: &str, v: usize, lo: usize, hi: usize) -> Result<(), ConfigError> {
    if v < lo || v > hi {
        return Err(ConfigError::new(field, format!("must be {lo} to {hi}, got {v}")));
    }
    Ok(())
}

/// A finite `lo ≤ v ≤ hi`.
pub fn check_real(field: &str, v: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
    if !(v.is_finite() && v >= lo && v <= hi) {
        return Err(ConfigError::new(field, format!("must be a finite value in [{lo}, {hi}], got {v}")));
    }
    Ok(())
}
