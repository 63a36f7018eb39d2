//! `sweep slurm`: a plan as Slurm job arrays, one sbatch script per task (env) of the plan, each
//! asking for the time and memory its runs need; array task i runs `moderate sweep run PLAN
//! --index i` (array indices are row indices).
//!
//! Preemption and time limits: the scripts ask for `--signal=B:USR1@MARGIN`, `--requeue` and
//! `--open-mode=append`. The batch shell forwards USR1 and TERM (preemption, `scancel`) to the
//! trainer, which checkpoints and exits 75; the script then requeues its own task (`scontrol
//! requeue JOB_TASK`), which resumes. Any other status ends the task (0 done, 1 failed).
//!
//! Requests: `--time` and `--mem` default to the figures `scripts/measure-sweep-costs` measured
//! (`measured.jsonl`: steps/s and peak RSS of every algorithm x task, 5 seeds), scaled to each run
//! as the script's header states. Next to read: `../train/signals.rs`.

use super::{Plan, PlannedRun, PLAN_JSON};
use crate::config::{default_config, Algo, TrainConfig};
use crate::train::memory;
use anyhow::{anyhow, bail, Context, Result};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// The submitted jobs of a plan, one line each: job id, script, array indices, unix time.
pub const JOBS_TSV: &str = "slurm/jobs.tsv";

/// Headroom on measured figures: the nodes, evaluations and checkpoints are not what was measured.
const TIME_HEADROOM: f64 = 1.25;
const MEMORY_HEADROOM: f64 = 1.25;

/// Flags of `moderate sweep slurm`.
#[derive(clap::Args)]
pub struct SlurmArgs {
    /// The plan directory (`sweep plan --out`).
    pub plan: PathBuf,
    /// Partition (`#SBATCH --partition`); default: the cluster's default.
    #[arg(long)]
    pub partition: Option<String>,
    /// Time limit of each array task, HH:MM:SS or D-HH:MM:SS (default: the longest estimated
    /// run of the array). A run longer than this is checkpointed and requeued, so a partition's
    /// maximum is enough.
    #[arg(long)]
    pub time: Option<String>,
    /// CPUs per task, and XLA's threads in its run (`sweep run --threads`); a run's bits do
    /// not depend on that count.
    #[arg(long, default_value_t = 1)]
    pub cpus_per_task: usize,
    /// Memory per task in Slurm's syntax (`16G`, `12000M`); default: the largest estimated
    /// peak RSS of the array's runs.
    #[arg(long)]
    pub mem: Option<String>,
    /// GPUs per task (`#SBATCH --gpus`); default none.
    #[arg(long)]
    pub gpus: Option<usize>,
    /// At most K tasks of each array at once (`--array=...%K`).
    #[arg(long)]
    pub max_parallel: Option<usize>,
    /// Seconds before the time limit at which Slurm warns the task (USR1) to checkpoint.
    #[arg(long, default_value_t = 300)]
    pub signal_margin: u64,
    /// The moderate binary the tasks run (default: this one).
    #[arg(long)]
    pub bin: Option<PathBuf>,
    /// Submit the scripts with sbatch and print the job ids.
    #[arg(long)]
    pub submit: bool,
}

/// One measured figure set: `moderate bench train` of an algorithm on a task.
#[derive(Clone, Debug, serde::Deserialize)]
struct Measured {
    algo: Algo,
    env: String,
    seeds: usize,
    updates_per_s: f64,
    peak_rss_mib: f64,
    compile_s: f64,
    machine: String,
}

fn measured() -> Result<Vec<Measured>> {
    include_str!("measured.jsonl")
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).map_err(|e| anyhow!("measured.jsonl: {e}: {l}")))
        .collect()
}

/// What one run is estimated to need, and the assumption behind it.
#[derive(Clone, Debug, PartialEq)]
pub struct Request {
    pub seconds: f64,
    pub mib: f64,
    pub basis: String,
}

