//! When bursts fire, in rig ticks. Pure: the node feeds frames' seqs.

use react_messages::PivCommand;

/// Ticks per second of the rig clock.
pub const TICK_HZ: f64 = 100.0;

/// A burst due at a tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DueBurst {
    pub seq: u64,
    pub frames: u32,
    pub rate_hz: f32,
}

/// An acquisition in progress: `remaining` bursts, the next at tick `next_seq` (None:
/// at the next frame, whatever its seq).
#[derive(Debug, Clone, PartialEq)]
pub struct Schedule {
    frames: u32,
    rate_hz: f32,
    interval_ticks: u64,
    remaining: u32,
    next_seq: Option<u64>,
}

impl Schedule {
    pub fn new(c: &PivCommand) -> Self {
        // A burst lasts frames/rate seconds: the next one may not start before it ends.
        let burst_ticks = (f64::from(c.frames) / f64::from(c.rate_hz) * TICK_HZ).ceil() as u64;
        let interval_ticks = ((f64::from(c.interval_s) * TICK_HZ).round() as u64).max(burst_ticks).max(1);
        Self { frames: c.frames, rate_hz: c.rate_hz, interval_ticks, remaining: c.bursts, next_seq: None }
    }

    pub fn done(&self) -> bool {
        self.remaining == 0
    }

    /// Bursts still to fire.
    pub fn remaining(&self) -> u32 {
        self.remaining
    }

    pub fn interval_ticks(&self) -> u64 {
        self.interval_ticks
    }

    /// The burst due at frame `seq`, if any.
    pub fn on_frame(&mut self, seq: u64) -> Option<DueBurst> {
        if self.remaining == 0 {
            return None;
        }
        let due = self.next_seq.is_none_or(|n| seq >= n);
        if !due {
            return None;
        }
        self.remaining -= 1;
        self.next_seq = Some(seq + self.interval_ticks);
        Some(DueBurst { seq, frames: self.frames, rate_hz: self.rate_hz })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn cmd(frames: u32, rate_hz: f32, bursts: u32, interval_s: f32) -> PivCommand {
        PivCommand { t_ns: 0, frames, rate_hz, bursts, interval_s }
    }

    #[test]
    fn bursts_fire_on_the_next_tick_then_every_interval() {
        let mut s = Schedule::new(&cmd(10, 15.0, 3, 2.0));
        let fired: Vec<u64> = (100..1000).filter_map(|q| s.on_frame(q)).map(|b| b.seq).collect();
        assert_eq!(fired, vec![100, 300, 500]);
        assert!(s.done());
    }

    #[test]
    fn bursts_never_overlap() {
        // 100 frames at 15 Hz last 6.67 s: an interval of 1 s is stretched to 667 ticks.
        let s = Schedule::new(&cmd(100, 15.0, 2, 1.0));
        assert_eq!(s.interval_ticks(), 667);
    }

    #[test]
    fn a_gap_in_the_ticks_fires_at_the_first_frame_after_the_due_tick() {
        let mut s = Schedule::new(&cmd(1, 100.0, 2, 0.5));
        assert_eq!(s.on_frame(10).unwrap().seq, 10);
        assert!(s.on_frame(59).is_none());
        assert_eq!(s.on_frame(65).unwrap().seq, 65);
    }
}
