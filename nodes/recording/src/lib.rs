//! Recordings: every run of the graph as MCAP files that standard tools read.
//!
//! - [`RunWriter`]: one channel per zenoh key (topic name = key), message encoding
//!   `msgpack` with the payload exactly as it was on the bus, a schema record per type
//!   (name = the message type, encoding `jsonschema`: the JSON Schema of the decoded map),
//!   log time = receive time, publish time = the message's own `t_ns`; metadata records;
//!   chunks closed on every [`RunWriter::flush`] (the logger does it at least every
//!   second, so a killed logger loses at most that); rotation into numbered segments.
//! - [`read_file`] / [`read_run`]: every message and metadata record of a file or a run
//!   folder, tolerating a truncated last chunk (the messages before it are returned, with
//!   a warning saying what was cut).
//! - [`stream_run`]: the same entries one at a time, reading each file in pieces (one
//!   record or chunk in memory), for tools that must not hold a long run in memory.
//! - [`export_json`]: a copy with JSON channels and JSON Schemas, for Foxglove (streamed).
//! - [`RunInfo`]: topics, counts, rates, duration and metadata (`react info`).
//!
//! Depends on react-messages and mcap. No transport, no async runtime, no tch, so offline
//! learning, replay and the report read recordings through it.

mod channels;
mod export;
mod info;
mod reader;
mod writer;

pub use export::{export_json, ExportError, ExportReport};
pub use info::{RunInfo, TopicInfo};
pub use reader::{read_file, read_run, segments, stream_run, Contents, Entry, ReadError, RecordedMessage};
pub use writer::{Compression, RunWriter, WriteError, WriterOptions};

/// The message encoding of recorded bus payloads (MCAP well-known encodings registry).
pub const MSGPACK: &str = "msgpack";
/// Profile string of REACT-rs recordings.
pub const PROFILE: &str = "react-rs";