/// The time and memory of `run`: its steps over the measured speed of its algorithm on its task
/// (else the costliest measured), scaled by seeds beyond the measured 5, critics beyond the
/// paper's and updates per env step; the measured peak RSS with its own replay buffers.
fn request(run: &PlannedRun, table: &[Measured]) -> Result<Request> {
    let cfg = &run.config;
    let of_algo = table.iter().filter(|m| m.algo == cfg.algo);
    let (m, proxy) = match table.iter().find(|m| m.algo == cfg.algo && m.env == cfg.env) {
        Some(m) => (m, false),
        None => {
            let slowest = of_algo.min_by(|a, b| a.updates_per_s.total_cmp(&b.updates_per_s));
            (slowest.ok_or_else(|| anyhow!("no measured figures for {}", cfg.algo))?, true)
        }
    };
    let paper = default_config(cfg.algo, &m.env);
    let seeds = (cfg.seeds.len() as f64 / m.seeds as f64).max(1.0);
    let critics = (cfg.n_critics as f64 / paper.n_critics as f64).max(1.0);
    let updates = (cfg.gradient_steps as f64 / cfg.train_freq as f64).max(1.0);
    let seconds = (cfg.steps as f64 / m.updates_per_s * seeds * critics * updates + m.compile_s) * TIME_HEADROOM;

    let bench = TrainConfig { seeds: (0..m.seeds as u64).collect(), buffer_size: 50_000, ..paper };
    let replay = |c: &TrainConfig, env: &str| -> Result<f64> {
        let e = envs::make(env, &envs::parse_options(&c.env_options)?)?;
        let est = memory::estimate(c, e.observation_space().size(), e.action_space().size());
        Ok(est.replay.unwrap_or(u64::MAX) as f64 / (1024.0 * 1024.0))
    };
    let mib = ((m.peak_rss_mib - replay(&bench, &m.env)?).max(0.0) * seeds * critics + replay(cfg, &cfg.env)?)
        * MEMORY_HEADROOM;
    let proxy = if proxy { "no figures for this task; the costliest measured: " } else { "" };
    let scale = seeds * critics * updates;
    let scaled = if scale > 1.0 {
        format!("; scaled x{scale:.2} for seeds, critics and updates per step")
    } else {
        String::new()
    };
    let (algo, env, speed, n, rss, machine) = (m.algo, &m.env, m.updates_per_s, m.seeds, m.peak_rss_mib, &m.machine);
    let basis =
        format!("{proxy}{algo} on {env}: {speed:.2} steps/s with {n} seeds, peak RSS {rss:.0} MiB ({machine}){scaled}");
    Ok(Request { seconds, mib, basis })
}

/// `D-HH:MM:SS`, rounded up to whole minutes.
fn slurm_time(seconds: f64) -> String {
    let minutes = (seconds / 60.0).ceil().max(1.0) as u64;
    let (d, h, m) = (minutes / 1440, minutes / 60 % 24, minutes % 60);
    if d > 0 {
        format!("{d}-{h:02}:{m:02}:00")
    } else {
        format!("{h:02}:{m:02}:00")
    }
}

