//! `moderate sweep`: the paper's studies as plans of training runs, run here or on a Slurm cluster
//! as job arrays, surviving preemption and time limits.
//!
//! A plan is a directory: `plan.json` (one row per run with its full resolved config and run
//! directory), `plan.txt` (the same as a table), `configs/NAME.toml` (valid `train --config` files)
//! and, by default, the run directories under `runs/`. A run directory's name comes from the
//! resolved config: algorithm, task, the fields that differ from the paper's, the seeds and a hash
//! of the config but `steps` (`mac_Ant-v4_s0-4_1f0c2a9e7b3d`). So a requeued task, a re-planned
//! study and another study needing the same run find the same directory and checkpoint, and more
//! `--steps` extend a run (a resumed run is bitwise the run trained in one go).
//!
//! Here: the plan and the CLI. `studies.rs`: the studies as cells. `run.rs`: `sweep run` and
//! `sweep status`. `slurm.rs`: the sbatch scripts.

mod check;
mod parallel;
mod run;
mod slurm;
pub mod studies;

use crate::atomic::write_atomic;
use crate::config::{default_config, parse_count, Algo, ConfigOverrides, TrainConfig, FIELD_NAMES};
use anyhow::{anyhow, bail, Context, Result};
pub use run::{not_the_planned_run, open_plan, run_plan, status_of, RunState, RunStatus};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
pub use studies::{parse_studies, Study};

/// The manifest's file name inside a plan directory.
pub const PLAN_JSON: &str = "plan.json";
/// The people's table beside it.
pub const PLAN_TXT: &str = "plan.txt";
/// Version of the `plan.json` layout.
const PLAN_FORMAT: u32 = 1;
/// Seeds of every run unless `--seeds` says otherwise: the paper's five.
pub const PAPER_SEEDS: [u64; 5] = [0, 1, 2, 3, 4];

/// The `moderate sweep` subcommands.
#[derive(clap::Subcommand)]
pub enum SweepCommand {
    /// Write a plan: one row per run of a study of the paper (table1, table3, table4, omega,
    /// bias, a comma list, or all).
    Plan(PlanArgs),
    /// Run the plan's unfinished runs, one per CPU side by side (`--jobs`), or in order (or
    /// only row --index): finished ones are skipped, interrupted ones resume from their
    /// checkpoint, a failed one is reported and the rest go on. Exit status: 0 all done, 1 a run failed, 75 stopped by a signal (resumable).
    Run {
        /// The plan directory (`sweep plan --out`).
        plan: PathBuf,
        /// Run only this row (a Slurm array task's `$SLURM_ARRAY_TASK_ID`).
        #[arg(long)]
        index: Option<usize>,
        /// Refuse to run unless the plan's id is this one (the sbatch scripts pass it, so a
        /// task never runs a row of a plan replaced after submission).
        #[arg(long)]
        expect_plan: Option<String>,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
        /// XLA's threads per run (`PJRT_NPROC` for its client). A run's bits depend neither on
        /// this count nor on where it ran, so every way of running a plan (in order, side by
        /// side, as Slurm tasks) gives its rows the same bits.
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=4096))]
        threads: u64,
        /// Runs trained side by side, each in a process of its own pinned to `--threads` CPUs
        /// of this process's (default: as many as fit; 1: one run after another, in this
        /// process). docs/cli.md, "Runs side by side".
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..=4096))]
        jobs: Option<u64>,
        /// A worker of a side-by-side sweep (started by it, with `--index`): a row another
        /// process holds is skipped instead of waited for.
        #[arg(long, hide = true, requires = "index")]
        worker: bool,
    },
    /// Write sbatch scripts: one job array per task of the plan, each array task running
    /// `sweep run PLAN --index I`, requeued after a time-limit warning or preemption.
    Slurm(slurm::SlurmArgs),
    /// A table of every run: done / running / interrupted / failed / not started, steps reached
    /// of planned, last evaluation. Exit status: 0 when all are done, 3 when some are not, 4
    /// when one failed.
    Status {
        /// The plan directory.
        plan: PathBuf,
    },
}

