//! The e-stop latch as industrial practice has it: any source engages it, it survives a
//! restart of the bridge (the bridge starts stopped if it was stopped), and only a
//! deliberate reset releases it: an [`EStopReset`] from a listed operator naming the latch
//! it releases. `EStop { engage: false }` releases nothing.
//!
//! The latch is pure state here; [`LatchFile`] persists it (write, fsync, rename), and the
//! node does that off the tick path, releasing the flaps only once the reset is on disk.

use std::path::{Path, PathBuf};

use react_messages::{EStop, EStopLatch, EStopReset};
use serde::{Deserialize, Serialize};

/// What the latch file holds.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LatchRecord {
    /// The engaged latch, if any.
    pub engaged: Option<EStopLatch>,
    /// The highest latch id ever issued (ids never repeat, across restarts too).
    pub last_id: u64,
}

/// Why a reset was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ResetRefused {
    #[error("no e-stop is latched")]
    NotEngaged,
    #[error("operator {0:?} is not in the bridge's `operators` list")]
    NotAnOperator(String),
    #[error("it names latch {named}, but the latched e-stop is {current} (look at the status first)")]
    WrongLatch { named: u64, current: u64 },
}

/// The latch state machine.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Latch {
    record: LatchRecord,
    /// Operators allowed to reset; empty: any named operator (the bus's access control
    /// then decides who may publish a reset at all).
    operators: Vec<String>,
}

impl Latch {
    pub fn new(record: LatchRecord, operators: Vec<String>) -> Self {
        Self { record, operators }
    }

    pub fn record(&self) -> &LatchRecord {
        &self.record
    }

    pub fn engaged(&self) -> Option<&EStopLatch> {
        self.record.engaged.as_ref()
    }

    /// Engages (a no-op while already engaged: the first cause is kept). Returns whether
    /// the latch changed, i.e. whether the record must be persisted.
    pub fn engage(&mut self, e: &EStop, now_ns: u64) -> bool {
        if self.record.engaged.is_some() {
            return false;
        }
        self.record.last_id += 1;
        self.record.engaged = Some(EStopLatch {
            id: self.record.last_id,
            since_ns: now_ns,
            source: e.source.clone(),
            reason: e.reason.clone(),
        });
        true
    }

    /// Checks a reset; on success returns the record to persist before releasing.
    pub fn check_reset(&self, r: &EStopReset) -> Result<LatchRecord, ResetRefused> {
        let Some(current) = &self.record.engaged else { return Err(ResetRefused::NotEngaged) };
        if !self.operators.is_empty() && !self.operators.iter().any(|o| o == &r.operator) {
            return Err(ResetRefused::NotAnOperator(r.operator.clone()));
        }
        if r.latch_id != current.id {
            return Err(ResetRefused::WrongLatch { named: r.latch_id, current: current.id });
        }
        Ok(LatchRecord { engaged: None, last_id: self.record.last_id })
    }

    /// Releases latch `id` once its reset is persisted; `false` if another latch has been
    /// engaged meanwhile (that one stays).
    pub fn release(&mut self, id: u64) -> bool {
        match &self.record.engaged {
            Some(l) if l.id == id => {
                self.record.engaged = None;
                true
            }
            _ => false,
        }
    }
}

/// Why the latch file could not be read.
#[derive(Debug, thiserror::Error)]
#[error("e-stop latch file {path}: {problem}")]
pub struct LatchFileError {
    pub path: PathBuf,
    pub problem: String,
}

/// The latch's file.
#[derive(Debug, Clone)]
pub struct LatchFile {
    path: PathBuf,
}

impl LatchFile {
    pub fn new(path: impl Into<PathBuf>) -> Self {
        Self { path: path.into() }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The stored record; a missing file is a clear latch (first start).
    pub fn load(&self) -> Result<LatchRecord, LatchFileError> {
        let err = |problem: String| LatchFileError { path: self.path.clone(), problem };
        let text = match std::fs::read_to_string(&self.path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(LatchRecord::default()),
            Err(e) => return Err(err(e.to_string())),
        };
        serde_json::from_str(&text).map_err(|e| err(format!("not a latch record: {e}")))
    }

    /// Writes the record atomically: a crash leaves the old record or the new one.
    pub fn store(&self, record: &LatchRecord) -> std::io::Result<()> {
        use std::io::Write;
        let dir = match self.path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&dir)?;
        let tmp = self.path.with_extension("json.tmp");
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(&serde_json::to_vec_pretty(record).map_err(std::io::Error::other)?)?;
        f.sync_all()?;
        std::fs::rename(&tmp, &self.path)?;
        // The rename itself must reach the disk before the flaps are released.
        std::fs::File::open(&dir)?.sync_all()
    }
}

/// A record written by the [`Persister`], and what to do once it is on disk.
#[derive(Debug)]
pub struct Persisted {
    /// The latch to release now that its reset is recorded.
    pub release: Option<u64>,
    pub result: Result<(), String>,
}

