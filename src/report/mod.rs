//! `moderate report`: the paper's tables and figures from run directories, with interval
//! estimates, side by side with the paper's published numbers. Writes `REPORT_DIR/index.md`
//! (every table, linking every figure), `report.json` (every number of it) and the figures as
//! SVG and PNG: learning curves (Fig. 2) per task, as a grid and base-vs-moderate pairs; the
//! target Q over training, sign-log transformed (Fig. 3); the true bias where runs measured it;
//! the omega ablation; Tables 1, 3 and 4.
//!
//! A run's score is one number per seed: that seed's final evaluation (mean return over its
//! evaluation episodes). Runs of different lengths on one task are compared at the last
//! evaluation step all of them reached (each seed's latest evaluation at or before it); the
//! report says where that is short of the plan. Runs with no evaluation yet are shown as
//! missing. A score that is not a finite number is left out of every statistic and curve, and a
//! run whose `config.toml` cannot be read is left out of the report; both are named as problems
//! (the Runs table, `report.json`, the notes). The report is never written inside a run
//! directory.
//!
//! Here: the flags, the analysis and `report.json`. `runs.rs` reads the inputs, `stats.rs`
//! holds the statistics, `paper.rs` the paper's numbers, `plots.rs` the figures, `markdown.rs`
//! `index.md`.

mod bias;
mod markdown;
mod note_check;
mod paper;
mod plots;
mod runs;
pub mod stats;

use crate::config::Algo;
use anyhow::{anyhow, Context, Result};
use plots::{Panel, Series};
use runs::Run;
use serde::Serialize;
use stats::Estimate;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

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
}

/// The moderate variants and the base each is compared with.
const PAIRS: [(Algo, Algo); 4] =
    [(Algo::Mpg, Algo::Ddpg), (Algo::MpgSd, Algo::Td3), (Algo::Mac, Algo::Sac), (Algo::Mqc, Algo::Tqc)];

/// One algorithm (variant) on one task: the seeds of the runs filling that cell.
#[derive(Clone, Debug)]
struct Group {
    algo: Algo,
    variant: String,
    env: String,
    runs: Vec<usize>,
}

impl Group {
    fn label(&self) -> String {
        if self.variant.is_empty() {
            self.algo.name().to_string()
        } else {
            format!("{}({})", self.algo.name(), self.variant)
        }
    }

    /// (seed, evaluations of that seed) over the group's runs.
    fn seeds<'a>(&self, all: &'a [Run]) -> Vec<(u64, Vec<&'a crate::metrics::EvalRow>)> {
        let mut out = vec![];
        for &i in &self.runs {
            for &s in &all[i].seeds {
                out.push((s, all[i].evals.iter().filter(|r| r.seed == s).collect()));
            }
        }
        out
    }

    /// The last step all its seeds reached (None when one has no evaluation).
    fn last_step(&self, all: &[Run]) -> Option<u64> {
        self.runs.iter().map(|&i| all[i].last_common_step()).collect::<Option<Vec<_>>>()?.into_iter().min()
    }

    fn planned_steps(&self, all: &[Run]) -> u64 {
        self.runs.iter().map(|&i| all[i].steps).max().unwrap_or(0)
    }
}

/// The groups of one study, by (env, algo, variant), in the paper's algorithm order.
fn groups(all: &[Run], study: &str) -> Vec<Group> {
    let mut map: BTreeMap<(String, Algo, String), Vec<usize>> = BTreeMap::new();
    for (i, r) in all.iter().enumerate() {
        for c in r.cells.iter().filter(|c| c.0 == study) {
            map.entry((c.1.clone(), c.2, c.3.clone())).or_default().push(i);
        }
    }
    let mut out: Vec<Group> =
        map.into_iter().map(|((env, algo, variant), runs)| Group { algo, variant, env, runs }).collect();
    sort_groups(&mut out);
    out
}

fn sort_groups(gs: &mut [Group]) {
    gs.sort_by(|a, b| {
        (a.algo, variant_key(&a.variant), &a.env)
            .partial_cmp(&(b.algo, variant_key(&b.variant), &b.env))
            .unwrap_or(std::cmp::Ordering::Equal)
    });
}

/// The omega study's groups, plus each moderate algorithm's Table 1 run as the point at its
/// paper omega where the study has that algorithm on that task but not that point (run
/// directories given one by one: a plan's omega cells name the shared run themselves).
fn omega_groups(all: &[Run], t1g: &[Group]) -> Vec<Group> {
    let mut og = groups(all, "omega");
    for g in t1g.iter().filter(|g| g.algo.is_moderate()) {
        let paper = crate::config::default_config(g.algo, &g.env).omega;
        let same = |o: &&Group| o.env == g.env && o.algo == g.algo;
        if og.iter().any(|o| same(&o)) && !og.iter().filter(same).any(|o| variant_key(&o.variant) == paper) {
            og.push(Group { variant: format!("omega={paper}"), ..g.clone() });
        }
    }
    sort_groups(&mut og);
    og
}

/// Orders variants `N=1 < N=2 < N=10` and `omega=0.05 < omega=0.2` by their number.
fn variant_key(v: &str) -> f64 {
    v.rsplit('=').next().and_then(|n| n.parse().ok()).unwrap_or(f64::NEG_INFINITY)
}

