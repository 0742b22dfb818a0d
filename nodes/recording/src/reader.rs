//! Reading recordings back: whole files or run folders, truncated files included.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::read::{ChunkFlattener, Options};
use mcap::records::Record;
use react_messages::{decode, Message};

/// One recorded message.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedMessage {
    /// The zenoh key it was published on.
    pub topic: Arc<str>,
    /// Message type (the schema's name; `unknown` when schemaless).
    pub type_name: Arc<str>,
    pub encoding: Arc<str>,
    /// Receive time at the logger, ns since the Unix epoch.
    pub log_time: u64,
    /// The message's own `t_ns`.
    pub publish_time: u64,
    pub sequence: u32,
    /// The payload exactly as it was on the bus.
    pub data: Vec<u8>,
}

impl RecordedMessage {
    pub fn decode<M: Message>(&self) -> Result<M, react_messages::DecodeError> {
        decode(&self.data)
    }
}

/// Everything read from a file or a run.
#[derive(Debug, Clone, Default)]
pub struct Contents {
    pub messages: Vec<RecordedMessage>,
    /// Metadata records in file order: (name, map).
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// Set when a file ended early (a killed writer): what was cut, and where.
    pub warnings: Vec<String>,
    pub files: Vec<PathBuf>,
}

impl Contents {
    /// Messages on `topic`, decoded as `M`; undecodable ones are skipped and counted.
    pub fn typed<M: Message>(&self, topic: &str) -> (Vec<M>, usize) {
        let mut bad = 0;
        let v = self
            .messages
            .iter()
            .filter(|m| &*m.topic == topic)
            .filter_map(|m| match m.decode::<M>() {
                Ok(x) => Some(x),
                Err(_) => {
                    bad += 1;
                    None
                }
            })
            .collect();
        (v, bad)
    }

    /// The last metadata record called `name`.
    pub fn metadata(&self, name: &str) -> Option<&BTreeMap<String, String>> {
        self.metadata.iter().rev().find(|(n, _)| n == name).map(|(_, m)| m)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    // The cause is in the message, so it is not also a `source` (printed twice by `{:#}`).
    #[error("{path}: {cause}")]
    Io { path: PathBuf, cause: std::io::Error },
    #[error("{path} is not an MCAP file (or its header is damaged): {problem}")]
    NotMcap { path: PathBuf, problem: String },
    #[error("{path}: no MCAP segments in this folder")]
    EmptyRun { path: PathBuf },
}

/// Reads every message and metadata record of one file. A file cut short (killed writer,
/// full disk) yields everything before the cut, and a warning; a file that is not MCAP at
/// all is an error.
pub fn read_file(path: &Path) -> Result<Contents, ReadError> {
    let bytes = std::fs::read(path).map_err(|source| ReadError::Io { path: path.to_path_buf(), cause: source })?;
    let mut out = Contents { files: vec![path.to_path_buf()], ..Default::default() };
    read_into(path, &bytes, &mut out)?;
    Ok(out)
}

/// The segments of a run folder in order (or the file itself).
pub fn segments(path: &Path) -> Result<Vec<PathBuf>, ReadError> {
    if path.is_file() {
        return Ok(vec![path.to_path_buf()]);
    }
    let rd = std::fs::read_dir(path).map_err(|source| ReadError::Io { path: path.to_path_buf(), cause: source })?;
    let mut files: Vec<PathBuf> =
        rd.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.extension().is_some_and(|x| x == "mcap")).collect();
    files.sort();
    if files.is_empty() {
        return Err(ReadError::EmptyRun { path: path.to_path_buf() });
    }
    Ok(files)
}

/// Reads a run folder (all segments, in order) or a single file.
pub fn read_run(path: &Path) -> Result<Contents, ReadError> {
    let mut out = Contents::default();
    for f in segments(path)? {
        let bytes = std::fs::read(&f).map_err(|source| ReadError::Io { path: f.clone(), cause: source })?;
        read_into(&f, &bytes, &mut out)?;
        out.files.push(f);
    }
    Ok(out)
}

fn read_into(path: &Path, bytes: &[u8], out: &mut Contents) -> Result<(), ReadError> {
    const MAGIC: &[u8] = b"\x89MCAP0\r\n";
    if !bytes.starts_with(MAGIC) {
        return Err(ReadError::NotMcap { path: path.to_path_buf(), problem: "no MCAP magic at the start".into() });
    }
    let reader = ChunkFlattener::new_with_options(bytes, Options::IgnoreEndMagic.into())
        .map_err(|e| ReadError::NotMcap { path: path.to_path_buf(), problem: e.to_string() })?;
    let mut schemas: HashMap<u16, Arc<str>> = HashMap::new();
    // channel id → (topic, type name, encoding)
    type ChannelInfo = (Arc<str>, Arc<str>, Arc<str>);
    let mut channels: HashMap<u16, ChannelInfo> = HashMap::new();
    let unknown: Arc<str> = Arc::from("unknown");
    let before = out.messages.len();
    for record in reader {
        match record {
            Ok(Record::Schema { header, .. }) => {
                schemas.insert(header.id, Arc::from(header.name.as_str()));
            }
            Ok(Record::Channel(c)) => {
                let ty = schemas.get(&c.schema_id).cloned().unwrap_or_else(|| unknown.clone());
                channels.insert(c.id, (Arc::from(c.topic.as_str()), ty, Arc::from(c.message_encoding.as_str())));
            }
            Ok(Record::Message { header, data }) => match channels.get(&header.channel_id) {
                Some((topic, ty, enc)) => out.messages.push(RecordedMessage {
                    topic: topic.clone(),
                    type_name: ty.clone(),
                    encoding: enc.clone(),
                    log_time: header.log_time,
                    publish_time: header.publish_time,
                    sequence: header.sequence,
                    data: data.into_owned(),
                }),
                None => out.warnings.push(format!(
                    "{}: message on undeclared channel {} skipped",
                    path.display(),
                    header.channel_id
                )),
            },
            Ok(Record::Metadata(m)) => out.metadata.push((m.name, m.metadata)),
            Ok(_) => {}
            Err(e) => {
                let last = out.messages.last().filter(|_| out.messages.len() > before).map(|m| m.log_time);
                out.warnings.push(format!(
                    "{}: file ends early ({e}); kept {} messages up to log time {}",
                    path.display(),
                    out.messages.len() - before,
                    last.map(|t| t.to_string()).unwrap_or_else(|| "-".into())
                ));
                break;
            }
        }
    }
    Ok(())
}
