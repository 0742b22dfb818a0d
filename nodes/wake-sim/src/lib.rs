//! The wake simulator: the `react-wake-sim` node, which stands in for the tunnel (it
//! publishes `sensors` and consumes `setpoint` exactly as the PXI does), and the model's
//! tools: `calibrate` measures each model's targets as named checks; `headroom` tunes the
//! policy server's baselines (from react-controllers) in-process against a 64-tap
//! estimator and a privileged law of the hidden state; `advantage`, `bench`, `figure`.
//!
//! The model itself is `react-wake-model`. Depends on it, react-messages (types,
//! geometry), react-controllers and react-analysis, and, for the node, react-runtime.
//! Never on tch.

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
