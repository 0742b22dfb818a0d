//! Node counters and latency windows behind the 1 Hz NodeStats.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use react_messages::{now_ns, LatencySummary, NodeStats};

/// Latency percentiles over a window, in µs resolution, 1 µs to 60 s.
#[derive(Debug)]
pub struct LatencyWindow {
    hist: Mutex<Histogram<u64>>,
}

impl Default for LatencyWindow {
    fn default() -> Self {
        // Bounds are constants known to be valid for hdrhistogram.
        #[allow(clippy::expect_used)]
        let hist = Histogram::new_with_bounds(1, 60_000_000, 3).expect("constant, valid bounds");
        Self { hist: Mutex::new(hist) }
    }
}

impl LatencyWindow {
    pub fn record_us(&self, us: u64) {
        let mut h = self.hist.lock().unwrap_or_else(|p| p.into_inner());
        h.saturating_record(us.max(1));
    }

    /// The window's summary; the window is cleared.
    pub fn take(&self) -> LatencySummary {
        let mut h = self.hist.lock().unwrap_or_else(|p| p.into_inner());
        let s = summarize(&h);
        h.reset();
        s
    }
}

/// p50/p99/max of a histogram of µs values.
pub fn summarize(h: &Histogram<u64>) -> LatencySummary {
    if h.is_empty() {
        return LatencySummary::default();
    }
    LatencySummary {
        count: h.len(),
        p50_us: h.value_at_quantile(0.50) as f32,
        p99_us: h.value_at_quantile(0.99) as f32,
        max_us: h.max() as f32,
    }
}

/// The counters of one node, shared by its publishers, subscribers and loop.
#[derive(Debug)]
pub struct StatsRecorder {
    node: String,
    started: Instant,
    received: AtomicU64,
    published: AtomicU64,
    decode_errors: AtomicU64,
    dropped: AtomicU64,
    rejected: AtomicU64,
    deadline_misses: AtomicU64,
    latency: LatencyWindow,
    step: LatencyWindow,
}

impl StatsRecorder {
    pub fn new(node: impl Into<String>) -> Self {
        Self {
            node: node.into(),
            started: Instant::now(),
            received: AtomicU64::new(0),
            published: AtomicU64::new(0),
            decode_errors: AtomicU64::new(0),
            dropped: AtomicU64::new(0),
            rejected: AtomicU64::new(0),
            deadline_misses: AtomicU64::new(0),
            latency: LatencyWindow::default(),
            step: LatencyWindow::default(),
        }
    }

    pub fn node(&self) -> &str {
        &self.node
    }
    pub fn received(&self) {
        self.received.fetch_add(1, Ordering::Relaxed);
    }
    pub fn published(&self) {
        self.published.fetch_add(1, Ordering::Relaxed);
    }
    pub fn decode_error(&self) {
        self.decode_errors.fetch_add(1, Ordering::Relaxed);
    }
    pub fn dropped(&self) {
        self.dropped.fetch_add(1, Ordering::Relaxed);
    }
    pub fn rejected(&self) {
        self.rejected.fetch_add(1, Ordering::Relaxed);
    }
    pub fn rejected_count(&self) -> u64 {
        self.rejected.load(Ordering::Relaxed)
    }
    pub fn deadline_miss(&self) {
        self.deadline_misses.fetch_add(1, Ordering::Relaxed);
    }
    /// Publish → receive latency of one message.
    pub fn record_latency_ns(&self, ns: u64) {
        self.latency.record_us(ns / 1_000);
    }
    /// The node's own work per tick (compute time of a controller, ...).
    pub fn record_step(&self, d: Duration) {
        self.step.record_us(d.as_micros() as u64);
    }

    pub fn counts(&self) -> (u64, u64, u64, u64, u64) {
        (
            self.received.load(Ordering::Relaxed),
            self.published.load(Ordering::Relaxed),
            self.decode_errors.load(Ordering::Relaxed),
            self.dropped.load(Ordering::Relaxed),
            self.deadline_misses.load(Ordering::Relaxed),
        )
    }

    /// Counters since start and the latency windows since the last snapshot.
    pub fn snapshot(&self) -> NodeStats {
        let (received, published, decode_errors, dropped, deadline_misses) = self.counts();
        NodeStats {
            node: self.node.clone(),
            t_ns: now_ns(),
            uptime_s: self.started.elapsed().as_secs_f64(),
            received,
            published,
            decode_errors,
            dropped,
            rejected: self.rejected.load(Ordering::Relaxed),
            deadline_misses,
            latency: self.latency.take(),
            step: self.step.take(),
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn snapshot_counts_and_resets_windows() {
        let s = StatsRecorder::new("n");
        s.received();
        s.received();
        s.decode_error();
        s.deadline_miss();
        for us in 1..=100u64 {
            s.record_latency_ns(us * 1000);
        }
        let a = s.snapshot();
        assert_eq!((a.received, a.decode_errors, a.deadline_misses), (2, 1, 1));
        assert_eq!(a.latency.count, 100);
        assert!((a.latency.p50_us - 50.0).abs() <= 1.0, "{:?}", a.latency);
        assert!((a.latency.p99_us - 99.0).abs() <= 1.0);
        assert_eq!(a.latency.max_us, 100.0);
        let b = s.snapshot();
        assert_eq!(b.received, 2, "counters are cumulative");
        assert_eq!(b.latency.count, 0, "latency is per window");
    }
}
