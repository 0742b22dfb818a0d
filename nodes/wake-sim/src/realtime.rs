//! The real-time tick grid of the simulator's clock source: absolute CLOCK_MONOTONIC
//! deadlines (`clock_nanosleep`, no drift), overruns skipped and counted, wake-up lateness
//! logged every 10 s.

use std::time::{Duration, Instant};

use react_runtime::StatsRecorder;
use tracing::info;

use react_wake_model::model::TICK_S;

/// Tick-timing summary logged periodically in real time.
struct Jitter {
    samples: Vec<f64>,
    last_log: Instant,
}

impl Jitter {
    fn record(&mut self, late_us: f64) {
        self.samples.push(late_us);
        if self.last_log.elapsed() >= Duration::from_secs(10) {
            self.flush();
        }
    }
    fn flush(&mut self) {
        if self.samples.is_empty() {
            return;
        }
        self.samples.sort_by(f64::total_cmp);
        let q = |p: f64| self.samples[((self.samples.len() - 1) as f64 * p) as usize];
        info!(
            ticks = self.samples.len(),
            p50_us = format!("{:.0}", q(0.5)),
            p99_us = format!("{:.0}", q(0.99)),
            max_us = format!("{:.0}", q(1.0)),
            "tick wake-up lateness"
        );
        self.samples.clear();
        self.last_log = Instant::now();
    }
}

/// The real-time tick grid: absolute deadlines from the start, overruns skipped.
pub(crate) struct RealtimeClock {
    start: Duration,
    period: Duration,
    tick_index: u64,
    jitter: Jitter,
}

impl RealtimeClock {
    pub(crate) fn new() -> Self {
        Self {
            start: monotonic_now(),
            period: Duration::from_secs_f64(TICK_S),
            tick_index: 0,
            jitter: Jitter { samples: Vec::with_capacity(1024), last_log: Instant::now() },
        }
    }

    /// Sleeps until the next tick; an overrun skips the ticks that passed, staying on the
    /// absolute grid.
    pub(crate) fn wait(&mut self, stats: &StatsRecorder) {
        self.tick_index += 1;
        let deadline = self.start + Duration::from_nanos(self.period.as_nanos() as u64 * self.tick_index);
        sleep_until(deadline);
        let late = monotonic_now().saturating_sub(deadline);
        if late > self.period {
            stats.deadline_miss();
            self.tick_index += (late.as_nanos() / self.period.as_nanos()) as u64;
        }
        self.jitter.record(late.as_secs_f64() * 1e6);
    }

    /// Logs the lateness of the ticks since the last summary (at the end of a run).
    pub(crate) fn flush_log(&mut self) {
        self.jitter.flush();
    }
}

fn monotonic_now() -> Duration {
    match nix::time::clock_gettime(nix::time::ClockId::CLOCK_MONOTONIC) {
        Ok(ts) => Duration::new(ts.tv_sec() as u64, ts.tv_nsec() as u32),
        Err(_) => Duration::ZERO,
    }
}

/// Sleeps until an absolute CLOCK_MONOTONIC time (no drift: deadlines are absolute).
fn sleep_until(deadline: Duration) {
    use nix::sys::time::TimeSpec;
    use nix::time::{clock_nanosleep, ClockId, ClockNanosleepFlags};
    let ts = TimeSpec::from_duration(deadline);
    // EINTR: retry until the deadline.
    while clock_nanosleep(ClockId::CLOCK_MONOTONIC, ClockNanosleepFlags::TIMER_ABSTIME, &ts).is_err() {
        if monotonic_now() >= deadline {
            break;
        }
    }
}
