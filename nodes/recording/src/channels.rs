//! The one place schemas and channels enter an MCAP file (the logger's segments and
//! `react export`): one JSON Schema per message kind, one channel per topic and kind,
//! each added on first use, every channel's metadata naming its type.

use std::collections::{BTreeMap, HashMap};
use std::io::{Seek, Write};

use react_messages::topics::MessageKind;

/// The schemas and channels of one MCAP file so far.
#[derive(Debug, Default)]
pub(crate) struct Channels {
    /// Per topic, its typed channel and its schemaless one: a topic whose payloads do not
    /// decode as its kind (an export) gets a schemaless channel beside its typed one.
    by_topic: HashMap<String, [Option<u16>; 2]>,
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
        match self.by_topic.get(topic).and_then(|c| c[usize::from(kind.is_some())]) {
            Some(c) => Ok(c),
            None => self.add(w, topic, kind, encoding),
        }
    }

    /// The channel of a recorded key, typed by what the key names ([`MessageKind::of_key`]):
    /// a lookup without allocating once the key has its channel (the logger's write path).
    pub(crate) fn for_key<W: Write + Seek>(
        &mut self,
        w: &mut mcap::Writer<W>,
        key: &str,
        encoding: &str,
    ) -> Result<u16, mcap::McapError> {
        // A key's kind never changes, so a key has only one of its two channels.
        match self.by_topic.get(key).and_then(|[schemaless, typed]| typed.or(*schemaless)) {
            Some(c) => Ok(c),
            None => self.add(w, key, MessageKind::of_key(key), encoding),
        }
    }

    fn add<W: Write + Seek>(
        &mut self,
        w: &mut mcap::Writer<W>,
        topic: &str,
        kind: Option<MessageKind>,
        encoding: &str,
    ) -> Result<u16, mcap::McapError> {
        let schema = match kind {
            None => 0,
            // The writer returns the id of an identical schema already added.
            Some(k) => {
                w.add_schema(k.name(), "jsonschema", &serde_json::to_vec(&k.json_schema()).unwrap_or_default())?
            }
        };
        let meta = BTreeMap::from([("type".to_string(), kind.map_or("unknown", |k| k.name()).to_string())]);
        let c = w.add_channel(schema, topic, encoding, &meta)?;
        self.by_topic.entry(topic.to_string()).or_default()[usize::from(kind.is_some())] = Some(c);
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
        // By key: the typed channel the key names, and an unknown key's schemaless one.
        assert_eq!(ch.for_key(&mut w, &b, "json").unwrap(), other_rig);
        let unknown = ch.for_key(&mut w, "react/sim0/custom", "json").unwrap();
        assert!(![first, other_rig, untyped].contains(&unknown));
        assert_eq!(ch.for_key(&mut w, "react/sim0/custom", "json").unwrap(), unknown);
        let fresh = ch.for_key(&mut w, &topics::cmd(&RigName::new("sim2").unwrap()), "json").unwrap();
        w.finish().unwrap();
        let bytes = w.into_inner().into_inner();
        let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
        assert_eq!(summary.schemas.len(), 2, "sensor frames and commands");
        assert_eq!(summary.channels.len(), 5, "no channel added twice");
        assert_eq!(summary.channels[&fresh].schema.as_ref().map(|s| s.name.as_str()), Some("FlapCommand"));
        assert!(summary.channels[&unknown].schema.is_none());
        let typed = &summary.channels[&first];
        assert_eq!(typed.schema.as_ref().map(|s| s.name.as_str()), kind.map(|k| k.name()));
        assert_eq!(typed.metadata.get("type").map(String::as_str), kind.map(|k| k.name()));
        let bare = &summary.channels[&untyped];
        assert!(bare.schema.is_none());
        assert_eq!(bare.metadata.get("type").map(String::as_str), Some("unknown"));
    }
}
