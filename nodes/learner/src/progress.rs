//! `<checkpoint_dir>/progress.jsonl`: one JSON line per episode the learner recorded
//! (rig, episode, return, drag change) and per update it finished (updates so far, the
//! version it released), each stamped with the wall time. The learning curve of a farm
//! across its rigs, readable while the learner runs (`react bench farm` reads it with
//! [`react_messages::parse_progress`]); a resumed learner appends. Writing is best-effort: a failure is logged (at most once a
//! minute) and never stops the learner.

use std::io::Write;
use std::path::{Path, PathBuf};

use react_messages::{now_ns, ProgressLine, RigName};
use react_runtime::RateLimited;
use tracing::warn;

use crate::episode::RecordedEpisode;

/// The file's name inside the checkpoint directory.
pub const FILE: &str = "progress.jsonl";

/// Appends lines to `<dir>/progress.jsonl`.
#[derive(Debug)]
pub struct Progress {
    path: PathBuf,
    file: Option<std::fs::File>,
    log: RateLimited,
}

impl Progress {
    pub fn open(dir: &Path) -> Self {
        let path = dir.join(FILE);
        let file = std::fs::create_dir_all(dir)
            .and_then(|_| std::fs::OpenOptions::new().create(true).append(true).open(&path))
            .map_err(|e| warn!(path = %path.display(), "progress log not written: {e}"))
            .ok();
        Self { path, file, log: RateLimited::new(std::time::Duration::from_secs(60)) }
    }

    pub fn episode(&mut self, rig: &RigName, ep: &RecordedEpisode) {
        self.write(&ProgressLine::Episode {
            t_ns: now_ns(),
            rig: rig.as_str().into(),
            episode: ep.episode,
            ticks: ep.len(),
            gaps: ep.gaps,
            u_inf_mps: ep.u_inf_mps,
            r#return: ep.episode_return(),
            drag_change_pct: ep.drag_change_pct,
        });
    }

    pub fn update(&mut self, updates: u64, version: u64, episodes_trained: usize) {
        self.write(&ProgressLine::Update { t_ns: now_ns(), updates, version, episodes_trained });
    }

    fn write(&mut self, line: &ProgressLine) {
        let Some(f) = &mut self.file else { return };
        let written = serde_json::to_string(line).map_err(std::io::Error::other).and_then(|text| writeln!(f, "{text}"));
        if let Err(e) = written {
            if let Some(suppressed) = self.log.allow() {
                warn!(path = %self.path.display(), suppressed, "progress line not written: {e}");
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use react_messages::parse_progress;

    #[test]
    fn lines_round_trip_and_a_bad_line_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = Progress::open(&dir.path().join("ck"));
        p.update(8, 2, 2);
        p.update(16, 3, 1);
        let lines = parse_progress(&std::fs::read_to_string(dir.path().join("ck").join(FILE)).unwrap()).unwrap();
        assert_eq!(lines.len(), 2);
        assert!(matches!(lines[1], ProgressLine::Update { updates: 16, version: 3, episodes_trained: 1, .. }));
        let e = parse_progress("\n{\"kind\":\"update\"}\n").unwrap_err();
        assert!(e.starts_with("line 2"), "{e}");
    }
}
