//! Writing a run: segments, channels, metadata, flushing, rotation.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::channels::Channels;
use crate::{MSGPACK, PROFILE};

/// Chunk compression.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Compression {
    Zstd,
    Lz4,
    None,
}

/// How a run is written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WriterOptions {
    pub compression: Compression,
    /// Start a new segment after this many bytes (0: never).
    pub rotate_bytes: u64,
    /// Start a new segment after this many seconds (0: never).
    pub rotate_seconds: u64,
    /// Largest chunk before it is closed regardless of flushing, bytes.
    pub chunk_bytes: u64,
    /// `fsync` the segment at every flush, so that a power cut (not only a killed
    /// process) loses at most one flush interval. Its cost: `react-logger bench`.
    pub fsync: bool,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self {
            compression: Compression::Zstd,
            rotate_bytes: 1 << 30,
            rotate_seconds: 0,
            chunk_bytes: 1 << 20,
            fsync: true,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    // Causes are in the messages, so they are not also a `source` (printed twice by `{:#}`).
    #[error("{path}: {cause}")]
    Io { path: PathBuf, cause: std::io::Error },
    #[error("{path}: mcap: {detail}", detail = with_causes(.cause))]
    Mcap { path: PathBuf, cause: mcap::McapError },
    #[error("{folder}: the recording has no open segment (an earlier rotation or write failed)")]
    NoSegment { folder: PathBuf },
}

/// An error with its chain of causes ("I/O error ...: No space left on device"): mcap's
/// own message alone does not say what the disk said.
fn with_causes(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        text.push_str(": ");
        text.push_str(&c.to_string());
        cause = c.source();
    }
    text
}

/// A file that counts what was written through it (for size-based rotation; the mcap
/// writer owns its sink, so the count is shared).
struct Counting {
    file: BufWriter<File>,
    written: Arc<AtomicU64>,
}

impl Write for Counting {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.file.write(buf)?;
        self.written.fetch_add(n as u64, Ordering::Relaxed);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

impl Seek for Counting {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.file.seek(pos)
    }
}

struct Segment {
    path: PathBuf,
    writer: mcap::Writer<Counting>,
    channels: Channels,
    opened: Instant,
    written: Arc<AtomicU64>,
    /// The same open file, for fsync (the mcap writer owns the buffered one).
    sync: File,
}

/// Writes one run as `<dir>/<run>/<run>-000.mcap`, `-001`, ...
pub struct RunWriter {
    folder: PathBuf,
    run: String,
    options: WriterOptions,
    segment: Option<Segment>,
    index: u32,
    sequence: u32,
    /// Written into every segment, so each is self-describing.
    run_metadata: Vec<(String, BTreeMap<String, String>)>,
    closed: Vec<PathBuf>,
    closed_bytes: u64,
    messages: u64,
}

impl std::fmt::Debug for RunWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunWriter").field("folder", &self.folder).field("index", &self.index).finish()
    }
}

impl RunWriter {
    /// Creates `<dir>/<run>/` and its next segment. A folder that already holds segments of
    /// this run (a restarted logger) is continued after the last one, never overwritten.
    pub fn create(dir: &Path, run: &str, options: WriterOptions) -> Result<Self, WriteError> {
        let folder = dir.join(run);
        std::fs::create_dir_all(&folder).map_err(|source| WriteError::Io { path: folder.clone(), cause: source })?;
        let index = next_segment_index(&folder, run)
            .map_err(|source| WriteError::Io { path: folder.clone(), cause: source })?;
        let mut w = Self {
            folder,
            run: run.to_string(),
            options,
            segment: None,
            index,
            sequence: 0,
            run_metadata: Vec::new(),
            closed: Vec::new(),
            closed_bytes: 0,
            messages: 0,
        };
        w.open_segment()?;
        Ok(w)
    }

    pub fn folder(&self) -> &Path {
        &self.folder
    }

    /// The segment being written.
    pub fn current_path(&self) -> Option<&Path> {
        self.segment.as_ref().map(|s| s.path.as_path())
    }

    pub fn messages(&self) -> u64 {
        self.messages
    }

    /// Bytes written to disk in this run so far (closed chunks and records).
    pub fn bytes(&self) -> u64 {
        self.closed_bytes + self.segment.as_ref().map_or(0, |s| s.written.load(Ordering::Relaxed))
    }

    fn open_segment(&mut self) -> Result<(), WriteError> {
        let path = self.folder.join(format!("{}-{:03}.mcap", self.run, self.index));
        let io = |source| WriteError::Io { path: path.clone(), cause: source };
        // create_new: an existing segment is an error, never truncated.
        let file = File::options().write(true).create_new(true).open(&path).map_err(io)?;
        let sync = file.try_clone().map_err(io)?;
        let written = Arc::new(AtomicU64::new(0));
        let compression = match self.options.compression {
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::None => None,
        };
        let writer = mcap::WriteOptions::new()
            .profile(PROFILE)
            .library(concat!("react-rs ", env!("CARGO_PKG_VERSION")))
            .compression(compression)
            .chunk_size(Some(self.options.chunk_bytes.max(4096)))
            .create(Counting { file: BufWriter::new(file), written: written.clone() })
            .map_err(|source| WriteError::Mcap { path: path.clone(), cause: source })?;
        self.segment =
            Some(Segment { path, writer, channels: Channels::default(), opened: Instant::now(), written, sync });
        for (name, map) in self.run_metadata.clone() {
            self.write_metadata_record(&name, &map)?;
        }
        // The header reaches the file now: a kill before the first flush leaves a
        // readable (if empty) segment, not an unreadable run.
        self.flush()
    }

