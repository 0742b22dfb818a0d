//! The REACT learner (LEARNING.md): soft actor-critic with the selective-SSM (Mamba) critic
//! ensemble and the MLP-LSTM actor of `react-rl`, in three ways:
//! - [`node`]: online on the bus, episodes from live topics, versions released to the
//!   policy server between ticks;
//! - [`offline`]: from MCAP recordings of any runs and speeds;
//! - [`inprocess`]: simulator instances stepped in this process, no bus.
//!
//! All three build episodes with [`episode::Assembler`] (the observation pipeline and the
//! reward are the policy server's and `react-messages`'s) and train through [`trainer`].
//! Depends on react-rl (libtorch), react-runtime (bus), react-recording, react-wake-sim.

pub mod episode;
pub mod evaluate;
pub mod inprocess;
pub mod node;
pub mod offline;
pub mod progress;
mod releases;
pub mod trainer;

pub use node::{run, LearnerConfig};
