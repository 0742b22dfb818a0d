//! Which message type a key carries, and that type's schema and JSON form: what `react
//! tap`, `react pub`, the logger and the exports need to handle a payload by its key.

use super::ROOT;
use crate::codec::{decode, DecodeError, Message};
use crate::{
    ActuatorStatus, ControlMode, EStop, EStopReset, EpisodeEvent, FlapCommand, FlapSetpoint, FlowConditions, NodeStats,
    PivCommand, PivFrame, PivStatus, PivTrigger, PolicyRelease, SensorFrame, SimControlReply, SimControlRequest,
};

/// Declares [`MessageKind`] from one list of the system's message types, so that adding a
/// type is one line and every per-type dispatch below covers it.
macro_rules! message_kinds {
    ($($kind:ident),+ $(,)?) => {
        /// The message type carried on a key, as `react tap` and the logger need to know it.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum MessageKind {
            $($kind),+
        }

        impl MessageKind {
            pub const ALL: [MessageKind; [$(stringify!($kind)),+].len()] = [$(Self::$kind),+];

            /// The type's name, as in `Message::TYPE_NAME`.
            pub fn name(self) -> &'static str {
                match self {
                    $(Self::$kind => $kind::TYPE_NAME),+
                }
            }

            /// The JSON Schema (draft 2020-12) of this type's decoded form: the fields of
            /// the MessagePack map, as JSON. Used for JSON channels in MCAP exports.
            pub fn json_schema(self) -> serde_json::Value {
                match self {
                    $(Self::$kind => schemars::schema_for!($kind).to_value()),+
                }
            }

            /// Decodes a payload of this type (strictly, as nodes do) into JSON.
            pub fn decode_to_json(self, bytes: &[u8]) -> Result<serde_json::Value, DecodeError> {
                match self {
                    $(Self::$kind => typed_to_json::<$kind>(bytes)),+
                }
            }

            /// Encodes a JSON value as this type (used by `react pub`): the JSON is checked
            /// against the type exactly as a decoder would check the bytes.
            pub fn encode_from_json(self, value: serde_json::Value) -> Result<Vec<u8>, String> {
                match self {
                    $(Self::$kind => typed_from_json::<$kind>(value)),+
                }
            }
        }
    };
}

message_kinds![
    SensorFrame,
    FlapCommand,
    FlapSetpoint,
    ControlMode,
    EpisodeEvent,
    EStop,
    EStopReset,
    PivTrigger,
    PivFrame,
    PolicyRelease,
    NodeStats,
    SimControlRequest,
    SimControlReply,
    FlowConditions,
    ActuatorStatus,
    PivCommand,
    PivStatus,
];

impl MessageKind {
    /// Looks a type up by name (case-insensitive).
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name().eq_ignore_ascii_case(name))
    }

    /// The type published on `key`, if the key is one of the system's topics (queryables'
    /// keys, such as the status ones, carry no published type).
    pub fn of_key(key: &str) -> Option<Self> {
        let rest = key.strip_prefix(ROOT)?.strip_prefix('/')?;
        let chunks: Vec<&str> = rest.split('/').collect();
        match chunks.as_slice() {
            ["learner", "policy"] => Some(Self::PolicyRelease),
            ["stats", _] => Some(Self::NodeStats),
            [_, "sensors"] => Some(Self::SensorFrame),
            [_, "cmd"] => Some(Self::FlapCommand),
            [_, "setpoint"] => Some(Self::FlapSetpoint),
            [_, "mode"] => Some(Self::ControlMode),
            [_, "episode"] => Some(Self::EpisodeEvent),
            [_, "estop"] => Some(Self::EStop),
            [_, "estop", "reset"] => Some(Self::EStopReset),
            [_, "piv", "trigger"] => Some(Self::PivTrigger),
            [_, "piv", "frame"] => Some(Self::PivFrame),
            [_, "piv", "command"] => Some(Self::PivCommand),
            [_, "tunnel", "flow"] => Some(Self::FlowConditions),
            _ => None,
        }
    }

    /// [`MessageKind::json_schema`] with every local `$ref` (`#/$defs/…`) replaced by the
    /// definition it names and `$defs` dropped: for viewers that do not resolve references.
    pub fn json_schema_inlined(self) -> serde_json::Value {
        inline_refs(self.json_schema())
    }
}

