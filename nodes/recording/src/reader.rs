//! Reading recordings back: whole files or run folders, truncated files included.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use std::io::Read;

use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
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

/// One entry of a recording, in file order.
#[derive(Debug, Clone, PartialEq)]
pub enum Entry {
    Message(RecordedMessage),
    Metadata(String, BTreeMap<String, String>),
}

/// Reads every message and metadata record of one file. A file cut short (killed writer,
/// full disk) yields everything before the cut, and a warning; a file that is not MCAP at
/// all is an error.
pub fn read_file(path: &Path) -> Result<Contents, ReadError> {
    let mut out = Contents::default();
    out.warnings = stream_files(std::slice::from_ref(&path.to_path_buf()), |e| collect(&mut out, e))?;
    out.files.push(path.to_path_buf());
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
    let files = segments(path)?;
    let mut out = Contents::default();
    out.warnings = stream_files(&files, |e| collect(&mut out, e))?;
    out.files = files;
    Ok(out)
}

fn collect(out: &mut Contents, entry: Entry) -> Result<(), ReadError> {
    match entry {
        Entry::Message(m) => out.messages.push(m),
        Entry::Metadata(name, map) => out.metadata.push((name, map)),
    }
    Ok(())
}

/// Visits every message and metadata record of a run folder (segments in order) or a
/// file, in file order, reading each file in pieces: one record or chunk is in memory at
/// a time, however long the run. Returns the warnings (a file cut short, a message on an
/// undeclared channel); `visit`'s first error stops the reading and is returned.
pub fn stream_run<E: From<ReadError>>(
    path: &Path,
    visit: impl FnMut(Entry) -> Result<(), E>,
) -> Result<Vec<String>, E> {
    stream_files(&segments(path)?, visit)
}

fn stream_files<E: From<ReadError>>(
    files: &[PathBuf],
    mut visit: impl FnMut(Entry) -> Result<(), E>,
) -> Result<Vec<String>, E> {
    let mut warnings = Vec::new();
    for f in files {
        stream_file(f, &mut visit, &mut warnings)?;
    }
    Ok(warnings)
}

fn stream_file<E: From<ReadError>>(
    path: &Path,
    visit: &mut impl FnMut(Entry) -> Result<(), E>,
    warnings: &mut Vec<String>,
) -> Result<(), E> {
    let io = |cause| ReadError::Io { path: path.to_path_buf(), cause };
    let mut file = std::fs::File::open(path).map_err(io)?;
    check_magic(path, &mut file)?;
    let options = LinearReaderOptions::default().with_skip_start_magic(true);
    let mut reader = LinearReader::new_with_options(options);
    let mut decoder = FileDecoder::new(path);
    while let Some(event) = reader.next_event() {
        let record = match event {
            Ok(LinearReadEvent::ReadRequest(need)) => {
                let n = file.read(reader.insert(need)).map_err(io)?;
                reader.notify_read(n);
                continue;
            }
            Ok(LinearReadEvent::Record { opcode, data }) => mcap::parse_record(opcode, data),
            Err(e) => Err(e),
        };
        match record {
            Ok(r) => {
                if let Some(entry) = decoder.entry(r, warnings) {
                    visit(entry)?;
                }
            }
            Err(e) => {
                warnings.push(decoder.cut_short(&e));
                break;
            }
        }
    }
    Ok(())
}

/// A file that does not start with the MCAP magic is not a recording (a file with only the
/// magic, from a writer killed at once, is one cut short).
fn check_magic(path: &Path, file: &mut std::fs::File) -> Result<(), ReadError> {
    const MAGIC: &[u8] = b"\x89MCAP0\r\n";
    let mut head = Vec::with_capacity(MAGIC.len());
    file.take(MAGIC.len() as u64)
        .read_to_end(&mut head)
        .map_err(|cause| ReadError::Io { path: path.to_path_buf(), cause })?;
    if head != MAGIC {
        return Err(ReadError::NotMcap { path: path.to_path_buf(), problem: "no MCAP magic at the start".into() });
    }
    Ok(())
}

/// channel id → (topic, type name, encoding)
type ChannelInfo = (Arc<str>, Arc<str>, Arc<str>);

/// Turns one file's records into entries, keeping its schemas and channels as they come.
struct FileDecoder<'p> {
    path: &'p Path,
    schemas: HashMap<u16, Arc<str>>,
    channels: HashMap<u16, ChannelInfo>,
    unknown: Arc<str>,
    messages: u64,
    last_log_time: Option<u64>,
}

impl<'p> FileDecoder<'p> {
    fn new(path: &'p Path) -> Self {
        let unknown = Arc::from("unknown");
        Self { path, schemas: HashMap::new(), channels: HashMap::new(), unknown, messages: 0, last_log_time: None }
    }

    fn entry(&mut self, record: Record<'_>, warnings: &mut Vec<String>) -> Option<Entry> {
        match record {
            Record::Schema { header, .. } => {
                self.schemas.insert(header.id, Arc::from(header.name.as_str()));
            }
            Record::Channel(c) => {
                let ty = self.schemas.get(&c.schema_id).cloned().unwrap_or_else(|| self.unknown.clone());
                self.channels.insert(c.id, (Arc::from(c.topic.as_str()), ty, Arc::from(c.message_encoding.as_str())));
            }
            Record::Message { header, data } => match self.channels.get(&header.channel_id) {
                Some((topic, ty, enc)) => {
                    self.messages += 1;
                    self.last_log_time = Some(header.log_time);
                    return Some(Entry::Message(RecordedMessage {
                        topic: topic.clone(),
                        type_name: ty.clone(),
                        encoding: enc.clone(),
                        log_time: header.log_time,
                        publish_time: header.publish_time,
                        sequence: header.sequence,
                        data: data.into_owned(),
                    }));
                }
                None => warnings.push(format!(
                    "{}: message on undeclared channel {} skipped",
                    self.path.display(),
                    header.channel_id
                )),
            },
            Record::Metadata(m) => return Some(Entry::Metadata(m.name, m.metadata)),
            _ => {}
        }
        None
    }

    /// The warning for a file that ends early (a killed writer, a full disk).
    fn cut_short(&self, e: &mcap::McapError) -> String {
        format!(
            "{}: file ends early ({e}); kept {} messages up to log time {}",
            self.path.display(),
            self.messages,
            self.last_log_time.map(|t| t.to_string()).unwrap_or_else(|| "-".into())
        )
    }
}
