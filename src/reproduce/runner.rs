//! Runs the tasks in order, each child's output in `logs/<task>.log`, a stamp in
//! `.state/<task>.json` when it succeeds. A rerun skips every task whose stamp names the
//! same command, whose proof holds and whose needed tasks are skipped too, and restarts
//! the others from an empty folder. Ctrl-C forwards SIGINT to
//! the running children (a `react run` then stops its graph cleanly), waits for them and
//! leaves no stamp for what was interrupted.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde::{Deserialize, Serialize};
use tokio::task::JoinSet;
use toml::{Table, Value};

use super::stages::{Action, Layout, Task};

/// What a finished task left behind.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Stamp {
    pub command: String,
    pub wall_s: f64,
    pub finished_unix_s: u64,
    /// The commit the binaries that ran it were built from (`-dirty`: with local edits);
    /// `None` in stamps written before it was recorded.
    #[serde(default)]
    pub built_at: Option<String>,
}

/// The run's shared state.
#[derive(Clone)]
pub struct Runner {
    pub layout: Arc<Layout>,
    /// Where the project's binaries are (beside this executable).
    pub bin_dir: PathBuf,
    pub jobs: usize,
    bars: MultiProgress,
    children: Arc<Mutex<Vec<u32>>>,
    total: usize,
}

impl Runner {
    pub fn new(layout: Layout, bin_dir: PathBuf, jobs: usize, total: usize) -> Self {
        let bars = MultiProgress::with_draw_target(ProgressDrawTarget::stderr_with_hz(2));
        Self { layout: Arc::new(layout), bin_dir, jobs: jobs.max(1), bars, children: Arc::default(), total }
    }

    fn stamp_path(&self, task: &Task) -> PathBuf {
        self.layout.path(&format!(".state/{}.json", task.name))
    }

    /// The task's stamp, if it finished with the same command.
    pub fn stamp(&self, task: &Task) -> Option<Stamp> {
        if task.action == Action::Compose {
            return None;
        }
        let text = std::fs::read_to_string(self.stamp_path(task)).ok()?;
        let s: Stamp = serde_json::from_str(&text).ok()?;
        (s.command == describe(task)).then_some(s)
    }

    fn say(&self, line: String) {
        let _ = self.bars.println(&line);
        if self.bars.is_hidden() {
            println!("{line}");
        }
    }

    /// Which tasks can be skipped: a task is done when its stamp names the same command,
    /// its proof (if any) still holds, and none of the tasks it needs has to run.
    pub fn states(&self, tasks: &[Task]) -> Vec<Option<Stamp>> {
        let mut out: Vec<Option<Stamp>> = Vec::with_capacity(tasks.len());
        for t in tasks {
            let upstream_runs = t
                .needs
                .iter()
                .any(|n| tasks[..out.len()].iter().position(|x| &x.name == n).is_none_or(|j| out[j].is_none()));
            let proven = t.proof.as_ref().is_none_or(super::stages::Proof::holds);
            out.push(if upstream_runs || !proven { None } else { self.stamp(t) });
        }
        out
    }

    /// Runs every task not done; stops after the first batch with a failure.
    pub async fn run_all(&self, tasks: &[Task]) -> anyhow::Result<()> {
        let states = self.states(tasks);
        for batch in batches(tasks) {
            self.run_batch(tasks, &states, batch).await?;
        }
        Ok(())
    }

    /// Runs a batch's tasks, at most `jobs` at a time.
    async fn run_batch(
        &self,
        tasks: &[Task],
        states: &[Option<Stamp>],
        batch: std::ops::Range<usize>,
    ) -> anyhow::Result<()> {
        let mut set = JoinSet::new();
        let mut failures = Vec::new();
        for i in batch {
            let tag = format!("[{}/{}] {}", i + 1, self.total, tasks[i].name);
            if let Some(s) = &states[i] {
                self.say(format!("{tag}: done earlier in {}, skipped", minutes(s.wall_s)));
                continue;
            }
            while set.len() >= self.jobs {
                collect(&mut set, &mut failures).await;
            }
            let (me, task) = (self.clone(), tasks[i].clone());
            set.spawn(async move { me.run_one(&task, tag).await });
        }
        while !set.is_empty() {
            collect(&mut set, &mut failures).await;
        }
        if !failures.is_empty() {
            bail!("{}", failures.join("\n"));
        }
        Ok(())
    }