/// Writes latch records on its own thread, in order, so that a slow or stuck disk never
/// holds up a tick; results come back on `done`.
#[derive(Debug)]
pub struct Persister {
    jobs: std::sync::mpsc::Sender<(LatchRecord, Option<u64>)>,
    results: tokio::sync::mpsc::UnboundedSender<Persisted>,
    pub done: tokio::sync::mpsc::UnboundedReceiver<Persisted>,
    /// Says when the writer thread has written everything queued and ended.
    finished: std::sync::mpsc::Receiver<()>,
}

impl Persister {
    pub fn spawn(file: LatchFile) -> Self {
        let (jobs, rx) = std::sync::mpsc::channel::<(LatchRecord, Option<u64>)>();
        let (results, done) = tokio::sync::mpsc::unbounded_channel();
        let (finished_tx, finished) = std::sync::mpsc::channel();
        let tx = results.clone();
        std::thread::spawn(move || {
            for (record, release) in rx {
                let result = file.store(&record).map_err(|e| format!("writing {}: {e}", file.path().display()));
                // Nobody reads the results once the bridge stops: the queued records are
                // still written.
                let _ = tx.send(Persisted { release, result });
            }
            let _ = finished_tx.send(());
        });
        Self { jobs, results, done, finished }
    }

    /// At shutdown: waits up to `timeout` for the queued records to reach the file, so a
    /// stopped bridge leaves the latch as it last was; false when the wait ran out.
    pub fn finish(self, timeout: std::time::Duration) -> bool {
        let Self { jobs, finished, .. } = self;
        drop(jobs);
        finished.recv_timeout(timeout).is_ok()
    }

    /// Queues a record; never blocks.
    pub fn save(&self, record: LatchRecord, release: Option<u64>) {
        if self.jobs.send((record, release)).is_err() {
            let result = Err("the latch writer thread is gone".to_string());
            let _ = self.results.send(Persisted { release, result });
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn stop(source: &str) -> EStop {
        EStop { t_ns: 1, engage: true, source: source.into(), reason: "drill".into() }
    }

    fn reset(operator: &str, latch_id: u64) -> EStopReset {
        EStopReset { t_ns: 2, operator: operator.into(), latch_id, reason: String::new() }
    }

    #[test]
    fn the_first_cause_is_kept_and_ids_increase_across_engagements() {
        let mut l = Latch::new(LatchRecord::default(), vec![]);
        assert!(l.engage(&stop("a"), 10));
        assert!(!l.engage(&stop("b"), 11), "a second stop while latched changes nothing");
        assert_eq!(l.engaged().unwrap().source, "a");
        let rec = l.check_reset(&reset("ada", 1)).unwrap();
        assert_eq!(rec, LatchRecord { engaged: None, last_id: 1 });
        assert!(l.release(1));
        assert!(l.engage(&stop("c"), 12));
        assert_eq!(l.engaged().unwrap().id, 2);
    }

    #[test]
    fn a_reset_needs_a_listed_operator_and_the_current_latch() {
        let mut l = Latch::new(LatchRecord::default(), vec!["ada".into()]);
        assert_eq!(l.check_reset(&reset("ada", 1)), Err(ResetRefused::NotEngaged));
        l.engage(&stop("a"), 10);
        assert_eq!(l.check_reset(&reset("eve", 1)), Err(ResetRefused::NotAnOperator("eve".into())));
        assert_eq!(l.check_reset(&reset("ada", 0)), Err(ResetRefused::WrongLatch { named: 0, current: 1 }));
        assert!(l.check_reset(&reset("ada", 1)).is_ok());
        assert!(l.engaged().is_some(), "checking releases nothing");
    }

    #[test]
    fn a_release_for_a_superseded_latch_keeps_the_new_one() {
        let mut l = Latch::new(LatchRecord::default(), vec![]);
        l.engage(&stop("a"), 10);
        l.check_reset(&reset("ada", 1)).unwrap();
        assert!(l.release(1));
        l.engage(&stop("b"), 11);
        assert!(!l.release(1), "the persisted reset of latch 1 must not release latch 2");
        assert_eq!(l.engaged().unwrap().id, 2);
    }

    #[test]
    fn the_file_round_trips_and_a_missing_file_is_clear_and_a_corrupt_one_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let f = LatchFile::new(dir.path().join("state/estop-sim0.json"));
        assert_eq!(f.load().unwrap(), LatchRecord::default());
        let mut l = Latch::new(LatchRecord::default(), vec![]);
        l.engage(&stop("a"), 10);
        f.store(l.record()).unwrap();
        assert_eq!(&f.load().unwrap(), l.record());
        std::fs::write(f.path(), "{ half").unwrap();
        let e = f.load().unwrap_err().to_string();
        assert!(e.contains("estop-sim0.json") && e.contains("not a latch record"), "{e}");
    }

    #[test]
    fn finishing_the_persister_writes_every_queued_record_first() {
        let dir = tempfile::tempdir().unwrap();
        let f = LatchFile::new(dir.path().join("estop.json"));
        let mut p = Persister::spawn(f.clone());
        for id in 1..=200 {
            p.save(LatchRecord { engaged: None, last_id: id }, None);
        }
        // Nobody reads the results (the bridge has stopped): the records are still written.
        p.done.close();
        assert!(p.finish(std::time::Duration::from_secs(20)));
        assert_eq!(f.load().unwrap(), LatchRecord { engaged: None, last_id: 200 });
    }
}
