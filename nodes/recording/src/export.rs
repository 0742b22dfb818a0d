//! `react export`: a copy of a recording with JSON channels and JSON Schemas, the
//! form Foxglove and other generic MCAP viewers decode.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use react_messages::topics::{decode_untyped_to_json, key_matches, MessageKind};

use crate::reader::read_run;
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
pub fn export_json(input: &Path, output: &Path, topics: &[String]) -> Result<ExportReport, ExportError> {
    let contents = read_run(input)?;
    let file = File::create(output).map_err(|source| WriteError::Io { path: output.to_path_buf(), cause: source })?;
    let werr = |source| WriteError::Mcap { path: output.to_path_buf(), cause: source };
    let mut w = mcap::WriteOptions::new()
        .profile(PROFILE)
        .compression(Some(mcap::Compression::Zstd))
        .create(BufWriter::new(file))
        .map_err(werr)?;
    let mut report = ExportReport { warnings: contents.warnings.clone(), ..Default::default() };
    for (name, map) in &contents.metadata {
        w.write_metadata(&mcap::records::Metadata { name: name.clone(), metadata: map.clone() }).map_err(werr)?;
    }
    let mut schemas: HashMap<&'static str, u16> = HashMap::new();
    let mut channels: HashMap<(String, bool), u16> = HashMap::new();
    for m in &contents.messages {
        if !topics.is_empty() && !topics.iter().any(|t| key_matches(t, &m.topic)) {
            report.filtered_out += 1;
            continue;
        }
        let kind = MessageKind::of_key(&m.topic).or_else(|| MessageKind::from_name(&m.type_name));
        let typed = kind.and_then(|k| k.decode_to_json(&m.data).ok().map(|j| (k, j)));
        let (value, kind) = match typed {
            Some((k, j)) => (j, Some(k)),
            None => {
                report.untyped += 1;
                (decode_untyped_to_json(&m.data).unwrap_or(serde_json::Value::Null), None)
            }
        };
        let channel = match channels.get(&(m.topic.to_string(), kind.is_some())) {
            Some(c) => *c,
            None => {
                let schema_id = match kind {
                    Some(k) => match schemas.get(k.name()) {
                        Some(s) => *s,
                        None => {
                            let data = serde_json::to_vec(&k.json_schema()).unwrap_or_default();
                            let s = w.add_schema(k.name(), "jsonschema", &data).map_err(werr)?;
                            schemas.insert(k.name(), s);
                            s
                        }
                    },
                    None => 0,
                };
                let c = w.add_channel(schema_id, &m.topic, "json", &BTreeMap::new()).map_err(werr)?;
                channels.insert((m.topic.to_string(), kind.is_some()), c);
                c
            }
        };
        let data = serde_json::to_vec(&value).unwrap_or_default();
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: m.sequence,
            log_time: m.log_time,
            publish_time: m.publish_time,
        };
        w.write_to_known_channel(&header, &data).map_err(werr)?;
        report.messages += 1;
    }
    w.finish().map_err(werr)?;
    Ok(report)
}
