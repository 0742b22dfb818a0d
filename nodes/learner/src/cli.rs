//! The command line of `react-learner`: the node (default), in-process and offline training, the benchmark.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use react_learner::trainer::TrainerConfig;
use react_runtime::NodeArgs;

#[derive(Debug, Parser)]
#[command(name = "react-learner", version, about = "SAC with the selective-SSM critic ensemble")]
struct Cli {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    #[command(flatten)]
    node: NodeArgs,
}

// Parsed once at start-up: the size of the `train` variant costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Subcommand)]
enum Cmd {
    /// Train without the bus: in-process simulators (--in-process) or recordings (--from).
    Train(TrainArgs),
    /// Deterministic policies and tuned baselines on the same seeds, in-process (the
    /// policy server's controllers on the wake model); writes OUT.json and OUT.md.
    ///
    /// Example: react-learner evaluate --policy online=runs/inproc/policy.safetensors
    ///   --baselines results/baselines/tuned.toml --speeds 6 15 36 --seconds 600 --out runs/eval
    Evaluate {
        /// LABEL=CHECKPOINT (repeatable).
        #[arg(long = "policy", value_name = "LABEL=CHECKPOINT", value_parser = labelled_path)]
        policies: Vec<(String, PathBuf)>,
        /// A tuned.toml (react-wake-sim headroom --tuned-out): every row is evaluated.
        #[arg(long)]
        baselines: Option<PathBuf>,
        /// The wake model (v1: what in-process training runs).
        #[arg(long, default_value = "v1")]
        model: react_wake_model::ModelVersion,
        #[arg(long, num_args = 1.., default_value = "15")]
        speeds: Vec<f64>,
        /// Measured seconds per run.
        #[arg(long, default_value_t = 600.0)]
        seconds: f64,
        #[arg(long, default_value_t = 3)]
        repeats: u64,
        /// First seed (headroom's evaluation seeds start at 111).
        #[arg(long, default_value_t = 111)]
        seed: u64,
        #[arg(long, default_value_t = 2)]
        threads: usize,
        #[arg(long, default_value = "runs/evaluate")]
        out: PathBuf,
    },
    /// What a learner's critics believe along the symmetric command: min_i Q_i(s, (u, u))
    /// at replayed states for u over [−1, 1], beside where its actor holds the flaps (JSON
    /// lines: one per grid point, then a summary), and what the replay itself says: each
    /// episode's mean reward against its held level, with and without its dither as a
    /// covariate (`replay_hold_curve`, newer half of the replay).
    ///
    /// Example: react-learner probe --state results/train/learner --points 21
    Probe {
        /// A learner state directory (OUT/learner of `train`).
        #[arg(long)]
        state: PathBuf,
        #[arg(long, default_value_t = 21)]
        points: usize,
        /// Batches of replayed states (each as the update samples it).
        #[arg(long, default_value_t = 4)]
        batches: usize,
    },
    /// Critic-ensemble update and scan throughput (fused, chunked, naive scan) and actor batch inference (JSON lines).
    Bench {
        #[arg(long, default_value = "small", value_parser = ["paper", "small"])]
        preset: String,
        /// Sequences per batch [default: 6, the lab's].
        #[arg(long)]
        batch: Option<usize>,
        /// Sequence length [default: 4096]. With the chunked scan the paper networks at
        /// 6 × 4096 need ~30 GB per critic for autograd: on a CPU machine add --no-chunked
        /// (the fused scan keeps no per-step state) or use e.g. --batch 1 --seq-len 1024.
        #[arg(long)]
        seq_len: Option<usize>,
        /// Skip the naive scan (minutes at paper size on a CPU).
        #[arg(long)]
        no_naive: bool,
        /// Skip the chunked scan on a CPU (on CUDA it is the critics' scan: always timed).
        #[arg(long)]
        no_chunked: bool,
    },
}

