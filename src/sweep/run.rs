//! `sweep run` and `sweep status`: each run's state, read from its run directory alone (so any
//! node, process or time sees the same), and running the unfinished ones here, one after another.
//! The states: *done* (checkpoint or `summary.json` at the planned steps), *running* (its lock is
//! held, here or on another node), *failed* (the last attempt's error is in `sweep-failure.json`),
//! *interrupted* (a `config.toml`, maybe a checkpoint, no trainer), *not started*. A run stopped
//! by a signal has saved its checkpoint and `sweep run` exits 75 (the next one resumes it); a
//! failed run (error or panic) is recorded and the next run starts. Next to read: `slurm.rs`.

use super::{text_table, ExitCode, Plan, PlannedRun};
use crate::atomic::write_atomic;
use crate::checkpoint::Checkpoint;
use crate::config::TrainConfig;
use crate::metrics::RunLog;
use crate::train::rundir::{config_differences, is_locked, InUse};
use crate::train::signals::{self, Interrupted};
use crate::train::{Summary, Trainer};
use anyhow::{anyhow, bail, Context, Result};
use std::fs::File;
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// The record of a run's last failed attempt in its directory, removed when one succeeds.
pub const FAILURE_JSON: &str = "sweep-failure.json";

/// How long `sweep run --index` waits for a run that another process holds.
const LOCK_WAIT: std::time::Duration = std::time::Duration::from_secs(60);

/// Where a run stands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RunState {
    Done,
    Running,
    Interrupted,
    Failed,
    NotStarted,
}

impl RunState {
    pub fn name(self) -> &'static str {
        match self {
            RunState::Done => "done",
            RunState::Running => "running",
            RunState::Interrupted => "interrupted",
            RunState::Failed => "failed",
            RunState::NotStarted => "not started",
        }
    }
}

/// A run's state with its figures.
#[derive(Clone, Debug, PartialEq)]
pub struct RunStatus {
    pub state: RunState,
    /// Env steps per seed reached: the checkpoint's (what a resume starts from), or for a
    /// running run the last logged step.
    pub step: u64,
    /// The last evaluation: its step and the mean over seeds of the seeds' mean returns.
    pub last_eval: Option<(u64, f64)>,
    /// The failure's message, for a failed run.
    pub error: Option<String>,
}

/// The step of the first column of the last line of `metrics.csv` (read from its tail only).
fn last_logged_step(dir: &Path) -> Option<u64> {
    let mut f = File::open(dir.join(RunLog::METRICS_CSV)).ok()?;
    let len = f.metadata().ok()?.len();
    f.seek(SeekFrom::Start(len.saturating_sub(4096))).ok()?;
    let mut tail = String::new();
    f.read_to_string(&mut tail).ok()?;
    tail.lines().rev().find_map(|l| l.split(',').next()?.parse().ok())
}

/// The last evaluation of the run in `dir`, if any.
fn last_evaluation(dir: &Path) -> Option<(u64, f64)> {
    let rows = RunLog::read_evaluations(dir).ok()?;
    let last = rows.iter().map(|r| r.step).max()?;
    let at: Vec<f64> = rows.iter().filter(|r| r.step == last).map(|r| r.mean_return).collect();
    Some((last, at.iter().sum::<f64>() / at.len() as f64))
}

fn read_summary(dir: &Path) -> Option<Summary> {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).ok()?).ok()
}

/// Why the run in `dir` is not the one `run` plans, if it is not: its `config.toml` is unreadable
/// or differs from the row's other than in `steps`.
pub fn not_the_planned_run(dir: &Path, run: &PlannedRun) -> Option<String> {
    let (path, row) = (dir.join("config.toml"), run.index);
    let run_cfg = std::fs::read_to_string(&path)
        .map_err(anyhow::Error::from)
        .and_then(|text| TrainConfig::from_toml_str(&text))
        .with_context(|| format!("{}", path.display()));
    let run_cfg = match run_cfg {
        Ok(c) => c,
        Err(e) => return Some(format!("{} cannot be checked against row {row} of the plan: {e:#}", dir.display())),
    };
    let diffs = config_differences(&run_cfg, &run.config, &["steps"]);
    (!diffs.is_empty()).then(|| {
        let diffs = diffs.join("\n  ").replace("checkpoint ", "run directory ").replace("config.toml ", "plan ");
        format!("{} holds another run than row {row} of the plan (its config.toml differs):\n  {diffs}", dir.display())
    })
}