    async fn run_one(&self, task: &Task, tag: String) -> anyhow::Result<()> {
        if let Some(dir) = &task.owns {
            remove_dir(dir)?;
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        self.say(format!("{tag}: {}", task.what));
        let t0 = Instant::now();
        match &task.action {
            Action::Exec { program, args } => self.exec(&tag, task, program, args).await?,
            Action::PolicyManifest { checkpoint, deterministic, out } => {
                policy_manifest(&self.layout.deploy, checkpoint, *deterministic, out)?
            }
            Action::Compose => {
                let path = super::compose::write(&self.layout)?;
                self.say(format!("{tag}: wrote {}", path.display()));
                return Ok(());
            }
        }
        let wall_s = t0.elapsed().as_secs_f64();
        self.write_stamp(task, wall_s)?;
        self.say(format!("{tag}: done in {}", minutes(wall_s)));
        Ok(())
    }

    fn write_stamp(&self, task: &Task, wall_s: f64) -> anyhow::Result<()> {
        let finished_unix_s =
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
        let built_at = Some(env!("REACT_BUILD_COMMIT").to_string());
        let stamp = Stamp { command: describe(task), wall_s, finished_unix_s, built_at };
        let path = self.stamp_path(task);
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        std::fs::write(&path, serde_json::to_vec_pretty(&stamp)?).with_context(|| format!("writing {}", path.display()))
    }

    async fn exec(&self, tag: &str, task: &Task, program: &str, args: &[String]) -> anyhow::Result<()> {
        let log_path = self.layout.path(&format!("logs/{}.log", task.name));
        if let Some(dir) = log_path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        let log = std::fs::File::create(&log_path).with_context(|| format!("creating {}", log_path.display()))?;
        let exe = self.bin_dir.join(program);
        let mut child = tokio::process::Command::new(&exe)
            .args(args)
            .stdin(std::process::Stdio::null())
            .kill_on_drop(true)
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .with_context(|| format!("{tag}: starting {}", exe.display()))?;
        let pid = child.id();
        if let (Some(pid), Ok(mut c)) = (pid, self.children.lock()) {
            c.push(pid);
        }
        let bar = self.bars.add(ProgressBar::new_spinner());
        bar.set_style(
            ProgressStyle::with_template("{spinner} {prefix} {elapsed} {wide_msg}")
                .unwrap_or_else(|_| ProgressStyle::default_spinner()),
        );
        bar.set_prefix(tag.to_string());
        let status = loop {
            tokio::select! {
                s = child.wait() => break s?,
                () = tokio::time::sleep(Duration::from_secs(1)) => bar.set_message(last_line(&log_path)),
            }
        };
        bar.finish_and_clear();
        if let (Some(pid), Ok(mut c)) = (pid, self.children.lock()) {
            c.retain(|p| *p != pid);
        }
        if !status.success() {
            bail!("{tag} failed ({status}); its log {} ends:\n{}", log_path.display(), tail(&log_path, 15));
        }
        Ok(())
    }

    /// SIGINT to every running child (after Ctrl-C).
    pub fn interrupt_children(&self) {
        let pids = self.children.lock().map(|c| c.clone()).unwrap_or_default();
        for pid in pids {
            let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), nix::sys::signal::Signal::SIGINT);
        }
    }
}

