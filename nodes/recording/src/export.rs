//! `react export`: a copy of a recording with JSON channels and JSON Schemas, the
//! form Foxglove and other generic MCAP viewers decode.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use react_messages::topics::{decode_untyped_to_json, key_matches, MessageKind};

use crate::channels::Channels;
use crate::reader::{stream_run, Entry, RecordedMessage};
use crate::{ReadError, WriteError, PROFILE};

/// What an export did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ExportReport {
    pub messages: u64,
    /// Messages on keys no `topics` expression matched: left out.
    pub filtered_out: u64,
    /// Messages whose payload did not decode as their topic's type: exported with the
    /// untyped decoding (schemaless), counted here.
    pub untyped: u64,
    pub warnings: Vec<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Read(#[from] ReadError),
    #[error(transparent)]
    Write(#[from] WriteError),
}

/// Writes `output` (one MCAP file) from the recording at `input` (file or run folder): the
/// messages on keys one of `topics` matches (zenoh key expressions; none: every message).
/// Streams: one message is decoded and written at a time, so memory does not grow with the
/// length of the run.
pub fn export_json(input: &Path, output: &Path, topics: &[String]) -> Result<ExportReport, ExportError> {
    let file = File::create(output).map_err(|source| WriteError::Io { path: output.to_path_buf(), cause: source })?;
    let mut out = JsonWriter {
        path: output,
        w: mcap::WriteOptions::new()
            .profile(PROFILE)
            .compression(Some(mcap::Compression::Zstd))
            .create(BufWriter::new(file))
            .map_err(|source| WriteError::Mcap { path: output.to_path_buf(), cause: source })?,
        channels: Channels::default(),
        report: ExportReport::default(),
    };
    let warnings = stream_run(input, |entry| match entry {
        Entry::Metadata(name, metadata) => out.metadata(name, metadata),
        Entry::Message(m) if !topics.is_empty() && !topics.iter().any(|t| key_matches(t, &m.topic)) => {
            out.report.filtered_out += 1;
            Ok(())
        }
        Entry::Message(m) => out.message(&m),
    })?;
    out.w.finish().map_err(|source| WriteError::Mcap { path: output.to_path_buf(), cause: source })?;
    Ok(ExportReport { warnings, ..out.report })
}

/// The export's output file and its schemas and channels so far.
struct JsonWriter<'p> {
    path: &'p Path,
    w: mcap::Writer<BufWriter<File>>,
    channels: Channels,
    report: ExportReport,
}

impl JsonWriter<'_> {
    fn werr(&self, cause: mcap::McapError) -> ExportError {
        WriteError::Mcap { path: self.path.to_path_buf(), cause }.into()
    }

    fn metadata(&mut self, name: String, metadata: BTreeMap<String, String>) -> Result<(), ExportError> {
        self.w.write_metadata(&mcap::records::Metadata { name, metadata }).map_err(|e| self.werr(e))
    }

    fn message(&mut self, m: &RecordedMessage) -> Result<(), ExportError> {
        let kind = MessageKind::of_key(&m.topic).or_else(|| MessageKind::from_name(&m.type_name));
        let typed = kind.and_then(|k| k.decode_to_json(&m.data).ok().map(|j| (k, j)));
        let (value, kind) = match typed {
            Some((k, j)) => (j, Some(k)),
            None => {
                self.report.untyped += 1;
                (decode_untyped_to_json(&m.data).unwrap_or(serde_json::Value::Null), None)
            }
        };
        let channel = self.channels.channel(&mut self.w, &m.topic, kind, "json").map_err(|e| self.werr(e))?;
        let data = serde_json::to_vec(&value).unwrap_or_default();
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: m.sequence,
            log_time: m.log_time,
            publish_time: m.publish_time,
        };
        self.w.write_to_known_channel(&header, &data).map_err(|e| self.werr(e))?;
        self.report.messages += 1;
        Ok(())
    }
}
