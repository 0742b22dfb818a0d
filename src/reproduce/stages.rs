//! The reproduction as a list of tasks: each a child process of one of the project's
//! binaries (or a small in-process step), with the folder it owns, the earlier tasks whose
//! outputs it reads, and what must still be on disk for it to count as done, so that a
//! rerun after Ctrl-C (or on another day, from the committed results) skips what finished
//! and redoes from scratch only what did not and what reads it.

use std::path::{Path, PathBuf};

use super::budget::{Budget, TrainBudget};

/// The ablation variants (paper Fig. "ablation study"): label and the extra training
/// arguments. `reference` is the default critic (Mamba, 2, full min) at the ablation
/// budget, so every variant is compared at the same wall time.
pub const ABLATIONS: [(&str, &[&str]); 8] = [
    ("reference", &[]),
    ("lstm", &["--critic", "lstm"]),
    ("mlp", &["--critic", "mlp"]),
    ("n1", &["--critics", "1"]),
    ("n5", &["--critics", "5"]),
    ("n10", &["--critics", "10"]),
    ("redq", &["--critics", "5", "--aggregation", "redq:2"]),
    ("pessimism", &["--critics", "5", "--aggregation", "pessimism:2:1"]),
];

/// The Reynolds-number sweep's speeds (the paper's 6 to 36 m/s).
pub const SWEEP_SPEEDS: [f64; 8] = [6.0, 9.0, 12.0, 15.0, 20.0, 25.0, 30.0, 36.0];

/// What a task does.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// One of the project's binaries (found beside this executable) with arguments.
    Exec { program: &'static str, args: Vec<String> },
    /// A copy of the deploy manifest whose policy server starts with `checkpoint`.
    PolicyManifest { checkpoint: PathBuf, deterministic: bool, out: PathBuf },
    /// REPRODUCTION.md from what the other tasks wrote (always rerun).
    Compose,
}

/// One step of the pipeline.
#[derive(Debug, Clone, PartialEq)]
pub struct Task {
    pub name: String,
    pub what: String,
    pub action: Action,
    /// Removed before the task (re)starts: a half-finished output never mixes with a new one.
    pub owns: Option<PathBuf>,
    /// Consecutive tasks of one group may run at the same time.
    pub group: Option<&'static str>,
    /// Earlier tasks whose outputs this one reads: when one of them runs, this one does.
    pub needs: Vec<String>,
    /// What must still exist for a finished task to count as done (outputs that results/
    /// does not keep in git, such as recordings, are gone on a fresh clone).
    pub proof: Option<Proof>,
}

/// An output a later task reads, checked before a finished task is skipped.
#[derive(Debug, Clone, PartialEq)]
pub enum Proof {
    /// This file.
    File(PathBuf),
    /// At least one file with this extension under this folder (any depth up to 4).
    AnyWithExtension { dir: PathBuf, extension: &'static str },
}

impl Proof {
    pub fn holds(&self) -> bool {
        match self {
            Proof::File(p) => p.is_file(),
            Proof::AnyWithExtension { dir, extension } => any_with_extension(dir, extension, 4),
        }
    }
}

fn any_with_extension(dir: &Path, extension: &str, depth: usize) -> bool {
    let Ok(entries) = std::fs::read_dir(dir) else { return false };
    entries.flatten().any(|e| {
        let p = e.path();
        if p.is_dir() {
            depth > 0 && any_with_extension(&p, extension, depth - 1)
        } else {
            p.extension().is_some_and(|x| x == extension)
        }
    })
}

impl Task {
    fn after(mut self, names: &[&str]) -> Self {
        self.needs = strings(names);
        self
    }

    fn proven_by(mut self, proof: Proof) -> Self {
        self.proof = Some(proof);
        self
    }
}

/// Where the pipeline reads and writes.
#[derive(Debug, Clone)]
pub struct Layout {
    /// The results folder (absolute).
    pub out: PathBuf,
    pub deploy: PathBuf,
    pub scenarios: PathBuf,
    pub endpoint: Option<String>,
    /// The budget's name, for the report.
    pub budget: String,
}

impl Layout {
    pub fn path(&self, rel: &str) -> PathBuf {
        self.out.join(rel)
    }
    fn s(&self, rel: &str) -> String {
        self.path(rel).display().to_string()
    }
    fn scenario(&self, file: &str) -> String {
        self.scenarios.join(file).display().to_string()
    }
}

fn strings(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| (*s).to_string()).collect()
}

