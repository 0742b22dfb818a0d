//! Runs the members: one bus session for all of them (zenoh delivers between its own
//! subscribers without a socket), each member a node of its own on it (its liveliness
//! token, its stats) and a task of its own, supervised apart: a member that fails or
//! panics leaves the bus (its token goes, as a dead process's does), is restarted by its
//! policy, and only a required member's final failure stops the process.

use std::time::Duration;

use react_graph::RestartPolicy;
use react_runtime::{Bus, Node, Shutdown, DEFAULT_DRAIN};
use tokio::task::{JoinError, JoinSet};
use tracing::{error, info, warn, Instrument};

use crate::config::{parse, Kind, Member};

/// Longest back-off between a member's restarts (as `react up`'s).
const MAX_BACKOFF: Duration = Duration::from_secs(30);

/// How a member ended.
#[derive(Debug, PartialEq)]
pub enum Ended {
    /// Returned by itself, or stopped at shutdown.
    Done,
    /// Failed for good (after its restarts).
    Failed(String),
}

/// Runs every member until shutdown or a required member's failure (which triggers
/// shutdown for the others). Returns the required members that failed.
pub async fn run_members(members: Vec<Member>, bus: Bus, shutdown: Shutdown) -> Vec<String> {
    let mut tasks = JoinSet::new();
    for m in members {
        let (bus, stop) = (bus.clone(), shutdown.clone());
        let span = tracing::info_span!("node", name = %m.name);
        tasks.spawn(
            async move {
                let ended = supervise(&m, &bus, &stop).await;
                (m.name.to_string(), m.required, ended)
            }
            .instrument(span),
        );
    }
    let mut failed_required = Vec::new();
    while let Some(joined) = tasks.join_next().await {
        let Ok((name, required, ended)) = joined else { continue };
        match ended {
            Ended::Failed(why) if required => {
                error!(node = %name, "required member failed: {why}; stopping the process");
                failed_required.push(name);
                shutdown.trigger();
            }
            Ended::Failed(why) => warn!(node = %name, "optional member failed: {why}; the others go on"),
            Ended::Done => info!(node = %name, "member finished"),
        }
    }
    failed_required
}

/// One member's life: run, and after a failure restart by its policy with a doubling
/// back-off (cut short by shutdown).
async fn supervise(m: &Member, bus: &Bus, shutdown: &Shutdown) -> Ended {
    let mut restarts = 0;
    let mut backoff = m.backoff;
    loop {
        let why = match run_once(m, bus, shutdown).await {
            Ok(()) => return Ended::Done,
            Err(_) if shutdown.is_triggered() => return Ended::Done,
            Err(why) => why,
        };
        if m.restart == RestartPolicy::Never || restarts >= m.max_restarts {
            return Ended::Failed(why);
        }
        restarts += 1;
        warn!(
            restart = restarts,
            of = m.max_restarts,
            in_ms = backoff.as_millis() as u64,
            "member failed: {why}; restarting"
        );
        tokio::select! {
            _ = tokio::time::sleep(backoff) => {}
            _ = shutdown.wait() => return Ended::Done,
        }
        backoff = (backoff * 2).min(MAX_BACKOFF);
    }
}

/// Joins the bus as the member, runs its node on its own task until it returns (or,
/// after shutdown, for at most the drain), then leaves the bus without closing the
/// shared session.
async fn run_once(m: &Member, bus: &Bus, shutdown: &Shutdown) -> Result<(), String> {
    let node = Node::join(m.name.clone(), bus).await.map_err(|e| format!("joining the bus: {e}"))?;
    let body = tokio::spawn(
        body(m.kind, m.config.clone(), node.bus().clone(), shutdown.clone(), m.drill_panic_after).in_current_span(),
    );
    let abort = body.abort_handle();
    let outcome = tokio::select! {
        r = body => Some(r),
        _ = async { shutdown.wait().await; tokio::time::sleep(DEFAULT_DRAIN).await } => None,
    };
    if outcome.is_none() {
        warn!("member did not stop within {DEFAULT_DRAIN:?} of shutdown; abandoning its work");
        abort.abort();
    }
    node.leave(DEFAULT_DRAIN).await;
    match outcome {
        None | Some(Ok(Ok(()))) => Ok(()),
        Some(Ok(Err(e))) => Err(format!("{e:#}")),
        Some(Err(j)) => Err(panic_text(j)),
    }
}

fn panic_text(j: JoinError) -> String {
    match j.try_into_panic() {
        Ok(p) => {
            let text = p.downcast_ref::<String>().cloned().or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()));
            format!("panicked: {}", text.unwrap_or_else(|| "(no message)".into()))
        }
        Err(j) => format!("its task ended: {j}"),
    }
}

