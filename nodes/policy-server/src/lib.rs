//! The policy server: the only place a controller runs in the loop. It answers every
//! `sensors` frame with a `cmd` carrying the frame's seq and the compute time, runs the
//! controller chosen on `mode` (switched between two ticks), resets controller state at
//! each episode start, and follows the learner's policy releases: fetch from the
//! checkpoint queryable, validate (hash, architecture, observation layout, finite weights)
//! off the tick path, swap in between ticks, keep the old policy if anything is wrong.
//!
//! Controllers: `neutral`, `proportional` (CoP_z feedback), `filtered` (CoP_z through a
//! Butterworth low-pass), `loop-shaped` (a zero-pole compensator), `replay` (open loop
//! from a command file), `policy` (the REACT actor, [`react_rl`]).
//!
//! Depends on react-messages, react-runtime, react-rl (tch).

pub mod bench;
pub mod controllers;
pub mod filters;
pub mod node;
pub mod policy;

pub use controllers::{ControlError, Controller};
pub use node::{run, PolicyServerConfig};
