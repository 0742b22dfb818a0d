//! The safety envelope: what a controller's command becomes before it reaches a flap.
//!
//! Pure logic, one call per rig tick, no sockets; the caller passes the time (the envelope
//! reads no clock), so every rule is unit-tested.
//! Order of the rules, each one's reason winning over the later ones:
//! e-stop (latched neutral) > non-finite command (hold) > missing command (hold, then
//! ramp to neutral) > slew-rate limit > per-flap clamp > ok.

use std::time::{Duration, Instant};

use react_messages::{FlapCommand, SetpointReason, N_FLAPS};
use react_runtime::FieldError;
use serde::{Deserialize, Serialize};

/// Envelope limits (the `[envelope]` table of the node config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvelopeConfig {
    /// Lowest allowed normalised command per flap.
    pub min: [f32; N_FLAPS],
    /// Highest allowed normalised command per flap.
    pub max: [f32; N_FLAPS],
    /// Largest change of the normalised command from one tick to the next.
    pub max_step: f32,
    /// The command the flaps rest at (faults, e-stop, ramps end here).
    pub neutral: [f32; N_FLAPS],
    /// Ticks without a valid command during which the last command is held.
    pub hold_ticks: u32,
    /// Ticks of the linear ramp from the held command to neutral once holding has ended.
    pub ramp_ticks: u32,
    /// Flap angle of the normalised command ±1, rad (for the setpoint's `angle_rad`).
    pub flap_limit_rad: f32,
    /// Neutral at most this long after the last valid command, however late the ticks
    /// come, ms: the hold and ramp run on whichever is further along, the ticks missed or
    /// the time elapsed at this bound's pace, and the node drives neutral between ticks
    /// when the bound expires. 0: ticks only (lockstep, where rig time is the tick count
    /// and the wall clock says nothing about the rig).
    pub neutral_within_ms: u32,
}

impl Default for EnvelopeConfig {
    fn default() -> Self {
        Self {
            min: [-1.0; N_FLAPS],
            max: [1.0; N_FLAPS],
            // Half the range per 10 ms tick: a full swing takes 40 ms, fast enough for
            // actuation at the wake's shedding frequency, slow enough to stop a runaway
            // bang-bang command from hammering the mechanism.
            max_step: 1.0,
            neutral: [0.0; N_FLAPS],
            hold_ticks: 3,
            ramp_ticks: 3,
            flap_limit_rad: 15f32.to_radians(),
            // Six 10 ms ticks and a tick's deadline (8 ms) end at 68 ms when ticks come on
            // time; 75 ms leaves that path alone and caps a hold whose ticks a loaded
            // machine delays (the hour soak's 103 ms: six ticks stretched by scheduling).
            neutral_within_ms: 75,
        }
    }
}

impl EnvelopeConfig {
    pub fn validate(&self) -> Result<(), FieldError> {
        for i in 0..N_FLAPS {
            let (lo, hi, n) = (self.min[i], self.max[i], self.neutral[i]);
            if !(lo.is_finite() && hi.is_finite() && (-1.0..=1.0).contains(&lo) && (-1.0..=1.0).contains(&hi)) {
                return Err(FieldError::new(format!("min/max[{i}]"), format!("must lie in [-1, 1], got {lo}..{hi}")));
            }
            if lo > hi {
                return Err(FieldError::new(format!("min[{i}]"), format!("{lo} is above max {hi}")));
            }
            if !(n.is_finite() && (lo..=hi).contains(&n)) {
                return Err(FieldError::new(format!("neutral[{i}]"), format!("{n} is outside {lo}..{hi}")));
            }
        }
        if !(self.max_step.is_finite() && self.max_step > 0.0) {
            return Err(FieldError::new("max_step", format!("must be finite and > 0, got {}", self.max_step)));
        }
        if self.ramp_ticks == 0 {
            return Err(FieldError::new("ramp_ticks", "must be at least 1 (1 = straight to neutral)"));
        }
        if self.hold_ticks + self.ramp_ticks > 100 {
            return Err(FieldError::new(
                "hold_ticks",
                format!(
                    "hold_ticks + ramp_ticks = {} ticks to reach neutral after a fault; at most 100 (1 s) allowed",
                    self.hold_ticks + self.ramp_ticks
                ),
            ));
        }
        if self.neutral_within_ms > 1_000 {
            return Err(FieldError::new(
                "neutral_within_ms",
                format!("expected 0 (ticks only) to 1000 ms, got {}", self.neutral_within_ms),
            ));
        }
        if !(self.flap_limit_rad.is_finite() && self.flap_limit_rad > 0.0 && self.flap_limit_rad < 1.6) {
            return Err(FieldError::new(
                "flap_limit_rad",
                format!("expected 0 to 1.6 rad, got {}", self.flap_limit_rad),
            ));
        }
        Ok(())
    }

