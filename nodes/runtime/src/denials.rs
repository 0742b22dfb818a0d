//! What a router's access control refused, read off zenoh's own counters.
//!
//! zenoh drops a message its ACL refuses with a trace-level log line only; built with its
//! `stats` feature it also counts each drop, per link and message kind, in the router's
//! Prometheus metrics (`@/<zid>/router/metrics`, reason `access-control`). The router
//! reads its own admin space (a local query: no link, no ACL) and
//! [`DenialCounter`] turns the totals into "who was refused how often since last time".

use std::collections::BTreeMap;

/// One source's refused messages of one kind, as zenoh counts them (totals since the
/// router started).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct Denial {
    /// `rx`: refused on the way in (the sender may not send it); `tx`: on the way out.
    pub direction: String,
    /// zenoh's message kind: `put`, `query`, `reply`, `declare`, ...
    pub kind: String,
    /// The session on the other end of the link.
    pub remote_zid: String,
    /// Its certificate's common name on a TLS link (the identity), when there is one.
    pub remote_cn: Option<String>,
    pub count: u64,
}

impl Denial {
    /// Who was refused, as a person reads it: the certificate's name, else the session.
    pub fn who(&self) -> String {
        match &self.remote_cn {
            Some(cn) => format!("{cn} (session {})", self.remote_zid),
            None => format!("session {}", self.remote_zid),
        }
    }
}

/// The access-control drops in a Prometheus text exposition (counts of the per-transport
/// dropped-payload histograms, summed over priorities). Other lines are ignored.
pub fn parse_denials(text: &str) -> Vec<Denial> {
    let mut sums: BTreeMap<(String, String, String, Option<String>), u64> = BTreeMap::new();
    for line in text.lines().filter(|l| !l.starts_with('#')) {
        let Some((name, rest)) = line.split_once('{') else { continue };
        // The per-transport family names the source; the plain one is their sum.
        if !name.contains("network_message_dropped_payload_per_transport") || !name.ends_with("_count") {
            continue;
        }
        let Some((labels, value)) = rest.rsplit_once('}') else { continue };
        let labels = parse_labels(labels);
        if labels.get("reason").map(String::as_str) != Some("access-control") {
            continue;
        }
        let Ok(count) = value.trim().parse::<f64>() else { continue };
        let direction = if name.contains("tx_network") { "tx" } else { "rx" };
        let key = (
            direction.to_string(),
            labels.get("message").cloned().unwrap_or_default(),
            labels.get("remote_zid").cloned().unwrap_or_default(),
            labels.get("remote_cn").filter(|cn| !cn.is_empty()).cloned(),
        );
        *sums.entry(key).or_default() += count as u64;
    }
    sums.into_iter()
        .filter(|(_, count)| *count > 0)
        .map(|((direction, kind, remote_zid, remote_cn), count)| Denial {
            direction,
            kind,
            remote_zid,
            remote_cn,
            count,
        })
        .collect()
}

/// `a="x",b="y"` (values may hold escaped quotes) into a map.
fn parse_labels(s: &str) -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    let mut rest = s;
    while let Some((name, after)) = rest.split_once("=\"") {
        let mut value = String::new();
        let mut chars = after.char_indices();
        let mut end = after.len();
        while let Some((i, c)) = chars.next() {
            match c {
                '\\' => {
                    if let Some((_, e)) = chars.next() {
                        value.push(e);
                    }
                }
                '"' => {
                    end = i + 1;
                    break;
                }
                c => value.push(c),
            }
        }
        out.insert(name.trim_start_matches(',').trim().to_string(), value);
        rest = &after[end..];
    }
    out
}

/// Totals into increments: what was refused since the previous reading.
#[derive(Debug, Default)]
pub struct DenialCounter {
    seen: BTreeMap<(String, String, String, Option<String>), u64>,
    total: u64,
}

impl DenialCounter {
    /// The denials whose count grew since the last call, with the increase as `count`.
    /// A total that went down (the link was closed and opened again) counts from zero.
    pub fn update(&mut self, now: &[Denial]) -> Vec<Denial> {
        let mut new = Vec::new();
        for d in now {
            let key = (d.direction.clone(), d.kind.clone(), d.remote_zid.clone(), d.remote_cn.clone());
            let before = self.seen.insert(key, d.count).unwrap_or(0);
            let grew = if d.count >= before { d.count - before } else { d.count };
            if grew > 0 {
                self.total += grew;
                new.push(Denial { count: grew, ..d.clone() });
            }
        }
        new
    }

