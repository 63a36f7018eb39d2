//! What ran in each session of a run: the steps it trained, the PJRT plugin, the matmul
//! precision, the library that ran the matmuls (after any fall-back), the CPU and XLA's thread
//! count. A run's bits depend on the first four (on the thread count too, for builds before
//! `graphs::prims::DotForms::thread_invariant`), so a run resumed under other ones is not the
//! computation one uninterrupted session would have been. The records go to `summary.json`
//! and, with each checkpoint, to `checkpoints/loop_usage.json`, so that a session killed after a
//! checkpoint is still recorded up to it. A resume under settings other than the previous
//! session's says so in one line, and `report` names the runs whose sessions differ.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::Matmuls;
use crate::config::MatmulPrecision;

/// One session of a run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SessionRecord {
    /// The env step per seed it started from, and the one it reached.
    pub from_step: u64,
    pub to_step: u64,
    /// The PJRT plugin's file name and its C API version (`libxla_cpu.so, PJRT API 0.115`).
    pub plugin: String,
    pub matmul_precision: String,
    /// The library that ran the matmuls: `dot_backend` after any fall-back.
    pub dot_backend: String,
    /// The CPU line ([`graphs::cpu::describe`]): XLA:CPU compiles for the host's instructions.
    pub cpu: String,
    pub xla_threads: Option<usize>,
}

impl SessionRecord {
    /// This process's session of a run, from step 0 until [`Sessions::resume_at`] sets its start.
    pub fn of_this_process(client: &graphs::pjrt::Client, matmuls: &Matmuls, precision: MatmulPrecision) -> Self {
        let (major, minor) = client.api_version();
        let file = client.plugin_path().file_name().map_or_else(String::new, |f| f.to_string_lossy().into_owned());
        SessionRecord {
            from_step: 0,
            to_step: 0,
            plugin: format!("{file}, PJRT API {major}.{minor}"),
            matmul_precision: precision.name().to_string(),
            dot_backend: matmuls.backend().name().to_string(),
            cpu: graphs::cpu::describe(),
            xla_threads: graphs::pjrt::threads::xla_threads().ok(),
        }
    }

    /// The settings a run's bits may depend on, by name, as written in the notes.
    fn settings(&self) -> [(&'static str, String); 5] {
        [
            ("plugin", self.plugin.clone()),
            ("matmuls on", self.dot_backend.clone()),
            ("matmul precision", self.matmul_precision.clone()),
            ("XLA threads", self.xla_threads.map_or("?".into(), |t| t.to_string())),
            ("CPU", self.cpu.clone()),
        ]
    }
}

/// How `now` differs from `before` in what ran, in words (`matmuls on xla (steps 0-1200:
/// onednn)`), or `None` when it does not.
fn difference(before: &SessionRecord, now: &SessionRecord) -> Option<String> {
    let settings = before.settings().into_iter().zip(now.settings());
    let changed: Vec<String> = settings
        .filter(|((_, a), (_, b))| a != b)
        .map(|((name, a), (_, b))| format!("{name} {b} (steps {}-{}: {a})", before.from_step, before.to_step))
        .collect();
    (!changed.is_empty()).then(|| changed.join("; "))
}

/// Where a run's sessions differ in what ran, in words, for `report`: `None` for a run of one
/// kind of session (or without records: runs of builds before them).
pub fn mixed(sessions: &[SessionRecord]) -> Option<String> {
    let changes: Vec<String> = sessions
        .windows(2)
        .filter_map(|w| difference(&w[0], &w[1]).map(|d| format!("from step {}: {d}", w[1].from_step)))
        .collect();
    (!changes.is_empty()).then(|| changes.join("; "))
}

/// The sessions of a run: the earlier ones as recorded, and this process's.
#[derive(Debug)]
pub struct Sessions {
    earlier: Vec<SessionRecord>,
    current: SessionRecord,
}

impl Sessions {
    /// A new run's first session.
    pub fn new(current: SessionRecord) -> Sessions {
        Sessions { earlier: vec![], current }
    }

    /// Resumed at `step` of the run in `dir`: the `recorded` earlier sessions (those written
    /// with this very checkpoint, else `summary.json`'s), each cut at `step` (a later session's
    /// steps past the checkpoint are trained again). Prints one line when this session runs
    /// under other settings than the last one.
    pub fn resume_at(&mut self, dir: &Path, step: u64, recorded: Vec<SessionRecord>) {
        self.earlier = recorded
            .into_iter()
            .filter(|s| s.from_step < step)
            .map(|s| SessionRecord { to_step: s.to_step.min(step), ..s })
            .collect();
        self.current.from_step = step;
        if let Some(d) = self.earlier.last().and_then(|last| difference(last, &self.current)) {
            let dir = dir.display();
            eprintln!("note: resuming {dir} at step {step} under other settings than its last session: {d}");
        }
    }

    /// The records up to `step`: the earlier sessions and, once it has trained a step, this one.
    pub fn up_to(&self, step: u64) -> Vec<SessionRecord> {
        let mut all = self.earlier.clone();
        if step > self.current.from_step {
            all.push(SessionRecord { to_step: step, ..self.current.clone() });
        }
        all
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(from_step: u64, to_step: u64, dot_backend: &str) -> SessionRecord {
        SessionRecord {
            from_step,
            to_step,
            plugin: "p.so, PJRT API 0.115".into(),
            matmul_precision: "f32".into(),
            dot_backend: dot_backend.into(),
            cpu: "CPU: x".into(),
            xla_threads: Some(1),
        }
    }

    #[test]
    fn sessions_are_cut_at_the_checkpoint_and_a_change_is_named() {
        let dir = std::env::temp_dir().join(format!("moderate-sessions-{}", std::process::id()));
        let mut s = Sessions::new(record(0, 0, "xla"));
        // Recorded: 0-1000 on onednn, then 1000-1822 on xla (killed; resumed from 1500).
        s.resume_at(&dir, 1500, vec![record(0, 1000, "onednn"), record(1000, 1822, "xla")]);
        assert_eq!(s.up_to(1500), [record(0, 1000, "onednn"), record(1000, 1500, "xla")]);
        assert_eq!(s.up_to(2000).last(), Some(&record(1500, 2000, "xla")));
        let runs = [record(0, 1000, "onednn"), record(1000, 2000, "xla")];
        assert_eq!(mixed(&runs).as_deref(), Some("from step 1000: matmuls on xla (steps 0-1000: onednn)"));
        assert_eq!(mixed(&[record(0, 1000, "xla"), record(1000, 2000, "xla")]), None);
        assert_eq!(mixed(&[]), None);
    }
}