/// The state of `run`'s directory `dir`; one holding another run than the row's is failed.
pub fn status_of(dir: &Path, run: &PlannedRun) -> Result<RunStatus> {
    let planned = run.steps;
    let mut status = RunStatus { state: RunState::NotStarted, step: 0, last_eval: None, error: None };
    if !dir.is_dir() {
        return Ok(status);
    }
    status.last_eval = last_evaluation(dir);
    let checkpoint = dir.join("checkpoints").join("latest.safetensors");
    if checkpoint.is_file() {
        // The header only: the tensors stay unread.
        match Checkpoint::load_deferring(&checkpoint, |_| true).and_then(|c| c.step()) {
            Ok(s) => status.step = s,
            Err(e) => status.error = Some(format!("its checkpoint is unreadable: {e:#}")),
        }
    }
    let summary_done = read_summary(dir).is_some_and(|s| !s.interrupted && s.steps >= planned);
    let started = checkpoint.is_file() || summary_done || dir.join("config.toml").exists();
    if status.error.is_none() && started {
        status.error = not_the_planned_run(dir, run);
    }
    status.state = if is_locked(dir)? {
        status.step = status.step.max(last_logged_step(dir).unwrap_or(0));
        RunState::Running
    } else if status.error.is_none() && (status.step >= planned || summary_done) {
        status.step = status.step.max(planned);
        RunState::Done
    } else if let Some(error) = read_failure(dir).or_else(|| status.error.take()) {
        status.error = Some(error);
        RunState::Failed
    } else if dir.join("config.toml").is_file() {
        RunState::Interrupted
    } else {
        RunState::NotStarted
    };
    Ok(status)
}

/// The error of the failure recorded in `dir`, if any.
pub(super) fn read_failure(dir: &Path) -> Option<String> {
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join(FAILURE_JSON)).ok()?).ok()?;
    Some(v.get("error")?.as_str()?.to_string())
}

/// Writes `sweep-failure.json` into `dir` (created if missing): error, time, host, process, Slurm task.
pub(super) fn record_failure(dir: &Path, error: &str) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let slurm: serde_json::Map<String, serde_json::Value> =
        ["SLURM_JOB_ID", "SLURM_ARRAY_JOB_ID", "SLURM_ARRAY_TASK_ID", "SLURM_RESTART_COUNT"]
            .iter()
            .filter_map(|k| Some((k.to_string(), serde_json::Value::String(std::env::var(k).ok()?))))
            .collect();
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").map(|s| s.trim().to_string()).unwrap_or_default();
    let record =
        serde_json::json!({"error": error, "unix_time": now, "host": host, "pid": std::process::id(), "slurm": slurm});
    write_atomic(&dir.join(FAILURE_JSON), serde_json::to_string_pretty(&record)?.as_bytes())
}

/// The error of a sweep stopped by `signal` between its rows: `resume` goes on with it.
pub(super) fn stopped_before_the_end(signal: String, plan_dir: &Path, resume: String) -> anyhow::Error {
    Interrupted { signal, step: 0, dir: plan_dir.to_path_buf(), resume_with: Some(resume) }.into()
}

/// Trains `run` in `dir` to its planned steps, new or resumed (whose config must be the plan's).
fn train_one(dir: &Path, run: &PlannedRun, quiet: bool) -> Result<Summary> {
    let mut trainer = if dir.join("config.toml").is_file() {
        if let Some(why) = not_the_planned_run(dir, run) {
            bail!(why);
        }
        Trainer::resume(dir, Some(run.steps))?
    } else {
        Trainer::new(run.config.clone(), dir)?
    };
    trainer.progress_bar = !quiet;
    trainer.run()
}

/// A row's directory, status and heading, or `None` when it is skipped: done (counted in `done`)
/// or, where `skip_running`, held by another process (added to `busy`).
pub(super) fn unless_skipped(
    plan: &Plan,
    plan_dir: &Path,
    run: &PlannedRun,
    skip_running: bool,
    done: &mut usize,
    busy: &mut Vec<usize>,
) -> Result<Option<(PathBuf, RunStatus, String)>> {
    let dir = plan.run_dir(plan_dir, run);
    let status = status_of(&dir, run)?;
    let head = format!("[{}/{}] {}", run.index, plan.runs.len(), run.name);
    match status.state {
        RunState::Done => {
            eprintln!("== {head}: done ({} steps), skipped", status.step);
            *done += 1;
            Ok(None)
        }
        RunState::Running if skip_running => {
            eprintln!("== {head}: running in another process, skipped");
            busy.push(run.index);
            Ok(None)
        }
        _ => Ok(Some((dir, status, head))),
    }
}

