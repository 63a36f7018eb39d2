//! `sweep run --jobs N` (N >= 2, the default on a machine of several cores): the rows run side by
//! side, each in a worker process (`sweep run PLAN --index I --worker`) pinned to `--threads` CPUs
//! of its own, with XLA's thread pool of that size (`PJRT_NPROC`).
//!
//! Why processes, pinned: a run's loop is a chain of small dependent steps, so a second core helps
//! it little while a second run on that core doubles the work done (docs/benchmarks.md, "Runs side
//! by side"). A process per run keeps its state, signals and lock those of a run trained alone, and
//! a run's bits depend neither on its thread count nor on its CPUs (`graphs::pjrt::threads`).
//!
//! The workers are in the parent's process group: a Ctrl-C reaches them all; a SIGTERM, SIGUSR1 or
//! SIGHUP to the parent alone is passed on as SIGTERM; each saves its checkpoint and the sweep
//! exits 75. A worker whose parent dies gets SIGTERM from the kernel. Each takes its row's lock, so
//! a second `sweep run` on the plan takes only the rows nobody holds.

use super::run::{read_failure, record_failure, status_of, stopped_before_the_end, unless_skipped, RunState};
use super::{Plan, PlannedRun};
use crate::train::signals;
use anyhow::{Context, Result};
use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

/// The CPUs each of `jobs` runs of `threads` threads is pinned to: `threads` contiguous CPUs of
/// `cpus` each, in turn (more jobs than fit share CPUs round-robin), never one CPU twice in a run.
pub fn slots(cpus: &[usize], jobs: usize, threads: usize) -> Vec<Vec<usize>> {
    let n = cpus.len();
    (0..jobs)
        .map(|k| {
            let mut slot: Vec<usize> = (0..threads.min(n)).map(|i| cpus[(k * threads + i) % n]).collect();
            slot.sort_unstable();
            slot
        })
        .collect()
}

/// A running worker: its row, its slot, the process.
struct Worker {
    run: usize,
    slot: usize,
    child: Child,
    /// The threads copying its output to ours, joined when it ends.
    pipes: Vec<std::thread::JoinHandle<()>>,
}

/// Copies each line of `from` to our stderr in one write (lines never interleave), `[row i] ` in
/// front of those not headed `== [i/n]`; a worker's closing `sweep PLAN: ...` line is dropped.
fn copy_lines(from: impl Read + Send + 'static, row: usize) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        for line in BufReader::new(from).split(b'\n').map_while(Result::ok) {
            let text = String::from_utf8_lossy(&line);
            if text.starts_with("sweep ") {
                continue;
            }
            let line = if text.starts_with("== [") { format!("{text}\n") } else { format!("[row {row}] {text}\n") };
            let _ = std::io::stderr().lock().write_all(line.as_bytes());
        }
    })
}

