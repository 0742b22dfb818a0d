//! The conductor's progress bar: phase, tick and rate (ticks per second and the multiple
//! of real time). Drawn on stderr when it is a terminal; phase boundaries are also logged.

use std::sync::Mutex;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::plan::{Phase, TICKS_PER_S};

#[derive(Debug)]
pub struct Progress {
    bar: ProgressBar,
    phases: usize,
    state: Mutex<(Instant, String)>,
}

impl Progress {
    pub fn new(phases: usize) -> Self {
        let bar = ProgressBar::with_draw_target(Some(0), ProgressDrawTarget::stderr_with_hz(5));
        let style = ProgressStyle::with_template("{prefix:.bold} {wide_bar} {pos}/{len} ticks  {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar());
        bar.set_style(style);
        Self { bar, phases, state: Mutex::new((Instant::now(), String::new())) }
    }

    pub fn start_phase(&self, p: &Phase) {
        self.bar.set_length(p.ticks);
        self.bar.set_position(0);
        self.bar.set_prefix(format!("phase {}/{} {}", p.index + 1, self.phases, p.name));
        if let Ok(mut s) = self.state.lock() {
            *s = (Instant::now(), p.name.clone());
        }
    }

    pub fn tick(&self, done: u64) {
        // Cheap enough per frame: indicatif rate-limits drawing itself.
        self.bar.set_position(done);
        if done.is_multiple_of(100) {
            if let Ok(s) = self.state.lock() {
                let dt = s.0.elapsed().as_secs_f64().max(1e-9);
                let rate = done as f64 / dt;
                self.bar.set_message(format!("{rate:.0} ticks/s ({:.1}× real time)", rate / TICKS_PER_S));
            }
        }
    }

    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}