/// Seconds of a `--time` in sbatch's forms (`M`, `M:S`, `H:M:S`, `D-H`, `D-H:M`, `D-H:M:S`). It
/// goes into the script as given, so anything else (`UNLIMITED`, 99 minutes, a line break) is refused.
fn parse_slurm_time(text: &str) -> Result<u64> {
    let bad = || {
        anyhow!("--time {text:?}: expected one of sbatch's forms M, M:S, H:M:S, D-H, D-H:M or D-H:M:S (e.g. 12:00:00, 2-00:00:00), minutes and seconds below 60, hours below 24 after days")
    };
    // Digits alone (`parse` also takes a sign); an empty part fails to parse.
    let number = |p: &str| match p.bytes().all(|b| b.is_ascii_digit()) {
        true => p.parse::<u64>().map_err(|_| bad()),
        false => Err(bad()),
    };
    let (days, rest) = match text.split_once('-') {
        Some((d, r)) => (Some(number(d)?), r),
        None => (None, text),
    };
    let parts: Vec<u64> = rest.split(':').map(number).collect::<Result<_>>()?;
    let below = |v: u64, limit: u64| if v < limit { Ok(v) } else { Err(bad()) };
    let secs = match (days, &parts[..]) {
        (None, [m]) => m * 60,
        (None, [m, s]) => m * 60 + below(*s, 60)?,
        (None, [h, m, s]) => h * 3600 + below(*m, 60)? * 60 + below(*s, 60)?,
        (Some(_), [h]) => below(*h, 24)? * 3600,
        (Some(_), [h, m]) => below(*h, 24)? * 3600 + below(*m, 60)? * 60,
        (Some(_), [h, m, s]) => below(*h, 24)? * 3600 + below(*m, 60)? * 60 + below(*s, 60)?,
        _ => return Err(bad()),
    };
    Ok(days.unwrap_or(0) * 86400 + secs)
}

/// A `--mem` in sbatch's syntax: a whole number with an optional unit K, M, G or T.
fn check_slurm_mem(text: &str) -> Result<()> {
    let digits = text.strip_suffix(['K', 'M', 'G', 'T', 'k', 'm', 'g', 't']).unwrap_or(text);
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) || digits.bytes().all(|b| b == b'0') {
        bail!("--mem {text:?}: expected sbatch's memory size, a whole number above 0 with an optional unit K, M, G or T (16G, 12000M)");
    }
    Ok(())
}

/// A `--partition`: a partition name, or a comma-separated list of them (sbatch takes either).
fn check_slurm_partition(text: &str) -> Result<()> {
    let name_ok = |n: &str| !n.is_empty() && n.chars().all(|c| c.is_ascii_alphanumeric() || "_-.".contains(c));
    if !text.split(',').all(name_ok) {
        bail!("--partition {text:?}: expected a partition name (letters, digits, `_`, `-`, `.`) or a comma-separated list of them");
    }
    Ok(())
}

/// A job name from an env id, other than `[A-Za-z0-9_.-]` made `-` so it cannot break `#SBATCH`.
fn job_name(env: &str) -> String {
    let safe: String = env
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || "_-.".contains(c) { c.to_ascii_lowercase() } else { '-' })
        .collect();
    format!("moderate-{safe}")
}

/// `0-8,45,50-52`: Slurm's array index list of sorted `indices`.
fn index_ranges(indices: &[usize]) -> String {
    let mut spans: Vec<(usize, usize)> = Vec::new();
    for &i in indices {
        match spans.last_mut() {
            Some((_, end)) if *end + 1 == i => *end = i,
            _ => spans.push((i, i)),
        }
    }
    let span = |&(a, b): &(usize, usize)| if a == b { a.to_string() } else { format!("{a}-{b}") };
    spans.iter().map(span).collect::<Vec<_>>().join(",")
}