/// Index ranges of consecutive tasks that may run together (one group, or one task).
fn batches(tasks: &[Task]) -> Vec<std::ops::Range<usize>> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < tasks.len() {
        let n = match tasks[i].group {
            Some(g) => tasks[i..].iter().take_while(|t| t.group == Some(g)).count(),
            None => 1,
        };
        out.push(i..i + n);
        i += n;
    }
    out
}

async fn collect(set: &mut JoinSet<anyhow::Result<()>>, failures: &mut Vec<String>) {
    match set.join_next().await {
        Some(Ok(Ok(()))) | None => {}
        Some(Ok(Err(e))) => failures.push(format!("{e:#}")),
        Some(Err(e)) => failures.push(format!("a task panicked: {e}")),
    }
}

/// The command a stamp records: a changed budget or path reruns the task.
pub fn describe(task: &Task) -> String {
    match &task.action {
        Action::Exec { program, args } => format!("{program} {}", args.join(" ")),
        Action::PolicyManifest { checkpoint, deterministic, out } => {
            format!("manifest {} deterministic={deterministic} -> {}", checkpoint.display(), out.display())
        }
        Action::Compose => "compose".into(),
    }
}

fn minutes(s: f64) -> String {
    if s < 120.0 {
        format!("{s:.0} s")
    } else {
        format!("{:.1} min", s / 60.0)
    }
}

fn remove_dir(dir: &Path) -> anyhow::Result<()> {
    match std::fs::remove_dir_all(dir) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            Err(e).with_context(|| format!("removing {}", dir.display()))
        }
        _ => Ok(()),
    }
}

