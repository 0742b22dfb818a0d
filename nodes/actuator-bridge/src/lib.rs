//! The actuator bridge: the safety layer between every controller and the flaps. It runs
//! in every deployment, simulated or real.
//!
//! For each rig tick (a `sensors` frame) it waits up to `deadline_ms` for the `cmd` with
//! the same seq, passes it through the [`envelope`] (non-finite refused, per-flap clamp,
//! slew-rate limit, hold-then-ramp watchdog, latched e-stop), and drives the backend with
//! the result: the `bus` backend leaves it to the simulator (which consumes `setpoint`),
//! the `pxi-udp` backend sends one action datagram to the PXI. Either way the `setpoint`
//! topic carries what was applied and why, exactly once per frame.
//!
//! Faults and the ticks they take to reach neutral (defaults):
//! - silent or dead policy server: held for `hold_ticks` (3), then a linear ramp over
//!   `ramp_ticks` (3): neutral at most 6 ticks after the last valid command, and at most
//!   `neutral_within_ms` (75) of wall time after it however late the ticks come (the hold
//!   and ramp run on whichever is further along; with no tick to ramp on, neutral is
//!   driven between ticks and counted as `neutral_between_ticks`). Lockstep sets the
//!   bound to 0: rig time is the tick count there;
//! - NaN/inf command: refused, counted, the last setpoint is held (then the same watchdog);
//! - e-stop: neutral at the next tick, latched (and persisted in `latch_file`, so a
//!   restarted bridge starts stopped) until an operator's `EStopReset` naming the latch
//!   ([`latch`]);
//! - no frames for `source_timeout_ms` (50 ms; dead bus, dead sensor source): neutral at
//!   once, not waiting for a tick; also at start-up and shutdown;
//! - frames of a second clock source, or more than `max_frame_rate_hz` in a second:
//!   refused, counted (`frames_refused`) and alarmed ([`gate`]).
//!
//! Depends on react-messages and react-runtime. Never on tch.

pub mod backend;
pub mod config;
pub mod envelope;
pub mod gate;
pub mod latch;
pub mod node;
pub mod ticks;

pub use backend::{Backend, BackendKind, PxiOutput};
pub use config::ActuatorBridgeConfig;
pub use envelope::{Decision, Envelope, EnvelopeConfig, TickInput};
pub use node::run;
