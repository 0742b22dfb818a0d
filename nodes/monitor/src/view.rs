//! What the page shows, folded from bus samples into batched updates.
//!
//! Every frame, command and setpoint of the watched rig goes into the next [`Update`] (the
//! page plots all 100 Hz samples; it only receives them in batches of `batch_ms`), the tap
//! map is the last frame's, and the slow state (node table, e-stop, phase) is sent with
//! every update so a page that joins late is complete after one update.

use std::collections::BTreeMap;

use react_messages::live::{Controller, RigView, TapGrid};
use react_messages::rig::RigGeometry;
use react_messages::topics::{self, MessageKind};
use react_messages::{
    decode, ActuatorStatus, EStopLatch, EpisodeEvent, EpisodePhase, FlapCommand, FlapSetpoint, NodeStats, PhaseEvent,
    RigName, SensorFrame, SetpointReason,
};
use serde::Serialize;

/// The 100 Hz samples since the previous update, as columns (seq is the rig tick).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Batch {
    pub seq: Vec<u64>,
    pub cop_z: Vec<f64>,
    pub drag_n: Vec<f64>,
    pub drag_mean_n: Vec<f64>,
    pub mean_cp: Vec<f64>,
    pub cd: Vec<f64>,
    pub latency_ms: Vec<f64>,
    pub cmd_seq: Vec<u64>,
    pub cmd: Vec<[f32; 2]>,
    pub setpoint_seq: Vec<u64>,
    pub setpoint: Vec<[f32; 2]>,
    pub setpoint_reason: Vec<SetpointReason>,
}

impl Batch {
    fn is_empty(&self) -> bool {
        self.seq.is_empty() && self.cmd_seq.is_empty() && self.setpoint_seq.is_empty()
    }
}

/// One row of the node table: liveliness and the node's latest NodeStats.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct NodeRow {
    pub node: String,
    /// Its liveliness token was seen by the last poll.
    pub alive: bool,
    /// Seconds since its last NodeStats (None: none seen).
    pub stats_age_s: Option<f64>,
    pub received: u64,
    pub published: u64,
    pub decode_errors: u64,
    pub dropped: u64,
    pub deadline_misses: u64,
    pub latency_p99_ms: f64,
    pub step_p99_ms: f64,
}

/// The scenario's current phase, from the last EpisodeEvent.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PhaseView {
    pub episode: u64,
    pub phase: EpisodePhase,
    pub event: PhaseEvent,
    pub label: String,
    /// Ticks into the phase and its planned length (0: open-ended).
    pub ticks: u64,
    pub phase_ticks: u64,
}

/// The actuator bridge's e-stop, from its status queryable.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EstopView {
    /// The bridge answered the last poll.
    pub answered: bool,
    pub estopped: bool,
    pub latch: Option<EStopLatch>,
    pub latch_unsaved: bool,
    pub resets_refused: u64,
}

/// What the page receives every `batch_ms`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Update {
    pub rig: String,
    pub t_ns: u64,
    pub batch: Batch,
    pub taps: Option<TapGrid>,
    pub controller: Option<Controller>,
    pub phase: Option<PhaseView>,
    pub nodes: Vec<NodeRow>,
    pub estop: Option<EstopView>,
    /// Setpoints the envelope changed since start, by reason (`ok` not counted).
    pub envelope: BTreeMap<&'static str, u64>,
    /// Payloads on watched keys that did not decode, since start.
    pub decode_errors: u64,
}

/// The monitor's state for one rig.
#[derive(Debug)]
pub struct View {
    rig: RigName,
    live: RigView,
    batch: Batch,
    taps: Option<TapGrid>,
    controller: Option<Controller>,
    phase: Option<(EpisodeEvent, u64)>,
    last_seq: u64,
    nodes: BTreeMap<String, (NodeRow, Option<u64>)>,
    estop: Option<EstopView>,
    envelope: BTreeMap<&'static str, u64>,
    decode_errors: u64,
}

impl View {
    pub fn new(rig: RigName, geometry: RigGeometry) -> Self {
        Self {
            rig,
            live: RigView::new(geometry),
            batch: Batch::default(),
            taps: None,
            controller: None,
            phase: None,
            last_seq: 0,
            nodes: BTreeMap::new(),
            estop: None,
            envelope: BTreeMap::new(),
            decode_errors: 0,
        }
    }

    /// Folds one sample in; returns false when its payload did not decode (counted).
    pub fn on_sample(&mut self, key: &str, payload: &[u8], recv_ns: u64) -> bool {
        let ok = match MessageKind::of_key(key) {
            Some(MessageKind::NodeStats) => decode::<NodeStats>(payload).map(|s| self.on_stats(s, recv_ns)).is_ok(),
            _ if topics::rig_of_key(key).as_ref() != Some(&self.rig) => true,
            Some(MessageKind::SensorFrame) => {
                decode::<SensorFrame>(payload).map(|f| self.on_frame(&f, recv_ns)).is_ok()
            }
            Some(MessageKind::FlapCommand) => decode::<FlapCommand>(payload).map(|c| self.on_command(&c)).is_ok(),
            Some(MessageKind::FlapSetpoint) => decode::<FlapSetpoint>(payload).map(|s| self.on_setpoint(&s)).is_ok(),
            Some(MessageKind::EpisodeEvent) => decode::<EpisodeEvent>(payload).map(|e| self.on_episode(e)).is_ok(),
            _ => true,
        };
        if !ok {
            self.decode_errors += 1;
        }
        ok
    }