/// Starts the worker of `run` on `cpus`.
fn spawn(
    plan_dir: &Path,
    plan: &Plan,
    run: &PlannedRun,
    cpus: &[usize],
    threads: usize,
    quiet: bool,
) -> Result<(Child, Vec<std::thread::JoinHandle<()>>)> {
    let exe = std::env::current_exe().context("cannot find this program's own executable to start a worker")?;
    let mut cmd = Command::new(exe);
    cmd.args(["sweep", "run"]).arg(plan_dir);
    cmd.args(["--index", &run.index.to_string(), "--expect-plan", &plan.id, "--worker"]);
    cmd.args(["--threads", &threads.to_string()]).args(quiet.then_some("--quiet"));
    cmd.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped());
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    for &c in cpus {
        // SAFETY: `c` is a CPU of this process's own mask, below CPU_SETSIZE.
        unsafe { libc::CPU_SET(c, &mut set) };
    }
    // SAFETY: between fork and exec the closure calls only async-signal-safe system calls.
    unsafe {
        cmd.pre_exec(move || {
            if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // A worker outliving this process would train unseen: SIGTERM saves and stops it.
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let mut child = cmd.spawn().with_context(|| format!("cannot start the worker of row {}", run.index))?;
    let pipes = vec![
        copy_lines(child.stdout.take().expect("piped stdout"), run.index),
        copy_lines(child.stderr.take().expect("piped stderr"), run.index),
    ];
    Ok((child, pipes))
}

/// How one worker ended.
enum Ended {
    Done,
    /// It found the row held by another process, and skipped it.
    Busy,
    Stopped,
    Failed(String),
}

fn ended(plan: &Plan, plan_dir: &Path, run: &PlannedRun, status: std::process::ExitStatus) -> Ended {
    let dir = plan.run_dir(plan_dir, run);
    let state = status_of(&dir, run).map(|s| s.state);
    match status.code() {
        Some(0) if matches!(state, Ok(RunState::Done)) => Ended::Done,
        Some(0) => Ended::Busy,
        Some(c) if c == signals::EXIT_INTERRUPTED as i32 || c == signals::EXIT_FORCED => Ended::Stopped,
        _ => {
            // The worker records its own failures; one that died without a word (a kill, a
            // crash of the plugin) is recorded here.
            let why = match (status.code(), status.signal()) {
                (_, Some(sig)) => format!("its worker process was killed by signal {sig}"),
                (Some(c), _) => format!("its worker process exited with status {c}"),
                _ => "its worker process ended".into(),
            };
            match read_failure(&dir) {
                Some(message) if status.code() == Some(1) => Ended::Failed(message),
                _ => {
                    if let Err(e) = record_failure(&dir, &why) {
                        eprintln!("   (and its failure could not be recorded: {e:#})");
                    }
                    Ended::Failed(why)
                }
            }
        }
    }
}

/// `moderate sweep run PLAN --jobs N` for N >= 2 (module doc).
pub fn run_side_by_side(plan_dir: &Path, plan: &Plan, jobs: usize, threads: usize, quiet: bool) -> Result<()> {
    let cpus = graphs::pjrt::threads::affinity();
    let slots = slots(&cpus, jobs, threads);
    let total = plan.runs.len();
    if jobs * threads > cpus.len() {
        eprintln!("sweep: {jobs} runs of {threads} thread(s) side by side on {} CPUs: some share a CPU", cpus.len());
    }
    let (mut done, mut ran, mut busy, mut failed) = (0usize, 0usize, Vec::new(), Vec::<(usize, String)>::new());
    let mut queue: std::collections::VecDeque<&PlannedRun> = std::collections::VecDeque::new();
    for run in &plan.runs {
        if unless_skipped(plan, plan_dir, run, true, &mut done, &mut busy)?.is_some() {
            queue.push_back(run);
        }
    }
    let in_use = slots.len().min(queue.len());
    if in_use > 0 {
        let shares: Vec<String> = slots[..in_use].iter().map(|s| format!("{s:?}")).collect();
        let (n, shares) = (queue.len(), shares.join(", "));
        eprintln!(
            "sweep: {n} runs to train, {in_use} side by side, each on {threads} thread(s) pinned to CPUs {shares}"
        );
    }
    let mut free: Vec<usize> = (0..slots.len()).rev().collect();
    let mut workers: Vec<Worker> = Vec::new();
    let mut stopping: Option<String> = None;
    let mut passed_on = false;
    loop {
        if stopping.is_none() {
            stopping = signals::pending().map(String::from);
        }
        if stopping.is_some() && !passed_on {
            passed_on = true;
            for w in &workers {
                // SAFETY: kill sends a signal to our own child, which we have not reaped.
                unsafe { libc::kill(w.child.id() as libc::pid_t, libc::SIGTERM) };
            }
        }
        while stopping.is_none() && !free.is_empty() {
            let Some(run) = queue.pop_front() else { break };
            let slot = free.pop().expect("a free slot");
            match spawn(plan_dir, plan, run, &slots[slot], threads, quiet) {
                Ok((child, pipes)) => workers.push(Worker { run: run.index, slot, child, pipes }),
                Err(e) => {
                    free.push(slot);
                    eprintln!("== [{}/{total}] {}: FAILED: {e:#}", run.index, run.name);
                    failed.push((run.index, format!("{e:#}")));
                }
            }
        }
        if workers.is_empty() {
            break;
        }
        let mut k = 0;
        while k < workers.len() {
            match workers[k].child.try_wait().context("waiting for a worker")? {
                None => k += 1,
                Some(status) => {
                    let w = workers.swap_remove(k);
                    for p in w.pipes {
                        let _ = p.join();
                    }
                    free.push(w.slot);
                    let run = &plan.runs[w.run];
                    match ended(plan, plan_dir, run, status) {
                        Ended::Done => {
                            done += 1;
                            ran += 1;
                        }
                        Ended::Busy => busy.push(run.index),
                        Ended::Stopped => {
                            stopping.get_or_insert_with(|| "a signal".into());
                        }
                        Ended::Failed(message) => failed.push((run.index, message)),
                    }
                }
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    if let Some(signal) = stopping {
        return Err(stopped_before_the_end(signal, plan_dir, format!("moderate sweep run {}", plan_dir.display())));
    }
    busy.sort_unstable();
    failed.sort_unstable_by_key(|f| f.0);
    super::run::finish(plan, plan_dir, (done, ran), &busy, true, &failed)
}

#[cfg(test)]
mod tests {
    use super::slots;

    #[test]
    fn every_run_gets_its_threads_worth_of_cpus_shared_in_turn_when_they_run_out() {
        assert_eq!(slots(&[0, 1], 2, 1), vec![vec![0], vec![1]]);
        assert_eq!(slots(&[0, 1, 2, 3], 2, 2), vec![vec![0, 1], vec![2, 3]]);
        // Three CPUs, two runs of one thread: one idles.
        assert_eq!(slots(&[4, 5, 6], 2, 1), vec![vec![4], vec![5]]);
        assert_eq!(slots(&[0, 1], 3, 1), vec![vec![0], vec![1], vec![0]]);
        assert_eq!(slots(&[0, 1, 2], 2, 2), vec![vec![0, 1], vec![0, 2]]);
        // More threads than CPUs: each run gets them all, once.
        assert_eq!(slots(&[3, 7], 1, 4), vec![vec![3, 7]]);
    }
}
