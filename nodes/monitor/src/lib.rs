//! The monitoring page: what a lab watches during a 100 Hz run, in any browser, served by
//! this node from its own binary (no CDN, no build step: labs are often offline).
//!
//! The page (`http://host:8080/`) shows, for one rig: CoP_z, the drag at 100 Hz with its
//! 0.6 s mean, the mean base Cp, the flap commands and the envelope's setpoints with the
//! envelope's interventions by reason, the 8 × 8 tap map, the controller and policy
//! version, the scenario's phase and progress, the node table (alive, received, decode
//! errors, drops, deadline misses, latency and step p99) and the e-stop with a button.
//!
//! Every sample reaches the page: the node folds the rig's frames, commands and setpoints
//! into an update every `batch_ms` (100 ms: ten frames per update at 100 Hz) and sends it
//! as a server-sent event. A page that falls `client_backlog` updates behind skips ahead
//! and is told how many it lost; the bus side never waits for a page. Liveliness and the
//! actuator bridge's status are polled every `poll_ms` off the sample loop.
//!
//! The button publishes an [`react_messages::EStop`] (any identity may, as on the bus)
//! with the operator's name, when given, as its source; a stop is never refused for a
//! missing name. Releasing it stays deliberate: `react estop reset` with the operator and
//! the latch id the page shows.
//!
//! Endpoints: `/` (the page), `/events` (server-sent events), `/api/state` (the last
//! update as JSON), `POST /api/estop` (`{"operator": "...", "reason": "..."}`).
//!
//! Depends on react-messages and react-runtime. Never on tch.

mod http;
pub mod node;
pub mod view;

pub use node::{run, MonitorConfig};