fn typed_to_json<M: Message>(bytes: &[u8]) -> Result<serde_json::Value, DecodeError> {
    let msg: M = decode(bytes)?;
    serde_json::to_value(&msg).map_err(|e| DecodeError {
        type_name: M::TYPE_NAME,
        len: bytes.len(),
        problem: format!("not representable as JSON: {e}"),
    })
}

fn typed_from_json<M: Message>(value: serde_json::Value) -> Result<Vec<u8>, String> {
    let msg: M = serde_json::from_value(value).map_err(|e| format!("not a valid {}: {e}", M::TYPE_NAME))?;
    msg.validate().map_err(|e| format!("not a valid {}: {e}", M::TYPE_NAME))?;
    crate::encode(&msg).map_err(|e| e.to_string())
}

/// `schema` with its local `$ref`s inlined from its `$defs` (recursive types are not
/// expanded past their first repetition: the inner reference is left as `{}`, any value).
pub fn inline_refs(mut schema: serde_json::Value) -> serde_json::Value {
    let defs = schema.as_object_mut().and_then(|o| o.remove("$defs")).unwrap_or_default();
    fn walk(v: &mut serde_json::Value, defs: &serde_json::Value, seen: &mut Vec<String>) {
        match v {
            serde_json::Value::Object(o) => {
                if let Some(name) = o.get("$ref").and_then(|r| r.as_str()).and_then(|r| r.strip_prefix("#/$defs/")) {
                    let name = name.to_string();
                    let mut def = if seen.contains(&name) {
                        serde_json::json!({})
                    } else {
                        defs.get(&name).cloned().unwrap_or_else(|| serde_json::json!({}))
                    };
                    seen.push(name);
                    walk(&mut def, defs, seen);
                    seen.pop();
                    o.remove("$ref");
                    if let serde_json::Value::Object(d) = def {
                        for (k, val) in d {
                            o.entry(k).or_insert(val);
                        }
                    }
                } else {
                    o.values_mut().for_each(|c| walk(c, defs, seen));
                }
            }
            serde_json::Value::Array(a) => a.iter_mut().for_each(|c| walk(c, defs, seen)),
            _ => {}
        }
    }
    walk(&mut schema, &defs, &mut Vec::new());
    schema
}

/// Decodes any MessagePack payload into JSON without knowing its type (for unknown keys).
pub fn decode_untyped_to_json(bytes: &[u8]) -> Result<serde_json::Value, DecodeError> {
    rmp_serde::from_slice(bytes).map_err(|e| DecodeError {
        type_name: "MessagePack value",
        len: bytes.len(),
        problem: e.to_string(),
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn every_type_has_a_json_schema_with_its_fields() {
        for k in MessageKind::ALL {
            let s = k.json_schema();
            assert_eq!(s["type"], "object", "{}", k.name());
            assert_eq!(s["title"], k.name());
        }
        let s = MessageKind::SensorFrame.json_schema();
        assert_eq!(s["properties"]["pressure_pa"]["minItems"], 64);
        assert!(s["required"].as_array().expect("required").iter().any(|r| r == "seq"));
    }

    #[test]
    fn inlined_schemas_have_no_references_and_keep_the_definitions() {
        let mut refs = 0;
        for k in MessageKind::ALL {
            refs += k.json_schema().to_string().matches("$ref").count();
            let s = k.json_schema_inlined().to_string();
            assert!(!s.contains("$ref") && !s.contains("$defs"), "{}: {s}", k.name());
        }
        assert!(refs > 0, "no type has a reference: the test would check nothing");
        // EpisodeEvent's phase is an enum defined once under $defs: inlined, its variants stay.
        let e = MessageKind::EpisodeEvent.json_schema_inlined().to_string();
        assert!(e.contains("evaluation") && e.contains("interaction"), "{e}");
    }

    #[test]
    fn kind_names_round_trip() {
        for k in MessageKind::ALL {
            assert_eq!(MessageKind::from_name(k.name()), Some(k));
        }
        assert_eq!(MessageKind::from_name("sensorframe"), Some(MessageKind::SensorFrame));
    }
}