    /// Every refused message counted so far.
    pub fn total(&self) -> u64 {
        self.total
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    // As zenoh 1.10 writes them (one aggregate line, which names no source, then per link).
    const TEXT: &str = r#"# TYPE zenoh_rx_network_message_dropped_payload_bytes histogram
zenoh_rx_network_message_dropped_payload_bytes_count{local_id="aa",local_whatami="router",priority="data-high",message="put",protocol="",reason="access-control"} 16
zenoh_rx_network_message_dropped_payload_per_transport_bytes_sum{local_id="aa",local_whatami="router",priority="data-high",message="put",protocol="",reason="access-control",remote_zid="b1",remote_whatami="client",remote_group="",remote_cn="observer",disconnected="false"} 480.0
zenoh_rx_network_message_dropped_payload_per_transport_bytes_count{local_id="aa",local_whatami="router",priority="data-high",message="put",protocol="",reason="access-control",remote_zid="b1",remote_whatami="client",remote_group="",remote_cn="observer",disconnected="false"} 12
zenoh_rx_network_message_dropped_payload_per_transport_bytes_bucket{local_id="aa",local_whatami="router",priority="data-high",message="put",protocol="",reason="access-control",remote_zid="b1",remote_whatami="client",remote_group="",remote_cn="observer",disconnected="false",le="64.0"} 12
zenoh_rx_network_message_dropped_payload_per_transport_bytes_count{local_id="aa",local_whatami="router",priority="real-time",message="put",protocol="",reason="access-control",remote_zid="b1",remote_whatami="client",remote_group="",remote_cn="observer",disconnected="false"} 3
zenoh_rx_network_message_dropped_payload_per_transport_bytes_count{local_id="aa",local_whatami="router",priority="data",message="query",protocol="",reason="access-control",remote_zid="c2",remote_whatami="client",remote_group="",remote_cn="",disconnected="false"} 1
zenoh_tx_network_message_dropped_payload_per_transport_bytes_count{local_id="aa",local_whatami="router",priority="data",message="put",protocol="",reason="congestion",remote_zid="c2",remote_whatami="client",remote_group="",remote_cn="",disconnected="false"} 7
zenoh_rx_network_message_per_transport_count{local_id="aa",remote_zid="b1",message="put"} 900
"#;

    #[test]
    fn access_control_drops_are_summed_per_source_and_kind_and_other_drops_ignored() {
        let d = parse_denials(TEXT);
        assert_eq!(d.len(), 2, "{d:?}");
        assert_eq!((d[0].remote_cn.as_deref(), d[0].kind.as_str(), d[0].count), (Some("observer"), "put", 15));
        assert_eq!(d[0].who(), "observer (session b1)");
        assert_eq!((d[1].remote_zid.as_str(), d[1].kind.as_str(), d[1].count), ("c2", "query", 1));
        assert_eq!(d[1].who(), "session c2");
        assert_eq!(d[1].direction, "rx");
    }

    #[test]
    fn the_counter_reports_what_grew_and_keeps_the_total() {
        let mut c = DenialCounter::default();
        let first = parse_denials(TEXT);
        assert_eq!(c.update(&first).iter().map(|d| d.count).sum::<u64>(), 16);
        assert!(c.update(&first).is_empty(), "nothing new");
        let mut later = first.clone();
        later[0].count = 20;
        later[1].count = 0; // its link closed and came back: counts from zero
        let grew = c.update(&later);
        assert_eq!(grew.len(), 1);
        assert_eq!(grew[0].count, 5);
        assert_eq!(c.total(), 21);
    }

    #[test]
    fn label_values_may_hold_commas_and_escaped_quotes() {
        let l = parse_labels(r#"a="x,y",b="say \"hi\"",c="""#);
        assert_eq!(l["a"], "x,y");
        assert_eq!(l["b"], "say \"hi\"");
        assert_eq!(l["c"], "");
    }
}
