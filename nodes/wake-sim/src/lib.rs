//! The wake simulator: a calibrated stochastic reduced-order model of the turbulent wake
//! behind the square-back Ahmed body with two rear flaps (SIMULATOR.md), usable
//! in-process (`WakeModel::step`) and as the `react-wake-sim` node, which stands in for
//! the tunnel: it publishes `sensors` and consumes `setpoint` exactly as the PXI does.
//!
//! Depends on react-messages (types, geometry) and, for the node, react-runtime. Never
//! on tch.

pub mod model;
pub mod params;

pub use model::{FlowSetting, ModalState, WakeModel, TICK_S};
pub use params::{ParamError, WakeParams};
pub mod bench;
pub mod calibrate;
pub mod figure;
pub mod node;
pub mod piv;
pub mod probe;
pub mod pxi;
pub mod run;
