//! A tch-linked binary runs with no environment at all (no LD_LIBRARY_PATH, no venv):
//! the RUNPATH from build.rs finds libtorch.
#![allow(clippy::unwrap_used, clippy::expect_used)]

#[test]
fn tch_binary_runs_without_environment_variables() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_react-rl-info")).env_clear().output().expect("spawn");
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON line");
    assert!(v["cuda_available"].is_boolean(), "{v}");
    assert!(v["threads"].as_i64().unwrap_or(0) >= 1, "{v}");
}
