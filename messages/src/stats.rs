//! Per-node health counters published at 1 Hz on `react/stats/<node>`.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::codec::Message;

/// Latency percentiles over the last reporting window, µs.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct LatencySummary {
    /// Samples in the window.
    pub count: u64,
    pub p50_us: f32,
    pub p99_us: f32,
    pub max_us: f32,
}

/// A node's counters since start (monotonic), plus the latency of the last window.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct NodeStats {
    pub node: String,
    pub t_ns: u64,
    pub uptime_s: f64,
    /// Messages received and decoded.
    pub received: u64,
    pub published: u64,
    /// Payloads that failed to decode (wrong type, truncated, invalid).
    pub decode_errors: u64,
    /// Messages lost because a subscriber queue was full.
    #[serde(default)]
    pub dropped: u64,
    /// Messages that decoded but were refused (stale or wrong seq, out of protocol).
    #[serde(default)]
    pub rejected: u64,
    /// Ticks whose deadline the node missed.
    pub deadline_misses: u64,
    /// Receive latency of decoded messages: publisher's `t_ns` → subscriber callback.
    pub latency: LatencySummary,
    /// The node's own work per tick (controller compute, simulator step, ...).
    #[serde(default)]
    pub step: LatencySummary,
}

impl Message for NodeStats {
    const TYPE_NAME: &'static str = "NodeStats";

    fn stamp_ns(&self) -> Option<u64> {
        Some(self.t_ns)
    }
}
