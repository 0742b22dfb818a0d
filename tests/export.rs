//! `react export` streams: exporting a run far larger than the memory it may use (128 MB
//! of 1 MB messages, the size of PIV frames) keeps the process's peak memory well below
//! the run's size, and every message is exported.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::process::Command;

use react_recording::{RunWriter, WriterOptions};
use support::*;

const MESSAGES: u64 = 128;
const MESSAGE_BYTES: usize = 1 << 20;

/// Bytes zstd cannot shrink, so the file on disk is as large as the run.
fn noise(seed: u64) -> Vec<u8> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..MESSAGE_BYTES / 8)
        .flat_map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x.to_le_bytes()
        })
        .collect()
}

#[test]
fn a_run_larger_than_the_exports_memory_is_exported_whole() {
    let dir = tempfile::tempdir().unwrap();
    let mut w =
        RunWriter::create(dir.path(), "big", WriterOptions { fsync: false, ..WriterOptions::default() }).unwrap();
    for i in 0..MESSAGES {
        let t = 1_000_000_000 + i * 10_000_000;
        w.write("react/sim0/piv/blob", &noise(i), t, t).unwrap();
    }
    w.finish().unwrap();
    let run = dir.path().join("big");
    let on_disk: u64 = std::fs::read_dir(&run).unwrap().map(|e| e.unwrap().metadata().unwrap().len()).sum();
    assert!(on_disk >= MESSAGES * MESSAGE_BYTES as u64, "the run is {on_disk} bytes on disk");

    let out = dir.path().join("big.json.mcap");
    let st = Command::new(react_bin()).args(["export", "-o"]).arg(&out).arg(&run).output().unwrap();
    let said = String::from_utf8_lossy(&st.stdout);
    assert!(st.status.success(), "{said}{}", String::from_utf8_lossy(&st.stderr));
    assert!(said.contains(&format!("({MESSAGES} messages")), "{said}");
    let peak_mb: u64 = said
        .split("peak memory ")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no peak memory in {said:?}"));
    // Holding the run would need at least its 128 MB (the reader used to hold it twice).
    assert!(peak_mb < 64, "export peaked at {peak_mb} MB for a {} MB run", on_disk >> 20);
}
