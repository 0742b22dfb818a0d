//! A scenario's checks, run once when it is loaded: each names the field it refuses.

use super::{PhaseKind, Protocol, Scenario, ScenarioError, CONTROLLERS};

impl Scenario {
    pub(super) fn validate(&self) -> Result<(), ScenarioError> {
        self.validate_common()?;
        self.only("grid", !self.grid.is_empty() && self.protocol != Protocol::Tune, "tune")?;
        self.only("seeds", !self.seeds.is_empty() && self.protocol != Protocol::Replay, "replay")?;
        self.only("episodes", self.episodes.is_some() && self.protocol != Protocol::Episodes, "episodes")?;
        self.only("phase", !self.phases.is_empty() && self.protocol != Protocol::Sequence, "sequence")?;
        match self.protocol {
            Protocol::Paired => self.needs(
                "controllers",
                !self.controllers.is_empty(),
                "name the controller(s) to benchmark, e.g. controller = \"proportional\"",
            )?,
            Protocol::Replay => self.validate_replay()?,
            Protocol::Tune => self.validate_tune()?,
            Protocol::Episodes => self.validate_episodes()?,
            Protocol::Sequence => {
                self.needs("phase", !self.phases.is_empty(), "list the phases as [[phase]] tables")?;
                for i in 0..self.phases.len() {
                    self.validate_phase(i)?;
                }
            }
        }
        if let Some(piv) = &self.piv {
            self.needs("piv.frames", piv.frames >= 1, "at least 1")?;
            self.needs("piv.rate_hz", piv.rate_hz.is_finite() && piv.rate_hz > 0.0, "must be > 0")?;
            self.needs("piv.kinds", !piv.kinds.is_empty(), "name the phase kinds that get bursts")?;
        }
        Ok(())
    }

    /// `what` is wrong with `field` unless `ok`.
    fn needs(&self, field: &str, ok: bool, what: &str) -> Result<(), ScenarioError> {
        if ok {
            Ok(())
        } else {
            Err(self.err(field, what))
        }
    }

    /// A `present` field that only `protocol` uses is an error.
    fn only(&self, field: &str, present: bool, protocol: &str) -> Result<(), ScenarioError> {
        if present {
            Err(self.err(field, format!("only used by protocol = \"{protocol}\"")))
        } else {
            Ok(())
        }
    }

    /// The fields every protocol uses: name, phase lengths, repeats, speeds, controllers.
    fn validate_common(&self) -> Result<(), ScenarioError> {
        self.needs("name", !self.name.trim().is_empty(), "must not be empty")?;
        seconds_ok(self.phase_seconds, 0.01).map_err(|p| self.err("phase_seconds", p))?;
        if !(self.settle_seconds.is_finite() && self.settle_seconds >= 0.0 && self.settle_seconds < self.phase_seconds)
        {
            return Err(
                self.err("settle_seconds", format!("expected 0 ≤ s < phase_seconds, got {}", self.settle_seconds))
            );
        }
        if self.repeats == 0 || self.repeats > 1000 {
            return Err(self.err("repeats", format!("expected 1 to 1000, got {}", self.repeats)));
        }
        if let Some(l) = &self.learner {
            react_messages::NodeName::new(l.clone()).map_err(|e| self.err("learner", e.to_string()))?;
        }
        if let Some(n) = self.rigs.filter(|n| !(1..=64).contains(n)) {
            return Err(self.err("rigs", format!("expected 1 to 64 rigs, got {n}")));
        }
        self.needs("speeds", !self.speeds.is_empty(), "list at least one speed, m/s")?;
        for (i, u) in self.speeds.iter().enumerate() {
            if !(u.is_finite() && (1.0..=60.0).contains(u)) {
                return Err(self.err(format!("speeds[{i}]"), format!("expected 1 to 60 m/s, got {u}")));
            }
        }
        for (i, c) in self.controllers.iter().enumerate() {
            check_controller(c).map_err(|p| self.err(format!("controllers[{i}]"), p))?;
        }
        for (name, params) in &self.params {
            check_controller(name).map_err(|p| self.err(format!("params.{name}"), p))?;
            if let Some((k, v)) = params.iter().find(|(_, v)| !v.is_finite()) {
                return Err(self.err(format!("params.{name}.{k}"), format!("must be finite, got {v}")));
            }
        }
        Ok(())
    }