/// Tasks in the paper's column order, then others by name.
fn ordered_tasks<'a>(envs: impl Iterator<Item = &'a String>) -> Vec<String> {
    let set: BTreeSet<&String> = envs.collect();
    let mut out: Vec<String> =
        paper::TASKS.iter().filter(|t| set.iter().any(|e| e == t)).map(|t| t.to_string()).collect();
    out.extend(set.into_iter().filter(|e| !paper::TASKS.contains(&e.as_str())).cloned());
    out
}

// ---------------------------------------------------------------------------------------------
// Score tables (Tables 1 and 4)
// ---------------------------------------------------------------------------------------------

#[derive(Clone, Debug, Serialize)]
struct Cell {
    /// The evaluation step the scores are from.
    step: u64,
    seeds: Vec<u64>,
    /// Each seed's mean evaluation return at `step`, in `seeds` order.
    scores: Vec<f64>,
    mean: f64,
    std: f64,
    best: bool,
    paper_mean: Option<f64>,
    paper_std: Option<f64>,
    /// mean - paper_mean.
    diff: Option<f64>,
}

#[derive(Clone, Debug, Serialize)]
struct Row {
    label: String,
    algo: Algo,
    /// One per task of the table; None where the cell has no run or no evaluation yet.
    cells: Vec<Option<Cell>>,
    /// Per task: whether the inputs hold a run for the cell, so that a `None` cell is told
    /// apart as missing (a run, planned or started, without an evaluation to compare) or as not
    /// reported (no run of the inputs is for it, as the cells a study does not plan).
    has_run: Vec<bool>,
    /// The paper's (mean, std) per task, where it has the cell.
    paper: Vec<Option<(f64, f64)>>,
    /// Mean over its tasks of the means, +- mean of the stds (the paper's Average column).
    average: Option<(f64, f64)>,
    average_tasks: usize,
    paper_average: Option<(f64, f64)>,
}

#[derive(Clone, Debug, Serialize)]
struct ScoreTable {
    tasks: Vec<String>,
    /// Per task: the step its runs are compared at, and the largest planned.
    compared_at: Vec<Option<u64>>,
    planned: Vec<u64>,
    /// Per task: the paper's env steps per seed ([`crate::config::paper_steps`]).
    paper_steps: Vec<u64>,
    seeds: Vec<usize>,
    rows: Vec<Row>,
}

/// Each seed's score at `step`: its latest evaluation at or before it. A seed whose score there
/// is not finite is left out (its run names the problem), not given an earlier step's score.
fn scores_at(g: &Group, all: &[Run], step: u64) -> (Vec<u64>, Vec<f64>) {
    let mut seeds = vec![];
    let mut scores = vec![];
    for (s, rows) in g.seeds(all) {
        if let Some(r) =
            rows.iter().filter(|r| r.step <= step).max_by_key(|r| r.step).filter(|r| r.mean_return.is_finite())
        {
            seeds.push(s);
            scores.push(r.mean_return);
        }
    }
    (seeds, scores)
}

fn score_table(all: &[Run], gs: &[Group], paper_of: impl Fn(&Group) -> Option<(f64, f64)>) -> ScoreTable {
    let tasks = ordered_tasks(gs.iter().map(|g| &g.env));
    let compared_at: Vec<Option<u64>> =
        tasks.iter().map(|t| gs.iter().filter(|g| &g.env == t).filter_map(|g| g.last_step(all)).min()).collect();
    let planned = tasks
        .iter()
        .map(|t| gs.iter().filter(|g| &g.env == t).map(|g| g.planned_steps(all)).max().unwrap_or(0))
        .collect();
    let mut labels: Vec<(Algo, String)> = vec![];
    for g in gs {
        if !labels.iter().any(|l| l.0 == g.algo && l.1 == g.variant) {
            labels.push((g.algo, g.variant.clone()));
        }
    }
    let mut rows: Vec<Row> = labels
        .iter()
        .map(|(algo, variant)| {
            // The row's run group on each task, if the inputs hold one.
            let groups: Vec<Option<&Group>> = tasks
                .iter()
                .map(|t| gs.iter().find(|g| &g.env == t && g.algo == *algo && &g.variant == variant))
                .collect();
            let cells: Vec<Option<Cell>> = groups
                .iter()
                .zip(&compared_at)
                .map(|(g, at)| {
                    let g = (*g)?;
                    let step = (*at)?;
                    let (seeds, scores) = scores_at(g, all, step);
                    if scores.is_empty() {
                        return None;
                    }
                    let p = paper_of(g);
                    let mean = stats::mean(&scores);
                    Some(Cell {
                        step,
                        seeds,
                        std: stats::std(&scores),
                        mean,
                        scores,
                        best: false,
                        paper_mean: p.map(|p| p.0),
                        paper_std: p.map(|p| p.1),
                        diff: p.map(|p| mean - p.0),
                    })
                })
                .collect();
            let present: Vec<(f64, f64)> = cells.iter().flatten().map(|c| (c.mean, c.std)).collect();
            // The paper's average over the same tasks as this row's.
            let papers: Option<Vec<(f64, f64)>> =
                cells.iter().flatten().map(|c| Some((c.paper_mean?, c.paper_std?))).collect();
            let paper = groups.iter().map(|g| g.and_then(&paper_of)).collect();
            let has_run = groups.iter().map(Option::is_some).collect();
            Row {
                paper,
                has_run,
                label: if variant.is_empty() { algo.name().to_string() } else { format!("{algo}({variant})") },
                algo: *algo,
                average: (!present.is_empty()).then(|| paper::average(&present)),
                average_tasks: present.len(),
                paper_average: papers.filter(|p| !p.is_empty()).map(|p| paper::average(&p)),
                cells,
            }
        })
        .collect();
    for t in 0..tasks.len() {
        let best = rows.iter().filter_map(|r| r.cells[t].as_ref().map(|c| c.mean)).fold(f64::NEG_INFINITY, f64::max);
        for r in &mut rows {
            if let Some(c) = r.cells[t].as_mut() {
                c.best = c.mean == best;
            }
        }
    }
    let seeds = tasks
        .iter()
        .map(|t| gs.iter().filter(|g| &g.env == t).map(|g| g.seeds(all).len()).max().unwrap_or(0))
        .collect();
    let paper_steps = tasks.iter().map(|t| crate::config::paper_steps(t)).collect();
    ScoreTable { tasks, compared_at, planned, paper_steps, seeds, rows }
}