    /// Ticks from the last valid command to neutral, at most (the watchdog bound).
    pub fn ticks_to_neutral(&self) -> u32 {
        self.hold_ticks + self.ramp_ticks
    }

    /// The wall-clock bound, if there is one.
    pub fn neutral_within(&self) -> Option<Duration> {
        (self.neutral_within_ms > 0).then(|| Duration::from_millis(self.neutral_within_ms.into()))
    }
}

/// The envelope's verdict for one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    pub action: [f32; N_FLAPS],
    pub reason: SetpointReason,
}

impl Decision {
    pub fn limited(&self) -> bool {
        self.reason != SetpointReason::Ok
    }
}

/// What arrived for a tick.
#[derive(Debug, Clone, Copy)]
pub enum TickInput<'a> {
    Command(&'a FlapCommand),
    /// Nothing (or nothing usable in time) for this tick.
    Missing,
}

/// The envelope with its state: last applied command, fault counters, e-stop latch.
#[derive(Debug, Clone)]
pub struct Envelope {
    config: EnvelopeConfig,
    applied: [f32; N_FLAPS],
    /// Consecutive ticks without a valid command.
    missing: u32,
    /// Where the ramp to neutral starts: the last valid command as applied.
    ramp_from: [f32; N_FLAPS],
    /// When the last valid command was applied (None: none since start, e-stop or neutral).
    last_valid: Option<Instant>,
    estop: bool,
}

impl Envelope {
    /// A new envelope resting at neutral. `config` must have passed `validate`.
    pub fn new(config: EnvelopeConfig) -> Self {
        let n = config.neutral;
        Self { config, applied: n, missing: 0, ramp_from: n, last_valid: None, estop: false }
    }

    pub fn config(&self) -> &EnvelopeConfig {
        &self.config
    }

    /// The command applied at the last tick.
    pub fn applied(&self) -> [f32; N_FLAPS] {
        self.applied
    }

    pub fn estopped(&self) -> bool {
        self.estop
    }

    /// Latches the e-stop: neutral from the next tick on until [`Envelope::reset_estop`].
    pub fn engage_estop(&mut self) {
        self.estop = true;
    }

    /// The explicit reset. The flaps leave neutral only as fast as the slew limit allows.
    pub fn reset_estop(&mut self) {
        self.estop = false;
    }

    /// Jumps to neutral with no ramp (the source is lost: there is no tick to ramp on).
    pub fn force_neutral(&mut self) {
        self.applied = self.config.neutral;
        self.ramp_from = self.config.neutral;
        self.missing = self.config.ticks_to_neutral();
        self.last_valid = None;
    }

    /// When the wall-clock bound drives neutral if no valid command comes first: only
    /// while the flaps are away from neutral on the strength of an old command.
    pub fn neutral_due(&self) -> Option<Instant> {
        let within = self.config.neutral_within()?;
        let away = self.applied != self.config.neutral;
        (away && !self.estop).then_some(self.last_valid? + within)
    }

    /// Called at [`Envelope::neutral_due`]: neutral now, between ticks. True when that
    /// moved the flaps (false if a command came in the meantime).
    pub fn expire(&mut self, now: Instant) -> bool {
        match self.neutral_due() {
            Some(due) if now >= due => {
                self.force_neutral();
                true
            }
            _ => false,
        }
    }