/// The member's node, as its own binary runs it; with a drill, it panics after `drill`.
async fn body(
    kind: Kind,
    table: toml::Table,
    bus: Bus,
    shutdown: Shutdown,
    drill: Option<Duration>,
) -> anyhow::Result<()> {
    let node = node(kind, table, bus, shutdown);
    match drill {
        None => node.await,
        Some(after) => tokio::select! {
            r = node => r,
            _ = tokio::time::sleep(after) => panic!("fault drill: panicking {} ms after the start", after.as_millis()),
        },
    }
}

async fn node(kind: Kind, table: toml::Table, bus: Bus, shutdown: Shutdown) -> anyhow::Result<()> {
    // Checked at start-up; parsed again for each start so a restart begins from the config.
    let bad = |e: react_runtime::FieldError| anyhow::anyhow!("{}: {}", e.field, e.problem);
    match kind {
        Kind::WakeSim => react_wake_sim::node::run(parse(&table).map_err(bad)?, bus, shutdown).await,
        Kind::SensorBridge => react_sensor_bridge::run(parse(&table).map_err(bad)?, bus, shutdown).await,
        Kind::PolicyServer => react_policy_server::run(parse(&table).map_err(bad)?, bus, shutdown).await,
        Kind::ActuatorBridge => react_actuator_bridge::run(parse(&table).map_err(bad)?, bus, shutdown).await,
        Kind::PivTrigger => react_piv_trigger::run(parse(&table).map_err(bad)?, bus, shutdown).await,
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::config::ProcessConfig;
    use react_messages::{topics, NodeStats};

    fn members(text: &str) -> Vec<Member> {
        toml::from_str::<ProcessConfig>(text).unwrap().members().unwrap()
    }

    /// Two members on an in-memory bus; one panics by drill and is restarted, the other
    /// keeps publishing its stats throughout; a required member's failure stops both.
    #[tokio::test]
    async fn a_member_that_panics_is_restarted_and_the_others_keep_running() {
        let bus = Bus::memory();
        let mut stats = bus.subscribe::<NodeStats>(&topics::stats_all()).await.unwrap();
        let ms = members(
            "[[member]]\nname = \"trigger\"\nbin = \"react-piv-trigger\"\nrequired = false\n\
             restart = \"on-failure\"\nmax_restarts = 2\nbackoff_ms = 50\ndrill_panic_after_ms = 300\n\
             [[member]]\nname = \"steady\"\nbin = \"react-piv-trigger\"\n",
        );
        let shutdown = Shutdown::new();
        let run = tokio::spawn(run_members(ms, bus.clone(), shutdown.clone()));
        // Two restarts of 300 ms plus back-offs: ≈ 1.1 s of drills, then the member is done.
        let t0 = tokio::time::Instant::now();
        // Each start publishes a first and a final snapshot: three starts give at least six.
        let (mut trigger_starts, mut trigger_after, mut steady_after) = (0, 0, 0);
        while t0.elapsed() < Duration::from_secs(4) {
            let Ok(Some(s)) = tokio::time::timeout(Duration::from_secs(2), stats.recv()).await else { break };
            let late = t0.elapsed() > Duration::from_millis(1500);
            match (s.msg.node.as_str(), late) {
                ("trigger", false) => trigger_starts += 1,
                ("trigger", true) => trigger_after += 1,
                ("steady", true) => steady_after += 1,
                _ => {}
            }
        }
        assert!(trigger_starts >= 6, "restarted twice after its drills: {trigger_starts} snapshots");
        assert_eq!(trigger_after, 0, "done for good after its restarts");
        assert!(steady_after >= 2, "the other member kept running: {steady_after}");
        assert!(!run.is_finished(), "an optional member's failure does not stop the process");
        shutdown.trigger();
        let failed = tokio::time::timeout(Duration::from_secs(5), run).await.unwrap().unwrap();
        assert!(failed.is_empty(), "{failed:?}");
    }

    #[tokio::test]
    async fn a_required_member_that_fails_for_good_stops_the_process() {
        let ms = members(
            "[[member]]\nname = \"crashes\"\nbin = \"react-piv-trigger\"\ndrill_panic_after_ms = 100\n\
             [[member]]\nname = \"steady\"\nbin = \"react-piv-trigger\"\n",
        );
        let shutdown = Shutdown::new();
        let failed = tokio::time::timeout(Duration::from_secs(10), run_members(ms, Bus::memory(), shutdown.clone()))
            .await
            .expect("the process stops");
        assert_eq!(failed, vec!["crashes".to_string()]);
        assert!(shutdown.is_triggered());
    }
}
