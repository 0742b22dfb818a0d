//! `react-learner`: the node (default), in-process and offline training, the benchmark.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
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

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Train without the bus: in-process simulators (--in-process) or recordings (--from).
    Train {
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
        /// Feed the actor raw Cp, as the lab did (no running observation normaliser).
        #[arg(long)]
        no_obs_norm: bool,
        /// In-process: how the behaviour noise is correlated in time: white (SAC's
        /// independent draws, the lab's), pink (power ∝ 1/f) or red:<ticks> (AR(1)).
        #[arg(long, default_value = "white", value_parser = |s: &str| s.parse::<react_rl::Exploration>())]
        exploration: react_rl::Exploration,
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

fn main() -> ExitCode {
    let cli = Cli::parse();
    let Some(cmd) = cli.cmd else {
        return react_runtime::run_node("learner", cli.node, react_learner::run);
    };
    react_runtime::init_tracing("react-learner");
    let r = match cmd {
        Cmd::Train {
            in_process,
            from,
            preset,
            critic,
            envs,
            speeds,
            seed,
            episodes,
            minutes,
            baseline_ticks,
            interaction_ticks,
            updates,
            evaluation,
            out,
            checkpoint_every,
            target_entropy,
            alpha,
            no_obs_norm,
            exploration,
        } => TrainerConfig::preset(&preset, &critic, seed)
            .and_then(|t| t.with_temperature(target_entropy, alpha))
            .and_then(|t| t.with_obs_norm(!no_obs_norm))
            .and_then(|trainer| {
                if in_process {
                    let opts = react_learner::inprocess::InProcessOptions {
                        updates_per_episode: updates.unwrap_or(trainer.updates_per_episode()),
                        trainer,
                        envs,
                        speeds,
                        seed,
                        episodes,
                        max_minutes: minutes,
                        baseline_ticks,
                        interaction_ticks,
                        out,
                        checkpoint_every,
                        exploration,
                    };
                    react_learner::inprocess::train(&opts).map(|_| ())
                } else if !from.is_empty() {
                    let opts = react_learner::offline::OfflineOptions {
                        trainer,
                        runs: from,
                        updates: updates.unwrap_or(1000),
                        include_evaluation: evaluation,
                        out,
                        max_gap_fraction: 0.02,
                    };
                    react_learner::offline::train(&opts)
                } else {
                    Err(anyhow::anyhow!("say --in-process or --from <runs>"))
                }
            }),
        Cmd::Bench { preset, batch, seq_len, no_naive, no_chunked } => {
            react_learner::trainer::bench(&preset, batch, seq_len, !no_naive, !no_chunked)
        }
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("react-learner: {e:#}");
            ExitCode::from(1)
        }
    }
}