    /// The angle, rad, a normalised command asks for.
    pub fn angle_rad(&self, action: [f32; N_FLAPS]) -> [f32; N_FLAPS] {
        action.map(|a| a * self.config.flap_limit_rad)
    }

    /// Decides the setpoint of the tick closing at `now`.
    pub fn tick(&mut self, input: TickInput<'_>, now: Instant) -> Decision {
        let d = self.decide(input, now);
        self.applied = d.action;
        if d.reason.fresh() {
            self.ramp_from = d.action;
            self.last_valid = Some(now);
        }
        d
    }

    fn decide(&mut self, input: TickInput<'_>, now: Instant) -> Decision {
        let cfg = &self.config;
        if self.estop {
            self.missing = 0;
            self.ramp_from = cfg.neutral;
            self.last_valid = None;
            return Decision { action: cfg.neutral, reason: SetpointReason::Estop };
        }
        let wanted = match input {
            TickInput::Command(c) if c.action.iter().all(|a| a.is_finite()) => c.action,
            other => {
                let reason =
                    if matches!(other, TickInput::Command(_)) { SetpointReason::Nan } else { SetpointReason::Stale };
                return Decision { action: self.fault_action(now), reason };
            }
        };
        self.missing = 0;
        let mut action = [0.0; N_FLAPS];
        let mut clamped = false;
        let mut slewed = false;
        for i in 0..N_FLAPS {
            let c = wanted[i].clamp(cfg.min[i], cfg.max[i]);
            clamped |= c != wanted[i];
            let delta = c - self.applied[i];
            let s = if delta.abs() <= cfg.max_step {
                // Exactly the command: no rounding from adding the step back.
                c
            } else {
                slewed = true;
                // Rounding must never push a slewed value outside the clamp range.
                (self.applied[i] + cfg.max_step.copysign(delta)).clamp(cfg.min[i], cfg.max[i])
            };
            action[i] = s;
        }
        let reason = if slewed {
            SetpointReason::Slew
        } else if clamped {
            SetpointReason::Clamped
        } else {
            SetpointReason::Ok
        };
        Decision { action, reason }
    }

    /// Hold for `hold_ticks`, then a linear ramp to neutral over `ramp_ticks`; in ticks
    /// missed or in time since the last valid command, whichever is further along.
    fn fault_action(&mut self, now: Instant) -> [f32; N_FLAPS] {
        let cfg = &self.config;
        self.missing = self.missing.saturating_add(1);
        let stage = self.missing.max(self.stage_by_time(now));
        if stage <= cfg.hold_ticks {
            return self.applied;
        }
        let k = (stage - cfg.hold_ticks).min(cfg.ramp_ticks);
        let frac = k as f32 / cfg.ramp_ticks as f32;
        if k == cfg.ramp_ticks {
            return cfg.neutral;
        }
        std::array::from_fn(|i| self.ramp_from[i] + (cfg.neutral[i] - self.ramp_from[i]) * frac)
    }

    /// The time since the last valid command as ticks missed at the bound's pace (the
    /// bound is `ticks_to_neutral` of them); 0 without a bound or a valid command.
    fn stage_by_time(&self, now: Instant) -> u32 {
        let (Some(within), Some(since)) = (self.config.neutral_within(), self.last_valid) else { return 0 };
        let elapsed = now.saturating_duration_since(since).as_secs_f64();
        let stage = elapsed / within.as_secs_f64() * f64::from(self.config.ticks_to_neutral());
        // Saturating float-to-int: a bound long past is simply "neutral".
        stage.floor() as u32
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::needless_range_loop)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn cmd(a: [f32; 2]) -> FlapCommand {
        FlapCommand { seq: 1, t_ns: 0, action: a, controller: "test".into(), policy_version: 0, compute_us: 0.0 }
    }

    fn env() -> Envelope {
        Envelope::new(EnvelopeConfig::default())
    }