/// Flags of `moderate sweep plan`.
#[derive(clap::Args)]
pub struct PlanArgs {
    /// The study: table1, table3, table4, omega, bias, a comma list of them, or all.
    pub study: String,
    /// The plan directory to write (created; an existing plan there is only replaced with
    /// --replace).
    #[arg(long)]
    pub out: PathBuf,
    /// Only these of the study's algorithms (`--algos mac,sac`).
    #[arg(long, value_delimiter = ',')]
    pub algos: Option<Vec<Algo>>,
    /// These tasks instead of the study's (`--envs Hopper-v4,Pendulum-v1`).
    #[arg(long, value_delimiter = ',')]
    pub envs: Option<Vec<String>>,
    /// Seeds of every run (default: the paper's 0,1,2,3,4).
    #[arg(long, value_delimiter = ',')]
    pub seeds: Option<Vec<u64>>,
    /// Env steps per seed of every run (default: the paper's, 1e6 and 2e6 on Humanoid).
    #[arg(long, value_parser = parse_count)]
    pub steps: Option<u64>,
    /// A config field for every run, as in a config file: `--set batch_size=128`,
    /// `--set actor_hidden=[64,64]` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// The omega study's grid instead of its own (`--omegas 0,0.1,0.2`).
    #[arg(long, value_delimiter = ',')]
    pub omegas: Option<Vec<f64>>,
    /// One run per seed instead of the seeds side by side in one process (for clusters of many
    /// small nodes).
    #[arg(long)]
    pub split_seeds: bool,
    /// Where the run directories live (default: PLAN_DIR/runs). Plans that share it share
    /// their identical runs.
    #[arg(long)]
    pub runs: Option<PathBuf>,
    /// Replace a different plan already in --out (a submitted job array would then run rows
    /// of the new plan: its tasks refuse that, by the plan id).
    #[arg(long)]
    pub replace: bool,
}

/// One run of a plan.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlannedRun {
    /// Its row (a Slurm array task id).
    pub index: usize,
    /// The run directory's name, from its config ([`run_name`]).
    pub name: String,
    pub algo: Algo,
    pub env: String,
    pub seeds: Vec<u64>,
    pub steps: u64,
    /// Its fields that differ from the paper's hyperparameters, `field = value`.
    pub changes: Vec<String>,
    /// The study cells it fills (`table1:Ant-v4/mac`, `omega:Hopper-v4/mpg/omega=0.05`).
    pub cells: Vec<String>,
    /// The full resolved config.
    pub config: TrainConfig,
}

/// A plan: the manifest of `plan.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    pub format: u32,
    /// A hash of the rows (names and steps, in order): two plans with the same id run the same.
    pub id: String,
    pub studies: Vec<String>,
    /// The command that wrote it.
    pub command: String,
    /// The run directories' parent: relative to the plan directory, or absolute.
    pub runs_root: PathBuf,
    pub runs: Vec<PlannedRun>,
}

impl Plan {
    /// The directory of `run`, for a plan read from `plan_dir`.
    pub fn run_dir(&self, plan_dir: &Path, run: &PlannedRun) -> PathBuf {
        plan_dir.join(&self.runs_root).join(&run.name)
    }

    /// Reads `PLAN_DIR/plan.json`; a missing or damaged manifest is an error naming the file.
    pub fn read(plan_dir: &Path) -> Result<Plan> {
        let path = plan_dir.join(PLAN_JSON);
        let (file, dir) = (path.display(), plan_dir.display());
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!("cannot read the plan {file} (write one with `moderate sweep plan STUDY --out {dir}`)")
        })?;
        let plan: Plan =
            serde_json::from_str(&text).map_err(|e| anyhow!("{file} is not a plan this build can read: {e}"))?;
        if plan.format != PLAN_FORMAT {
            bail!("{} has plan format {}; this build reads format {PLAN_FORMAT}", path.display(), plan.format);
        }
        check::rows_hold_what_they_say(&plan, &path)?;
        Ok(plan)
    }

    /// Row `index`, or an error naming the plan's size.
    pub fn row(&self, index: usize, plan_dir: &Path) -> Result<&PlannedRun> {
        let (n, last) = (self.runs.len(), self.runs.len().saturating_sub(1));
        self.runs.get(index).ok_or_else(|| {
            anyhow!("--index {index}: the plan {} has {n} runs (indices 0 to {last})", plan_dir.display())
        })
    }
}

