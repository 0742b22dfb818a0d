//! `react-rl-info`: prints what libtorch sees (CUDA, cuDNN, threads) as one JSON line.
fn main() {
    println!("{}", serde_json::to_string(&react_rl::device_report()).unwrap_or_default());
}