    /// Tick times `ms` apart (10: on time at 100 Hz).
    struct Clock {
        t: Instant,
        step: Duration,
    }

    impl Clock {
        fn every_ms(ms: u64) -> Self {
            Self { t: Instant::now(), step: Duration::from_millis(ms) }
        }
        fn next(&mut self) -> Instant {
            self.t += self.step;
            self.t
        }
    }

    #[test]
    fn a_command_inside_the_envelope_passes_unchanged() {
        let mut e = env();
        let mut clock = Clock::every_ms(10);
        let d = e.tick(TickInput::Command(&cmd([0.3, -0.4])), clock.next());
        assert_eq!(d, Decision { action: [0.3, -0.4], reason: SetpointReason::Ok });
        assert!(!d.limited());
    }

    #[test]
    fn out_of_range_commands_are_clamped_per_flap() {
        let mut e = Envelope::new(EnvelopeConfig { min: [-0.5, -1.0], max: [0.5, 0.2], ..Default::default() });
        let mut clock = Clock::every_ms(10);
        let d = e.tick(TickInput::Command(&cmd([0.9, 0.9])), clock.next());
        assert_eq!(d.action, [0.5, 0.2]);
        assert_eq!(d.reason, SetpointReason::Clamped);
    }

    #[test]
    fn the_slew_limit_spreads_a_jump_over_ticks() {
        let mut e = Envelope::new(EnvelopeConfig { max_step: 0.25, ..Default::default() });
        let mut clock = Clock::every_ms(10);
        let mut seen = vec![];
        for _ in 0..5 {
            let d = e.tick(TickInput::Command(&cmd([1.0, -1.0])), clock.next());
            seen.push((d.action, d.reason));
        }
        assert_eq!(seen[0], ([0.25, -0.25], SetpointReason::Slew));
        assert_eq!(seen[2], ([0.75, -0.75], SetpointReason::Slew));
        assert_eq!(seen[3], ([1.0, -1.0], SetpointReason::Ok));
    }

    #[test]
    fn nan_and_inf_are_never_applied_and_the_last_command_is_held() {
        let mut e = env();
        let mut clock = Clock::every_ms(10);
        e.tick(TickInput::Command(&cmd([0.4, 0.1])), clock.next());
        for bad in [[f32::NAN, 0.0], [0.0, f32::INFINITY], [f32::NEG_INFINITY, f32::NAN]] {
            let d = e.tick(TickInput::Command(&cmd(bad)), clock.next());
            assert_eq!(d.reason, SetpointReason::Nan);
            assert!(d.action.iter().all(|a| a.is_finite()));
        }
    }

    #[test]
    fn a_silent_controller_is_held_then_ramped_to_neutral_within_the_bound() {
        let cfg = EnvelopeConfig { hold_ticks: 3, ramp_ticks: 4, ..Default::default() };
        let mut e = Envelope::new(cfg.clone());
        let mut clock = Clock::every_ms(10);
        e.tick(TickInput::Command(&cmd([0.8, -0.8])), clock.next());
        let mut actions = vec![];
        for _ in 0..10 {
            let d = e.tick(TickInput::Missing, clock.next());
            assert_eq!(d.reason, SetpointReason::Stale);
            actions.push(d.action[0]);
        }
        assert_eq!(&actions[..3], &[0.8, 0.8, 0.8], "held for hold_ticks");
        assert!((actions[3] - 0.6).abs() < 1e-6 && (actions[5] - 0.2).abs() < 1e-6, "linear ramp: {actions:?}");
        let first_neutral = actions.iter().position(|a| *a == 0.0).unwrap() as u32 + 1;
        assert_eq!(first_neutral, cfg.ticks_to_neutral());
        assert!(actions[6..].iter().all(|a| *a == 0.0));
    }