/// The plan of `sweep run PLAN_DIR`, once the stop signals are handled; refused when it is not
/// `expect_plan`.
pub fn open_plan(plan_dir: &Path, expect_plan: Option<&str>) -> Result<Plan> {
    signals::install().context("cannot install the SIGINT/SIGTERM/SIGUSR1 handlers")?;
    let plan = Plan::read(plan_dir)?;
    if let Some(id) = expect_plan.filter(|id| *id != plan.id) {
        bail!(
            "{} now holds plan {}, not {id}, the plan this task was submitted with (it was replaced): \
             refusing to run its rows; submit the new plan's scripts instead",
            plan_dir.display(),
            plan.id
        );
    }
    Ok(plan)
}

/// `moderate sweep run PLAN [--index I]`, one row after another in this process (side by side:
/// `parallel.rs`). A `worker` of a side-by-side sweep skips its row if another process holds it.
pub fn run_plan(plan_dir: &Path, plan: &Plan, index: Option<usize>, quiet: bool, worker: bool) -> Result<()> {
    let (rows, resume) = match index {
        Some(i) => (vec![plan.row(i, plan_dir)?], format!("moderate sweep run {} --index {i}", plan_dir.display())),
        None => (plan.runs.iter().collect(), format!("moderate sweep run {}", plan_dir.display())),
    };
    let (mut done, mut ran, mut busy, mut failed) = (0usize, 0usize, Vec::new(), Vec::<(usize, String)>::new());
    for run in rows {
        if let Some(signal) = signals::pending() {
            return Err(stopped_before_the_end(signal.into(), plan_dir, resume));
        }
        let Some((dir, status, head)) =
            unless_skipped(plan, plan_dir, run, index.is_none() || worker, &mut done, &mut busy)?
        else {
            continue;
        };
        match status.state {
            RunState::Running => {
                // A task restarted while the trainer of its previous allocation still writes its
                // last checkpoint: wait for it a while, then ask to be tried again later.
                eprintln!("== {head}: in use by another process; waiting up to {} s for it", LOCK_WAIT.as_secs());
                let t0 = std::time::Instant::now();
                while is_locked(&dir)? && t0.elapsed() < LOCK_WAIT && signals::pending().is_none() {
                    std::thread::sleep(std::time::Duration::from_millis(500));
                }
                if is_locked(&dir)? {
                    return Err(ExitCode { code: signals::EXIT_INTERRUPTED, message: format!("{}: still in use by another process; try again later (status 75: the sbatch script requeues the task)", dir.display()) }.into());
                }
            }
            RunState::NotStarted => {
                let (algo, env, seeds, steps) = (run.algo, &run.env, &run.seeds, run.steps);
                eprintln!("== {head}: starting ({algo} on {env}, seeds {seeds:?}, {steps} steps) in {}", dir.display())
            }
            _ => eprintln!("== {head}: resuming at step {} of {} in {}", status.step, run.steps, dir.display()),
        }
        let attempt = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| train_one(&dir, run, quiet)));
        let outcome = attempt.unwrap_or_else(|panic| {
            let what = (panic.downcast_ref::<String>().map(String::as_str))
                .or_else(|| panic.downcast_ref::<&str>().copied())
                .unwrap_or("a panic");
            Err(anyhow!("panicked: {what}"))
        });
        match outcome {
            Ok(summary) if summary.interrupted => {
                let signal = summary.signal.clone().unwrap_or_else(|| "a signal".into());
                // A stop during the start-up (the compile, say) comes before any checkpoint.
                let saved = if dir.join("checkpoints/latest.safetensors").exists() {
                    "with its checkpoint saved".to_string()
                } else {
                    "before its first checkpoint (it starts again from step 0)".to_string()
                };
                eprintln!("== {head}: stopped by {signal} at step {} {saved}", summary.steps);
                return Err(Interrupted { signal, step: summary.steps, dir, resume_with: Some(resume) }.into());
            }
            Ok(summary) => {
                let _ = std::fs::remove_file(dir.join(FAILURE_JSON));
                let evals: Vec<String> =
                    summary.final_eval.iter().map(|(s, m, _)| format!("seed {s}: {m:.1}")).collect();
                eprintln!("== {head}: done at step {} (final evaluation {})", summary.steps, evals.join(", "));
                done += 1;
                ran += 1;
            }
            // Another process took it between the status check and the start (it holds the
            // lock, or already finished it): not a failure of the run.
            Err(_) if status_of(&dir, run).is_ok_and(|s| s.state == RunState::Done) => {
                eprintln!("== {head}: done by another process");
                done += 1;
            }
            Err(e)
                if e.downcast_ref::<InUse>().is_some()
                    || status_of(&dir, run).is_ok_and(|s| s.state == RunState::Running) =>
            {
                if index.is_some() && !worker {
                    let message = format!("{e:#}; try again later (status 75: the sbatch script requeues the task)");
                    return Err(ExitCode { code: signals::EXIT_INTERRUPTED, message }.into());
                }
                eprintln!("== {head}: running in another process, skipped");
                busy.push(run.index);
            }
            Err(e) => {
                let message = format!("{e:#}");
                eprintln!("== {head}: FAILED: {message}");
                if let Err(r) = record_failure(&dir, &message) {
                    eprintln!("   (and its failure could not be recorded: {r:#})");
                }
                failed.push((run.index, message));
            }
        }
    }
    // A sweep of the whole plan waits for the rows it found running elsewhere; a task of one
    // row, or a worker of a side-by-side sweep (whose coordinator waits), does not.
    finish(plan, plan_dir, (done, ran), &busy, index.is_none(), &failed)
}

