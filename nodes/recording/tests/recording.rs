//! Recordings written, rotated, cut short, corrupted, read back and exported.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;

use react_messages::*;
use react_recording::*;

fn frame(seq: u64) -> SensorFrame {
    let mut f = SensorFrame::zeroed(seq, 1_000 + seq, 15.0, 1.225, 1.5e-5);
    for (k, p) in f.pressure_pa.iter_mut().enumerate() {
        *p = -30.0 - (seq % 17) as f32 - k as f32 * 0.01;
    }
    f
}

fn cmd(seq: u64) -> FlapCommand {
    FlapCommand {
        seq,
        t_ns: 2_000 + seq,
        action: [0.1, -0.1],
        controller: "p".into(),
        policy_version: 0,
        compute_us: 1.0,
    }
}

/// Writes `n` ticks of sensors + cmd; flushes every `flush_every` ticks.
fn write_run(dir: &std::path::Path, n: u64, flush_every: u64, options: WriterOptions) -> RunWriter {
    let mut w = RunWriter::create(dir, "run1", options).unwrap();
    let mut meta = BTreeMap::new();
    meta.insert("seed".to_string(), "7".to_string());
    w.run_metadata("rig", meta).unwrap();
    for seq in 1..=n {
        w.write("react/sim0/sensors", &encode(&frame(seq)).unwrap(), 10_000 + seq * 10, 1_000 + seq).unwrap();
        w.write("react/sim0/cmd", &encode(&cmd(seq)).unwrap(), 10_000 + seq * 10 + 1, 2_000 + seq).unwrap();
        if seq % flush_every == 0 {
            w.flush().unwrap();
        }
    }
    w
}

#[test]
fn a_run_reads_back_complete_in_order_with_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let w = write_run(dir.path(), 2000, 100, WriterOptions::default());
    let files = w.finish().unwrap();
    assert_eq!(files.len(), 1);
    let c = read_run(&dir.path().join("run1")).unwrap();
    assert!(c.warnings.is_empty(), "{:?}", c.warnings);
    assert_eq!(c.messages.len(), 4000);
    let (frames, bad) = c.typed::<SensorFrame>("react/sim0/sensors");
    assert_eq!(bad, 0);
    assert_eq!(frames, (1..=2000).map(frame).collect::<Vec<_>>(), "bytes exactly as published, in order");
    let m = c.messages.iter().find(|m| &*m.topic == "react/sim0/cmd").unwrap();
    assert_eq!((&*m.type_name, &*m.encoding, m.publish_time), ("FlapCommand", "msgpack", 2_001));
    assert_eq!(c.metadata("rig").unwrap()["seed"], "7");
    let info = RunInfo::of(&c);
    assert_eq!(info.topics.len(), 2);
    assert_eq!(info.topics[1].count, 2000);
    assert!(info.to_string().contains("react/sim0/sensors"));
}

#[test]
fn rotation_splits_a_run_into_self_describing_segments() {
    let dir = tempfile::tempdir().unwrap();
    let opts = WriterOptions { rotate_bytes: 64 * 1024, chunk_bytes: 16 * 1024, ..Default::default() };
    let w = write_run(dir.path(), 3000, 50, opts);
    let files = w.finish().unwrap();
    assert!(files.len() >= 3, "{} segments", files.len());
    for f in &files {
        let c = read_file(f).unwrap();
        assert!(c.warnings.is_empty());
        assert_eq!(c.metadata("rig").unwrap()["seed"], "7", "{} has the run metadata", f.display());
    }
    let all = read_run(&dir.path().join("run1")).unwrap();
    assert_eq!(all.messages.len(), 6000);
    let seqs: Vec<u64> = all.typed::<SensorFrame>("react/sim0/sensors").0.iter().map(|f| f.seq).collect();
    assert_eq!(seqs, (1..=3000).collect::<Vec<_>>());
}

#[test]
fn a_file_cut_short_keeps_everything_flushed_and_says_so() {
    let dir = tempfile::tempdir().unwrap();
    // Flushed every 100 ticks; never finished (a killed logger).
    let w = write_run(dir.path(), 1050, 100, WriterOptions::default());
    let path = w.current_path().unwrap().to_path_buf();
    let bytes = std::fs::read(&path).unwrap();
    std::mem::forget(w); // no summary, no footer: as after SIGKILL
    let c = read_file(&path).unwrap();
    let (frames, _) = c.typed::<SensorFrame>("react/sim0/sensors");
    assert!(frames.len() >= 1000, "everything up to the last flush: {}", frames.len());
    assert_eq!(frames.iter().map(|f| f.seq).collect::<Vec<_>>(), (1..=frames.len() as u64).collect::<Vec<_>>());
    // Cut in the middle of a chunk: the chunks before it survive, with a warning.
    for cut in [bytes.len() - 1, bytes.len() * 2 / 3, bytes.len() / 3] {
        let p = dir.path().join(format!("cut-{cut}.mcap"));
        std::fs::write(&p, &bytes[..cut]).unwrap();
        let c = read_file(&p).unwrap();
        assert!(!c.warnings.is_empty() || cut == bytes.len() - 1, "cut at {cut}: a warning");
        let (frames, bad) = c.typed::<SensorFrame>("react/sim0/sensors");
        assert_eq!(bad, 0);
        assert!(frames.iter().enumerate().all(|(i, f)| f.seq == i as u64 + 1));
    }
}