    /// Ticks of a silent controller `pace_ms` apart after one valid command: the actions.
    fn silent(cfg: &EnvelopeConfig, pace_ms: u64, ticks: usize) -> Vec<f32> {
        let mut e = Envelope::new(cfg.clone());
        let mut clock = Clock::every_ms(pace_ms);
        e.tick(TickInput::Command(&cmd([0.9, 0.9])), clock.next());
        (0..ticks).map(|_| e.tick(TickInput::Missing, clock.next()).action[0]).collect()
    }

    #[test]
    fn ticks_on_time_leave_the_hold_and_ramp_to_the_tick_count() {
        let on_time = silent(&EnvelopeConfig::default(), 10, 8);
        let ticks_only = silent(&EnvelopeConfig { neutral_within_ms: 0, ..Default::default() }, 10, 8);
        assert_eq!(on_time, ticks_only);
        assert_eq!(&on_time[..3], &[0.9, 0.9, 0.9]);
        assert!((on_time[3] - 0.6).abs() < 1e-6 && on_time[5] == 0.0, "{on_time:?}");
        // Ticks closing at their deadline (8 ms late) still hold three and ramp three.
        let e = &mut Envelope::new(EnvelopeConfig::default());
        let t0 = Instant::now();
        e.tick(TickInput::Command(&cmd([0.9, 0.9])), t0);
        let late = |k: u64| t0 + Duration::from_millis(10 * k + 8);
        let actions: Vec<f32> = (1..=6).map(|k| e.tick(TickInput::Missing, late(k)).action[0]).collect();
        assert_eq!(actions, on_time[..6]);
    }

    #[test]
    fn late_ticks_reach_neutral_within_the_wall_clock_bound() {
        // 30 ms apart: the third late tick is 90 ms after the last valid command, past 75.
        let late = silent(&EnvelopeConfig::default(), 30, 6);
        assert_eq!(late[0], 0.9, "18 ms in time is still the hold: {late:?}");
        assert!(late[1] < 0.9 && late[1] > 0.0, "60 ms: ramping: {late:?}");
        assert_eq!(late[2], 0.0, "90 ms: neutral: {late:?}");
        // Without the bound, the tick count alone: neutral only at the sixth (180 ms).
        let ticks_only = silent(&EnvelopeConfig { neutral_within_ms: 0, ..Default::default() }, 30, 6);
        assert_eq!(&ticks_only[..3], &[0.9, 0.9, 0.9]);
        assert_eq!(ticks_only[5], 0.0);
    }

    #[test]
    fn the_bound_drives_neutral_between_ticks_only_when_a_valid_command_is_that_old() {
        let mut e = env();
        let t0 = Instant::now();
        assert_eq!(e.neutral_due(), None, "at neutral nothing is due");
        e.tick(TickInput::Command(&cmd([0.0, 0.0])), t0);
        assert_eq!(e.neutral_due(), None, "commanded to neutral: nothing to bound");
        e.tick(TickInput::Command(&cmd([0.5, 0.0])), t0);
        let due = e.neutral_due().expect("away from neutral on a command");
        assert_eq!(due, t0 + Duration::from_millis(75));
        assert!(!e.expire(due - Duration::from_millis(1)), "not before the bound");
        assert_eq!(e.applied(), [0.5, 0.0]);
        e.tick(TickInput::Command(&cmd([0.4, 0.0])), t0 + Duration::from_millis(10));
        assert!(!e.expire(due), "a newer command moved the bound");
        assert!(e.expire(due + Duration::from_millis(10)));
        assert_eq!((e.applied(), e.neutral_due()), ([0.0, 0.0], None));
        let d = e.tick(TickInput::Missing, due + Duration::from_millis(12));
        assert_eq!((d.action, d.reason), ([0.0, 0.0], SetpointReason::Stale), "the next tick records it");
        let mut ticks_only = Envelope::new(EnvelopeConfig { neutral_within_ms: 0, ..Default::default() });
        ticks_only.tick(TickInput::Command(&cmd([0.5, 0.0])), t0);
        assert_eq!(ticks_only.neutral_due(), None);
        e.engage_estop();
        assert_eq!(e.neutral_due(), None, "the e-stop is neutral already");
    }