    fn validate_replay(&self) -> Result<(), ScenarioError> {
        self.needs("controller", self.controllers.len() == 1, "name exactly one controller to validate")?;
        self.needs("seeds", self.seeds.len() == 2, "give [closed-loop seed, replay seed]")?;
        self.needs(
            "seeds",
            self.seeds.first() != self.seeds.get(1),
            "the replay must start from another initial condition",
        )?;
        self.needs("controller", self.controllers[0] != "replay", "the closed-loop controller cannot itself be replay")
    }

    fn validate_tune(&self) -> Result<(), ScenarioError> {
        self.needs(
            "grid",
            !self.grid.is_empty(),
            "give candidate values, e.g. [grid.proportional] gain = [5, 10, 20]",
        )?;
        for (c, g) in &self.grid {
            check_controller(c).map_err(|p| self.err(format!("grid.{c}"), p))?;
            self.needs(&format!("grid.{c}"), !g.is_empty(), "list at least one parameter")?;
            for (k, vals) in g {
                self.needs(&format!("grid.{c}.{k}"), !vals.is_empty(), "list at least one value")?;
                if let Some(v) = vals.iter().find(|v| !v.is_finite()) {
                    return Err(self.err(format!("grid.{c}.{k}"), format!("must be finite, got {v}")));
                }
            }
        }
        let points: usize = self.grid.values().map(|g| g.values().map(Vec::len).product::<usize>()).sum();
        self.needs("grid", points <= 500, "more than 500 candidates: narrow the grid")
    }

    fn validate_episodes(&self) -> Result<(), ScenarioError> {
        self.needs("episodes", self.episodes.is_some_and(|e| (1..=100_000).contains(&e)), "give 1 to 100000 episodes")?;
        seconds_ok(self.baseline_seconds, 0.01).map_err(|p| self.err("baseline_seconds", p))?;
        self.needs("interaction_ticks", (1..=1_000_000).contains(&self.interaction_ticks), "expected 1 to 1000000")?;
        seconds_ok(self.update_timeout_s, 0.1).map_err(|p| self.err("update_timeout_s", p))
    }

    /// `[[phase]]` number `i` of a sequence: its fields, and what `of` may name.
    fn validate_phase(&self, i: usize) -> Result<(), ScenarioError> {
        let p = &self.phases[i];
        let f = |x: &str| format!("phase[{i}].{x}");
        self.needs(&f("name"), !p.name.trim().is_empty(), "must not be empty")?;
        if self.phases[..i].iter().any(|q| q.name == p.name) {
            return Err(self.err(f("name"), format!("duplicate phase name {:?}", p.name)));
        }
        if let Some(c) = &p.controller {
            check_controller(c).map_err(|e| self.err(f("controller"), e))?;
        }
        if let Some(s) = p.seconds {
            seconds_ok(s, 0.01).map_err(|e| self.err(f("seconds"), e))?;
        }
        if let Some(u) = p.u_inf_mps {
            self.needs(&f("u_inf_mps"), u.is_finite() && (1.0..=60.0).contains(&u), "expected 1 to 60 m/s")?;
        }
        let earlier = |n: &str| self.phases[..i].iter().find(|q| q.name == n);
        match (p.kind, &p.of) {
            (PhaseKind::Control, Some(of)) => match earlier(of) {
                Some(q) if q.kind == PhaseKind::Reference => Ok(()),
                _ => Err(self.err(f("of"), format!("{of:?} is not an earlier reference phase"))),
            },
            (PhaseKind::Replay, Some(of)) => match earlier(of) {
                Some(q) if q.kind == PhaseKind::Control => Ok(()),
                _ => Err(self.err(f("of"), format!("{of:?} is not an earlier control phase"))),
            },
            (PhaseKind::Replay, None) => Err(self.err(f("of"), "name the control phase to replay")),
            (PhaseKind::Control, None) if p.controller.is_none() => {
                Err(self.err(f("controller"), "a control phase needs a controller"))
            }
            (_, Some(_)) => Err(self.err(f("of"), "only control and replay phases refer to another phase")),
            _ => Ok(()),
        }
    }
}

fn seconds_ok(s: f64, min: f64) -> Result<(), String> {
    if s.is_finite() && s >= min && s <= 7.0 * 86_400.0 {
        Ok(())
    } else {
        Err(format!("expected {min} s to 7 days, got {s}"))
    }
}

pub(super) fn check_controller(c: &str) -> Result<(), String> {
    if CONTROLLERS.contains(&c) {
        Ok(())
    } else {
        Err(format!("unknown controller {c:?}, expected one of {CONTROLLERS:?}"))
    }
}
