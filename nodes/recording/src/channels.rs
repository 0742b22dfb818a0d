//! The one place schemas and channels enter an MCAP file (the logger's segments and
//! `react export`): one JSON Schema per message kind, one channel per topic and kind,
//! each added on first use, every channel's metadata naming its type.

use std::collections::{BTreeMap, HashMap};
use std::io::{Seek, Write};

use react_messages::topics::MessageKind;

/// The schemas and channels of one MCAP file so far.
#[derive(Debug, Default)]
pub(crate) struct Channels {
    /// (topic, typed) → channel id: a topic whose payloads do not decode as its kind
    /// (an export) gets a schemaless channel beside its typed one.
    channels: HashMap<(String, bool), u16>,
}

impl Channels {
    /// The channel of `topic` in `encoding`, typed by `kind` (its JSON Schema) or
    /// schemaless, added to `w` on first use; its metadata `type` is the kind's name or
    /// `unknown`.
    pub(crate) fn channel<W: Write + Seek>(
        &mut self,
        w: &mut mcap::Writer<W>,
        topic: &str,
        kind: Option<MessageKind>,
        encoding: &str,
    ) -> Result<u16, mcap::McapError> {
        let key = (topic.to_string(), kind.is_some());
        if let Some(c) = self.channels.get(&key) {
            return Ok(*c);
        }
        let schema = match kind {
            None => 0,
            // The writer returns the id of an identical schema already added.
            Some(k) => {
                w.add_schema(k.name(), "jsonschema", &serde_json::to_vec(&k.json_schema()).unwrap_or_default())?
            }
        };
        let meta = BTreeMap::from([("type".to_string(), kind.map_or("unknown", |k| k.name()).to_string())]);
        let c = w.add_channel(schema, topic, encoding, &meta)?;
        self.channels.insert(key, c);
        Ok(c)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use react_messages::topics::{self, RigName};

    #[test]
    fn one_schema_per_kind_one_channel_per_topic_and_kind() {
        let mut w = mcap::WriteOptions::new().create(std::io::Cursor::new(Vec::new())).unwrap();
        let mut ch = Channels::default();
        let (a, b) = (topics::sensors(&RigName::new("sim0").unwrap()), topics::sensors(&RigName::new("sim1").unwrap()));
        let kind = MessageKind::of_key(&a);
        assert!(kind.is_some());
        let first = ch.channel(&mut w, &a, kind, "json").unwrap();
        assert_eq!(ch.channel(&mut w, &a, kind, "json").unwrap(), first);
        let other_rig = ch.channel(&mut w, &b, kind, "json").unwrap();
        let untyped = ch.channel(&mut w, &a, None, "json").unwrap();
        assert!(other_rig != first && untyped != first && untyped != other_rig);
        w.finish().unwrap();
        let bytes = w.into_inner().into_inner();
        let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
        assert_eq!(summary.schemas.len(), 1, "one schema for the two sensor channels");
        let typed = &summary.channels[&first];
        assert_eq!(typed.schema.as_ref().map(|s| s.name.as_str()), kind.map(|k| k.name()));
        assert_eq!(typed.metadata.get("type").map(String::as_str), kind.map(|k| k.name()));
        let bare = &summary.channels[&untyped];
        assert!(bare.schema.is_none());
        assert_eq!(bare.metadata.get("type").map(String::as_str), Some("unknown"));
    }
}