    fn mcap_err(&self, source: mcap::McapError) -> WriteError {
        WriteError::Mcap { path: self.current_path().map(Path::to_path_buf).unwrap_or_default(), cause: source }
    }

    /// Metadata repeated at the start of every segment (run, manifest, rig).
    pub fn run_metadata(&mut self, name: &str, map: BTreeMap<String, String>) -> Result<(), WriteError> {
        self.run_metadata.push((name.to_string(), map.clone()));
        self.write_metadata_record(name, &map)
    }

    /// Metadata of an event (a policy version, a configuration change): this segment only.
    pub fn metadata(&mut self, name: &str, map: BTreeMap<String, String>) -> Result<(), WriteError> {
        self.write_metadata_record(name, &map)
    }

    fn write_metadata_record(&mut self, name: &str, map: &BTreeMap<String, String>) -> Result<(), WriteError> {
        let Some(seg) = self.segment.as_mut() else {
            return Err(WriteError::NoSegment { folder: self.folder.clone() });
        };
        let m = mcap::records::Metadata { name: name.to_string(), metadata: map.clone() };
        let r = seg.writer.write_metadata(&m);
        r.map_err(|e| self.mcap_err(e))
    }

    /// Records one bus payload as received.
    pub fn write(&mut self, key: &str, payload: &[u8], log_time: u64, publish_time: u64) -> Result<(), WriteError> {
        self.maybe_rotate()?;
        let Some(seg) = self.segment.as_mut() else {
            return Err(WriteError::NoSegment { folder: self.folder.clone() });
        };
        // An unknown key is recorded schemaless, still msgpack.
        let channel = seg
            .channels
            .for_key(&mut seg.writer, key, MSGPACK)
            .map_err(|e| WriteError::Mcap { path: seg.path.clone(), cause: e })?;
        self.sequence = self.sequence.wrapping_add(1);
        let header =
            mcap::records::MessageHeader { channel_id: channel, sequence: self.sequence, log_time, publish_time };
        seg.writer
            .write_to_known_channel(&header, payload)
            .map_err(|e| WriteError::Mcap { path: seg.path.clone(), cause: e })?;
        self.messages += 1;
        Ok(())
    }

    /// Closes the open chunk and hands everything to the OS: after this, a killed process
    /// leaves all of it readable.
    pub fn flush(&mut self) -> Result<(), WriteError> {
        let fsync = self.options.fsync;
        let Some(seg) = self.segment.as_mut() else {
            return Err(WriteError::NoSegment { folder: self.folder.clone() });
        };
        seg.writer.flush().map_err(|e| WriteError::Mcap { path: seg.path.clone(), cause: e })?;
        if fsync {
            seg.sync.sync_data().map_err(|source| WriteError::Io { path: seg.path.clone(), cause: source })?;
        }
        Ok(())
    }

    fn maybe_rotate(&mut self) -> Result<(), WriteError> {
        let Some(seg) = self.segment.as_mut() else { return Ok(()) };
        let by_size = self.options.rotate_bytes > 0 && seg.written.load(Ordering::Relaxed) >= self.options.rotate_bytes;
        let by_time = self.options.rotate_seconds > 0 && seg.opened.elapsed().as_secs() >= self.options.rotate_seconds;
        if by_size || by_time {
            self.finish_segment()?;
            self.index += 1;
            self.open_segment()?;
        }
        Ok(())
    }

    fn finish_segment(&mut self) -> Result<(), WriteError> {
        if let Some(mut seg) = self.segment.take() {
            seg.writer.finish().map_err(|e| WriteError::Mcap { path: seg.path.clone(), cause: e })?;
            let mut inner = seg.writer.into_inner();
            let io = |source| WriteError::Io { path: seg.path.clone(), cause: source };
            inner.file.flush().map_err(io)?;
            // A closed segment is on disk whatever `fsync` says: rotation and stop are rare.
            seg.sync.sync_all().map_err(io)?;
            self.closed_bytes += seg.written.load(Ordering::Relaxed);
            self.closed.push(seg.path);
        }
        Ok(())
    }

    /// Writes the summary and closes the run. Returns every segment written.
    pub fn finish(mut self) -> Result<Vec<PathBuf>, WriteError> {
        self.finish_segment()?;
        Ok(std::mem::take(&mut self.closed))
    }
}

/// One past the highest `<run>-NNN.mcap` index in `folder` (0 when there is none).
fn next_segment_index(folder: &Path, run: &str) -> std::io::Result<u32> {
    let prefix = format!("{run}-");
    let mut next = 0;
    for entry in std::fs::read_dir(folder)? {
        let name = entry?.file_name();
        let Some(name) = name.to_str() else { continue };
        let index =
            name.strip_prefix(&prefix).and_then(|r| r.strip_suffix(".mcap")).and_then(|n| n.parse::<u32>().ok());
        if let Some(i) = index {
            next = next.max(i + 1);
        }
    }
    Ok(next)
}
