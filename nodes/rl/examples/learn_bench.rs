//! Prints the learning benchmark's records as JSON lines:
//! `cargo run --release -p react-rl --example learn_bench -- [paper|small] [batch] [seq_len] [threads]`.
//! The learner node's `bench` command calls the same [`react_rl::bench::run`].
use react_rl::bench::{run, BenchConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut cfg = BenchConfig::preset(args.first().map(String::as_str).unwrap_or("small"))?;
    if let Some(b) = args.get(1) {
        cfg.batch = b.parse()?;
    }
    if let Some(l) = args.get(2) {
        cfg.seq_len = l.parse()?;
    }
    if let Some(c) = args.get(4) {
        cfg.chunk = c.parse()?;
    }
    if std::env::var("NO_NAIVE").is_ok() {
        cfg.naive = false;
    }
    if let Some(t) = args.get(3) {
        tch::set_num_threads(t.parse()?);
    }
    for r in run(&cfg, react_rl::default_device())? {
        println!("{}", serde_json::to_string(&r)?);
    }
    Ok(())
}
