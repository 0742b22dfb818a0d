//! A process group: several nodes of one host as tasks of one process, as ROS 2's
//! component containers run components. A manifest puts nodes in a group with
//! `process = "<name>"`; `react up` then starts one `react-process` named after the group
//! with the members' specs, instead of one process per node.
//!
//! All members share one bus session, so zenoh hands a message from one member to another
//! inside the process (no socket, no serialisation round trip through the router) while
//! every other subscriber (taps, the logger, other hosts) still receives it as before:
//! topics, liveliness tokens (`react/@alive/<member>`) and stats are each member's own.
//! A member that fails or panics leaves the bus as a dead process would (its token is
//! undeclared, so the loop's safety functions see it gone), is restarted by its own
//! `restart` policy, and does not stop the others unless it is required and fails for
//! good. A crash of the process itself (a segfault in native code, SIGKILL) takes every
//! member with it: group only nodes that are lost together anyway, such as one rig's loop.
//!
//! Which nodes can be members: [`Kind`] (the loop's nodes). On an authenticated bus the
//! group joins as one identity named after it, with the union of its members' rights.
//!
//! Depends on: react-runtime, react-graph (restart policy), and the member node crates.

pub mod config;
pub mod group;

use std::process::ExitCode;

use react_runtime::NodeArgs;
use tracing::error;

pub use config::{Kind, Member, MemberSpec, ProcessConfig};

/// The `react-process` binary: config, signals, one bus session, the members, drain.
/// Exit codes as a node's: 0 clean, 1 a required member failed, 2 bad config.
pub fn main(args: NodeArgs) -> ExitCode {
    let name = args.node_name.clone().unwrap_or_else(|| "process".into());
    react_runtime::init_tracing(&name);
    let config: ProcessConfig = match react_runtime::start_config(&name, &args) {
        Ok(c) => c,
        Err(code) => return code,
    };
    let members = match config.members() {
        Ok(m) => m,
        Err(e) => {
            error!("{e}");
            return ExitCode::from(2);
        }
    };
    match react_runtime::start_runtime() {
        Ok(runtime) => runtime.block_on(run(members, &args)),
        Err(code) => code,
    }
}

async fn run(members: Vec<Member>, args: &NodeArgs) -> ExitCode {
    let (shutdown, bus) = match react_runtime::open_bus(args).await {
        Ok(opened) => opened,
        Err(code) => return code,
    };
    let failed = group::run_members(members, bus.clone(), shutdown).await;
    if let Err(e) = bus.close(react_runtime::DEFAULT_DRAIN).await {
        tracing::warn!("{e}");
    }
    if failed.is_empty() {
        ExitCode::SUCCESS
    } else {
        error!("required members failed: {}", failed.join(", "));
        ExitCode::from(1)
    }
}