    fn on_frame(&mut self, f: &SensorFrame, recv_ns: u64) {
        let (a, grid) = self.live.on_frame(f, recv_ns);
        let b = &mut self.batch;
        b.seq.push(a.seq);
        b.cop_z.push(a.cop_z);
        b.drag_n.push(a.drag_n);
        b.drag_mean_n.push(a.drag_mean_n);
        b.mean_cp.push(a.mean_cp);
        b.cd.push(a.cd);
        b.latency_ms.push(a.latency_ms);
        self.taps = Some(grid);
        self.last_seq = f.seq;
    }

    fn on_command(&mut self, c: &FlapCommand) {
        self.batch.cmd_seq.push(c.seq);
        self.batch.cmd.push(c.action);
        self.controller = Some(react_messages::live::controller(c));
    }

    fn on_setpoint(&mut self, s: &FlapSetpoint) {
        self.batch.setpoint_seq.push(s.seq);
        self.batch.setpoint.push(s.action);
        self.batch.setpoint_reason.push(s.reason);
        if s.reason != SetpointReason::Ok {
            *self.envelope.entry(s.reason.as_str()).or_default() += 1;
        }
    }

    fn on_episode(&mut self, e: EpisodeEvent) {
        let start = e.seq;
        self.phase = Some((e, start));
    }

    fn on_stats(&mut self, s: NodeStats, recv_ns: u64) {
        let row = self.nodes.entry(s.node.clone()).or_insert_with(|| (NodeRow::default(), None));
        let alive = row.0.alive;
        row.0 = NodeRow {
            node: s.node,
            alive,
            stats_age_s: None,
            received: s.received,
            published: s.published,
            decode_errors: s.decode_errors,
            dropped: s.dropped,
            deadline_misses: s.deadline_misses,
            latency_p99_ms: f64::from(s.latency.p99_us) / 1e3,
            step_p99_ms: f64::from(s.step.p99_us) / 1e3,
        };
        row.1 = Some(recv_ns);
    }

    /// The liveliness poll's answer: every node seen gets a row; the others are not alive.
    pub fn on_alive(&mut self, alive: &[String]) {
        for (row, _) in self.nodes.values_mut() {
            row.alive = false;
        }
        for name in alive {
            let row = self.nodes.entry(name.clone()).or_insert_with(|| (NodeRow::default(), None));
            row.0.node.clone_from(name);
            row.0.alive = true;
        }
    }

    /// The actuator status poll's answer (None: no bridge answered).
    pub fn on_actuator(&mut self, status: Option<&ActuatorStatus>) {
        self.estop = Some(match status {
            Some(s) => EstopView {
                answered: true,
                estopped: s.estopped,
                latch: s.latch.clone(),
                latch_unsaved: s.latch_unsaved,
                resets_refused: s.resets_refused,
            },
            None => {
                EstopView { answered: false, estopped: false, latch: None, latch_unsaved: false, resets_refused: 0 }
            }
        });
    }