// ---------------------------------------------------------------------------------------------
// Interval estimates
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Serialize)]
struct TaskEstimate {
    env: String,
    /// The Table 1 row: the algorithm, with its variant where it has one (`mac(protester=policy)`).
    algo: String,
    runs: usize,
    iqm: Estimate,
    mean: Estimate,
}

#[derive(Debug, Serialize)]
struct Aggregate {
    algo: String,
    tasks: Vec<String>,
    iqm: Estimate,
    mean: Estimate,
}

#[derive(Debug, Serialize)]
struct Improvement {
    /// The Table 1 rows compared: a moderate variant (or a variant of any algorithm) and the
    /// row it is compared with.
    moderate: String,
    base: String,
    tasks: Vec<String>,
    per_task: Vec<f64>,
    probability: Estimate,
}

#[derive(Debug, Serialize)]
struct Intervals {
    reps: usize,
    seed: u64,
    normalisation: String,
    /// Per task: (task, reference score or the own range used).
    references: Vec<(String, String)>,
    per_task: Vec<TaskEstimate>,
    aggregate: Vec<Aggregate>,
    improvement: Vec<Improvement>,
}

const NORMALISATION: &str = "A score is divided by the task's reference: the mean of the paper's Table 1 over its nine algorithms on that task (1.0 = the paper's average algorithm). A task not in the paper has no reference; its scores are min-max scaled over this report's own Table 1 scores on it (0 = the lowest run, 1 = the highest), so its normalised values compare runs of this report only.";

fn intervals(t: &ScoreTable, reps: usize, seed: u64) -> Intervals {
    let scores = |row: &Row, k: usize| row.cells[k].as_ref().map(|c| c.scores.clone());
    let mut references = vec![];
    let mut norm: Vec<Box<dyn Fn(f64) -> f64>> = vec![];
    for (k, task) in t.tasks.iter().enumerate() {
        if let Some(r) = paper::reference(task) {
            references.push((task.clone(), format!("{r:.2} (paper)")));
            norm.push(Box::new(move |x| x / r));
        } else {
            let all: Vec<f64> = t.rows.iter().filter_map(|r| scores(r, k)).flatten().collect();
            let (lo, hi) = all.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
            if all.is_empty() {
                references.push((task.clone(), "none: no run has a score on it".into()));
            } else {
                references.push((task.clone(), format!("min-max of this report: {lo:.2} .. {hi:.2}")));
            }
            norm.push(Box::new(move |x| if hi > lo { (x - lo) / (hi - lo) } else { 0.5 }));
        }
    }
    let mut per_task = vec![];
    let mut aggregate = vec![];
    for row in &t.rows {
        let mut matrix = vec![];
        let mut tasks = vec![];
        for (k, task) in t.tasks.iter().enumerate() {
            let Some(s) = scores(row, k) else { continue };
            let one = [s.clone()];
            per_task.push(TaskEstimate {
                env: task.clone(),
                algo: row.label.clone(),
                runs: s.len(),
                iqm: stats::bootstrap(&one, stats::pooled_iqm, reps, seed),
                mean: stats::bootstrap(&one, stats::pooled_mean, reps, seed),
            });
            matrix.push(s.iter().map(|&x| norm[k](x)).collect::<Vec<_>>());
            tasks.push(task.clone());
        }
        if !matrix.is_empty() {
            aggregate.push(Aggregate {
                algo: row.label.clone(),
                tasks,
                iqm: stats::bootstrap(&matrix, stats::pooled_iqm, reps, seed),
                mean: stats::bootstrap(&matrix, stats::pooled_mean, reps, seed),
            });
        }
    }
    // Each moderate row (the paper's and any variant of it) against its base's paper row, and
    // each variant row (an ablation) against the paper row of its own algorithm.
    let plain = |algo: Algo| t.rows.iter().find(|r| r.algo == algo && r.label == algo.name());
    let mut compared: Vec<(&Row, &Row)> = vec![];
    for (m, b) in PAIRS {
        for rm in t.rows.iter().filter(|r| r.algo == m) {
            compared.extend(plain(b).map(|rb| (rm, rb)));
        }
    }
    for rv in t.rows.iter().filter(|r| r.label != r.algo.name()) {
        compared.extend(plain(rv.algo).map(|rp| (rv, rp)));
    }
    let mut improvement = vec![];
    for (rm, rb) in compared {
        let (mut x, mut y, mut tasks) = (vec![], vec![], vec![]);
        for (k, task) in t.tasks.iter().enumerate() {
            if let (Some(a), Some(c)) = (scores(rm, k), scores(rb, k)) {
                x.push(a);
                y.push(c);
                tasks.push(task.clone());
            }
        }
        if !tasks.is_empty() {
            let per_task = x.iter().zip(&y).map(|(a, c)| stats::prob_improvement_task(a, c)).collect();
            improvement.push(Improvement {
                moderate: rm.label.clone(),
                base: rb.label.clone(),
                tasks,
                per_task,
                probability: stats::bootstrap_pair(&x, &y, reps, seed),
            });
        }
    }
    Intervals { reps, seed, normalisation: NORMALISATION.to_string(), references, per_task, aggregate, improvement }
}

