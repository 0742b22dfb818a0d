//! Matching commands to rig ticks: exactly one decision per frame, none late, none twice.
//!
//! Pure bookkeeping (the node supplies the clock): a frame opens a tick with a deadline;
//! the first command carrying its seq closes it; the deadline or the next frame closes it
//! as missing. A command for a tick not seen yet waits (bus paths can reorder across
//! publishers); one for a closed tick is refused as late.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use react_messages::FlapCommand;

/// Commands waiting for their frame, at most.
const EARLY_CAPACITY: usize = 8;

/// An open tick: a frame waiting for its command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OpenTick {
    pub seq: u64,
    pub opened: Instant,
    pub deadline: Instant,
}

/// How a tick closed.
#[derive(Debug, Clone, PartialEq)]
pub enum Closed {
    Answered(OpenTick, FlapCommand),
    /// Deadline passed (or the next frame came first).
    Missing(OpenTick),
}

/// Why an input was refused.
#[derive(Debug, Clone, PartialEq)]
pub enum Refused {
    /// A command for a tick already closed (late, or a second controller answering).
    LateCommand { seq: u64, open: Option<u64> },
    /// A frame whose seq does not advance (duplicate).
    DuplicateFrame { seq: u64 },
    /// Too many commands ahead of their frames; the oldest was dropped.
    EarlyOverflow { seq: u64 },
}

/// What one input produced.
#[derive(Debug, Default)]
pub struct Outcome {
    pub closed: Vec<Closed>,
    pub refused: Option<Refused>,
    /// The frame's seq went backwards: the source restarted (a new run).
    pub restarted: bool,
}

#[derive(Debug)]
pub struct TickMatcher {
    deadline: Duration,
    open: Option<OpenTick>,
    last_frame: Option<u64>,
    early: VecDeque<FlapCommand>,
}

impl TickMatcher {
    pub fn new(deadline: Duration) -> Self {
        Self { deadline, open: None, last_frame: None, early: VecDeque::new() }
    }

    pub fn open_tick(&self) -> Option<OpenTick> {
        self.open
    }

    pub fn last_frame(&self) -> Option<u64> {
        self.last_frame
    }

    /// A frame arrived at `now`.
    pub fn frame(&mut self, seq: u64, now: Instant) -> Outcome {
        let mut out = Outcome::default();
        if let Some(last) = self.last_frame {
            if seq == last {
                out.refused = Some(Refused::DuplicateFrame { seq });
                return out;
            }
            if seq < last {
                out.restarted = true;
                self.early.clear();
            }
        }
        if let Some(t) = self.open.take() {
            out.closed.push(Closed::Missing(t));
        }
        self.last_frame = Some(seq);
        let tick = OpenTick { seq, opened: now, deadline: now + self.deadline };
        self.early.retain(|c| c.seq >= seq);
        if let Some(pos) = self.early.iter().position(|c| c.seq == seq) {
            if let Some(c) = self.early.remove(pos) {
                out.closed.push(Closed::Answered(tick, c));
                return out;
            }
        }
        self.open = Some(tick);
        out
    }

    /// A command arrived.
    pub fn command(&mut self, cmd: FlapCommand) -> Outcome {
        let mut out = Outcome::default();
        match (self.open, self.last_frame) {
            (Some(t), _) if cmd.seq == t.seq => {
                self.open = None;
                out.closed.push(Closed::Answered(t, cmd));
            }
            (_, Some(last)) if cmd.seq <= last => {
                out.refused = Some(Refused::LateCommand { seq: cmd.seq, open: self.open.map(|t| t.seq) });
            }
            _ => {
                if self.early.len() == EARLY_CAPACITY {
                    if let Some(old) = self.early.pop_front() {
                        out.refused = Some(Refused::EarlyOverflow { seq: old.seq });
                    }
                }
                self.early.push_back(cmd);
            }
        }
        out
    }

    /// Closes the open tick if its deadline has passed.
    pub fn expire(&mut self, now: Instant) -> Option<Closed> {
        match self.open {
            Some(t) if now >= t.deadline => {
                self.open = None;
                Some(Closed::Missing(t))
            }
            _ => None,
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn cmd(seq: u64) -> FlapCommand {
        FlapCommand { seq, t_ns: 0, action: [0.1, 0.2], controller: "t".into(), policy_version: 0, compute_us: 0.0 }
    }

    const D: Duration = Duration::from_millis(8);

    #[test]
    fn a_command_answers_its_frame_once() {
        let mut m = TickMatcher::new(D);
        let t0 = Instant::now();
        assert!(m.frame(1, t0).closed.is_empty());
        let out = m.command(cmd(1));
        assert!(matches!(&out.closed[..], [Closed::Answered(t, c)] if t.seq == 1 && c.seq == 1));
        let again = m.command(cmd(1));
        assert_eq!(again.refused, Some(Refused::LateCommand { seq: 1, open: None }));
        assert!(again.closed.is_empty());
    }

    #[test]
    fn the_deadline_closes_a_tick_as_missing_and_a_late_command_is_refused() {
        let mut m = TickMatcher::new(D);
        let t0 = Instant::now();
        m.frame(5, t0);
        assert!(m.expire(t0 + Duration::from_millis(7)).is_none());
        assert!(matches!(m.expire(t0 + D), Some(Closed::Missing(t)) if t.seq == 5));
        assert!(matches!(m.command(cmd(5)).refused, Some(Refused::LateCommand { seq: 5, .. })));
    }

    #[test]
    fn the_next_frame_closes_an_unanswered_tick() {
        let mut m = TickMatcher::new(Duration::from_secs(1));
        let t0 = Instant::now();
        m.frame(1, t0);
        let out = m.frame(2, t0 + Duration::from_millis(10));
        assert!(matches!(&out.closed[..], [Closed::Missing(t)] if t.seq == 1));
        assert_eq!(m.open_tick().unwrap().seq, 2);
    }

    #[test]
    fn a_command_ahead_of_its_frame_waits_for_it() {
        let mut m = TickMatcher::new(D);
        let t0 = Instant::now();
        m.frame(1, t0);
        m.command(cmd(1));
        assert!(m.command(cmd(2)).closed.is_empty());
        let out = m.frame(2, t0);
        assert!(matches!(&out.closed[..], [Closed::Answered(t, _)] if t.seq == 2));
        assert!(m.open_tick().is_none());
    }

    #[test]
    fn duplicates_are_refused_and_a_restart_is_reported() {
        let mut m = TickMatcher::new(D);
        let t0 = Instant::now();
        m.frame(10, t0);
        assert_eq!(m.frame(10, t0).refused, Some(Refused::DuplicateFrame { seq: 10 }));
        let out = m.frame(1, t0);
        assert!(out.restarted);
        assert!(matches!(&out.closed[..], [Closed::Missing(t)] if t.seq == 10));
        assert_eq!(m.open_tick().unwrap().seq, 1);
    }

    #[test]
    fn commands_far_ahead_are_bounded() {
        let mut m = TickMatcher::new(D);
        m.frame(1, Instant::now());
        for s in 0..EARLY_CAPACITY as u64 {
            assert!(m.command(cmd(100 + s)).refused.is_none());
        }
        assert_eq!(m.command(cmd(200)).refused, Some(Refused::EarlyOverflow { seq: 100 }));
    }
}