    /// The update for the page, taking the batch; None when nothing at all is known yet.
    pub fn take_update(&mut self, now_ns: u64) -> Option<Update> {
        if self.batch.is_empty() && self.nodes.is_empty() && self.estop.is_none() {
            return None;
        }
        let nodes = self
            .nodes
            .values()
            .map(|(row, seen)| NodeRow {
                stats_age_s: seen.map(|t| now_ns.saturating_sub(t) as f64 / 1e9),
                ..row.clone()
            })
            .collect();
        let phase = self.phase.as_ref().map(|(e, start)| PhaseView {
            episode: e.episode,
            phase: e.phase,
            event: e.event,
            label: e.label.clone(),
            ticks: self.last_seq.saturating_sub(*start),
            phase_ticks: e.phase_ticks,
        });
        Some(Update {
            rig: self.rig.to_string(),
            t_ns: now_ns,
            batch: std::mem::take(&mut self.batch),
            taps: self.taps.take(),
            controller: self.controller.clone(),
            phase,
            nodes,
            estop: self.estop.clone(),
            envelope: self.envelope.clone(),
            decode_errors: self.decode_errors,
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use react_messages::encode;

    use super::*;

    fn rig() -> RigName {
        RigName::new("sim0").unwrap()
    }

    fn frame(seq: u64) -> Vec<u8> {
        let mut f = SensorFrame::zeroed(seq, 1_000_000_000 + seq * 10_000_000, 15.0, 1.225, 1.5e-5);
        f.drag_n = seq as f32;
        f.pressure_pa.iter_mut().enumerate().for_each(|(k, p)| *p = -10.0 - k as f32);
        encode(&f).unwrap()
    }

    fn setpoint(seq: u64, reason: SetpointReason) -> Vec<u8> {
        let s = FlapSetpoint { seq, t_ns: 1, action: [0.1, -0.2], angle_rad: [0.0, 0.0], limited: true, reason };
        encode(&s).unwrap()
    }

    #[test]
    fn an_update_carries_every_frame_since_the_last_and_then_starts_empty() {
        let mut v = View::new(rig(), RigGeometry::default());
        assert!(v.take_update(0).is_none(), "nothing known yet");
        let key = topics::sensors(&rig());
        for s in 1..=7 {
            assert!(v.on_sample(&key, &frame(s), 0));
        }
        let u = v.take_update(5).unwrap();
        assert_eq!(u.batch.seq, (1..=7).collect::<Vec<_>>());
        assert_eq!(u.batch.drag_n, (1..=7).map(f64::from).collect::<Vec<_>>());
        assert!(u.batch.cop_z.iter().all(|c| c.is_finite()) && u.batch.cop_z.len() == 7);
        assert_eq!(u.taps.as_ref().map(|t| t.seq), Some(7));
        assert!(v.take_update(6).is_none(), "a second update without news is not sent");
    }

    #[test]
    fn another_rigs_frames_are_ignored_and_a_malformed_payload_is_counted() {
        let mut v = View::new(rig(), RigGeometry::default());
        let other = RigName::new("sim1").unwrap();
        assert!(v.on_sample(&topics::sensors(&other), &frame(1), 0));
        assert!(!v.on_sample(&topics::sensors(&rig()), &[0xc1, 0x00], 0));
        assert!(v.on_sample(&topics::sensors(&rig()), &frame(2), 0));
        let u = v.take_update(1).unwrap();
        assert_eq!((u.batch.seq.clone(), u.decode_errors), (vec![2], 1));
    }

    #[test]
    fn envelope_interventions_are_counted_by_reason_and_ok_is_not() {
        let mut v = View::new(rig(), RigGeometry::default());
        let key = topics::setpoint(&rig());
        for (s, r) in [
            (1, SetpointReason::Ok),
            (2, SetpointReason::Clamped),
            (3, SetpointReason::Clamped),
            (4, SetpointReason::Stale),
        ] {
            assert!(v.on_sample(&key, &setpoint(s, r), 0));
        }
        let u = v.take_update(1).unwrap();
        assert_eq!(u.envelope.get("clamped"), Some(&2));
        assert_eq!(u.envelope.get("stale"), Some(&1));
        assert_eq!(u.envelope.get("ok"), None);
        assert_eq!(u.batch.setpoint_seq, vec![1, 2, 3, 4]);
    }

    #[test]
    fn the_node_table_joins_liveliness_and_stats() {
        let mut v = View::new(rig(), RigGeometry::default());
        let stats = NodeStats { node: "wake-sim".into(), received: 9, decode_errors: 2, ..NodeStats::default() };
        let key = topics::stats(&react_messages::NodeName::new("wake-sim").unwrap());
        assert!(v.on_sample(&key, &encode(&stats).unwrap(), 1_000_000_000));
        v.on_alive(&["wake-sim".to_string(), "policy-server".to_string()]);
        let u = v.take_update(3_000_000_000).unwrap();
        let names: Vec<_> = u.nodes.iter().map(|n| (n.node.as_str(), n.alive)).collect();
        assert_eq!(names, vec![("policy-server", true), ("wake-sim", true)]);
        assert_eq!((u.nodes[1].received, u.nodes[1].decode_errors), (9, 2));
        assert_eq!((u.nodes[0].stats_age_s, u.nodes[1].stats_age_s), (None, Some(2.0)));
        v.on_alive(&["policy-server".to_string()]);
        assert!(!v.take_update(4_000_000_000).unwrap().nodes[1].alive, "a node whose token went is not alive");
    }

    #[test]
    fn the_phase_progress_counts_frames_since_the_event() {
        let mut v = View::new(rig(), RigGeometry::default());
        let e = EpisodeEvent {
            t_ns: 1,
            seq: 10,
            episode: 3,
            phase: EpisodePhase::Evaluation,
            event: PhaseEvent::Start,
            phase_ticks: 100,
            label: "paired-benchmark/controlled".into(),
        };
        assert!(v.on_sample(&topics::episode(&rig()), &encode(&e).unwrap(), 0));
        for s in 10..=35 {
            v.on_sample(&topics::sensors(&rig()), &frame(s), 0);
        }
        let p = v.take_update(1).unwrap().phase.unwrap();
        assert_eq!((p.episode, p.ticks, p.phase_ticks, p.phase), (3, 25, 100, EpisodePhase::Evaluation));
    }
}
