//! `moderate report`: the paper's tables and figures from run directories, with interval
//! estimates, beside the paper's numbers: `REPORT_DIR/index.md` (every table, linking every
//! figure), `report.json` (every number of it) and SVG + PNG figures: learning curves (Fig. 2)
//! per task, as a grid and base-vs-moderate pairs; the sign-log target Q (Fig. 3); the true bias
//! where runs measured it; the omega ablation; Tables 1, 3 and 4.
//!
//! A run's score is one number per seed: its final evaluation's mean return. Runs of different
//! lengths on one task are compared at the last evaluation step all of them reached (each seed's
//! latest evaluation at or before it), and the report says where that is short of the plan; runs
//! with no evaluation yet are missing. A non-finite score is left out of every statistic and
//! curve, and a run whose `config.toml` cannot be read out of the report; both are named as
//! problems. The report is never written inside a run directory.
//!
//! Here: the flags, the assembly and `report.json`. `runs.rs` reads the inputs, `groups.rs`
//! groups them into cells, `tables.rs` the tables and intervals, `curves.rs` the curves,
//! `bias.rs` the true-bias and protester tables, `stats.rs` the statistics, `paper.rs` the
//! paper's numbers, `plots.rs` the figures, `markdown.rs` `index.md`, `note_check.rs` `--check-note`.

mod bias;
mod curves;
mod groups;
mod markdown;
mod note_check;
mod paper;
mod plots;
mod runs;
pub mod stats;
mod tables;

use crate::config::Algo;
use anyhow::{anyhow, Context, Result};
use curves::*;
use groups::*;
use plots::{Panel, Series};
use runs::Run;
use serde::Serialize;
use std::path::{Path, PathBuf};
use tables::*;

/// Flags of `moderate report`.
#[derive(clap::Args, Debug)]
pub struct ReportArgs {
    /// A plan directory (`moderate sweep plan --out`), or run directories (or directories
    /// holding run directories).
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// The report directory to write (created; files of an earlier report there are replaced).
    #[arg(long)]
    pub out: PathBuf,
    /// Bootstrap resamples of every interval (1 to 1000000).
    #[arg(long, default_value_t = 2000, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=1_000_000))]
    pub bootstrap_reps: usize,
    /// Seed of the bootstrap resampling (reported; the same seed gives the same intervals).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Moving-average window (in evaluations) of the learning curves; 1 is none.
    #[arg(long, default_value_t = 1)]
    pub smooth: usize,
    /// A Markdown file placed at the top of index.md under "About this study" (and its text in
    /// report.json): what the study is and what its budget does and does not show.
    #[arg(long)]
    pub note: Option<PathBuf>,
    /// Leave out the runs that have not reached their planned steps (by their `summary.json`):
    /// the report of a study in progress, where a run still training would pull its task's
    /// comparison step back to its last evaluation. Each run left out is named in the notes, and
    /// its cells show as missing.
    #[arg(long)]
    pub finished_only: bool,
    /// Fail unless every number of the --note's prose is one this report printed (in
    /// report.json, or in index.md outside the note), at the note's precision; the error names
    /// each number that is not, with its line. Numbers in code spans and link targets are skipped.
    #[arg(long, requires = "note")]
    pub check_note: bool,
    /// Env steps (`--improvement-at 50000,100000`) at which to give P(moderate > base) per task
    /// as well, each from every seed's latest evaluation at or before the step, beside its value
    /// at the task's comparison step: how the comparison moves with the budget.
    #[arg(long, value_delimiter = ',', value_parser = clap::value_parser!(u64).range(1..))]
    pub improvement_at: Vec<u64>,
}

#[derive(Debug, Default, Serialize)]
struct RunInfo {
    name: String,
    dir: String,
    /// None for a run whose config could not be read (its problem says why).
    algo: Option<Algo>,
    env: Option<String>,
    seeds: Vec<u64>,
    steps_planned: Option<u64>,
    last_step: Option<u64>,
    cells: Vec<String>,
    problems: Vec<String>,
}

#[derive(Debug, Serialize)]
struct Figure {
    title: String,
    png: String,
    svg: String,
    /// What is drawn: each panel's lines as (x, y, half band) points.
    panels: Vec<Panel>,
}

