//! Policy versions released by the learner, and the lines of its progress log.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::codec::Message;

/// A new policy version is available (learner → policy server). The checkpoint bytes are
/// fetched from the queryable at `checkpoint_key` and must hash to `sha256`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct PolicyRelease {
    pub t_ns: u64,
    pub version: u64,
    /// Key expression of the checkpoint queryable (`react/learner/checkpoint/<version>`).
    pub checkpoint_key: String,
    /// Hex SHA-256 of the checkpoint bytes.
    pub sha256: String,
    pub bytes: u64,
    /// Episode after which this version was produced.
    #[serde(default)]
    pub episode: u64,
    /// Architecture preset or config summary, for logs.
    #[serde(default)]
    pub config: String,
}

impl Message for PolicyRelease {
    const TYPE_NAME: &'static str = "PolicyRelease";

    fn stamp_ns(&self) -> Option<u64> {
        Some(self.t_ns)
    }

    fn validate(&self) -> Result<(), String> {
        let hex = self.sha256.len() == 64 && self.sha256.bytes().all(|b| b.is_ascii_hexdigit());
        if !hex {
            return Err(format!("sha256 must be 64 hex digits, got {:?}", self.sha256));
        }
        if self.checkpoint_key.is_empty() {
            return Err("checkpoint_key must not be empty".into());
        }
        Ok(())
    }
}

/// A policy checkpoint as the learner's queryable serves it: the actor's safetensors
/// bytes and its JSON sidecar (architecture, observation layout, hash, provenance).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct PolicyCheckpoint {
    pub version: u64,
    pub sidecar_json: String,
    #[serde(with = "serde_bytes")]
    #[schemars(with = "Vec<u8>")]
    pub weights: Vec<u8>,
}

impl Message for PolicyCheckpoint {
    const TYPE_NAME: &'static str = "PolicyCheckpoint";

    fn validate(&self) -> Result<(), String> {
        if self.weights.is_empty() {
            return Err("weights must not be empty".into());
        }
        Ok(())
    }
}

/// One line of a learner's `progress.jsonl` (a file, not a bus message): an episode it
/// recorded or an update it finished, stamped with the wall time (ns since the epoch).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ProgressLine {
    /// An episode recorded from `rig` (its return in the reward's units).
    Episode {
        t_ns: u64,
        rig: String,
        episode: u64,
        ticks: usize,
        gaps: usize,
        u_inf_mps: f32,
        r#return: f64,
        drag_change_pct: f64,
    },
    /// An update phase finished: `updates` SAC updates so far, `version` released, trained
    /// for `episodes_trained` rigs' episodes.
    Update { t_ns: u64, updates: u64, version: u64, episodes_trained: usize },
}

/// Every line of a progress log's text (blank lines skipped); a line that does not parse
/// is an error naming its number.
pub fn parse_progress(text: &str) -> Result<Vec<ProgressLine>, String> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| serde_json::from_str(l).map_err(|e| format!("line {}: {e}", i + 1)))
        .collect()
}