// ---------------------------------------------------------------------------------------------
// Table 3 and the omega ablation
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Serialize)]
struct Resources {
    algo: Algo,
    env: String,
    run: String,
    seeds: usize,
    steps: Option<u64>,
    wall_s: Option<f64>,
    compile_s: Option<f64>,
    updates: Option<u64>,
    updates_per_s: Option<f64>,
    peak_rss_mb: Option<f64>,
    paper_time_s: Option<f64>,
    paper_gpu_mb: Option<f64>,
}

fn resources(all: &[Run], gs: &[Group]) -> Vec<Resources> {
    let mut out = vec![];
    for g in gs {
        for &i in &g.runs {
            let r = &all[i];
            let s = r.summary.as_ref();
            let wall = s.and_then(|s| s.wall_s);
            let measured = (!r.updates_per_s.is_empty()).then(|| stats::mean(&r.updates_per_s));
            let paper = (r.env == "Ant-v4").then(|| paper::table3(r.algo)).flatten();
            out.push(Resources {
                algo: r.algo,
                env: r.env.clone(),
                run: r.name.clone(),
                seeds: r.seeds.len(),
                steps: s.map(|s| s.steps),
                wall_s: wall,
                compile_s: s.map(|s| s.compile_s),
                updates: s.map(|s| s.updates),
                updates_per_s: match (s, wall) {
                    (Some(s), Some(w)) if w > 0.0 => Some(s.updates as f64 / w),
                    _ => measured,
                },
                peak_rss_mb: s.and_then(|s| s.peak_rss_bytes).map(|b| b as f64 / (1024.0 * 1024.0)),
                paper_time_s: paper.map(|p| p.0),
                paper_gpu_mb: paper.map(|p| p.1),
            });
        }
    }
    out
}

#[derive(Debug, Serialize)]
struct OmegaPoint {
    env: String,
    algo: Algo,
    omega: f64,
    step: Option<u64>,
    seeds: usize,
    mean: Option<f64>,
    std: Option<f64>,
}

