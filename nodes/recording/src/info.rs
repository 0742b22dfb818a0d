//! `react info`: what a recording holds.

use std::collections::BTreeMap;

use crate::reader::Contents;

/// One topic of a recording.
#[derive(Debug, Clone, PartialEq)]
pub struct TopicInfo {
    pub topic: String,
    pub type_name: String,
    pub count: u64,
    pub bytes: u64,
    /// Messages per second over the topic's own span.
    pub rate_hz: f64,
}

/// Topics, counts, rates, duration and metadata of a recording.
#[derive(Debug, Clone, PartialEq)]
pub struct RunInfo {
    pub files: usize,
    pub messages: u64,
    pub start_ns: u64,
    pub end_ns: u64,
    pub topics: Vec<TopicInfo>,
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    pub warnings: Vec<String>,
}

impl RunInfo {
    pub fn of(c: &Contents) -> Self {
        let mut by_topic: BTreeMap<&str, (String, u64, u64, u64, u64)> = BTreeMap::new();
        for m in &c.messages {
            let e = by_topic.entry(&m.topic).or_insert((m.type_name.to_string(), 0, 0, u64::MAX, 0));
            e.1 += 1;
            e.2 += m.data.len() as u64;
            e.3 = e.3.min(m.log_time);
            e.4 = e.4.max(m.log_time);
        }
        let topics = by_topic
            .into_iter()
            .map(|(t, (ty, n, b, lo, hi))| {
                let span = (hi.saturating_sub(lo)) as f64 / 1e9;
                let rate_hz = if n > 1 && span > 0.0 { (n - 1) as f64 / span } else { 0.0 };
                TopicInfo { topic: t.to_string(), type_name: ty, count: n, bytes: b, rate_hz }
            })
            .collect();
        let start_ns = c.messages.iter().map(|m| m.log_time).min().unwrap_or(0);
        let end_ns = c.messages.iter().map(|m| m.log_time).max().unwrap_or(0);
        Self {
            files: c.files.len(),
            messages: c.messages.len() as u64,
            start_ns,
            end_ns,
            topics,
            metadata: c.metadata.clone(),
            warnings: c.warnings.clone(),
        }
    }

    pub fn duration_s(&self) -> f64 {
        self.end_ns.saturating_sub(self.start_ns) as f64 / 1e9
    }

    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "files": self.files, "messages": self.messages, "duration_s": self.duration_s(),
            "start_ns": self.start_ns, "end_ns": self.end_ns,
            "topics": self.topics.iter().map(|t| serde_json::json!({
                "topic": t.topic, "type": t.type_name, "count": t.count, "bytes": t.bytes, "rate_hz": t.rate_hz
            })).collect::<Vec<_>>(),
            "metadata": self.metadata.iter().map(|(n, m)| serde_json::json!({"name": n, "data": m})).collect::<Vec<_>>(),
            "warnings": self.warnings,
        })
    }
}

impl std::fmt::Display for RunInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "files:     {}", self.files)?;
        writeln!(f, "messages:  {}", self.messages)?;
        writeln!(f, "duration:  {:.3} s", self.duration_s())?;
        writeln!(f, "{:<40} {:<18} {:>9} {:>10} {:>9}", "topic", "type", "count", "bytes", "rate_hz")?;
        for t in &self.topics {
            writeln!(f, "{:<40} {:<18} {:>9} {:>10} {:>9.2}", t.topic, t.type_name, t.count, t.bytes, t.rate_hz)?;
        }
        writeln!(f, "metadata:")?;
        for (name, map) in &self.metadata {
            let shown: Vec<String> = map
                .iter()
                .map(|(k, v)| {
                    let v = if v.chars().count() > 60 {
                        format!("{}… ({} bytes)", v.chars().take(60).collect::<String>(), v.len())
                    } else {
                        v.clone()
                    };
                    format!("{k}={v}")
                })
                .collect();
            writeln!(f, "  {name}: {}", shown.join(", "))?;
        }
        for w in &self.warnings {
            writeln!(f, "warning: {w}")?;
        }
        Ok(())
    }
}