/// `react-learner train`.
#[derive(Debug, Args)]
struct TrainArgs {
    /// Step simulator instances in this process.
    #[arg(long, conflicts_with = "from")]
    in_process: bool,
    /// Recordings (MCAP files or run folders) to learn from offline.
    #[arg(long, num_args = 1.., value_name = "RUN")]
    from: Vec<PathBuf>,
    /// small (CPU, CI), medium (small networks, the lab's training protocol) or paper.
    #[arg(long, default_value = "small", value_parser = ["paper", "medium", "small"])]
    preset: String,
    /// Critic family: mamba (the paper's), lstm or mlp (ablations).
    #[arg(long, default_value = "mamba", value_parser = ["mamba", "lstm", "mlp"])]
    critic: String,
    /// Critics in the ensemble [default: the preset's, 2].
    #[arg(long)]
    critics: Option<usize>,
    /// How target critics are combined: min (default), redq:<subset> or
    /// pessimism:<subset>:<beta>.
    #[arg(long, value_parser = |s: &str| s.parse::<react_rl::TargetAggregation>())]
    aggregation: Option<react_rl::TargetAggregation>,
    #[arg(long, default_value_t = 2)]
    envs: usize,
    /// Speeds, m/s (env i runs at speeds[i % n]).
    #[arg(long, num_args = 1.., default_value = "15")]
    speeds: Vec<f64>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[arg(long, default_value_t = 300)]
    episodes: usize,
    /// Stop after this many minutes of wall time.
    #[arg(long)]
    minutes: Option<f64>,
    #[arg(long, default_value_t = 1000)]
    baseline_ticks: u64,
    #[arg(long, default_value_t = 4096)]
    interaction_ticks: u64,
    /// SAC updates after each episode (default: the preset's); offline: the total.
    #[arg(long)]
    updates: Option<usize>,
    /// Offline: also learn from benchmark evaluation phases.
    #[arg(long)]
    evaluation: bool,
    #[arg(long, default_value = "runs/train")]
    out: PathBuf,
    #[arg(long, default_value_t = 10)]
    checkpoint_every: usize,
    /// Target entropy of the automatic temperature [default: the preset's: small −6,
    /// medium and paper the lab's −|A|(1 + ln 2.5) ≈ −3.83].
    #[arg(long, allow_negative_numbers = true)]
    target_entropy: Option<f64>,
    /// A fixed temperature α instead of the automatic one.
    #[arg(long)]
    alpha: Option<f64>,
    /// Weight of E[Σ μ²] on the actor's pre-tanh mean (SAC v1 used 1e-3) [default: 0,
    /// the lab's].
    #[arg(long)]
    mean_penalty: Option<f64>,
    /// Critics' target on the actor's mean action, without the entropy term (the value
    /// of the deterministic policy evaluated) [default: off, SAC's soft value, the lab's].
    #[arg(long)]
    mean_target: bool,
    /// The actor's Q term at its mean action for the mean (a deterministic policy
    /// gradient), at the sample for the spread, so its own noise does not pull it
    /// towards the bounds [default: off, SAC's sampled action, the lab's].
    #[arg(long)]
    mean_actor: bool,
    /// Critics with a state-value branch, their action value centred on the actor's
    /// mean action (V(s) + H(s, a) − H(s, ā)), so the action branch learns from the
    /// exploration only [default: off, the lab's critics].
    #[arg(long)]
    advantage_head: bool,
    /// Replay budget, MiB [default: 2048]; the oldest episodes are evicted beyond it
    /// (an in-process episode of 4097 ticks is ≈ 1.1 MiB).
    #[arg(long)]
    replay_mib: Option<u64>,
    /// Feed the actor raw Cp, as the lab did (no running observation normaliser).
    #[arg(long)]
    no_obs_norm: bool,
    /// In-process: how the behaviour noise is correlated in time: white (SAC's
    /// independent draws, the lab's), pink (power ∝ 1/f) or red:<ticks> (AR(1)).
    #[arg(long, default_value = "white", value_parser = |s: &str| s.parse::<react_rl::Exploration>())]
    exploration: react_rl::Exploration,
    /// In-process: add a symmetric offset drawn per episode from U(−W, W) to both
    /// flaps (clamped; recorded as applied), so the batches compare episodes held at
    /// different deflections. 0: off (the lab's).
    #[arg(long, default_value_t = 0.0)]
    offset_exploration: f64,
    /// In-process: explore with noise of this fixed spread σ (in [-1, 1] units, its
    /// correlation from --exploration) added to the deterministic action, the mean held
    /// within ±(1 − 3σ), instead of SAC's sampled action [default: SAC's, the lab's].
    #[arg(long)]
    action_noise: Option<f64>,
}