/// Waits until no other process holds a row of `busy`, so that a sweep of the whole plan ends when
/// the plan does (`sweep run P && moderate report P`): the rows that ended done, and the others
/// with their state. A stop signal ends the wait (exit 75; the runs elsewhere go on).
fn wait_for_rows_elsewhere(plan: &Plan, plan_dir: &Path, busy: &[usize]) -> Result<(usize, Vec<(usize, String)>)> {
    eprintln!("== waiting for rows {busy:?}, which another process is training, to end");
    let mut waiting: Vec<&PlannedRun> = busy.iter().map(|&i| &plan.runs[i]).collect();
    let (mut done, mut unfinished) = (0, Vec::new());
    while !waiting.is_empty() {
        if let Some(signal) = signals::pending() {
            let message = format!("stopped by {signal} while waiting for rows {busy:?} (their trainers go on)");
            return Err(ExitCode { code: signals::EXIT_INTERRUPTED, message }.into());
        }
        let mut still = Vec::new();
        for run in waiting {
            let status = status_of(&plan.run_dir(plan_dir, run), run)?;
            match status.state {
                RunState::Running => still.push(run),
                RunState::Done => {
                    eprintln!("== row {}: done by another process", run.index);
                    done += 1;
                }
                other => {
                    let (state, step) = (other.name(), status.step);
                    eprintln!("== row {}: ended in another process, {state} at step {step}", run.index);
                    unfinished.push((run.index, format!("{state} in another process at step {step}")));
                }
            }
        }
        waiting = still;
        if !waiting.is_empty() {
            std::thread::sleep(std::time::Duration::from_millis(500));
        }
    }
    Ok((done, unfinished))
}