/// The last `n` lines of a log.
fn tail(path: &Path, n: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

fn last_line(path: &Path) -> String {
    let line = tail(path, 1);
    line.chars().take(120).collect()
}

/// Writes a copy of `deploy` whose policy server starts with `checkpoint` (deterministic
/// or sampling), with `base_dir` so its relative paths still resolve; then validates it.
pub fn policy_manifest(deploy: &Path, checkpoint: &Path, deterministic: bool, out: &Path) -> anyhow::Result<()> {
    let checked = react_graph::manifest::Manifest::load(deploy)?;
    let text = std::fs::read_to_string(deploy).with_context(|| format!("reading {}", deploy.display()))?;
    let mut raw: Table = toml::from_str(&text).with_context(|| format!("parsing {}", deploy.display()))?;
    let base = std::path::absolute(&checked.dir).unwrap_or(checked.dir.clone());
    raw.insert("base_dir".into(), Value::String(base.display().to_string()));
    let nodes = raw.get_mut("node").and_then(Value::as_array_mut).context("the manifest has no [[node]] tables")?;
    let server = nodes
        .iter_mut()
        .filter_map(Value::as_table_mut)
        .find(|t| t.get("bin").and_then(Value::as_str) == Some("react-policy-server"))
        .with_context(|| format!("{}: no policy-server node (bin = \"react-policy-server\")", deploy.display()))?;
    let config = server.entry("config").or_insert_with(|| Value::Table(Table::new()));
    let config = config.as_table_mut().context("the policy server's `config` must be a table")?;
    let ck = std::path::absolute(checkpoint).unwrap_or(checkpoint.to_path_buf());
    config.insert("checkpoint".into(), Value::String(ck.display().to_string()));
    config.insert("deterministic".into(), Value::Boolean(deterministic));
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(out, toml::to_string(&raw)?).with_context(|| format!("writing {}", out.display()))?;
    react_graph::manifest::Manifest::load(out)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_policy_manifest_points_the_server_at_the_checkpoint_and_keeps_the_rest() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("deploy/policy.toml");
        let deploy = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/sim.toml");
        policy_manifest(&deploy, Path::new("/ck/policy.safetensors"), false, &out).unwrap();
        let raw: Table = toml::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        let nodes = raw["node"].as_array().unwrap();
        let server = nodes.iter().find(|n| n["bin"].as_str() == Some("react-policy-server")).unwrap();
        assert_eq!(server["config"]["checkpoint"].as_str(), Some("/ck/policy.safetensors"));
        assert_eq!(server["config"]["deterministic"].as_bool(), Some(false));
        let original: Table = toml::from_str(&std::fs::read_to_string(&deploy).unwrap()).unwrap();
        assert_eq!(nodes.len(), original["node"].as_array().unwrap().len());
        assert!(raw["base_dir"].as_str().unwrap().ends_with("deploy"), "relative paths resolve against the original");
    }

    fn done(states: &[Option<Stamp>], tasks: &[Task]) -> Vec<String> {
        tasks.iter().zip(states).filter(|(_, s)| s.is_some()).map(|(t, _)| t.name.clone()).collect()
    }

    #[test]
    fn a_rerun_redoes_a_changed_or_unproven_task_and_only_what_reads_it() {
        let dir = tempfile::tempdir().unwrap();
        let layout = Layout {
            out: dir.path().into(),
            deploy: "/d.toml".into(),
            scenarios: "/s".into(),
            endpoint: None,
            budget: "smoke".into(),
        };
        let tasks = super::super::stages::tasks(&"smoke".parse().unwrap(), &layout);
        let runner = Runner::new(layout.clone(), "/bin".into(), 2, tasks.len());
        for t in &tasks {
            runner.write_stamp(t, 1.0).unwrap();
        }
        // Stamps alone: the manifests and the recordings are not on disk.
        let names: Vec<String> = tasks.iter().map(|t| t.name.clone()).collect();
        let not_done = |states: &[Option<Stamp>]| -> Vec<String> {
            let d = done(states, &tasks);
            names.iter().filter(|n| !d.contains(n)).cloned().collect()
        };
        let missing = not_done(&runner.states(&tasks));
        for n in [
            "manifest-policy",
            "bus-benchmark",
            "bus-replay",
            "record-15-17",
            "bus-piv",
            "offline",
            "evaluate-reynolds",
        ] {
            assert!(missing.contains(&n.to_string()), "{n} must rerun without its inputs: {missing:?}");
        }
        assert!(!missing.iter().any(|n| n.starts_with("ablation-") || n == "train" || n == "evaluate"), "{missing:?}");
        for f in ["deploy/policy.toml", "deploy/policy-stochastic.toml", "record-15-17/run/r.mcap"] {
            let p = layout.path(f);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(p, "x").unwrap();
        }
        assert_eq!(not_done(&runner.states(&tasks)), ["compose"], "every stamped and proven task is done");
        // An ablation's stamp from another command: it and the ablations' evaluation rerun.
        let k = tasks.iter().position(|t| t.name == "ablation-mlp").unwrap();
        let mut other = tasks[k].clone();
        other.action = Action::Exec { program: "react-learner", args: vec!["other".into()] };
        runner.write_stamp(&other, 1.0).unwrap();
        assert_eq!(not_done(&runner.states(&tasks)), ["ablation-mlp", "evaluate-ablations", "compose"]);
        runner.write_stamp(&tasks[k], 1.0).unwrap();
        // Recordings deleted: they are made again, and what was trained from them.
        std::fs::remove_file(layout.path("record-15-17/run/r.mcap")).unwrap();
        assert_eq!(not_done(&runner.states(&tasks)), ["record-15-17", "offline", "evaluate-reynolds", "compose"]);
    }

    #[test]
    fn a_manifest_without_a_policy_server_is_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let deploy = dir.path().join("m.toml");
        std::fs::write(
            &deploy,
            "name = \"x\"\n[bus]\nconnect = [\"tcp/127.0.0.1:7447\"]\n[[node]]\nname = \"a\"\nbin = \"react-logger\"\n",
        )
        .unwrap();
        let e = policy_manifest(&deploy, Path::new("/ck.safetensors"), true, &dir.path().join("o.toml")).unwrap_err();
        assert!(format!("{e:#}").contains("no policy-server node"), "{e:#}");
    }
}
