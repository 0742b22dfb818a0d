//! Wire types of the REACT-rs bus and the physics every node agrees on.
//!
//! Plain data only: serde message types ([`SensorFrame`], [`FlapCommand`], ...), the one
//! codec ([`encode`]/[`decode`], named MessagePack so any language decodes by field name),
//! the key-expression builders ([`topics`]), the rig geometry ([`rig`]) and the
//! nondimensional quantities ([`aero`], [`reward`]): Cp, Cd, Re, CoP_z, the power-based
//! reward and cumulative energy. This crate depends on no transport, no async runtime and
//! no tensor library, so bridges, the simulator, analysis and external tools share it.
//!
//! Decoding is strict about types and lengths (a 63-tap frame is an error, not a short
//! frame) and lenient about unknown fields, so that fields can be added to the contract
//! without breaking older readers (ARCHITECTURE.md: add fields freely, never rename).

pub mod aero;
mod codec;
mod control;
mod learner;
pub mod live;
mod piv;
pub mod pxi;
pub mod reward;
pub mod rig;
mod sensor;
mod stats;
pub mod topics;
mod tunnel;

pub use codec::{decode, encode, DecodeError, EncodeError, Message};
pub use control::{
    ControlMode, EStop, EStopLatch, EStopReset, EpisodeEvent, EpisodePhase, PhaseEvent, SimControlReply,
    SimControlRequest,
};
pub use learner::{parse_progress, PolicyCheckpoint, PolicyRelease, ProgressLine};
pub use piv::{PivCommand, PivFrame, PivStatus, PivTrigger};
pub use sensor::{FlapCommand, FlapSetpoint, SensorFrame, SetpointReason, N_FLAPS, N_TAPS};
pub use stats::{LatencySummary, NodeStats};
pub use topics::{NodeName, RigName};
pub use tunnel::{ActuatorStatus, FlowConditions};

/// Wall-clock time in nanoseconds since the Unix epoch, the `t_ns` of every message.
///
/// All processes of one machine share this clock, so a subscriber can compute the
/// publish-to-receive latency of a message stamped by another process.
pub fn now_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}