    #[test]
    fn a_controller_that_comes_back_resumes_from_where_the_flaps_are() {
        let mut e = Envelope::new(EnvelopeConfig { max_step: 0.5, ..Default::default() });
        let mut clock = Clock::every_ms(10);
        for _ in 0..3 {
            e.tick(TickInput::Command(&cmd([1.0, 1.0])), clock.next());
        }
        for _ in 0..10 {
            e.tick(TickInput::Missing, clock.next());
        }
        assert_eq!(e.applied(), [0.0, 0.0]);
        let d = e.tick(TickInput::Command(&cmd([1.0, 1.0])), clock.next());
        assert_eq!((d.action, d.reason), ([0.5, 0.5], SetpointReason::Slew));
    }

    #[test]
    fn estop_is_neutral_at_once_and_latched_until_reset() {
        let mut e = env();
        let mut clock = Clock::every_ms(10);
        e.tick(TickInput::Command(&cmd([0.9, 0.9])), clock.next());
        e.engage_estop();
        for _ in 0..5 {
            let d = e.tick(TickInput::Command(&cmd([0.9, 0.9])), clock.next());
            assert_eq!((d.action, d.reason), ([0.0, 0.0], SetpointReason::Estop));
        }
        e.reset_estop();
        let d = e.tick(TickInput::Command(&cmd([0.9, 0.9])), clock.next());
        assert_eq!(d.reason, SetpointReason::Ok, "0.9 is within one step of neutral");
    }

    #[test]
    fn config_validation_names_the_field() {
        let bad = EnvelopeConfig { min: [0.5, -1.0], max: [0.2, 1.0], ..Default::default() };
        assert_eq!(bad.validate().unwrap_err().field, "min[0]");
        let bad = EnvelopeConfig { neutral: [0.0, 1.5], ..Default::default() };
        assert!(bad.validate().is_err());
        let bad = EnvelopeConfig { max_step: f32::NAN, ..Default::default() };
        assert_eq!(bad.validate().unwrap_err().field, "max_step");
        let bad = EnvelopeConfig { ramp_ticks: 0, ..Default::default() };
        assert_eq!(bad.validate().unwrap_err().field, "ramp_ticks");
        let bad = EnvelopeConfig { neutral_within_ms: 1_001, ..Default::default() };
        assert_eq!(bad.validate().unwrap_err().field, "neutral_within_ms");
        assert!(EnvelopeConfig::default().validate().is_ok());
    }

    proptest! {
        /// Whatever arrives, the output is finite, inside the limits and within one step
        /// of the previous tick's (except e-stop and the watchdog ramp, which go to neutral).
        #[test]
        fn the_output_always_respects_the_envelope(
            inputs in proptest::collection::vec(
                prop_oneof![
                    Just(None),
                    any::<(f32, f32)>().prop_map(Some),
                    (-3.0f32..3.0, -3.0f32..3.0).prop_map(Some),
                ],
                1..200,
            ),
            estop_at in proptest::option::of(0usize..200),
        ) {
            let cfg = EnvelopeConfig { min: [-0.8, -0.6], max: [0.7, 0.9], max_step: 0.3, ..Default::default() };
            let mut e = Envelope::new(cfg.clone());
            let mut clock = Clock::every_ms(10);
            let mut prev = e.applied();
            for (k, input) in inputs.iter().enumerate() {
                if Some(k) == estop_at { e.engage_estop(); }
                let c = input.map(|(a, b)| cmd([a, b]));
                let d = e.tick(match &c { Some(c) => TickInput::Command(c), None => TickInput::Missing }, clock.next());
                for i in 0..2 {
                    prop_assert!(d.action[i].is_finite());
                    prop_assert!(d.action[i] >= cfg.min[i] && d.action[i] <= cfg.max[i]);
                    if matches!(d.reason, SetpointReason::Ok | SetpointReason::Slew | SetpointReason::Clamped) {
                        prop_assert!((d.action[i] - prev[i]).abs() <= cfg.max_step + 1e-6);
                    }
                }
                prev = d.action;
            }
        }
    }
}
