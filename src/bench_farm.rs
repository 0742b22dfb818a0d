//! `react bench farm`: the learner's throughput against the number of lockstep simulated
//! rigs feeding it. For each N it runs the scenario (`train-online` on `deploy/farm.toml`
//! by default) with `--set rigs=N` and the same total number of episodes split over the
//! rigs, as a `react run` child in a folder of its own, then reads the learner's
//! `progress.jsonl`: episodes and updates per hour of wall time, and the wall time until
//! an episode's return first reaches a fixed target (by default the mean return of the
//! last quarter of the first N's episodes, so every N chases the same number).

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Instant;

use anyhow::{bail, Context};
use react_messages::{now_ns, parse_progress, ProgressLine};
use serde_json::json;

#[derive(Debug, Clone)]
pub struct BenchFarmOptions {
    pub rigs: Vec<usize>,
    /// Episodes over all rigs per N (each rig runs ⌈episodes / N⌉).
    pub episodes: usize,
    pub scenario: PathBuf,
    pub deploy: PathBuf,
    /// The return every N chases; None: from the first N's run.
    pub target_return: Option<f64>,
    /// Where the runs go (kept for inspection); None: a temporary folder.
    pub out: Option<PathBuf>,
    /// The scaling figure (PNG): episodes and updates per hour against N, beside N × the
    /// first N's rate.
    pub figure: Option<PathBuf>,
}

/// What one N's run measured.
#[derive(Debug)]
struct FarmRun {
    wall_s: f64,
    /// (seconds since the run started, return) of each recorded episode, in order.
    returns: Vec<(f64, f64)>,
    updates: u64,
    versions: u64,
}

pub async fn bench_farm(opts: BenchFarmOptions) -> anyhow::Result<()> {
    if opts.rigs.is_empty() || opts.rigs.iter().any(|&n| !(1..=64).contains(&n)) || opts.episodes == 0 {
        bail!("--rigs: numbers of rigs 1 to 64; --episodes > 0");
    }
    let tmp = tempfile::tempdir()?;
    let root = opts.out.clone().unwrap_or_else(|| tmp.path().to_path_buf());
    let (scenario, deploy) = (std::path::absolute(&opts.scenario)?, std::path::absolute(&opts.deploy)?);
    let mut target = opts.target_return;
    let mut rates: Vec<(f64, f64, f64)> = Vec::new();
    for &n in &opts.rigs {
        let per_rig = opts.episodes.div_ceil(n);
        let run = run_farm(&scenario, &deploy, n, per_rig, &root.join(format!("rigs-{n}")))?;
        let target = *target.get_or_insert_with(|| late_mean(&run.returns));
        let reached = run.returns.iter().find(|(_, r)| *r >= target).map(|(t, _)| *t);
        let episodes = run.returns.len();
        let hours = run.wall_s / 3600.0;
        rates.push((n as f64, episodes as f64 / hours, run.updates as f64 / hours));
        println!(
            "{}",
            json!({
                "bench": "farm", "rigs": n, "episodes_per_rig": per_rig, "episodes": episodes,
                "updates": run.updates, "versions_released": run.versions, "wall_s": run.wall_s,
                "episodes_per_hour": episodes as f64 / hours, "updates_per_hour": run.updates as f64 / hours,
                "target_return": target, "wall_s_to_target": reached,
                // Start-up of the graph plus one episode: what a short run's rates include.
                "first_episode_s": run.returns[0].0,
                "best_return": run.returns.iter().map(|r| r.1).fold(f64::NEG_INFINITY, f64::max),
                "scenario": opts.scenario, "deploy": opts.deploy,
            })
        );
    }
    if let Some(path) = &opts.figure {
        scaling_figure(path, &rates)?;
    }
    Ok(())
}