/// The sweep's closing line on stdout, and an error naming the rows that failed or, waited for
/// (`wait_for_busy`), ended unfinished.
pub(super) fn finish(
    plan: &Plan,
    plan_dir: &Path,
    (mut done, ran): (usize, usize),
    busy: &[usize],
    wait_for_busy: bool,
    failed: &[(usize, String)],
) -> Result<()> {
    let (mut busy, mut unfinished) = (busy, Vec::new());
    if wait_for_busy && !busy.is_empty() {
        let (ended_done, ended_unfinished) = wait_for_rows_elsewhere(plan, plan_dir, busy)?;
        done += ended_done;
        unfinished = ended_unfinished;
        busy = &[];
    }
    let mut line = format!("sweep {}: {done} done ({ran} trained now)", plan_dir.display());
    if !busy.is_empty() {
        line.push_str(&format!(", {} running elsewhere (rows {busy:?})", busy.len()));
    }
    let indices = |rows: &[(usize, String)]| rows.iter().map(|f| f.0).collect::<Vec<_>>();
    if !failed.is_empty() {
        let (n, rows, dir) = (failed.len(), indices(failed), plan_dir.display());
        line.push_str(&format!(", {n} failed (rows {rows:?}; `moderate sweep status {dir}` shows why)"));
    }
    if !unfinished.is_empty() {
        let (n, rows) = (unfinished.len(), indices(&unfinished));
        line.push_str(&format!(", {n} ended unfinished in another process (rows {rows:?})"));
    }
    writeln!(crate::output::Stdout, "{line}")?;
    let (code, what, rows) = match (failed, &unfinished[..]) {
        ([], []) => return Ok(()),
        ([], unfinished) => (3, "did not finish", unfinished),
        (failed, _) => (1, "failed", failed),
    };
    let detail: Vec<String> = rows.iter().map(|(i, m)| format!("row {i}: {m}")).collect();
    Err(ExitCode { code, message: format!("{} run(s) {what}:\n  {}", rows.len(), detail.join("\n  ")) }.into())
}

/// The Slurm states of the plan's submitted array tasks by row, from `sacct` if it answers.
fn slurm_states(plan_dir: &Path) -> std::collections::BTreeMap<usize, String> {
    let read = || {
        let jobs = std::fs::read_to_string(plan_dir.join(super::slurm::JOBS_TSV)).ok()?;
        let ids: Vec<&str> = jobs
            .lines()
            .filter_map(|l| l.split('\t').next())
            .filter(|id| !id.is_empty() && id.bytes().all(|b| b.is_ascii_digit()))
            .collect();
        (!ids.is_empty()).then_some(())?;
        let o = std::process::Command::new("timeout")
            .args(["10", "sacct", "-n", "-P", "-X", "--format=JobID,State", "-j", &ids.join(",")])
            .output()
            .ok()
            .filter(|o| o.status.success())?;
        let states = String::from_utf8_lossy(&o.stdout);
        let task_state = |line: &str| {
            let (job, state) = line.split_once('|')?;
            // `12_3` is task 3 of array 12 (= row 3); `12_[4-9%2]` is the pending rest.
            Some((job.split_once('_')?.1.parse::<usize>().ok()?, state.to_string()))
        };
        Some(states.lines().filter_map(task_state).collect())
    };
    read().unwrap_or_default()
}

/// `moderate sweep status PLAN`.
pub fn status(plan_dir: &Path) -> Result<()> {
    let plan = Plan::read(plan_dir)?;
    let slurm = slurm_states(plan_dir);
    let (mut rows, mut failures) = (Vec::new(), Vec::new());
    let mut counts = std::collections::BTreeMap::<&str, usize>::new();
    for run in &plan.runs {
        let st = status_of(&plan.run_dir(plan_dir, run), run)?;
        *counts.entry(st.state.name()).or_default() += 1;
        if let Some(e) = &st.error {
            failures.push(format!("row {}: {e}", run.index));
        }
        rows.push([
            run.index.to_string(),
            st.state.name().into(),
            format!("{}/{}", st.step, run.steps),
            st.last_eval.map_or("-".to_string(), |(s, m)| format!("{m:.1} at {s}")),
            slurm.get(&run.index).cloned().unwrap_or_else(|| "-".into()),
            run.name.clone(),
        ]);
    }
    let mut out = crate::output::Stdout;
    if slurm.is_empty() {
        let rows: Vec<[String; 5]> = rows.into_iter().map(|[a, b, c, d, _, f]| [a, b, c, d, f]).collect();
        write!(out, "{}", text_table(&["index", "state", "steps", "last eval (mean return)", "run"], &rows))?;
    } else {
        write!(out, "{}", text_table(&["index", "state", "steps", "last eval (mean return)", "slurm", "run"], &rows))?;
    }
    for f in &failures {
        writeln!(out, "{f}")?;
    }
    let summary: Vec<String> = counts.iter().map(|(k, n)| format!("{n} {k}")).collect();
    writeln!(out, "{} runs: {}", plan.runs.len(), summary.join(", "))?;
    if counts.get("done").copied().unwrap_or(0) == plan.runs.len() {
        return Ok(());
    }
    Err(ExitCode { code: if counts.contains_key("failed") { 4 } else { 3 }, message: String::new() }.into())
}
