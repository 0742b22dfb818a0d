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
//! One server may answer several rigs (`rigs = ["sim0", "sim1", …]`, or `rigs = "all"` on
//! the node in a manifest): each rig has its own controller, mode, replay, episode resets
//! and slot of the policy's LSTM state; releases swap in for all rigs at once. The rigs on
//! the policy that tick together are answered with one batched inference (one matrix
//! product per layer over weights read once): when a policy rig's frame arrives, the
//! server answers as soon as every other ticking policy rig's frame of that tick is in,
//! or `batch_wait_us` after the oldest waiting frame, whichever is first, so no rig's frame
//! waits on another beyond that bound. A rig silent for 100 ms is not waited for. Baseline
//! rigs are answered at once, alone. A rig that falls behind skips to its newest frame
//! (each skipped frame a deadline miss), as a one-rig server does.
//!
//! Depends on react-messages, react-runtime, react-rl (tch).

pub mod bench;
pub mod controllers;
pub mod filters;
pub mod node;
pub mod policy;
mod serve;

pub use controllers::{ControlError, Controller};
pub use node::{run, PolicyServerConfig};