/// Episodes and updates per hour against the number of rigs, each beside linear scaling
/// from the first N.
fn scaling_figure(path: &Path, rates: &[(f64, f64, f64)]) -> anyhow::Result<()> {
    use react_analysis::figures::{panels_png, Panel, Series};
    let Some(&(n0, e0, u0)) = rates.first() else { bail!("no run to draw") };
    let panel = |title: &str, y: &str, of: fn(&(f64, f64, f64)) -> f64, base: f64| Panel {
        title: title.into(),
        x_label: "simulated rigs N (lockstep)".into(),
        y_label: y.into(),
        series: vec![
            Series { label: "measured".into(), points: rates.iter().map(|r| (r.0, of(r))).collect() },
            Series {
                label: format!("N × the rate at N = {n0}"),
                points: rates.iter().map(|r| (r.0, base * r.0 / n0)).collect(),
            },
        ],
        log_x: false,
        log_y: false,
    };
    let panels = [
        panel("Learner throughput: episodes", "episodes per hour", |r| r.1, e0),
        panel("Learner throughput: SAC updates", "updates per hour", |r| r.2, u0),
    ];
    panels_png(path, (1100, 420), 2, &panels).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

/// The mean return of the last quarter of the episodes (at least one).
fn late_mean(returns: &[(f64, f64)]) -> f64 {
    let k = returns.len().div_ceil(4).max(1).min(returns.len().max(1));
    let tail = &returns[returns.len().saturating_sub(k)..];
    tail.iter().map(|r| r.1).sum::<f64>() / tail.len().max(1) as f64
}

/// One `react run` of the farm with `n` rigs in `dir` (its working folder, so the
/// learner's relative checkpoint folder lands there too).
fn run_farm(scenario: &Path, deploy: &Path, n: usize, per_rig: usize, dir: &Path) -> anyhow::Result<FarmRun> {
    std::fs::create_dir_all(dir)?;
    let exe = std::env::current_exe().context("locating the react binary")?;
    let endpoint = react_runtime::free_loopback_endpoint()?;
    let log = std::fs::File::create(dir.join("react-run.log"))?;
    let (t0, start_ns) = (Instant::now(), now_ns());
    let status = std::process::Command::new(exe)
        .arg("run")
        .arg(scenario)
        .arg("--deploy")
        .arg(deploy)
        .args(["--set", &format!("rigs={n}"), "--set", &format!("episodes={per_rig}")])
        .args(["--endpoint", &endpoint, "--out", "run", "--no-report"])
        .current_dir(dir)
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .status()
        .context("starting react run")?;
    let wall_s = t0.elapsed().as_secs_f64();
    if !status.success() {
        bail!("react run with {n} rigs failed ({status}); its output: {}", dir.join("react-run.log").display());
    }
    let progress = learner_dir(&dir.join("run/deploy.toml"), dir)?.join("progress.jsonl");
    let text = std::fs::read_to_string(&progress).with_context(|| format!("reading {}", progress.display()))?;
    let lines = parse_progress(&text).map_err(|e| anyhow::anyhow!("{}: {e}", progress.display()))?;
    let since = |t_ns: u64| t_ns.saturating_sub(start_ns) as f64 / 1e9;
    let mut run = FarmRun { wall_s, returns: Vec::new(), updates: 0, versions: 0 };
    for l in lines {
        match l {
            ProgressLine::Episode { t_ns, r#return, .. } => run.returns.push((since(t_ns), r#return)),
            ProgressLine::Update { updates, .. } => {
                run.updates = run.updates.max(updates);
                run.versions += 1;
            }
        }
    }
    if run.returns.is_empty() {
        bail!("{}: the learner recorded no episode", progress.display());
    }
    Ok(run)
}

/// The learner's checkpoint folder in the run's derived manifest, relative to `cwd`.
fn learner_dir(manifest: &Path, cwd: &Path) -> anyhow::Result<PathBuf> {
    let text = std::fs::read_to_string(manifest).with_context(|| format!("reading {}", manifest.display()))?;
    let raw: toml::Table = toml::from_str(&text).with_context(|| format!("parsing {}", manifest.display()))?;
    let nodes = raw.get("node").and_then(toml::Value::as_array).map(Vec::as_slice).unwrap_or_default();
    let learner = nodes
        .iter()
        .find(|n| n.get("bin").and_then(toml::Value::as_str) == Some("react-learner"))
        .with_context(|| format!("{}: no learner node (bin = \"react-learner\")", manifest.display()))?;
    let dir = learner.get("config").and_then(|c| c.get("checkpoint_dir")).and_then(toml::Value::as_str);
    // The learner's default when the manifest names none.
    Ok(cwd.join(dir.unwrap_or("checkpoints")))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn the_default_target_is_the_mean_of_the_last_quarter() {
        let r: Vec<(f64, f64)> = (0..8).map(|i| (i as f64, i as f64)).collect();
        assert_eq!(late_mean(&r), 6.5, "episodes 6 and 7");
        assert_eq!(late_mean(&r[..1]), 0.0);
        assert_eq!(late_mean(&r[..3]), 2.0);
    }
}