fn omega_points(all: &[Run], gs: &[Group]) -> Vec<OmegaPoint> {
    let mut out = vec![];
    for env in ordered_tasks(gs.iter().map(|g| &g.env)) {
        let on: Vec<&Group> = gs.iter().filter(|g| g.env == env).collect();
        let step = on.iter().filter_map(|g| g.last_step(all)).min();
        for g in on {
            let (_, scores) = step.map(|s| scores_at(g, all, s)).unwrap_or_default();
            let some = !scores.is_empty();
            out.push(OmegaPoint {
                env: env.clone(),
                algo: g.algo,
                omega: variant_key(&g.variant),
                step,
                seeds: scores.len(),
                mean: some.then(|| stats::mean(&scores)),
                std: some.then(|| stats::std(&scores)),
            });
        }
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Curves
// ---------------------------------------------------------------------------------------------

/// Mean over seeds and half the std over seeds at each step every seed has a finite value for
/// (a non-finite one is a named problem of its run, `runs.rs`).
fn band(per_seed: &[Vec<(u64, f64)>]) -> Vec<(f64, f64, f64)> {
    let Some(first) = per_seed.first() else { return vec![] };
    let mut out = vec![];
    for &(step, _) in first {
        let v: Option<Vec<f64>> =
            per_seed.iter().map(|s| s.iter().find(|p| p.0 == step).map(|p| p.1).filter(|v| v.is_finite())).collect();
        if let Some(v) = v {
            out.push((step as f64, stats::mean(&v), 0.5 * stats::std(&v)));
        }
    }
    out
}

/// A trailing moving average of `window` points (of the line and of the band).
fn smooth(points: Vec<(f64, f64, f64)>, window: usize) -> Vec<(f64, f64, f64)> {
    if window <= 1 {
        return points;
    }
    (0..points.len())
        .map(|i| {
            let w = &points[i.saturating_sub(window - 1)..=i];
            (
                points[i].0,
                stats::mean(&w.iter().map(|p| p.1).collect::<Vec<_>>()),
                stats::mean(&w.iter().map(|p| p.2).collect::<Vec<_>>()),
            )
        })
        .collect()
}

fn color_of(algo: Algo) -> usize {
    Algo::ALL.iter().position(|a| *a == algo).unwrap_or(0)
}

/// The learning curve of a group: mean evaluation return over seeds.
fn return_curve(g: &Group, all: &[Run], window: usize) -> Series {
    let per_seed: Vec<Vec<(u64, f64)>> =
        g.seeds(all).into_iter().map(|(_, rows)| rows.iter().map(|r| (r.step, r.mean_return)).collect()).collect();
    Series { label: g.label(), color: color_of(g.algo), points: smooth(band(&per_seed), window) }
}

/// sign(q) ln(1 + |q|): the paper's log transform of the target Q, defined for negative Q too.
fn sign_log(q: f64) -> f64 {
    q.signum() * q.abs().ln_1p()
}

fn target_q_curve(g: &Group, all: &[Run]) -> Series {
    let mut per_seed = vec![];
    for &i in &g.runs {
        for &s in &all[i].seeds {
            per_seed.push(all[i].target_q.iter().filter(|p| p.1 == s).map(|p| (p.0, sign_log(p.2))).collect());
        }
    }
    Series { label: g.label(), color: color_of(g.algo), points: band(&per_seed) }
}

fn bias_curve(g: &Group, all: &[Run], normalised: bool) -> Series {
    let mut per_seed = vec![];
    for &i in &g.runs {
        for &s in &all[i].seeds {
            per_seed.push(
                all[i]
                    .bias
                    .iter()
                    .filter(|b| b.seed == s)
                    .map(|b| (b.step, if normalised { b.mean_normalised_bias } else { b.mean_bias }))
                    .collect(),
            );
        }
    }
    Series { label: g.label(), color: color_of(g.algo), points: band(&per_seed) }
}

// ---------------------------------------------------------------------------------------------
// The report
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Serialize)]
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
    /// The text of `--note`.
    note: Option<String>,
    paper_source: &'static str,
    runs: Vec<RunInfo>,
    table1: Option<ScoreTable>,
    intervals: Option<Intervals>,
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

/// `moderate report`.
pub fn main(args: ReportArgs) -> Result<()> {
    if args.bootstrap_reps == 0 {
        anyhow::bail!("--bootstrap-reps 0: an interval needs at least one resample (default 2000)");
    }
    // Read before anything is written, so a wrong path leaves no half-made report.
    let note = match &args.note {
        Some(p) => Some(
            std::fs::read_to_string(p).with_context(|| format!("--note {}: cannot read the note file", p.display()))?,
        ),
        None => None,
    };
    if let Some(run) = crate::train::rundir::run_dir_containing(&args.out) {
        anyhow::bail!(
            "--out {} is inside the run directory {}, whose files only training writes: write the report to a directory outside any run",
            args.out.display(),
            run.display()
        );
    }
    let (all, unreadable) = runs::load(&args.inputs)?;
    let mut all = all;
    let left_out = if args.finished_only { leave_out_unfinished(&mut all) } else { vec![] };
    if !all.is_empty() && left_out.len() == all.len() {
        anyhow::bail!("--finished-only: no run has reached its planned steps ({})", left_out.join("; "));
    }
    if all.is_empty() {
        match unreadable.is_empty() {
            true => anyhow::bail!("{}: the plan has no runs", args.inputs[0].display()),
            false => anyhow::bail!(
                "no run could be read: {}",
                unreadable.iter().map(|u| u.problem.as_str()).collect::<Vec<_>>().join("; ")
            ),
        }
    }
    let report = build(&args, &all, &unreadable, note, left_out)?;
    let out = &mut crate::output::Stdout;
    use std::io::Write;
    writeln!(
        out,
        "wrote {} ({} runs, {} figures)",
        args.out.join("index.md").display(),
        report.runs.len(),
        report.figures.len()
    )?;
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
            anyhow::bail!(
                "--check-note: {} number(s) of {note_path} are not in this report's report.json or index.md: {}",
                unbacked.len(),
                listed.join("; ")
            );
        }
        writeln!(out, "--check-note: every number of {note_path} is one the report printed")?;
    }
    Ok(())
}