// ---- Building a plan

/// One `--set key=value`: a config field's key, its value parsed as in a config file.
fn parse_setting(text: &str, varied: &[(&'static str, Study)]) -> Result<(String, String)> {
    let (key, value) =
        text.split_once('=').ok_or_else(|| anyhow!("--set {text}: expected KEY=VALUE, e.g. --set batch_size=128"))?;
    let (key, value) = (key.trim(), value.trim());
    let by_flag = [("algo", "--algos"), ("env", "--envs"), ("seeds", "--seeds"), ("steps", "--steps")];
    if let Some((_, flag)) = by_flag.iter().find(|(k, _)| *k == key) {
        bail!("--set {text}: `{key}` is given by {flag} in a plan");
    }
    if !FIELD_NAMES.contains(&key) {
        bail!("--set {text}: `{key}` is not a config field (the fields: {})", FIELD_NAMES.join(", "));
    }
    if let Some((_, study)) = varied.iter().find(|(k, _)| *k == key) {
        bail!("--set {text}: the {study} study varies `{key}` itself");
    }
    overrides_of(key, value).with_context(|| format!("--set {text}"))?;
    Ok((key.to_string(), value.to_string()))
}

/// `key = value` as a partial config file, also in the flag forms: a list without brackets
/// (`64,64`), a bare word as a string (`env_options=...` needs no quotes).
fn overrides_of(key: &str, value: &str) -> Result<ConfigOverrides> {
    let parse = |v: &str| toml::from_str::<ConfigOverrides>(&format!("{key} = {v}\n"));
    let quoted = |v: &str| toml::Value::String(v.to_string()).to_string();
    let strings = value.split(',').map(quoted).collect::<Vec<_>>().join(", ");
    let mut last = None;
    for form in [value.to_string(), format!("[{value}]"), quoted(value), format!("[{strings}]")] {
        match parse(&form) {
            Ok(o) => return Ok(o),
            Err(e) => last = Some(e),
        }
    }
    let why = last.map_or(String::new(), |e| e.message().to_string());
    Err(anyhow!("`{value}` is not a value of `{key}` ({why})"))
}

/// The fields of `cfg` but seeds and steps that differ from the paper's for its algorithm and task.
fn changes_from_paper(cfg: &TrainConfig) -> Vec<(String, serde_json::Value)> {
    let paper = serde_json::to_value(default_config(cfg.algo, &cfg.env)).expect("a config serialises");
    let ours = serde_json::to_value(cfg).expect("a config serialises");
    FIELD_NAMES
        .iter()
        .filter(|f| !["seeds", "steps"].contains(f) && paper.get(**f) != ours.get(**f))
        .map(|f| (f.to_string(), ours.get(*f).cloned().unwrap_or(serde_json::Value::Null)))
        .collect()
}

/// [`changes_from_paper`] as a plan's rows list them, `field = value`.
fn listed_changes(cfg: &TrainConfig) -> Vec<String> {
    changes_from_paper(cfg).into_iter().map(|(f, v)| format!("{f} = {v}")).collect()
}

/// `cfg` with every -0.0 made 0.0, one value of any field (`--set action_noise=-0.0` is the
/// default), so one run under one name.
fn with_positive_zeros(cfg: TrainConfig) -> TrainConfig {
    fn walk(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Number(n) if n.is_f64() && n.as_f64() == Some(0.0) => *v = serde_json::json!(0.0),
            serde_json::Value::Array(items) => items.iter_mut().for_each(walk),
            serde_json::Value::Object(fields) => fields.values_mut().for_each(walk),
            _ => {}
        }
    }
    let mut value = serde_json::to_value(&cfg).expect("a config serialises");
    walk(&mut value);
    serde_json::from_value(value).expect("a config reads back what it wrote")
}

/// 64-bit FNV-1a: a stable hash (Rust's `DefaultHasher` may change between releases, and run
/// directory names must not).
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

/// `0-4` for a run of consecutive seeds, `0.2.7` otherwise.
fn seeds_label(seeds: &[u64]) -> String {
    let consecutive = seeds.windows(2).all(|w| w[1] == w[0] + 1);
    match seeds {
        [one] => one.to_string(),
        [first, .., last] if consecutive => format!("{first}-{last}"),
        _ => seeds.iter().map(u64::to_string).collect::<Vec<_>>().join("."),
    }
}

/// The run directory name of `cfg`: `algo_env[_field=value...]_sSEEDS_HASH`, the hash (48 bits
/// of FNV-1a) over the whole config except `steps`. Characters other than letters, digits and
/// `.,=+-` become `-`; changed fields that do not fit in 72 characters are counted (`+3`)
/// instead of named (the hash keeps names apart).
pub fn run_name(cfg: &TrainConfig) -> String {
    let hash = fnv1a(TrainConfig { steps: 0, ..cfg.clone() }.to_json().as_bytes());
    let clean = |s: String| -> String {
        s.chars().map(|c| if c.is_ascii_alphanumeric() || ".,=+-".contains(c) { c } else { '-' }).collect()
    };
    let mut readable = format!("{}_{}", cfg.algo.name(), clean(cfg.env.clone()));
    let mut left_out = 0;
    for (field, value) in changes_from_paper(cfg) {
        let bare = |v: &serde_json::Value| v.to_string().trim_matches('"').to_string();
        let shown = match value {
            serde_json::Value::Array(v) => v.iter().map(bare).collect::<Vec<_>>().join(","),
            v => bare(&v),
        };
        let part = format!("_{field}={}", clean(shown));
        if left_out == 0 && readable.len() + part.len() <= 72 {
            readable.push_str(&part);
        } else {
            left_out += 1;
        }
    }
    if left_out > 0 {
        readable.push_str(&format!("_+{left_out}"));
    }
    format!("{readable}_s{}_{:012x}", seeds_label(&cfg.seeds), hash >> 16)
}

/// Builds the plan `args` asks for, checking every config (memory is checked where it runs).
pub fn build_plan(args: &PlanArgs, command: String) -> Result<Plan> {
    let studies = parse_studies(&args.study)?;
    let varied: Vec<(&'static str, Study)> = studies.iter().filter_map(|s| s.varied_field().map(|f| (f, *s))).collect();
    let settings: Vec<(String, String)> = args.set.iter().map(|s| parse_setting(s, &varied)).collect::<Result<_>>()?;
    if let Some(w) = args.omegas.iter().flatten().find(|w| !(0.0..=1.0).contains(*w)) {
        bail!("--omegas: {w} is not a cautious weight (omega is in [0, 1])");
    }
    if args.omegas.is_some() && !studies.contains(&Study::Omega) {
        bail!("--omegas is for the omega study, which `{}` does not include", args.study);
    }
    let seeds = args.seeds.clone().unwrap_or(PAPER_SEEDS.to_vec());
    if seeds.is_empty() {
        bail!("--seeds: no seeds given");
    }
    for env in args.envs.iter().flatten() {
        envs::make(env, &Default::default()).with_context(|| format!("--envs {env}"))?;
    }

    // Resolve every cell; cells with the same resolved config are one run.
    let mut runs: Vec<PlannedRun> = Vec::new();
    for &study in &studies {
        for cell in studies::cells(study, args.algos.as_deref(), args.envs.as_deref(), args.omegas.as_deref())? {
            let mut cfg = default_config(cell.algo, &cell.env);
            cfg.seeds = seeds.clone();
            for (key, value) in cell.settings.iter().chain(&settings) {
                overrides_of(key, value)?.apply(&mut cfg);
            }
            let mut cfg = with_positive_zeros(cfg);
            cfg.steps = args.steps.unwrap_or(cfg.steps);
            cfg.follow_eval_interval(cell.settings.iter().chain(&settings).any(|(k, _)| k == "bias_every"));
            crate::train::preflight_within(&cfg, None)
                .and_then(|()| crate::config::check_fields_read(&cfg))
                .with_context(|| format!("{}: config", cell.label))?;
            let per_run: Vec<TrainConfig> = if args.split_seeds {
                seeds.iter().map(|&s| TrainConfig { seeds: vec![s], ..cfg.clone() }).collect()
            } else {
                vec![cfg]
            };
            for cfg in per_run {
                let name = run_name(&cfg);
                let label =
                    if args.split_seeds { format!("{}/seed={}", cell.label, cfg.seeds[0]) } else { cell.label.clone() };
                match runs.iter_mut().find(|r| r.name == name) {
                    Some(run) => {
                        run.steps = run.steps.max(cfg.steps);
                        run.config.steps = run.steps;
                        run.cells.push(label);
                    }
                    None => runs.push(PlannedRun {
                        index: runs.len(),
                        name,
                        algo: cfg.algo,
                        env: cfg.env.clone(),
                        seeds: cfg.seeds.clone(),
                        steps: cfg.steps,
                        changes: listed_changes(&cfg),
                        cells: vec![label],
                        config: cfg,
                    }),
                }
            }
        }
    }
    let runs_root = match &args.runs {
        None => PathBuf::from("runs"),
        Some(p) if p.is_absolute() => p.clone(),
        Some(p) => std::env::current_dir().context("the current directory")?.join(p),
    };
    let (id, studies) = (check::plan_id(&runs), studies.iter().map(|s| s.name().to_string()).collect());
    Ok(Plan { format: PLAN_FORMAT, id, studies, command, runs_root, runs })
}

/// The people's table of `plan`.
pub fn plan_table(plan: &Plan, plan_dir: &Path) -> String {
    let (id, n, command) = (&plan.id, plan.runs.len(), &plan.command);
    let mut out = format!("# moderate sweep plan {id} ({n} runs), written by: {command}\n");
    for s in plan.studies.iter().filter_map(|s| parse_studies(s).ok()).flatten() {
        out.push_str(&format!("# {}: {}\n", s.name(), s.about()));
    }
    out.push_str(&format!("# run directories: {}\n", plan_dir.join(&plan.runs_root).display()));
    out.push_str("# config of each: configs/NAME.toml (the paper's hyperparameters plus the changes listed)\n");
    let header = ["index", "algo", "env", "seeds", "steps", "changes", "cells", "run"];
    let rows: Vec<[String; 8]> = plan
        .runs
        .iter()
        .map(|r| {
            let changes = if r.changes.is_empty() { "-".to_string() } else { r.changes.join("; ") };
            [
                r.index.to_string(),
                r.algo.name().into(),
                r.env.clone(),
                seeds_label(&r.seeds),
                r.steps.to_string(),
                changes,
                r.cells.join(" "),
                r.name.clone(),
            ]
        })
        .collect();
    out.push_str(&crate::sweep::text_table(&header, &rows));
    out
}

/// Left-aligned columns, two spaces apart.
pub fn text_table<const N: usize>(header: &[&str; N], rows: &[[String; N]]) -> String {
    let mut widths = header.map(str::len);
    for row in rows {
        for (w, cell) in widths.iter_mut().zip(row) {
            *w = (*w).max(cell.chars().count());
        }
    }
    let line = |cells: Vec<&str>| {
        let s: Vec<String> = cells.iter().zip(widths).map(|(c, w)| format!("{c:<w$}")).collect();
        s.join("  ").trim_end().to_string() + "\n"
    };
    let body: String = rows.iter().map(|row| line(row.iter().map(String::as_str).collect())).collect();
    line(header.to_vec()) + &body
}

/// Writes `plan.json`, `plan.txt` and `configs/` into `plan_dir`; a different plan already there
/// is refused unless `replace`.
pub fn write_plan(plan: &Plan, plan_dir: &Path, replace: bool) -> Result<()> {
    let path = plan_dir.join(PLAN_JSON);
    if path.exists() {
        match Plan::read(plan_dir) {
            Ok(old) if old.id == plan.id && old.runs_root == plan.runs_root => {}
            Ok(old) if !replace => {
                bail!("{} holds another plan ({}, {} runs; this one is {}, {} runs): choose another --out, or pass --replace (a job array submitted from the old plan then refuses to run)", plan_dir.display(), old.id, old.runs.len(), plan.id, plan.runs.len())
            }
            Err(e) if !replace => {
                return Err(e.context(format!(
                    "{} holds a plan.json that is not readable: pass --replace to overwrite it",
                    plan_dir.display()
                )))
            }
            _ => {}
        }
    } else if plan_dir.exists() && std::fs::read_dir(plan_dir).map(|mut d| d.next().is_some()).unwrap_or(true) {
        let dir = plan_dir.display();
        bail!("{dir} exists and is not a plan directory (no {PLAN_JSON}): choose an empty or new --out");
    }
    let configs = plan_dir.join("configs");
    std::fs::create_dir_all(&configs).with_context(|| format!("cannot create {}", configs.display()))?;
    for run in &plan.runs {
        write_atomic(&configs.join(format!("{}.toml", run.name)), run.config.to_toml_string()?.as_bytes())?;
    }
    write_atomic(&plan_dir.join(PLAN_TXT), plan_table(plan, plan_dir).as_bytes())?;
    write_atomic(&path, serde_json::to_string_pretty(plan)?.as_bytes())
}

/// A failure whose message is already printed, ending the process with `code` (`sweep status`:
/// some runs not done; `sweep run`: a run failed).
#[derive(Debug)]
pub struct ExitCode {
    pub code: u8,
    pub message: String,
}

impl std::fmt::Display for ExitCode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for ExitCode {}

/// Runs one `moderate sweep` subcommand.
pub fn main(command: SweepCommand) -> Result<()> {
    let out = &mut crate::output::Stdout;
    match command {
        SweepCommand::Plan(args) => {
            let words: Vec<String> = std::env::args().skip(1).collect();
            let plan = build_plan(&args, format!("moderate {}", words.join(" ")))?;
            write_plan(&plan, &args.out, args.replace)?;
            let shared: usize = plan.runs.iter().filter(|r| r.cells.len() > 1).count();
            write!(out, "{}", plan_table(&plan, &args.out))?;
            writeln!(out, "wrote {} ({} runs, {} of them shared by several study cells); run it with `moderate sweep run {}` or `moderate sweep slurm {}`", args.out.join(PLAN_JSON).display(), plan.runs.len(), shared, args.out.display(), args.out.display())?;
            Ok(())
        }
        SweepCommand::Run { plan, index, expect_plan, quiet, threads, jobs, worker } => {
            let threads = threads as usize;
            let jobs = match (jobs, index) {
                (Some(j), Some(i)) if j > 1 => {
                    bail!("--jobs {j} runs several rows side by side, but --index {i} names one row: drop one of them")
                }
                (Some(j), _) => j as usize,
                (None, Some(_)) => 1,
                (None, None) => (graphs::pjrt::threads::affinity().len() / threads).max(1),
            };
            // Every client this process creates (one per run trained here) reads it, and no
            // other thread runs yet to read the environment meanwhile.
            std::env::set_var("PJRT_NPROC", threads.to_string());
            let opened = run::open_plan(&plan, expect_plan.as_deref())?;
            if jobs >= 2 && index.is_none() {
                parallel::run_side_by_side(&plan, &opened, jobs, threads, quiet)
            } else {
                run_plan(&plan, &opened, index, quiet, worker)
            }
        }
        SweepCommand::Slurm(args) => slurm::main(&args),
        SweepCommand::Status { plan } => run::status(&plan),
    }
}

#[cfg(test)]
mod tests;