fn exec(name: &str, what: &str, program: &'static str, args: Vec<String>, owns: Option<PathBuf>) -> Task {
    Task {
        name: name.into(),
        what: what.into(),
        action: Action::Exec { program, args },
        owns,
        group: None,
        needs: Vec::new(),
        proof: None,
    }
}

/// `react-learner train --in-process` arguments for a training budget.
fn train_args(t: &TrainBudget, out: &Path, extra: &[&str]) -> Vec<String> {
    let mut a = strings(&["train", "--in-process", "--preset", t.preset, "--speeds", "15", "--seed", "1"]);
    a.extend([
        "--envs".into(),
        t.envs.to_string(),
        "--episodes".into(),
        t.episodes.to_string(),
        "--updates".into(),
        t.updates.to_string(),
        "--baseline-ticks".into(),
        t.baseline_ticks.to_string(),
        "--interaction-ticks".into(),
        t.interaction_ticks.to_string(),
        "--exploration".into(),
        t.exploration.into(),
        "--out".into(),
        out.display().to_string(),
    ]);
    if let Some(m) = t.minutes {
        a.extend(["--minutes".into(), m.to_string()]);
    }
    if let Some(h) = t.target_entropy {
        a.extend(["--target-entropy".into(), format!("{h:.4}")]);
    }
    let o = &t.options;
    if o.offset_exploration > 0.0 {
        a.extend(["--offset-exploration".into(), o.offset_exploration.to_string()]);
    }
    if o.mean_actor {
        a.push("--mean-actor".into());
    }
    if o.advantage_head {
        a.push("--advantage-head".into());
    }
    a.extend(strings(extra));
    a
}

/// `react run` arguments: the scenario, the manifest, the run folder and overrides.
fn run_args(l: &Layout, scenario: &str, deploy: &Path, out: &Path, sets: &[String]) -> Vec<String> {
    let mut a = vec!["run".into(), l.scenario(scenario), "--deploy".into(), deploy.display().to_string()];
    a.extend(["--out".into(), out.display().to_string(), "--set".into(), "simulator_model=v1".into()]);
    for s in sets {
        a.extend(["--set".into(), s.clone()]);
    }
    if let Some(ep) = &l.endpoint {
        a.extend(["--endpoint".into(), ep.clone()]);
    }
    a
}

/// Every task, in order.
pub fn tasks(b: &Budget, l: &Layout) -> Vec<Task> {
    let mut t = vec![baselines(b, l), train(b, l), evaluate_main(b, l)];
    t.extend(bus(b, l));
    t.extend(ablations(b, l));
    t.extend(reynolds(b, l));
    t.push(Task {
        name: "compose".into(),
        what: "REPRODUCTION.md from every table".into(),
        action: Action::Compose,
        owns: None,
        group: None,
        needs: Vec::new(),
        proof: None,
    });
    t
}

fn baselines(b: &Budget, l: &Layout) -> Task {
    let args = vec![
        "headroom".into(),
        "--model".into(),
        "v1".into(),
        "--u".into(),
        "15".into(),
        "--tune-seconds".into(),
        b.tune_seconds.to_string(),
        "--eval-seconds".into(),
        b.tune_eval_seconds.to_string(),
        "--search-evaluations".into(),
        b.search_evaluations.to_string(),
        "--grid".into(),
        l.scenario("tune-baselines.toml"),
        "--out".into(),
        l.s("baselines/headroom.md"),
        "--tuned-out".into(),
        l.s("baselines/tuned.toml"),
        "--checks-advisory".into(),
    ];
    let what = "tune every baseline with its offset (in-process, net energy)";
    exec("baselines", what, "react-wake-sim", args, Some(l.path("baselines")))
}

fn train(b: &Budget, l: &Layout) -> Task {
    let out = l.path("train");
    let what = format!("train REACT in-process ({} preset, {})", b.train.preset, limit(&b.train));
    exec("train", &what, "react-learner", train_args(&b.train, &out, &[]), Some(out))
}

fn limit(t: &TrainBudget) -> String {
    match t.minutes {
        Some(m) => format!("{m} min"),
        None => format!("{} episodes", t.episodes),
    }
}