#[derive(Debug, Serialize)]
struct Report {
    inputs: Vec<String>,
    note: Option<String>,
    paper_source: &'static str,
    runs: Vec<RunInfo>,
    table1: Option<ScoreTable>,
    intervals: Option<Intervals>,
    /// P(moderate > base) per task at the `--improvement-at` steps (absent without them).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    improvement_over_steps: Vec<ImprovementOverSteps>,
    /// The true bias of Table 1's runs at each task's comparison step.
    true_bias: Option<bias::BiasTable>,
    /// The moderate rows' protester value against their target Q, before that step.
    protester: Option<bias::ProtesterTable>,
    table3: Vec<Resources>,
    table4: Option<ScoreTable>,
    omega: Vec<OmegaPoint>,
    figures: Vec<Figure>,
    notes: Vec<String>,
}

pub fn main(args: ReportArgs) -> Result<()> {
    if args.bootstrap_reps == 0 {
        anyhow::bail!("--bootstrap-reps 0: an interval needs at least one resample (default 2000)");
    }
    // Read before anything is written, so a wrong path leaves no half-made report.
    let note = (args.note.as_ref())
        .map(|p| {
            std::fs::read_to_string(p).with_context(|| format!("--note {}: cannot read the note file", p.display()))
        })
        .transpose()?;
    if let Some(run) = crate::train::rundir::run_dir_containing(&args.out) {
        anyhow::bail!(
            "--out {} is inside the run directory {}, whose files only training writes: write the report to a directory outside any run",
            args.out.display(),
            run.display()
        );
    }
    let (mut all, unreadable) = runs::load(&args.inputs)?;
    let left_out = if args.finished_only { leave_out_unfinished(&mut all) } else { vec![] };
    if !all.is_empty() && left_out.len() == all.len() {
        anyhow::bail!("--finished-only: no run has reached its planned steps ({})", left_out.join("; "));
    }
    if all.is_empty() {
        let problems: Vec<&str> = unreadable.iter().map(|u| u.problem.as_str()).collect();
        match problems.is_empty() {
            true => anyhow::bail!("{}: the plan has no runs", args.inputs[0].display()),
            false => anyhow::bail!("no run could be read: {}", problems.join("; ")),
        }
    }
    let report = build(&args, &all, &unreadable, note, left_out)?;
    let out = &mut crate::output::Stdout;
    use std::io::Write;
    let (runs, figures) = (report.runs.len(), report.figures.len());
    writeln!(out, "wrote {} ({runs} runs, {figures} figures)", args.out.join("index.md").display())?;
    for n in &report.notes {
        writeln!(out, "note: {n}")?;
    }
    if let (true, Some(note)) = (args.check_note, &report.note) {
        let json = std::fs::read_to_string(args.out.join("report.json"))?;
        let index = note_check::without_note(&std::fs::read_to_string(args.out.join("index.md"))?);
        let unbacked = note_check::unbacked(note, &note_check::report_numbers(&json, &index));
        let note_path = args.note.as_ref().expect("clap requires --note with --check-note").display();
        if !unbacked.is_empty() {
            let listed: Vec<String> = unbacked.iter().map(|(line, n)| format!("line {line}: {n}")).collect();
            let (n, listed) = (unbacked.len(), listed.join("; "));
            anyhow::bail!(
                "--check-note: {n} number(s) of {note_path} are not in this report's report.json or index.md: {listed}"
            );
        }
        writeln!(out, "--check-note: every number of {note_path} is one the report printed")?;
    }
    Ok(())
}

/// Empties the logs of every run whose `summary.json` does not say it reached its planned steps
/// (its cells stay, `missing`); returns a note naming each with how far it got.
fn leave_out_unfinished(all: &mut [Run]) -> Vec<String> {
    let mut left_out = vec![];
    for r in all.iter_mut().filter(|r| r.summary.as_ref().is_none_or(|s| s.steps < r.steps)) {
        let reached = match r.last_common_step() {
            Some(step) => format!("its last evaluation every seed reached is at step {step}"),
            None => "no evaluation yet".to_string(),
        };
        left_out.push(format!(
            "{} ({} on {}): left out (--finished-only), not at its {} planned steps: {reached}",
            r.name, r.algo, r.env, r.steps
        ));
        (r.evals, r.target_q, r.protester_v, r.updates_per_s, r.bias) = (vec![], vec![], vec![], vec![], vec![]);
        r.left_out = true;
    }
    left_out
}

