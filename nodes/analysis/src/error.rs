//! The crate's one error type: every variant names the input (or file) at fault.

/// Why an analysis, a figure or a table could not be produced.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AnalysisError {
    /// An input had no values at all.
    #[error("{what}: no data")]
    Empty {
        /// The input.
        what: String,
    },
    /// An input had values, but none (or not enough) finite ones.
    #[error("{what}: no finite values")]
    NotFinite {
        /// The input.
        what: String,
    },
    /// Two inputs that must agree in length do not.
    #[error("{what}: {got} values, expected {expected}")]
    Length {
        /// The input with the wrong length.
        what: String,
        /// Its length.
        got: usize,
        /// The length it must have.
        expected: usize,
    },
    /// A parameter or input is outside what the computation accepts.
    #[error("{what}: {why}")]
    Invalid {
        /// The parameter or input.
        what: String,
        /// What is wrong with it.
        why: String,
    },
    /// The plotting backend failed (file not writable, drawing error).
    #[error("figure {path}: {message}")]
    Plot {
        /// The figure's file.
        path: String,
        /// What the backend reported.
        message: String,
    },
    /// A Markdown table could not be parsed.
    #[error("table line {line}: {why}")]
    Table {
        /// 1-based line within the parsed text.
        line: usize,
        /// What is wrong there.
        why: String,
    },
}

impl AnalysisError {
    pub(crate) fn empty(what: impl Into<String>) -> Self {
        Self::Empty { what: what.into() }
    }

    pub(crate) fn not_finite(what: impl Into<String>) -> Self {
        Self::NotFinite { what: what.into() }
    }

    pub(crate) fn length(what: impl Into<String>, got: usize, expected: usize) -> Self {
        Self::Length { what: what.into(), got, expected }
    }

    pub(crate) fn invalid(what: impl Into<String>, why: impl Into<String>) -> Self {
        Self::Invalid { what: what.into(), why: why.into() }
    }

    /// Checks that `x` is non-empty and has at least one finite value.
    pub(crate) fn check_some_finite(what: &str, x: &[f64]) -> Result<(), Self> {
        if x.is_empty() {
            return Err(Self::empty(what));
        }
        if !x.iter().any(|v| v.is_finite()) {
            return Err(Self::not_finite(what));
        }
        Ok(())
    }

    /// Checks that `x` is non-empty and entirely finite.
    pub(crate) fn check_all_finite(what: &str, x: &[f64]) -> Result<(), Self> {
        if x.is_empty() {
            return Err(Self::empty(what));
        }
        if let Some(i) = x.iter().position(|v| !v.is_finite()) {
            return Err(Self::invalid(what, format!("value {i} is not finite ({})", x[i])));
        }
        Ok(())
    }

    /// Checks that a parameter is finite and strictly positive.
    pub(crate) fn check_positive(what: &str, v: f64) -> Result<(), Self> {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(Self::invalid(what, format!("must be finite and > 0, got {v}")))
        }
    }
}
