//! The wake simulator: a calibrated stochastic reduced-order model of the turbulent wake
//! behind the square-back Ahmed body with two rear flaps, usable in-process
//! (`WakeModel::step`) and as the `react-wake-sim` node, which stands in for the tunnel:
//! it publishes `sensors` and consumes `setpoint` exactly as the PXI does.
//!
//! Two models: v1 (SIMULATOR.md as first written, kept for regression) and v2 ([`v2`]:
//! saturating and Re-dependent flap authority, a lagged bubble, wells shrunk by
//! symmetric deflection, shedding tied to the asymmetry, pumping, distinct tap shapes).
//! `calibrate` measures each model's targets as named checks; `headroom` tunes the
//! policy server's baselines (from react-controllers) in-process against a 64-tap
//! estimator and a privileged law of the hidden state.
//!
//! Depends on react-messages (types, geometry), react-controllers and react-analysis,
//! and, for the node, react-runtime. Never on tch.

pub mod model;
pub mod params;
pub mod v2;

pub use model::{FlowSetting, ModalState, WakeModel, TICK_S};
pub use params::{ModelVersion, ParamError, WakeParams};
pub mod advantage;
pub mod bench;
pub mod bench_controllers;
pub mod calibrate;
pub mod figure;
pub mod headroom;
pub mod node;
pub mod piv;
pub mod probe;
pub mod pxi;
mod realtime;
pub mod simulate;