fn build(
    args: &ReportArgs,
    all: &[Run],
    unreadable: &[runs::Unreadable],
    note: Option<String>,
    left_out: Vec<String>,
) -> Result<Report> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create the report directory {}", args.out.display()))?;
    let mut notes = left_out;
    let t1g = groups(all, "table1");
    let table1 = (!t1g.is_empty()).then(|| score_table(all, &t1g, |g| paper::table1(g.algo, &g.env)));
    let t4g = groups(all, "table4");
    let table4 = (!t4g.is_empty()).then(|| score_table(all, &t4g, table4_paper));
    let intervals = table1
        .as_ref()
        .filter(|t| t.rows.iter().any(|r| r.cells.iter().any(Option::is_some)))
        .map(|t| intervals(t, args.bootstrap_reps, args.seed));
    let improvement_over_steps = match (&table1, args.improvement_at.is_empty()) {
        (Some(t), false) => improvement_over_steps(all, &t1g, t, &args.improvement_at, args.bootstrap_reps, args.seed),
        _ => vec![],
    };
    let true_bias = table1.as_ref().and_then(|t| bias::bias_table(all, &t1g, t, args.bootstrap_reps, args.seed));
    let protester = table1.as_ref().and_then(|t| bias::protester_table(all, &t1g, t));
    for t in [&table1, &table4].into_iter().flatten() {
        for (k, task) in t.tasks.iter().enumerate() {
            match t.compared_at[k] {
                None => notes.push(format!("{task}: no run has an evaluation yet")),
                Some(s) if s < t.planned[k] => notes.push(format!("{task}: compared at step {s}, the last evaluation every run reached ({} planned): runs are still in progress or stopped early", t.planned[k])),
                _ => {}
            }
        }
    }
    notes.extend(
        all.iter().flat_map(|r| r.problems.iter().map(|p| format!("{} ({} on {}): {p}", r.name, r.algo, r.env))),
    );
    notes.extend(unreadable.iter().map(|u| format!("{}: {}", u.name, u.problem)));
    // Table 3 lists every Table 1 run (a plan's table3 cells are its Ant-v4 Table 1 runs).
    let table3 = resources(all, &t1g);
    let omega = omega_points(all, &omega_groups(all, &t1g));
    let mut figures = vec![];
    let mut fig = |stem: &str, title: String, panels: Vec<Panel>, cols: usize| -> Result<()> {
        plots::figure(&args.out.join(stem), &panels, cols)?;
        figures.push(Figure { title, png: format!("{stem}.png"), svg: format!("{stem}.svg"), panels });
        Ok(())
    };
    // Learning curves: one per task, a grid, and the base-vs-moderate pairs.
    let tasks = ordered_tasks(t1g.iter().map(|g| &g.env));
    let smooth_note =
        if args.smooth > 1 { format!(", moving average over {} evaluations", args.smooth) } else { String::new() };
    let curve_panel = |task: &String, keep: &dyn Fn(Algo) -> bool, title: String| {
        let series = t1g.iter().filter(|g| &g.env == task && keep(g.algo));
        panel(title, "env steps", "evaluation return", series.map(|g| return_curve(g, all, args.smooth)).collect())
    };
    let mut grid = vec![];
    for task in &tasks {
        let p = curve_panel(task, &|_: Algo| true, task.clone());
        fig(
            &format!("curves/{task}"),
            format!("Learning curves on {task} (mean over seeds, band = half the std over seeds{smooth_note})"),
            vec![p.clone()],
            1,
        )?;
        grid.push(p);
        for (m, b) in PAIRS {
            if t1g.iter().any(|g| &g.env == task && g.algo == m) && t1g.iter().any(|g| &g.env == task && g.algo == b) {
                let p = curve_panel(task, &|a: Algo| a == m || a == b, format!("{task}: {m} vs {b}"));
                fig(&format!("pairs/{task}_{m}_vs_{b}"), format!("{m} vs {b} on {task}"), vec![p], 1)?;
            }
        }
    }
    if grid.len() > 1 {
        fig("curves/all", "Learning curves, every task".into(), grid, 3)?;
    }
    // Overestimation: target Q per task (the bias study's runs, else Table 1's).
    let bias_g = groups(all, "bias");
    let bias_has_q = bias_g.iter().any(|g| !g.runs.iter().all(|&i| all[i].target_q.is_empty()));
    let q_groups: Vec<&Group> = if bias_has_q { &bias_g } else { &t1g }.iter().collect();
    for task in ordered_tasks(q_groups.iter().map(|g| &g.env)) {
        let series = q_groups.iter().filter(|g| g.env == task).map(|g| target_q_curve(g, all)).collect();
        fig(
            &format!("overestimation/target_q_{task}"),
            format!("Target Q during training on {task}, sign(q) ln(1+|q|) (mean over seeds, band = half the std)"),
            vec![panel(format!("{task}: log-transformed target Q"), "env steps", "sign(Q) ln(1+|Q|)", series)],
            1,
        )?;
        let with_bias: Vec<&&Group> =
            q_groups.iter().filter(|g| g.env == task && g.runs.iter().any(|&i| !all[i].bias.is_empty())).collect();
        if !with_bias.is_empty() {
            let bias_panel = |normalised: bool, what: &str, y_label: &str| {
                let series = with_bias.iter().map(|g| bias_curve(g, all, normalised)).collect();
                panel(format!("{task}: {what}"), "env steps", y_label, series)
            };
            let panels = vec![
                bias_panel(false, "true bias Q - G", "Q - G"),
                bias_panel(true, "normalised true bias", "(Q - G) / max(|G|, 10)"),
            ];
            fig(&format!("overestimation/true_bias_{task}"), format!("True bias on {task}: Q estimate minus discounted Monte-Carlo return (mean over seeds, band = half the std over seeds)"), panels, 2)?;
        }
    }
    // The omega ablation: final score against omega.
    for task in ordered_tasks(omega.iter().map(|p| &p.env)) {
        let mut series: Vec<Series> = vec![];
        for p in omega.iter().filter(|p| p.env == task) {
            let (Some(m), Some(s)) = (p.mean, p.std) else { continue };
            let line = series.iter().position(|s| s.label == p.algo.name()).unwrap_or_else(|| {
                series.push(Series { label: p.algo.name().into(), color: color_of(p.algo), points: vec![] });
                series.len() - 1
            });
            series[line].points.push((p.omega, m, 0.5 * s));
        }
        fig(
            &format!("omega/{task}"),
            format!("Final return against omega on {task}"),
            vec![panel(format!("{task}: omega ablation"), "omega", "final evaluation return", series)],
            1,
        )?;
    }
    let cwd = std::env::current_dir().ok();
    let mut runs: Vec<RunInfo> = all
        .iter()
        .map(|r| RunInfo {
            name: r.name.clone(),
            dir: shown_dir(&r.dir, cwd.as_deref()),
            algo: Some(r.algo),
            env: Some(r.env.clone()),
            seeds: r.seeds.clone(),
            steps_planned: Some(r.steps),
            last_step: r.last_common_step(),
            cells: (r.cells.iter())
                .map(|(study, env, algo, v)| format!("{study}:{env}/{algo}{}{v}", if v.is_empty() { "" } else { "/" }))
                .collect(),
            problems: r.problems.clone(),
        })
        .collect();
    runs.extend(unreadable.iter().map(|u| RunInfo {
        name: u.name.clone(),
        dir: shown_dir(&u.dir, cwd.as_deref()),
        problems: vec![u.problem.clone()],
        ..Default::default()
    }));
    let report = Report {
        inputs: args.inputs.iter().map(|p| p.display().to_string()).collect(),
        note,
        paper_source: paper::SOURCE,
        runs,
        table1,
        intervals,
        improvement_over_steps,
        true_bias,
        protester,
        table3,
        table4,
        omega,
        figures,
        notes,
    };
    let json = serde_json::to_string_pretty(&report).map_err(|e| anyhow!("report.json: {e}"))?;
    write(&args.out.join("report.json"), &json)?;
    write(&args.out.join("index.md"), &markdown::index(&report, args))?;
    Ok(report)
}

/// The paper's cell of a Table 4 group: TQC with its N critics, or MQC (Table 1's).
fn table4_paper(g: &Group) -> Option<(f64, f64)> {
    match g.algo {
        Algo::Tqc => paper::table4_tqc(variant_key(&g.variant) as usize, &g.env),
        _ => paper::table1(g.algo, &g.env),
    }
}

/// A panel of `series` with its title and axis labels.
fn panel(title: String, x_label: &str, y_label: &str, series: Vec<Series>) -> Panel {
    Panel { title, x_label: x_label.into(), y_label: y_label.into(), series }
}

fn write(path: &Path, text: &str) -> Result<()> {
    crate::atomic::write_atomic(path, text.as_bytes()).with_context(|| format!("cannot write {}", path.display()))
}

/// A run directory as shown: relative to the working directory when below it, so that a
/// committed report holds no machine's paths.
fn shown_dir(dir: &Path, cwd: Option<&Path>) -> String {
    cwd.and_then(|c| dir.strip_prefix(c).ok()).unwrap_or(dir).display().to_string()
}

#[cfg(test)]
mod tests;
