//! Loading a node's typed config file, with errors that name the file and the field.

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;

/// A config file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    /// toml's message names the key and shows the line.
    #[error("invalid config {path}: {message}")]
    Parse { path: PathBuf, message: String },
    /// A value that parses but is not usable (from the node's own validation).
    #[error("invalid config {path}: {field}: {problem}")]
    Invalid { path: PathBuf, field: String, problem: String },
}

/// A field that fails a node's own validation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {problem}")]
pub struct FieldError {
    pub field: String,
    pub problem: String,
}

impl FieldError {
    pub fn new(field: impl Into<String>, problem: impl Into<String>) -> Self {
        Self { field: field.into(), problem: problem.into() }
    }
}

/// A config's list of rig names (`field`): each a key chunk, none twice, at most `max`.
/// Errors name the entry (`rigs[2]`).
pub fn rig_list(field: &str, names: &[String], max: usize) -> Result<Vec<react_messages::RigName>, FieldError> {
    if names.len() > max {
        return Err(FieldError::new(field, format!("at most {max} rigs, got {}", names.len())));
    }
    let mut rigs: Vec<react_messages::RigName> = Vec::with_capacity(names.len());
    for (i, r) in names.iter().enumerate() {
        let entry = || format!("{field}[{i}]");
        let rig = react_messages::RigName::new(r.clone()).map_err(|e| FieldError::new(entry(), e.to_string()))?;
        if rigs.contains(&rig) {
            return Err(FieldError::new(entry(), format!("{r:?} is listed twice")));
        }
        rigs.push(rig);
    }
    Ok(rigs)
}

/// A node's config: TOML with defaults for everything, checked once at start-up.
pub trait NodeConfig: DeserializeOwned + Default + Send + 'static {
    fn validate(&self) -> Result<(), FieldError> {
        Ok(())
    }
}

/// Reads `path` as TOML into `C` (or takes `C::default()` when no file is given) and
/// validates it. Unknown fields are errors when `C` says `#[serde(deny_unknown_fields)]`
/// (node configs do), so a typo never silently falls back to a default.
pub fn load_config<C: NodeConfig>(path: Option<&Path>) -> Result<C, ConfigError> {
    let shown = path.map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from("<defaults>"));
    let config: C = match path {
        None => C::default(),
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .map_err(|source| ConfigError::Read { path: path.to_path_buf(), source })?;
            toml::from_str(&text)
                .map_err(|e| ConfigError::Parse { path: path.to_path_buf(), message: e.to_string() })?
        }
    };
    config.validate().map_err(|e| ConfigError::Invalid { path: shown, field: e.field, problem: e.problem })?;
    Ok(config)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[derive(Debug, Default, serde::Deserialize)]
    #[serde(default, deny_unknown_fields)]
    struct Demo {
        rate_hz: f64,
    }

    impl NodeConfig for Demo {
        fn validate(&self) -> Result<(), FieldError> {
            if self.rate_hz < 0.0 {
                return Err(FieldError::new("rate_hz", "must be >= 0"));
            }
            Ok(())
        }
    }

    fn write(text: &str) -> tempfile_lite::TempFile {
        tempfile_lite::TempFile::with(text)
    }

    mod tempfile_lite {
        pub struct TempFile(pub std::path::PathBuf);
        impl TempFile {
            pub fn with(text: &str) -> Self {
                let p = std::env::temp_dir().join(format!(
                    "react-cfg-{}-{:?}.toml",
                    std::process::id(),
                    std::thread::current().id()
                ));
                std::fs::write(&p, text).expect("temp dir writable");
                Self(p)
            }
        }
        impl Drop for TempFile {
            fn drop(&mut self) {
                let _ = std::fs::remove_file(&self.0);
            }
        }
    }

    #[test]
    fn errors_name_file_and_field() {
        let f = write("rate_hz = -1.0\n");
        let e = load_config::<Demo>(Some(&f.0)).expect_err("invalid");
        let s = e.to_string();
        assert!(s.contains("rate_hz") && s.contains(&f.0.display().to_string()), "{s}");
        drop(f);
        let f = write("rate_hzz = 1.0\n");
        let s = load_config::<Demo>(Some(&f.0)).expect_err("unknown").to_string();
        assert!(s.contains("rate_hzz"), "{s}");
        drop(f);
        let s = load_config::<Demo>(Some(Path::new("/nonexistent.toml"))).expect_err("missing").to_string();
        assert!(s.contains("/nonexistent.toml"), "{s}");
        assert_eq!(load_config::<Demo>(None).expect("defaults").rate_hz, 0.0);
    }
}
