//! Rate-limited logging, so a flood of bad packets cannot flood the log.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

/// Allows one event per interval and counts the ones it suppressed. Lock-free, usable
/// from transport callbacks.
#[derive(Debug)]
pub struct RateLimited {
    origin: Instant,
    interval_ns: u64,
    next_ns: AtomicU64,
    suppressed: AtomicU64,
}

impl RateLimited {
    pub fn new(interval: std::time::Duration) -> Self {
        Self {
            origin: Instant::now(),
            interval_ns: interval.as_nanos() as u64,
            next_ns: AtomicU64::new(0),
            suppressed: AtomicU64::new(0),
        }
    }

    pub fn per_second() -> Self {
        Self::new(std::time::Duration::from_secs(1))
    }

    /// `Some(n)` when this event may be logged, `n` being how many were suppressed since
    /// the last one; `None` when it should be counted silently.
    pub fn allow(&self) -> Option<u64> {
        let now = self.origin.elapsed().as_nanos() as u64;
        let next = self.next_ns.load(Ordering::Relaxed);
        if now >= next
            && self.next_ns.compare_exchange(next, now + self.interval_ns, Ordering::Relaxed, Ordering::Relaxed).is_ok()
        {
            return Some(self.suppressed.swap(0, Ordering::Relaxed));
        }
        self.suppressed.fetch_add(1, Ordering::Relaxed);
        None
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn first_event_passes_then_counts() {
        let r = RateLimited::new(std::time::Duration::from_secs(3600));
        assert_eq!(r.allow(), Some(0));
        assert_eq!(r.allow(), None);
        assert_eq!(r.allow(), None);
        let r2 = RateLimited::new(std::time::Duration::ZERO);
        assert_eq!(r2.allow(), Some(0));
        assert_eq!(r2.allow(), Some(0));
    }
}