/// Quotes `s` for bash (single quotes).
fn sh(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// The sbatch script of one array: `rows` of `plan`, with the requests given or estimated.
fn script(
    plan: &Plan,
    plan_dir: &Path,
    bin: &Path,
    env: &str,
    rows: &[&PlannedRun],
    args: &SlurmArgs,
    all_requests: &[Request],
) -> Result<String> {
    let requests: Vec<&Request> = rows.iter().map(|r| &all_requests[r.index]).collect();
    let longest = requests.iter().map(|r| r.seconds).fold(0.0, f64::max);
    let largest = requests.iter().map(|r| r.mib).fold(0.0, f64::max);
    let time = args.time.clone().unwrap_or_else(|| slurm_time(longest + args.signal_margin as f64));
    let limit = parse_slurm_time(&time)?;
    if args.signal_margin >= limit {
        bail!(
            "--signal-margin {} is not below the time limit {time}: the warning would come before the task starts",
            args.signal_margin
        );
    }
    let mem = args.mem.clone().unwrap_or_else(|| format!("{}M", ((largest / 256.0).ceil() * 256.0).max(256.0) as u64));
    let indices: Vec<usize> = rows.iter().map(|r| r.index).collect();
    let mut array = index_ranges(&indices);
    if let Some(k) = args.max_parallel {
        if k == 0 {
            bail!("--max-parallel 0: at least one task must run");
        }
        array = format!("{array}%{k}");
    }
    let logs = plan_dir.join("slurm").join("logs");
    let row_lines: String = rows
        .iter()
        .zip(&requests)
        .map(|(r, q)| {
            let changes = if r.changes.is_empty() { "paper config".to_string() } else { r.changes.join("; ") };
            let (algo, time, mib, basis) = (r.algo.name(), slurm_time(q.seconds), q.mib, &q.basis);
            format!("#   row {:>3} {algo:<10} {changes}: {time} and {mib:.0} MiB (from {basis})\n", r.index)
        })
        .collect();
    let time_why = if args.time.is_some() { " (given)" } else { " (the longest run, plus the signal margin)" };
    let mem_why = if args.mem.is_some() { " (given)" } else { " (the largest run)" };
    let optional: String = [
        args.partition.as_ref().map(|p| format!("#SBATCH --partition={p}\n")),
        args.gpus.map(|g| format!("#SBATCH --gpus={g}\n")),
    ]
    .into_iter()
    .flatten()
    .collect();
    let (n, studies, job, margin, cpus) =
        (rows.len(), plan.studies.join(", "), job_name(env), args.signal_margin, args.cpus_per_task);
    Ok(format!(
        r#"#!/bin/bash
# moderate sweep: {n} runs on {env} of plan {id} ({studies}), as one Slurm job array.
# Written by `moderate sweep slurm`; array task i runs row i of the plan (`moderate sweep run PLAN --index i`).
#
# Requests and the assumption behind them: the estimate of a run is its steps over the measured
# env steps/s of its algorithm on its task, plus compile time, times {TIME_HEADROOM} headroom; its memory the
# measured peak RSS with the run's replay buffers in place of the benchmark's, times {MEMORY_HEADROOM}.
{row_lines}# --time {time}{time_why}; --mem {mem}{mem_why}.
# A run that outlasts --time gets USR1 {margin} s before the limit, checkpoints, exits with status 75 and is
# requeued by this script; preemption (SIGTERM) does the same. Status 0: done; other: failed (see `moderate sweep status`).
#SBATCH --job-name={job}
#SBATCH --array={array}
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output={logs}/%x_%A_%a.out
#SBATCH --signal=B:USR1@{margin}
#SBATCH --time={time}
#SBATCH --cpus-per-task={cpus}
#SBATCH --mem={mem}
{optional}
set -u
plan={plan}
bin={bin}
task="${{SLURM_ARRAY_JOB_ID}}_${{SLURM_ARRAY_TASK_ID}}"
echo "== moderate sweep: task $task (row $SLURM_ARRAY_TASK_ID, restart ${{SLURM_RESTART_COUNT:-0}}) on $(hostname) at $(date -u +%Y-%m-%dT%H:%M:%SZ)"
"$bin" sweep run "$plan" --index "$SLURM_ARRAY_TASK_ID" --expect-plan {id} --threads {cpus} --quiet &
child=$!
# The time-limit warning (USR1, to this shell only) and SIGTERM go on to the trainer, which
# saves its checkpoint and exits 75. `wait` returns early on a trapped signal: wait again.
trap 'kill -USR1 "$child" 2>/dev/null' USR1
trap 'kill -TERM "$child" 2>/dev/null' TERM
while kill -0 "$child" 2>/dev/null; do wait "$child"; done
wait "$child"
status=$?
echo "== task $task: exit status $status at $(date -u +%Y-%m-%dT%H:%M:%SZ)"
if [ "$status" -eq 75 ]; then
  # Slurm kills this shell as it requeues the task: nothing after this line runs. The task is
  # named as ARRAY_TASK: an array's last task has the array's own job id, which names them all.
  echo "== task $task: stopped with its checkpoint saved; requeueing it to resume"
  scontrol requeue "$task" || echo "== task $task: not requeued by this script (fine if Slurm requeued it already, as on preemption; otherwise submit the script again: the run resumes from its checkpoint)"
fi
exit "$status"
"#,
        id = plan.id,
        logs = logs.display(),
        plan = sh(&plan_dir.display().to_string()),
        bin = sh(&bin.display().to_string()),
    ))
}

/// `moderate sweep slurm PLAN ...`.
pub fn main(args: &SlurmArgs) -> Result<()> {
    let plan_dir = std::fs::canonicalize(&args.plan)
        .with_context(|| format!("cannot find the plan directory {}", args.plan.display()))?;
    // `#SBATCH --output=PATH` takes no quoting.
    if plan_dir.to_string_lossy().chars().any(char::is_whitespace) {
        bail!("the plan directory {} has white space in its path, which #SBATCH --output cannot take: move or link the plan elsewhere", plan_dir.display());
    }
    let plan = Plan::read(&plan_dir)?;
    if plan.runs.is_empty() {
        bail!("{} has no runs", plan_dir.join(PLAN_JSON).display());
    }
    if args.cpus_per_task == 0 || args.cpus_per_task > 4096 {
        bail!("--cpus-per-task {}: a task needs 1 to 4096 CPUs (its run's XLA threads)", args.cpus_per_task);
    }
    // The values written into the scripts as given, checked before anything is written.
    args.time.as_deref().map(parse_slurm_time).transpose()?;
    args.mem.as_deref().map(check_slurm_mem).transpose()?;
    args.partition.as_deref().map(check_slurm_partition).transpose()?;
    let bin = match &args.bin {
        Some(b) => std::fs::canonicalize(b).with_context(|| format!("--bin {}: no such file", b.display()))?,
        None => std::env::current_exe().context("cannot find this binary's path for the scripts (pass --bin)")?,
    };
    let table = measured()?;
    let mut by_env: BTreeMap<&str, Vec<&PlannedRun>> = BTreeMap::new();
    for r in &plan.runs {
        by_env.entry(r.env.as_str()).or_default().push(r);
    }
    let slurm_dir = plan_dir.join("slurm");
    std::fs::create_dir_all(slurm_dir.join("logs"))
        .with_context(|| format!("cannot create {}", slurm_dir.join("logs").display()))?;
    let mut out = crate::output::Stdout;
    let mut scripts = Vec::new();
    // By row index (the rows are numbered 0, 1, ... in order: `Plan::read` checks).
    let requests: Vec<Request> = plan.runs.iter().map(|r| request(r, &table)).collect::<Result<_>>()?;
    for (env, rows) in &by_env {
        let path = slurm_dir.join(format!("{env}.sbatch"));
        crate::atomic::write_atomic(&path, script(&plan, &plan_dir, &bin, env, rows, args, &requests)?.as_bytes())?;
        let indices = index_ranges(&rows.iter().map(|r| r.index).collect::<Vec<_>>());
        writeln!(out, "wrote {} (array {indices}: {} runs on {env})", path.display(), rows.len())?;
        scripts.push((path, indices));
    }
    let machine = table.first().map_or("", |m| m.machine.as_str());
    // The estimates without the requests' headroom.
    let run_seconds: Vec<f64> = requests.iter().map(|q| q.seconds / TIME_HEADROOM).collect();
    let hours = run_seconds.iter().sum::<f64>() / 3600.0;
    let longest = run_seconds.iter().copied().fold(0.0, f64::max);
    writeln!(out, "estimated cost: {hours:.0} run-hours at the measured speeds ({machine}), {:.0} core-hours at --cpus-per-task {}; the largest run {}", hours * args.cpus_per_task as f64, args.cpus_per_task, slurm_time(longest))?;
    if !args.submit {
        writeln!(
            out,
            "submit with `sbatch SCRIPT` for each, or again with --submit; follow with `moderate sweep status {}`",
            plan_dir.display()
        )?;
        return Ok(());
    }
    for (path, indices) in scripts {
        let sbatch = std::process::Command::new("sbatch").arg("--parsable").arg(&path).output();
        let o = sbatch
            .context("cannot run sbatch (is this a Slurm login node? the scripts are written: submit them by hand)")?;
        if !o.status.success() {
            bail!("sbatch {} failed ({}): {}", path.display(), o.status, String::from_utf8_lossy(&o.stderr).trim());
        }
        let stdout = String::from_utf8_lossy(&o.stdout);
        let id = stdout.trim().split(';').next().unwrap_or("").to_string();
        if id.is_empty() || !id.bytes().all(|b| b.is_ascii_digit()) {
            bail!("sbatch {} printed no job id: {stdout}", path.display());
        }
        let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
        let mut jobs = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(plan_dir.join(JOBS_TSV))
            .with_context(|| format!("cannot write {}", plan_dir.join(JOBS_TSV).display()))?;
        writeln!(jobs, "{id}\t{}\t{indices}\t{now}", path.display())?;
        writeln!(out, "submitted {} as job {id}", path.display())?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slurm_times_and_index_lists() {
        assert_eq!(slurm_time(59.0), "00:01:00");
        assert_eq!(slurm_time(3600.0 * 30.0 + 1.0), "1-06:01:00");
        assert_eq!(parse_slurm_time("1-06:01:00").unwrap(), 86400 + 6 * 3600 + 60);
        assert_eq!(parse_slurm_time("02:00").unwrap(), 120);
        assert_eq!(parse_slurm_time("90").unwrap(), 90 * 60);
        assert_eq!(parse_slurm_time("1-12").unwrap(), 86400 + 12 * 3600);
        assert_eq!(parse_slurm_time("1-12:30").unwrap(), 86400 + 12 * 3600 + 30 * 60);
        let bad = ["2h", "99:99:99", "1:60", "1-24:00:00", "", "-1", "1--2", "UNLIMITED", "1:2:3:4", " 10"];
        for bad in bad.into_iter().chain(["10\n#SBATCH --wrap=rm"]) {
            let e = parse_slurm_time(bad).unwrap_err().to_string();
            assert!(e.contains(&format!("--time {bad:?}")), "{bad:?}: {e}");
        }
        ["16G", "12000M", "512", "2t"].into_iter().try_for_each(check_slurm_mem).unwrap();
        for bad in ["lots", "16GB", "0", "", "-1G", "1.5G", "16G\n#SBATCH --wrap=rm"] {
            assert!(check_slurm_mem(bad).unwrap_err().to_string().contains("--mem"), "{bad:?}");
        }
        ["debug", "cpu,gpu-a100", "long.q"].into_iter().try_for_each(check_slurm_partition).unwrap();
        for bad in ["cpu\n#SBATCH --wrap=rm", "", "a,,b", "a b", "a;b"] {
            assert!(check_slurm_partition(bad).unwrap_err().to_string().contains("--partition"), "{bad:?}");
        }
        assert_eq!(job_name("Hopper-v4"), "moderate-hopper-v4");
        assert_eq!(job_name("gym:My Env\n#SBATCH x"), "moderate-gym-my-env--sbatch-x");
        assert_eq!(index_ranges(&[0, 1, 2, 5, 7, 8]), "0-2,5,7-8");
        assert_eq!(sh("a'b"), r"'a'\''b'");
    }

    #[test]
    fn every_paper_cell_has_measured_figures() {
        let table = measured().unwrap();
        for env in super::super::studies::PAPER_TASKS {
            for algo in Algo::ALL {
                assert!(table.iter().any(|m| m.algo == algo && m.env == env), "{algo} on {env}");
            }
        }
    }
}