fn evaluate_args(
    l: &Layout,
    policies: &[(String, PathBuf)],
    baselines: bool,
    speeds: &[f64],
    s: f64,
    r: u64,
    out: &str,
) -> Vec<String> {
    let mut a = strings(&["evaluate", "--model", "v1"]);
    for (label, p) in policies {
        a.extend(["--policy".into(), format!("{label}={}", p.display())]);
    }
    if baselines {
        a.extend(["--baselines".into(), l.s("baselines/tuned.toml")]);
    }
    a.push("--speeds".into());
    a.extend(speeds.iter().map(|u| u.to_string()));
    a.extend(["--seconds".into(), s.to_string(), "--repeats".into(), r.to_string(), "--out".into(), l.s(out)]);
    a
}

fn policy(l: &Layout, run: &str) -> PathBuf {
    l.path(run).join("policy.safetensors")
}

fn evaluate_main(b: &Budget, l: &Layout) -> Task {
    let policies = [("REACT".to_string(), policy(l, "train"))];
    let args = evaluate_args(l, &policies, true, &[15.0], b.eval_seconds, b.eval_repeats, "evaluate/main");
    exec("evaluate", "REACT against every tuned baseline on the same seeds (in-process)", "react-learner", args, None)
        .after(&["baselines", "train"])
}

fn manifest(name: &str, l: &Layout, checkpoint: PathBuf, deterministic: bool) -> Task {
    let out = l.path(&format!("deploy/{name}.toml"));
    Task {
        name: format!("manifest-{name}"),
        what: format!("deploy manifest with the policy server on {}", checkpoint.display()),
        action: Action::PolicyManifest { checkpoint, deterministic, out: out.clone() },
        owns: None,
        group: None,
        needs: strings(&["train"]),
        proof: Some(Proof::File(out)),
    }
}

fn bus(b: &Budget, l: &Layout) -> Vec<Task> {
    let det = l.path("deploy/policy.toml");
    let sto = l.path("deploy/policy-stochastic.toml");
    let bench_sets =
        vec![format!("baselines_file={:?}", l.s("baselines/tuned.toml")), format!("repeats={}", b.bus_repeats)];
    let replay_sets = vec!["controller=policy".to_string()];
    let record_sets = vec![
        "controller=policy".to_string(),
        "speeds=[15.0, 17.0]".to_string(),
        "seed=21".to_string(),
        format!("repeats={}", b.record_repeats),
    ];
    let with_phase = |mut sets: Vec<String>, s: f64| {
        // The scenarios' 5 s settle, shortened for phases too short for it (smoke).
        sets.extend([format!("phase_seconds={s}"), format!("settle_seconds={}", (s / 4.0).min(5.0))]);
        sets
    };
    let (bench_sets, replay_sets) =
        (with_phase(bench_sets, b.bus_phase_seconds), with_phase(replay_sets, b.replay_seconds));
    let record_sets = with_phase(record_sets, b.record_phase_seconds);
    let piv_sets = with_phase(piv_sets(b.record_phase_seconds), b.record_phase_seconds);
    let out = |n: &str| l.path(n);
    vec![
        manifest("policy", l, policy(l, "train"), true),
        manifest("policy-stochastic", l, policy(l, "train"), false),
        exec(
            "bus-benchmark",
            "the paper's protocol on the bus: REACT and the tuned filtered baseline, paired",
            "react",
            run_args(l, "reproduce-benchmark.toml", &det, &out("bus-benchmark"), &bench_sets),
            Some(out("bus-benchmark")),
        )
        .after(&["baselines", "manifest-policy"]),
        exec(
            "bus-replay",
            "closed loop, then its commands replayed open loop (bus)",
            "react",
            run_args(l, "open-loop-replay.toml", &det, &out("bus-replay"), &replay_sets),
            Some(out("bus-replay")),
        )
        .after(&["manifest-policy"]),
        exec(
            "record-15-17",
            "recordings of the stochastic policy at 15 and 17 m/s for offline training (bus)",
            "react",
            run_args(l, "paired-benchmark.toml", &sto, &out("record-15-17"), &record_sets),
            Some(out("record-15-17")),
        )
        .after(&["manifest-policy-stochastic"])
        .proven_by(Proof::AnyWithExtension { dir: out("record-15-17"), extension: "mcap" }),
        exec(
            "bus-piv",
            "synthetic PIV of the uncontrolled and the REACT-controlled wake: POD mode energies (bus)",
            "react",
            run_args(l, "paired-benchmark.toml", &det, &out("bus-piv"), &piv_sets),
            Some(out("bus-piv")),
        )
        .after(&["manifest-policy"]),
    ]
}

