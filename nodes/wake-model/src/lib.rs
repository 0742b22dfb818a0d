//! The wake model: a calibrated stochastic reduced-order model of the turbulent wake behind
//! the square-back Ahmed body with two rear flaps, stepped in-process (`WakeModel::step`,
//! one 10 ms tick, the frame the PXI would send).
//!
//! Two models: v1 (SIMULATOR.md as first written, kept for regression) and v2 ([`v2`]:
//! saturating and Re-dependent flap authority, a lagged bubble, wells shrunk by symmetric
//! deflection, shedding tied to the asymmetry, pumping, distinct tap shapes).
//!
//! A plain library (react-messages, rand, serde): the simulator node and its tools
//! (`react-wake-sim`) and the learner's in-process environments depend on it.

pub mod model;
pub mod params;
pub mod v2;

pub use model::{FlowSetting, ModalState, WakeModel, TICK_S};
pub use params::{ModelVersion, ParamError, WakeParams};