#[test]
fn garbage_is_a_clear_error_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("garbage.mcap");
    std::fs::write(&p, (0..5000u32).map(|i| (i * 7919 % 251) as u8).collect::<Vec<_>>()).unwrap();
    let e = read_file(&p).unwrap_err().to_string();
    assert!(e.contains("not an MCAP file") && e.contains("garbage.mcap"), "{e}");
    std::fs::write(&p, b"").unwrap();
    assert!(read_file(&p).is_err());
    // A valid start followed by garbage: what is readable is kept, then a warning.
    let w = write_run(dir.path(), 200, 50, WriterOptions::default());
    let path = w.current_path().unwrap().to_path_buf();
    std::mem::forget(w);
    let mut bytes = std::fs::read(&path).unwrap();
    let n = bytes.len();
    for b in &mut bytes[n / 2..] {
        *b = b.wrapping_mul(31).wrapping_add(7);
    }
    std::fs::write(&p, &bytes).unwrap();
    let c = read_file(&p).unwrap();
    assert!(!c.warnings.is_empty(), "the damage is reported");
    let e = read_run(dir.path().join("nothing").as_path()).unwrap_err();
    // The cause is in the message once, and not repeated as a source (anyhow's `{:#}`
    // would print it twice).
    assert!(e.to_string().contains("No such file") && std::error::Error::source(&e).is_none(), "{e}");
}

#[test]
fn the_json_export_has_json_channels_with_json_schemas() {
    let dir = tempfile::tempdir().unwrap();
    write_run(dir.path(), 100, 10, WriterOptions::default()).finish().unwrap();
    let out = dir.path().join("run1.json.mcap");
    let report = export_json(&dir.path().join("run1"), &out, &[]).unwrap();
    assert_eq!((report.messages, report.untyped, report.filtered_out), (200, 0, 0));
    let bytes = std::fs::read(&out).unwrap();
    let mut schemas = 0;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        assert_eq!(m.channel.message_encoding, "json");
        let schema = m.channel.schema.as_ref().unwrap();
        assert_eq!(schema.encoding, "jsonschema");
        let s: serde_json::Value = serde_json::from_slice(&schema.data).unwrap();
        let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        // Every required field of the schema is in the message.
        for r in s["required"].as_array().unwrap() {
            assert!(v.get(r.as_str().unwrap()).is_some(), "{} lacks {r}", schema.name);
        }
        schemas += 1;
    }
    assert_eq!(schemas, 200);
    let c = read_file(&out).unwrap();
    assert_eq!(c.metadata("rig").unwrap()["seed"], "7", "metadata carried over");
}

#[test]
fn the_json_export_keeps_only_the_keys_its_topics_match() {
    let dir = tempfile::tempdir().unwrap();
    write_run(dir.path(), 100, 10, WriterOptions::default()).finish().unwrap();
    let out = dir.path().join("sensors.json.mcap");
    let report = export_json(&dir.path().join("run1"), &out, &["react/*/sensors".to_string()]).unwrap();
    assert_eq!((report.messages, report.filtered_out), (100, 100));
    let c = read_file(&out).unwrap();
    assert!(c.messages.iter().all(|m| &*m.topic == "react/sim0/sensors") && c.messages.len() == 100);
}

#[test]
fn a_restarted_writer_continues_the_run_after_its_segments_and_never_overwrites_one() {
    let dir = tempfile::tempdir().unwrap();
    let first = write_run(dir.path(), 100, 10, WriterOptions::default()).finish().unwrap();
    let before = std::fs::read(&first[0]).unwrap();
    // A restarted logger with the same run name.
    let second = write_run(dir.path(), 50, 10, WriterOptions::default()).finish().unwrap();
    assert_eq!(second, vec![dir.path().join("run1/run1-001.mcap")]);
    assert_eq!(std::fs::read(&first[0]).unwrap(), before, "the first segment is untouched");
    let all = read_run(&dir.path().join("run1")).unwrap();
    assert_eq!(all.messages.len(), 300, "both lives of the run");
}

#[test]
fn a_new_segment_is_readable_before_its_first_flush() {
    let dir = tempfile::tempdir().unwrap();
    // No metadata either (writing a record would seek, which flushes the buffer).
    let w = RunWriter::create(dir.path(), "run2", WriterOptions::default()).unwrap();
    let path = w.current_path().unwrap().to_path_buf();
    std::mem::forget(w); // killed before any flush
    let c = read_file(&path).unwrap();
    assert!(c.messages.is_empty());
}

#[test]
fn a_failed_rotation_is_an_error_and_every_later_write_too() {
    let dir = tempfile::tempdir().unwrap();
    let opts = WriterOptions { rotate_bytes: 16 * 1024, chunk_bytes: 4096, ..Default::default() };
    let mut w = RunWriter::create(dir.path(), "run3", opts).unwrap();
    // The next segment's name is taken: rotating must fail, not truncate it.
    let taken = dir.path().join("run3/run3-001.mcap");
    std::fs::write(&taken, b"precious").unwrap();
    let mut failed_at = None;
    for seq in 1..=5000u64 {
        let r = w.write("react/sim0/sensors", &encode(&frame(seq)).unwrap(), seq, seq).and_then(|_| w.flush());
        if let Err(e) = r {
            assert!(e.to_string().contains("run3-001.mcap"), "{e}");
            failed_at = Some(seq);
            break;
        }
    }
    let failed_at = failed_at.expect("the rotation came and failed");
    let e = w.write("react/sim0/sensors", &encode(&frame(failed_at + 1)).unwrap(), 0, 0).unwrap_err();
    assert!(e.to_string().contains("no open segment"), "{e}");
    assert_eq!(std::fs::read(&taken).unwrap(), b"precious");
    // Everything before the failed rotation is in the closed first segment.
    let c = read_file(&dir.path().join("run3/run3-000.mcap")).unwrap();
    assert_eq!(c.typed::<SensorFrame>("react/sim0/sensors").0.len() as u64, failed_at - 1);
}