impl TrainArgs {
    /// The trainer's settings: the preset's, with what the flags change.
    fn trainer(&self) -> anyhow::Result<TrainerConfig> {
        TrainerConfig::preset(&self.preset, &self.critic, self.seed)
            .and_then(|t| t.with_replay_budget(self.replay_mib))
            .and_then(|t| t.with_temperature(self.target_entropy, self.alpha))
            .and_then(|t| t.with_mean_penalty(self.mean_penalty))
            .and_then(|t| t.with_mean_action(self.mean_target, self.mean_actor))
            .and_then(|t| t.with_advantage_head(self.advantage_head))
            .and_then(|t| t.with_obs_norm(!self.no_obs_norm))
            .and_then(|t| t.with_ensemble(self.critics, self.aggregation.clone()))
    }

    fn run(self) -> anyhow::Result<()> {
        let trainer = self.trainer()?;
        if self.in_process {
            let opts = react_learner::inprocess::InProcessOptions {
                updates_per_episode: self.updates.unwrap_or(trainer.updates_per_episode()),
                trainer,
                envs: self.envs,
                speeds: self.speeds,
                seed: self.seed,
                episodes: self.episodes,
                max_minutes: self.minutes,
                baseline_ticks: self.baseline_ticks,
                interaction_ticks: self.interaction_ticks,
                out: self.out,
                checkpoint_every: self.checkpoint_every,
                exploration: self.exploration,
                offset_exploration: self.offset_exploration,
                action_noise: self.action_noise,
            };
            react_learner::inprocess::train(&opts).map(|_| ())
        } else if !self.from.is_empty() {
            let opts = react_learner::offline::OfflineOptions {
                trainer,
                runs: self.from,
                updates: self.updates.unwrap_or(1000),
                include_evaluation: self.evaluation,
                out: self.out,
                max_gap_fraction: 0.02,
            };
            react_learner::offline::train(&opts)
        } else {
            Err(anyhow::anyhow!("say --in-process or --from <runs>"))
        }
    }
}

pub fn run() -> ExitCode {
    let cli = Cli::parse();
    let Some(cmd) = cli.cmd else {
        return react_runtime::run_node("learner", cli.node, react_learner::run);
    };
    react_runtime::init_tracing("react-learner");
    let r = match cmd {
        Cmd::Train(args) => args.run(),
        Cmd::Evaluate { policies, baselines, model, speeds, seconds, repeats, seed, threads, out } => {
            let o = react_learner::evaluate::EvaluateOptions {
                policies,
                baselines,
                model,
                speeds,
                seconds,
                repeats,
                seed,
                threads,
            };
            react_learner::evaluate::evaluate(&o).and_then(|e| {
                print!("{}", react_learner::evaluate::markdown(&e));
                react_learner::evaluate::write(&e, &out)
            })
        }
        Cmd::Probe { state, points, batches } => probe(&state, points, batches),
        Cmd::Bench { preset, batch, seq_len, no_naive, no_chunked } => {
            react_learner::trainer::bench(&preset, batch, seq_len, !no_naive, !no_chunked)
        }
    };
    react_runtime::exit_status("react-learner", r)
}

fn probe(state: &std::path::Path, points: usize, batches: usize) -> anyhow::Result<()> {
    let mut trainer = react_learner::trainer::Trainer::load(state)?;
    let p = trainer.probe_symmetric(batches, points)?;
    for point in &p.points {
        println!("{}", serde_json::to_string(point)?);
    }
    let best = p.best().map(|b| b.u_s);
    println!("{}", serde_json::json!({ "critics_best_u_s": best, "policy_u_s": p.policy_u_s, "states": p.states }));
    // A short replay (under 16 episodes) has no curve; the critics' probe above still stands.
    let curve = match trainer.replay_hold_curve() {
        Ok(c) => serde_json::json!({ "replay_hold_curve": c }),
        Err(e) => serde_json::json!({ "replay_hold_curve": null, "why": format!("{e:#}") }),
    };
    println!("{curve}");
    Ok(())
}

/// `LABEL=PATH`.
fn labelled_path(s: &str) -> Result<(String, PathBuf), String> {
    let (label, path) = s.split_once('=').ok_or_else(|| format!("{s:?}: expected LABEL=CHECKPOINT"))?;
    Ok((label.to_string(), PathBuf::from(path)))
}