/// One 15 Hz PIV burst at the start of each phase of the deterministic policy and of its
/// uncontrolled reference, over most of the phase after its settle time (at least the 8
/// snapshots a POD needs, at most 20 s).
fn piv_sets(phase_seconds: f64) -> Vec<String> {
    let rate_hz = 15.0;
    let settle = (phase_seconds / 4.0).min(5.0);
    let frames = ((phase_seconds - settle) * rate_hz * 0.8).floor().clamp(8.0, 300.0) as u32;
    vec![
        "controller=policy".to_string(),
        "repeats=1".to_string(),
        format!("piv={{frames={frames}, rate_hz={rate_hz:.1}, bursts=1, interval_s=0.0, kinds=[\"reference\", \"control\"]}}"),
    ]
}

fn ablations(b: &Budget, l: &Layout) -> Vec<Task> {
    let mut t: Vec<Task> = ABLATIONS
        .iter()
        .map(|(label, extra)| {
            let out = l.path(&format!("ablations/{label}"));
            let what = format!("ablation {label} ({} preset, {})", b.ablation.preset, limit(&b.ablation));
            let mut task = exec(
                &format!("ablation-{label}"),
                &what,
                "react-learner",
                train_args(&b.ablation, &out, extra),
                Some(out),
            );
            task.group = Some("ablations");
            task
        })
        .collect();
    let policies: Vec<(String, PathBuf)> =
        ABLATIONS.iter().map(|(label, _)| ((*label).to_string(), policy(l, &format!("ablations/{label}")))).collect();
    let args = evaluate_args(l, &policies, false, &[15.0], b.eval_seconds, b.eval_repeats, "evaluate/ablations");
    let variants: Vec<String> = ABLATIONS.iter().map(|(label, _)| format!("ablation-{label}")).collect();
    let mut evaluate = exec(
        "evaluate-ablations",
        "every ablation variant on the same seeds (in-process)",
        "react-learner",
        args,
        None,
    );
    evaluate.needs = variants;
    t.push(evaluate);
    t
}