/// Empties the logs of every run whose `summary.json` does not say it reached its planned
/// steps, so that its cells are `missing` (the run and its cells stay in the report), and
/// returns a note naming each with how far it got.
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
        (r.evals, r.target_q, r.updates_per_s, r.bias) = (vec![], vec![], vec![], vec![]);
        r.protester_v = vec![];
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
    let table4 = (!t4g.is_empty()).then(|| {
        score_table(all, &t4g, |g| {
            if g.algo == Algo::Tqc {
                paper::table4_tqc(variant_key(&g.variant) as usize, &g.env)
            } else {
                paper::table1(g.algo, &g.env)
            }
        })
    });
    let intervals = table1
        .as_ref()
        .filter(|t| t.rows.iter().any(|r| r.cells.iter().any(Option::is_some)))
        .map(|t| intervals(t, args.bootstrap_reps, args.seed));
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
    for r in all {
        for p in &r.problems {
            notes.push(format!("{} ({} on {}): {p}", r.name, r.algo, r.env));
        }
    }
    for u in unreadable {
        notes.push(format!("{}: {}", u.name, u.problem));
    }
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
    let curve_panel = |task: &String, keep: &dyn Fn(Algo) -> bool, title: String| Panel {
        title,
        x_label: "env steps".into(),
        y_label: "evaluation return".into(),
        series: t1g
            .iter()
            .filter(|g| &g.env == task && keep(g.algo))
            .map(|g| return_curve(g, all, args.smooth))
            .collect(),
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
    let q_groups: Vec<&Group> = if bias_g.iter().any(|g| !g.runs.iter().all(|&i| all[i].target_q.is_empty())) {
        bias_g.iter().collect()
    } else {
        t1g.iter().collect()
    };
    for task in ordered_tasks(q_groups.iter().map(|g| &g.env)) {
        let series = q_groups.iter().filter(|g| g.env == task).map(|g| target_q_curve(g, all)).collect();
        fig(
            &format!("overestimation/target_q_{task}"),
            format!("Target Q during training on {task}, sign(q) ln(1+|q|) (mean over seeds, band = half the std)"),
            vec![Panel {
                title: format!("{task}: log-transformed target Q"),
                x_label: "env steps".into(),
                y_label: "sign(Q) ln(1+|Q|)".into(),
                series,
            }],
            1,
        )?;
        let with_bias: Vec<&&Group> =
            q_groups.iter().filter(|g| g.env == task && g.runs.iter().any(|&i| !all[i].bias.is_empty())).collect();
        if !with_bias.is_empty() {
            let panel = |normalised: bool| Panel {
                title: format!("{task}: {}", if normalised { "normalised true bias" } else { "true bias Q - G" }),
                x_label: "env steps".into(),
                y_label: if normalised { "(Q - G) / max(|G|, 10)".into() } else { "Q - G".into() },
                series: with_bias.iter().map(|g| bias_curve(g, all, normalised)).collect(),
            };
            fig(&format!("overestimation/true_bias_{task}"), format!("True bias on {task}: Q estimate minus discounted Monte-Carlo return (mean over seeds, band = half the std over seeds)"), vec![panel(false), panel(true)], 2)?;
        }
    }
    // The omega ablation: final score against omega.
    for task in ordered_tasks(omega.iter().map(|p| &p.env)) {
        let mut series: Vec<Series> = vec![];
        for p in omega.iter().filter(|p| p.env == task) {
            let (Some(m), Some(s)) = (p.mean, p.std) else { continue };
            match series.iter_mut().find(|s| s.label == p.algo.name()) {
                Some(line) => line.points.push((p.omega, m, 0.5 * s)),
                None => series.push(Series {
                    label: p.algo.name().into(),
                    color: color_of(p.algo),
                    points: vec![(p.omega, m, 0.5 * s)],
                }),
            }
        }
        fig(
            &format!("omega/{task}"),
            format!("Final return against omega on {task}"),
            vec![Panel {
                title: format!("{task}: omega ablation"),
                x_label: "omega".into(),
                y_label: "final evaluation return".into(),
                series,
            }],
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
            cells: r
                .cells
                .iter()
                .map(|c| {
                    format!(
                        "{}:{}/{}{}",
                        c.0,
                        c.1,
                        c.2,
                        if c.3.is_empty() { String::new() } else { format!("/{}", c.3) }
                    )
                })
                .collect(),
            problems: r.problems.clone(),
        })
        .collect();
    runs.extend(unreadable.iter().map(|u| RunInfo {
        name: u.name.clone(),
        dir: shown_dir(&u.dir, cwd.as_deref()),
        algo: None,
        env: None,
        seeds: vec![],
        steps_planned: None,
        last_step: None,
        cells: vec![],
        problems: vec![u.problem.clone()],
    }));
    let report = Report {
        inputs: args.inputs.iter().map(|p| p.display().to_string()).collect(),
        note,
        paper_source: paper::SOURCE,
        runs,
        table1,
        intervals,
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

fn write(path: &Path, text: &str) -> Result<()> {
    crate::atomic::write_atomic(path, text.as_bytes()).with_context(|| format!("cannot write {}", path.display()))
}

/// A run directory as the report shows it: relative to the working directory when it is below
/// it, so that a report committed to the repository holds no machine's paths.
fn shown_dir(dir: &Path, cwd: Option<&Path>) -> String {
    cwd.and_then(|c| dir.strip_prefix(c).ok()).unwrap_or(dir).display().to_string()
}

#[cfg(test)]
mod tests {

    #[test]
    fn run_directories_below_the_working_directory_are_shown_relative() {
        let cwd = Path::new("/home/u/repo");
        assert_eq!(shown_dir(Path::new("/home/u/repo/runs/a"), Some(cwd)), "runs/a");
        assert_eq!(shown_dir(Path::new("/data/runs/a"), Some(cwd)), "/data/runs/a");
        assert_eq!(shown_dir(Path::new("runs/a"), None), "runs/a");
    }
    use super::*;
    use crate::metrics::EvalRow;

    fn run(algo: Algo, env: &str, variant: &str, study: &str, steps: u64, evals: &[(u64, u64, f64)]) -> Run {
        let seeds: BTreeSet<u64> = evals.iter().map(|e| e.1).collect();
        Run {
            dir: PathBuf::from(format!("{algo}-{env}")),
            name: format!("{algo}-{env}"),
            algo,
            env: env.into(),
            seeds: if seeds.is_empty() { vec![0, 1] } else { seeds.into_iter().collect() },
            steps,
            cells: vec![(study.into(), env.into(), algo, variant.into())],
            evals: evals
                .iter()
                .map(|&(step, seed, r)| EvalRow { step, seed, mean_return: r, std_return: 0.0, episodes: 1 })
                .collect(),
            target_q: vec![],
            protester_v: vec![],
            updates_per_s: vec![],
            bias: vec![],
            summary: None,
            problems: vec![],
        }
    }

    #[test]
    fn tables_compare_at_the_last_step_all_reached_and_mark_missing_cells() {
        let all = vec![
            // MPG reached 200 on both seeds; MAC only 100 (still running); SAC has nothing yet.
            run(
                Algo::Mpg,
                "Hopper-v4",
                "",
                "table1",
                300,
                &[(100, 0, 1.0), (100, 1, 3.0), (200, 0, 10.0), (200, 1, 20.0)],
            ),
            run(Algo::Mac, "Hopper-v4", "", "table1", 300, &[(100, 0, 5.0), (100, 1, 7.0)]),
            run(Algo::Sac, "Hopper-v4", "", "table1", 300, &[]),
            run(Algo::Mpg, "Ant-v4", "", "table1", 300, &[(300, 0, 2.0), (300, 1, 4.0)]),
        ];
        let t = score_table(&all, &groups(&all, "table1"), |g| paper::table1(g.algo, &g.env));
        assert_eq!(t.tasks, ["Ant-v4", "Hopper-v4"]);
        assert_eq!(t.compared_at, [Some(300), Some(100)]);
        let row = |a: Algo| t.rows.iter().find(|r| r.algo == a).unwrap();
        let mpg = row(Algo::Mpg).cells[1].as_ref().unwrap();
        assert_eq!((mpg.step, mpg.scores.clone(), mpg.mean, mpg.std), (100, vec![1.0, 3.0], 2.0, 1.0));
        assert_eq!(mpg.paper_mean, Some(3143.5));
        assert!(row(Algo::Mac).cells[1].as_ref().unwrap().best && !mpg.best);
        assert!(row(Algo::Sac).cells[1].is_none());
        assert_eq!(row(Algo::Sac).paper[1], Some((2750.5, 880.5)));
        // MPG's average over its two tasks (as the paper: mean of means +- mean of stds).
        assert_eq!((row(Algo::Mpg).average, row(Algo::Mpg).average_tasks), (Some((2.5, 1.0)), 2));
        assert_eq!(row(Algo::Mac).average_tasks, 1);
        // No base shares a task with its moderate variant (SAC has no score): no probability.
        let iv = intervals(&t, 200, 3);
        assert!(iv.improvement.is_empty());
        let agg = iv.aggregate.iter().find(|a| a.algo == "mpg").unwrap();
        assert_eq!(agg.tasks, ["Ant-v4", "Hopper-v4"]);
        // Normalised by the paper's per-task means.
        let (ant, hop) = (paper::reference("Ant-v4").unwrap(), paper::reference("Hopper-v4").unwrap());
        let want = stats::mean(&[2.0 / ant, 4.0 / ant, 1.0 / hop, 3.0 / hop]);
        assert!((agg.mean.value - want).abs() < 1e-12);
    }

    #[test]
    fn the_protester_table_averages_the_last_tenth_of_each_seed_then_the_seeds() {
        let mut mac = run(Algo::Mac, "Hopper-v4", "", "table1", 100, &[(100, 0, 1.0), (100, 1, 2.0)]);
        // Seed 0: V 80 and 90 in (90, 100], 10 before the window; seed 1: V 70. Q 100 throughout.
        mac.protester_v = vec![(80, 0, 10.0), (95, 0, 80.0), (100, 0, 90.0), (100, 1, 70.0)];
        mac.target_q = vec![(80, 0, 1.0), (95, 0, 100.0), (100, 0, 100.0), (100, 1, 100.0)];
        let sac = run(Algo::Sac, "Hopper-v4", "", "table1", 100, &[(100, 0, 1.0), (100, 1, 2.0)]);
        let all = vec![mac, sac];
        let gs = groups(&all, "table1");
        let t = score_table(&all, &gs, |g| paper::table1(g.algo, &g.env));
        let p = bias::protester_table(&all, &gs, &t).unwrap();
        assert_eq!(p.rows.len(), 1, "only the moderate rows");
        let c = p.rows[0].cells[0].as_ref().unwrap();
        assert_eq!((c.from, c.to, c.protester_v, c.target_q), (90, 100, 77.5, 100.0));
        assert!((c.gap_percent + 22.5).abs() < 1e-12);
    }

    #[test]
    fn an_ablation_row_is_compared_with_the_base_and_with_its_own_algorithm() {
        let evals = [(100, 0, 1.0), (100, 1, 2.0)];
        let all = vec![
            run(Algo::Sac, "Hopper-v4", "", "table1", 100, &evals),
            run(Algo::Mac, "Hopper-v4", "", "table1", 100, &evals),
            run(Algo::Mac, "Hopper-v4", "protester=policy", "table1", 100, &[(100, 0, 3.0), (100, 1, 4.0)]),
        ];
        let t = score_table(&all, &groups(&all, "table1"), |g| paper::table1(g.algo, &g.env));
        let labels: Vec<&str> = t.rows.iter().map(|r| r.label.as_str()).collect();
        assert_eq!(labels, ["sac", "mac", "mac(protester=policy)"]);
        let iv = intervals(&t, 200, 3);
        let pairs: Vec<(&str, &str, f64)> =
            iv.improvement.iter().map(|p| (p.moderate.as_str(), p.base.as_str(), p.per_task[0])).collect();
        assert_eq!(
            pairs,
            [("mac", "sac", 0.5), ("mac(protester=policy)", "sac", 1.0), ("mac(protester=policy)", "mac", 1.0)]
        );
        assert!(iv.per_task.iter().any(|e| e.algo == "mac(protester=policy)"));
    }

    #[test]
    fn finished_only_keeps_the_runs_at_their_planned_steps_and_names_the_others() {
        let summary = |steps: u64| -> crate::train::Summary {
            serde_json::from_value(serde_json::json!({
                "steps": steps, "updates": 0, "final_eval": [], "interrupted": steps < 300,
                "compiles": 0, "startup_compiles": 0, "compile_s": 0.0
            }))
            .unwrap()
        };
        let mut done = run(Algo::Mpg, "Hopper-v4", "", "table1", 300, &[(300, 0, 1.0), (300, 1, 2.0)]);
        done.summary = Some(summary(300));
        let mut stopped = run(Algo::Ddpg, "Hopper-v4", "", "table1", 300, &[(100, 0, 1.0), (100, 1, 2.0)]);
        stopped.summary = Some(summary(150));
        let running = run(Algo::Mac, "Hopper-v4", "", "table1", 300, &[]);
        let mut all = vec![done, stopped, running];
        let notes = leave_out_unfinished(&mut all);
        assert_eq!(notes.len(), 2, "{notes:?}");
        assert!(notes[0].contains("ddpg-Hopper-v4") && notes[0].contains("step 100"), "{}", notes[0]);
        assert!(notes[1].contains("mac-Hopper-v4") && notes[1].contains("no evaluation yet"), "{}", notes[1]);
        assert_eq!(all.iter().map(|r| r.evals.len()).collect::<Vec<_>>(), [2, 0, 0]);
        // The table then compares at the finished run's last step, not the stopped one's, and
        // keeps the rows of the others with their cells missing.
        let t = score_table(&all, &groups(&all, "table1"), |g| paper::table1(g.algo, &g.env));
        assert_eq!(t.compared_at, [Some(300)]);
        let ddpg = t.rows.iter().find(|r| r.algo == Algo::Ddpg).unwrap();
        assert!(ddpg.cells[0].is_none());
    }

    #[test]
    fn table4_rows_are_ordered_by_critics_and_look_up_the_paper() {
        let e = |r: f64| [(100, 0, r), (100, 1, r + 1.0)];
        let all = vec![
            run(Algo::Tqc, "Ant-v4", "N=5", "table4", 100, &e(5.0)),
            run(Algo::Tqc, "Ant-v4", "N=1", "table4", 100, &e(1.0)),
            run(Algo::Mqc, "Ant-v4", "N=2", "table4", 100, &e(9.0)),
        ];
        let t = score_table(&all, &groups(&all, "table4"), |g| {
            if g.algo == Algo::Tqc {
                paper::table4_tqc(variant_key(&g.variant) as usize, &g.env)
            } else {
                paper::table1(g.algo, &g.env)
            }
        });
        let labels: Vec<&str> = t.rows.iter().map(|r| r.label.as_str()).collect();
        assert_eq!(labels, ["tqc(N=1)", "tqc(N=5)", "mqc(N=2)"]);
        assert_eq!(t.rows[1].cells[0].as_ref().unwrap().paper_mean, Some(3645.9));
        assert_eq!(t.rows[2].cells[0].as_ref().unwrap().paper_mean, Some(4861.3));
    }

    #[test]
    fn bands_use_steps_every_seed_reached_and_smoothing_trails() {
        let b = band(&[vec![(10, 1.0), (20, 3.0)], vec![(10, 3.0)]]);
        assert_eq!(b, vec![(10.0, 2.0, 0.5)]);
        let s = smooth(vec![(1.0, 1.0, 0.0), (2.0, 3.0, 2.0), (3.0, 5.0, 0.0)], 2);
        assert_eq!(s, vec![(1.0, 1.0, 0.0), (2.0, 2.0, 1.0), (3.0, 4.0, 1.0)]);
        assert!((sign_log(-(std::f64::consts::E - 1.0)) + 1.0).abs() < 1e-12);
        assert_eq!(variant_key("N=10"), 10.0);
        assert_eq!(
            ordered_tasks(["Pendulum-v1".to_string(), "Hopper-v4".into(), "Ant-v4".into()].iter()),
            ["Ant-v4", "Hopper-v4", "Pendulum-v1"]
        );
    }
}
