//! What a run reports when it ends: `summary.json` (steps, updates, final evaluations, compile
//! counts, wall time and peak memory over its sessions, the matmul library that ran), the
//! process's peak RSS, and the summary of a finished run rebuilt when a kill came between its
//! final checkpoint and that file.

use super::Trainer;
use crate::metrics::RunLog;
use anyhow::{anyhow, Result};
use std::path::Path;

/// What a finished (or interrupted) run reports.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct Summary {
    /// Env steps per seed done.
    pub steps: u64,
    /// Gradient updates done.
    pub updates: u64,
    /// The final evaluation per seed: (seed, mean return, std return).
    pub final_eval: Vec<(u64, f64, f64)>,
    /// True when stopped before `steps` (a signal, or [`Trainer::run_until`]).
    pub interrupted: bool,
    /// The signal that stopped the run (`SIGINT`, `SIGTERM`, `SIGUSR1`, `SIGHUP`), if one did.
    #[serde(default)]
    pub signal: Option<String>,
    /// XLA compilations after start-up, inside the loop: 0 (every program compiles before the
    /// first step; a non-zero count is a bug).
    pub compiles: usize,
    /// Programs compiled at start-up (init, update variants, act variants).
    pub startup_compiles: usize,
    /// Seconds to trace and compile them.
    pub compile_s: f64,
    /// Wall-clock seconds in the training loop, summed over the sessions of a resumed run (a
    /// session killed without writing its summary counts up to its last checkpoint, from
    /// `checkpoints/loop_usage.json`); start-up compiles are `compile_s`. `None` in summaries
    /// of builds before it was recorded.
    #[serde(default)]
    pub wall_s: Option<f64>,
    /// Peak resident set size of the training process in bytes (`getrusage` max RSS), the
    /// largest over the sessions of a resumed run; all seeds of a run share one process.
    #[serde(default)]
    pub peak_rss_bytes: Option<u64>,
    /// The seed groups this session's updates ran in (`seed_groups`, resolved on this
    /// machine); `None` in summaries of builds before them.
    #[serde(default)]
    pub seed_groups: Option<usize>,
    /// The library that ran this session's matmuls (`dot_backend` after any fall-back) and,
    /// for oneDNN, its implementations (`{"backend": "onednn", "onednn_kernels":
    /// ["brg:avx512_core_amx"]}`); `None` in summaries of builds before it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub matmuls: Option<serde_json::Value>,
    /// What ran in each session of the run (`sessions.rs`); empty in summaries of builds
    /// before them.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub sessions: Vec<super::sessions::SessionRecord>,
    /// For a `gym:` env: the worker's Python, the versions it reported (Python, gymnasium,
    /// numpy) and the env's spaces as Gymnasium prints them (`envs::gym::worker_facts`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gym: Option<serde_json::Value>,
}

/// The run's `summary.json`, if it has one that parses.
pub(super) fn read(dir: &Path) -> Option<Summary> {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).ok()?).ok()
}

/// Wall time and peak RSS recorded by the run's previous sessions (its `summary.json`).
pub(super) fn previous_usage(dir: &Path) -> (f64, u64) {
    read(dir).map_or((0.0, 0), |s| (s.wall_s.and_then(plausible_wall_s).unwrap_or(0.0), s.peak_rss_bytes.unwrap_or(0)))
}

/// A recorded loop time read back (`summary.json`, `checkpoints/loop_usage.json`), if it can be
/// one: finite, not negative, and under a century; a damaged or hand-edited figure is not
/// carried into the next summary.
pub(super) fn plausible_wall_s(seconds: f64) -> Option<f64> {
    const CENTURY_S: f64 = 100.0 * 365.25 * 86400.0;
    (seconds.is_finite() && (0.0..CENTURY_S).contains(&seconds)).then_some(seconds)
}

/// This process's peak resident set size in bytes (Linux reports `ru_maxrss` in KiB): the one
/// reader of it, for `summary.json`, the end-of-run summary and the benchmarks.
pub fn peak_rss_bytes() -> Option<u64> {
    // SAFETY: getrusage only writes the struct it is given.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    let ok = unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) } == 0;
    ok.then(|| u.ru_maxrss.max(0) as u64 * 1024)
}

/// [`peak_rss_bytes`] in MiB.
pub fn peak_rss_mib() -> Option<f64> {
    peak_rss_bytes().map(|b| b as f64 / (1024.0 * 1024.0))
}

/// Writes `summary.json` atomically.
pub(super) fn write(dir: &Path, summary: &Summary) -> Result<()> {
    crate::atomic::write_atomic(&dir.join("summary.json"), serde_json::to_string_pretty(summary)?.as_bytes())
}

/// The summary of a finished run: its `summary.json`, or, when a kill came between the final
/// checkpoint and that file, one rebuilt from the checkpoint's counts (step, updates, the
/// start-up compiles) and `evaluations.csv`, and written.
pub(super) fn of_finished_run(t: &Trainer) -> Result<Summary> {
    let (dir, step) = (&t.dir, t.p.step);
    if let Some(s) = read(dir).filter(|s| s.steps == step && !s.interrupted) {
        return Ok(s);
    }
    let rows = RunLog::read_evaluations(dir)?;
    let csv = dir.join(RunLog::EVALUATIONS_CSV);
    let mut final_eval = vec![];
    for &seed in &t.cfg.seeds {
        let r = rows.iter().rev().find(|r| r.step == step && r.seed == seed);
        let r = r.ok_or_else(|| anyhow!("{}: no final evaluation of seed {seed} at step {step}", csv.display()))?;
        final_eval.push((seed, r.mean_return, r.std_return));
    }
    let summary = Summary {
        steps: step,
        updates: t.p.n_updates,
        final_eval,
        startup_compiles: t.startup_compiles,
        compile_s: t.programs.compile_s,
        peak_rss_bytes: peak_rss_bytes(),
        sessions: t.sessions.up_to(step),
        ..Summary::default()
    };
    write(dir, &summary)?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    #[test]
    fn only_a_plausible_loop_time_is_read_back() {
        assert_eq!(super::plausible_wall_s(12.5), Some(12.5));
        assert_eq!(super::plausible_wall_s(0.0), Some(0.0));
        for bad in [-1.0, 1e308, f64::NAN, f64::INFINITY] {
            assert_eq!(super::plausible_wall_s(bad), None, "{bad}");
        }
    }
}