fn reynolds(b: &Budget, l: &Layout) -> Vec<Task> {
    let out = l.path("offline");
    let mut args = strings(&["train", "--from"]);
    args.push(l.s("record-15-17"));
    args.extend(strings(&["--evaluation", "--preset", b.train.preset, "--updates"]));
    args.extend([b.offline_updates.to_string(), "--out".into(), out.display().to_string()]);
    let policies =
        [("REACT-offline".to_string(), policy(l, "offline")), ("REACT-online".to_string(), policy(l, "train"))];
    let sweep = evaluate_args(l, &policies, true, &SWEEP_SPEEDS, b.sweep_seconds, b.sweep_repeats, "evaluate/reynolds");
    vec![
        exec("offline", "offline training from the 15 and 17 m/s recordings only", "react-learner", args, Some(out))
            .after(&["record-15-17"]),
        exec(
            "evaluate-reynolds",
            "offline, online and tuned baselines from 6 to 36 m/s (in-process)",
            "react-learner",
            sweep,
            None,
        )
        .after(&["baselines", "train", "offline"]),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reproduce::budget::LearnerOptions;

    #[test]
    fn training_runs_carry_the_learner_options_and_the_lab_run_none() {
        let b: Budget = "2h".parse().unwrap();
        let with = train_args(&b.train, Path::new("/o"), &[]);
        let joined = with.join(" ");
        assert!(joined.contains("--offset-exploration 1 --mean-actor --advantage-head"), "{joined}");
        let lab = TrainBudget {
            options: LearnerOptions { offset_exploration: 0.0, mean_actor: false, advantage_head: false },
            ..b.train.clone()
        };
        let without = train_args(&lab, Path::new("/o"), &[]).join(" ");
        for flag in ["--offset-exploration", "--mean-actor", "--advantage-head"] {
            assert!(!without.contains(flag), "{without}");
        }
    }

    fn layout() -> Layout {
        Layout {
            out: "/r".into(),
            deploy: "/d/sim.toml".into(),
            scenarios: "/s".into(),
            endpoint: Some("tcp/127.0.0.1:7999".into()),
            budget: "test".into(),
        }
    }

    #[test]
    fn every_task_has_a_unique_name_and_compose_comes_last() {
        let t = tasks(&"1h".parse().unwrap(), &layout());
        let mut names: Vec<&str> = t.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(names.last(), Some(&"compose"));
        let n = names.len();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), n, "duplicate task names");
        assert!(n >= 18, "{n} tasks");
    }

    #[test]
    fn every_need_names_an_earlier_task() {
        let t = tasks(&"1h".parse().unwrap(), &layout());
        for (i, task) in t.iter().enumerate() {
            for n in &task.needs {
                assert!(t[..i].iter().any(|x| &x.name == n), "{}: needs {n}, not an earlier task", task.name);
            }
        }
        let needs = |name: &str| t.iter().find(|x| x.name == name).unwrap().needs.clone();
        assert_eq!(needs("offline"), ["record-15-17"]);
        assert_eq!(needs("evaluate-ablations").len(), ABLATIONS.len());
    }

    #[test]
    fn a_task_reads_only_what_an_earlier_task_writes() {
        let t = tasks(&"smoke".parse().unwrap(), &layout());
        let pos = |name: &str| t.iter().position(|x| x.name == name).unwrap();
        let args = |name: &str| match &t[pos(name)].action {
            Action::Exec { args, .. } => args.join(" "),
            other => panic!("{name}: {other:?}"),
        };
        assert!(pos("baselines") < pos("evaluate") && args("evaluate").contains("/r/baselines/tuned.toml"));
        assert!(pos("train") < pos("evaluate") && args("evaluate").contains("REACT=/r/train/policy.safetensors"));
        assert!(
            pos("manifest-policy") < pos("bus-benchmark") && args("bus-benchmark").contains("/r/deploy/policy.toml")
        );
        assert!(pos("record-15-17") < pos("offline") && args("offline").contains("--from /r/record-15-17"));
        assert!(pos("offline") < pos("evaluate-reynolds"));
        assert!(args("evaluate-reynolds").contains("REACT-offline=/r/offline/policy.safetensors"));
        assert!(args("bus-replay").contains("--endpoint tcp/127.0.0.1:7999"));
        assert!(args("bus-benchmark").contains("simulator_model=v1"), "the bus runs the model training ran on");
        assert!(pos("manifest-policy") < pos("bus-piv") && args("bus-piv").contains("/r/deploy/policy.toml"));
        assert!(args("bus-piv").contains("--endpoint tcp/127.0.0.1:7999"));
    }

    /// The PIV burst fits the phase after its settle time and goes to both the reference and
    /// the controlled phase; it never has fewer frames than a POD needs (so a phase under
    /// about a second gets a burst longer than itself).
    #[test]
    fn the_piv_burst_fits_its_phase() {
        let frames = |seconds: f64| -> u32 {
            let sets = piv_sets(seconds);
            let piv = sets.iter().find_map(|s| s.strip_prefix("piv=")).unwrap();
            let t: toml::Table = toml::from_str(&format!("v = {piv}")).unwrap();
            let v = t["v"].as_table().unwrap();
            assert_eq!(v["kinds"].as_array().unwrap().len(), 2, "{piv}");
            v["frames"].as_integer().unwrap() as u32
        };
        assert_eq!(frames(4.0), 36, "smoke: 3 s after the settle at 15 Hz, 80 %");
        assert_eq!(frames(120.0), 300, "capped at 20 s");
        assert_eq!(frames(0.5), 8, "at least a POD's 8 snapshots");
    }

    #[test]
    fn ablation_variants_differ_only_in_their_critics() {
        let t = tasks(&"2h".parse().unwrap(), &layout());
        let ab: Vec<&Task> = t.iter().filter(|x| x.name.starts_with("ablation-")).collect();
        assert_eq!(ab.len(), ABLATIONS.len());
        assert!(ab.iter().all(|x| x.group == Some("ablations")));
        let base = match &ab[0].action {
            Action::Exec { args, .. } => args.clone(),
            _ => unreachable!(),
        };
        assert!(base.join(" ").contains("--minutes 16"), "{base:?}");
        for (task, (label, extra)) in ab.iter().zip(ABLATIONS) {
            let Action::Exec { args, .. } = &task.action else { unreachable!() };
            let (head, tail) = args.split_at(args.len() - extra.len());
            assert_eq!(tail, strings(extra).as_slice(), "{label}");
            let strip = |v: &[String]| v.iter().filter(|a| !a.contains("/ablations/")).cloned().collect::<Vec<_>>();
            assert_eq!(strip(head), strip(&base), "{label}: only the critic arguments may differ");
        }
    }
}
