//! The report's tables: Tables 1 and 4 (each cell's scores at its task's comparison step,
//! beside the paper's), the interval estimates over Table 1, Table 3 (resources) and the omega
//! ablation's points.

use super::groups::{ordered_tasks, variant_key, Group, PAIRS};
use super::paper;
use super::runs::Run;
use super::stats::{self, Estimate};
use crate::config::Algo;
use serde::Serialize;

#[derive(Clone, Debug, Serialize)]
pub(super) struct Cell {
    /// The evaluation step the scores are from.
    pub(super) step: u64,
    pub(super) seeds: Vec<u64>,
    /// Each seed's mean evaluation return at `step`, in `seeds` order.
    pub(super) scores: Vec<f64>,
    pub(super) mean: f64,
    pub(super) std: f64,
    pub(super) best: bool,
    pub(super) paper_mean: Option<f64>,
    pub(super) paper_std: Option<f64>,
    /// mean - paper_mean.
    pub(super) diff: Option<f64>,
}

#[derive(Clone, Debug, Serialize)]
pub(super) struct Row {
    pub(super) label: String,
    pub(super) algo: Algo,
    /// One per task of the table; None where the cell has no run or no evaluation yet.
    pub(super) cells: Vec<Option<Cell>>,
    /// Per task: whether the inputs hold a run for the cell, so that a `None` cell is told
    /// apart as missing (a run, planned or started, without an evaluation to compare) or as not
    /// reported (no run of the inputs is for it, as the cells a study does not plan).
    pub(super) has_run: Vec<bool>,
    /// The paper's (mean, std) per task, where it has the cell.
    pub(super) paper: Vec<Option<(f64, f64)>>,
    /// Mean over its tasks of the means, +- mean of the stds (the paper's Average column).
    pub(super) average: Option<(f64, f64)>,
    pub(super) average_tasks: usize,
    pub(super) paper_average: Option<(f64, f64)>,
}

#[derive(Clone, Debug, Serialize)]
pub(super) struct ScoreTable {
    pub(super) tasks: Vec<String>,
    /// Per task: the step its runs are compared at, and the largest planned.
    pub(super) compared_at: Vec<Option<u64>>,
    pub(super) planned: Vec<u64>,
    /// Per task: the paper's env steps per seed ([`crate::config::paper_steps`]).
    pub(super) paper_steps: Vec<u64>,
    pub(super) seeds: Vec<usize>,
    pub(super) rows: Vec<Row>,
}

/// Each seed's score at `step`: its latest evaluation at or before it. A seed whose score there
/// is not finite is left out (its run names the problem), not given an earlier step's score.
pub(super) fn scores_at(g: &Group, all: &[Run], step: u64) -> (Vec<u64>, Vec<f64>) {
    let (mut seeds, mut scores) = (vec![], vec![]);
    for (s, rows) in g.seeds(all) {
        let latest = rows.iter().filter(|r| r.step <= step).max_by_key(|r| r.step);
        if let Some(r) = latest.filter(|r| r.mean_return.is_finite()) {
            seeds.push(s);
            scores.push(r.mean_return);
        }
    }
    (seeds, scores)
}

pub(super) fn score_table(all: &[Run], gs: &[Group], paper_of: impl Fn(&Group) -> Option<(f64, f64)>) -> ScoreTable {
    let tasks = ordered_tasks(gs.iter().map(|g| &g.env));
    let (mut compared_at, mut planned, mut seeds) = (vec![], vec![], vec![]);
    for t in &tasks {
        let on: Vec<&Group> = gs.iter().filter(|g| &g.env == t).collect();
        compared_at.push(on.iter().filter_map(|g| g.last_step(all)).min());
        planned.push(on.iter().map(|g| g.planned_steps(all)).max().unwrap_or(0));
        seeds.push(on.iter().map(|g| g.seeds(all).len()).max().unwrap_or(0));
    }
    let mut labels: Vec<(Algo, String)> = vec![];
    for l in gs.iter().map(|g| (g.algo, g.variant.clone())) {
        if !labels.contains(&l) {
            labels.push(l);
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
                    let (g, step) = ((*g)?, (*at)?);
                    let (seeds, scores) = scores_at(g, all, step);
                    if scores.is_empty() {
                        return None;
                    }
                    let (p, mean, std) = (paper_of(g), stats::mean(&scores), stats::std(&scores));
                    let (paper_mean, paper_std, diff) = (p.map(|p| p.0), p.map(|p| p.1), p.map(|p| mean - p.0));
                    Some(Cell { step, seeds, scores, mean, std, best: false, paper_mean, paper_std, diff })
                })
                .collect();
            let present: Vec<(f64, f64)> = cells.iter().flatten().map(|c| (c.mean, c.std)).collect();
            // The paper's average over the same tasks as this row's.
            let papers: Option<Vec<(f64, f64)>> =
                cells.iter().flatten().map(|c| Some((c.paper_mean?, c.paper_std?))).collect();
            Row {
                paper: groups.iter().map(|g| g.and_then(&paper_of)).collect(),
                has_run: groups.iter().map(Option::is_some).collect(),
                label: super::groups::label(*algo, variant),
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
    let paper_steps = tasks.iter().map(|t| crate::config::paper_steps(t)).collect();
    ScoreTable { tasks, compared_at, planned, paper_steps, seeds, rows }
}

// ---- Interval estimates

#[derive(Debug, Serialize)]
pub(super) struct TaskEstimate {
    pub(super) env: String,
    /// The Table 1 row: the algorithm, with its variant where it has one (`mac(protester=policy)`).
    pub(super) algo: String,
    pub(super) runs: usize,
    pub(super) iqm: Estimate,
    pub(super) mean: Estimate,
}

#[derive(Debug, Serialize)]
pub(super) struct Aggregate {
    pub(super) algo: String,
    pub(super) tasks: Vec<String>,
    pub(super) iqm: Estimate,
    pub(super) mean: Estimate,
}

#[derive(Debug, Serialize)]
pub(super) struct Improvement {
    /// The Table 1 rows compared: a moderate variant (or a variant of any algorithm) and the
    /// row it is compared with.
    pub(super) moderate: String,
    pub(super) base: String,
    pub(super) tasks: Vec<String>,
    pub(super) per_task: Vec<f64>,
    pub(super) probability: Estimate,
}

#[derive(Debug, Serialize)]
pub(super) struct Intervals {
    pub(super) reps: usize,
    pub(super) seed: u64,
    pub(super) normalisation: String,
    /// Per task: (task, reference score or the own range used).
    pub(super) references: Vec<(String, String)>,
    pub(super) per_task: Vec<TaskEstimate>,
    pub(super) aggregate: Vec<Aggregate>,
    pub(super) improvement: Vec<Improvement>,
}

pub(super) const NORMALISATION: &str = "A score is divided by the task's reference: the mean of the paper's Table 1 over its nine algorithms on that task (1.0 = the paper's average algorithm). A task not in the paper has no reference; its scores are min-max scaled over this report's own Table 1 scores on it (0 = the lowest run, 1 = the highest), so its normalised values compare runs of this report only.";

pub(super) fn intervals(t: &ScoreTable, reps: usize, seed: u64) -> Intervals {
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
            let reference = match all.is_empty() {
                true => "none: no run has a score on it".into(),
                false => format!("min-max of this report: {lo:.2} .. {hi:.2}"),
            };
            references.push((task.clone(), reference));
            norm.push(Box::new(move |x| if hi > lo { (x - lo) / (hi - lo) } else { 0.5 }));
        }
    }
    let iqm_and_mean = |m: &[Vec<f64>]| {
        (stats::bootstrap(m, stats::pooled_iqm, reps, seed), stats::bootstrap(m, stats::pooled_mean, reps, seed))
    };
    let (mut per_task, mut aggregate) = (vec![], vec![]);
    for row in &t.rows {
        let (mut matrix, mut tasks) = (vec![], vec![]);
        for (k, task) in t.tasks.iter().enumerate() {
            let Some(s) = scores(row, k) else { continue };
            let (iqm, mean) = iqm_and_mean(std::slice::from_ref(&s));
            per_task.push(TaskEstimate { env: task.clone(), algo: row.label.clone(), runs: s.len(), iqm, mean });
            matrix.push(s.iter().map(|&x| norm[k](x)).collect::<Vec<_>>());
            tasks.push(task.clone());
        }
        if !matrix.is_empty() {
            let (iqm, mean) = iqm_and_mean(&matrix);
            aggregate.push(Aggregate { algo: row.label.clone(), tasks, iqm, mean });
        }
    }
    let mut improvement = vec![];
    for (rm, rb) in compared_rows(t) {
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
            let (moderate, base) = (rm.label.clone(), rb.label.clone());
            let probability = stats::bootstrap_pair(&x, &y, reps, seed);
            improvement.push(Improvement { moderate, base, tasks, per_task, probability });
        }
    }
    Intervals { reps, seed, normalisation: NORMALISATION.to_string(), references, per_task, aggregate, improvement }
}

/// The rows P(moderate > base) compares: each moderate row (the paper's and any variant of it)
/// against its base's paper row, and each variant row (an ablation) against the paper row of its
/// own algorithm.
fn compared_rows(t: &ScoreTable) -> Vec<(&Row, &Row)> {
    let plain = |algo: Algo| t.rows.iter().find(|r| r.algo == algo && r.label == algo.name());
    let mut compared = vec![];
    for (m, b) in PAIRS {
        for rm in t.rows.iter().filter(|r| r.algo == m) {
            compared.extend(plain(b).map(|rb| (rm, rb)));
        }
    }
    for rv in t.rows.iter().filter(|r| r.label != r.algo.name()) {
        compared.extend(plain(rv.algo).map(|rp| (rv, rp)));
    }
    compared
}

/// P(moderate > base) on one task at one step.
#[derive(Debug, Serialize)]
pub(super) struct ImprovementAt {
    pub(super) step: u64,
    /// The seeds with a score at `step`: the moderate row's, the base's.
    pub(super) seeds: (usize, usize),
    /// None where `step` is past the task's comparison step (not every run reached it) or a
    /// side has no score at it.
    pub(super) probability: Option<Estimate>,
}

/// One compared pair of rows on one task during training (`moderate report --improvement-at`).
#[derive(Debug, Serialize)]
pub(super) struct ImprovementOverSteps {
    pub(super) moderate: String,
    pub(super) base: String,
    pub(super) env: String,
    /// At each asked step (ascending), then at the task's comparison step (Table 1's).
    pub(super) at: Vec<ImprovementAt>,
}

/// P(moderate > base) per task at each of `steps` and at the task's comparison step, each from
/// every seed's latest evaluation at or before the step (Table 1's rule), with a percentile
/// bootstrap interval over the seeds of each side: how the comparison moves with the budget.
pub(super) fn improvement_over_steps(
    all: &[Run],
    gs: &[Group],
    t: &ScoreTable,
    steps: &[u64],
    reps: usize,
    seed: u64,
) -> Vec<ImprovementOverSteps> {
    let mut steps = steps.to_vec();
    steps.sort_unstable();
    steps.dedup();
    let group =
        |row: &Row, task: &str| gs.iter().find(|g| g.env == task && g.algo == row.algo && g.label() == row.label);
    let mut out = vec![];
    for (rm, rb) in compared_rows(t) {
        for (k, task) in t.tasks.iter().enumerate() {
            let (Some(compared_at), Some(gm), Some(gb)) = (t.compared_at[k], group(rm, task), group(rb, task)) else {
                continue;
            };
            let at = (steps.iter().copied().chain([compared_at]))
                .map(|step| {
                    let (x, y) = (scores_at(gm, all, step).1, scores_at(gb, all, step).1);
                    let reached = step <= compared_at && !x.is_empty() && !y.is_empty();
                    let probability = reached
                        .then(|| stats::bootstrap_pair(std::slice::from_ref(&x), std::slice::from_ref(&y), reps, seed));
                    ImprovementAt { step, seeds: (x.len(), y.len()), probability }
                })
                .collect();
            let (moderate, base, env) = (rm.label.clone(), rb.label.clone(), task.clone());
            out.push(ImprovementOverSteps { moderate, base, env, at });
        }
    }
    out
}

// ---- Table 3 and the omega ablation

#[derive(Debug, Serialize)]
pub(super) struct Resources {
    pub(super) algo: Algo,
    pub(super) env: String,
    pub(super) run: String,
    pub(super) seeds: usize,
    pub(super) steps: Option<u64>,
    pub(super) wall_s: Option<f64>,
    pub(super) compile_s: Option<f64>,
    pub(super) updates: Option<u64>,
    pub(super) updates_per_s: Option<f64>,
    pub(super) peak_rss_mb: Option<f64>,
    pub(super) paper_time_s: Option<f64>,
    pub(super) paper_gpu_mb: Option<f64>,
}

pub(super) fn resources(all: &[Run], gs: &[Group]) -> Vec<Resources> {
    let runs = gs.iter().flat_map(|g| g.runs.iter().map(|&i| &all[i]));
    runs.map(|r| {
        let s = r.summary.as_ref();
        let wall = s.and_then(|s| s.wall_s);
        let measured = (!r.updates_per_s.is_empty()).then(|| stats::mean(&r.updates_per_s));
        let paper = (r.env == "Ant-v4").then(|| paper::table3(r.algo)).flatten();
        Resources {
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
        }
    })
    .collect()
}

#[derive(Debug, Serialize)]
pub(super) struct OmegaPoint {
    pub(super) env: String,
    pub(super) algo: Algo,
    pub(super) omega: f64,
    pub(super) step: Option<u64>,
    pub(super) seeds: usize,
    pub(super) mean: Option<f64>,
    pub(super) std: Option<f64>,
}

pub(super) fn omega_points(all: &[Run], gs: &[Group]) -> Vec<OmegaPoint> {
    let mut out = vec![];
    for env in ordered_tasks(gs.iter().map(|g| &g.env)) {
        let on: Vec<&Group> = gs.iter().filter(|g| g.env == env).collect();
        let step = on.iter().filter_map(|g| g.last_step(all)).min();
        for g in on {
            let (_, scores) = step.map(|s| scores_at(g, all, s)).unwrap_or_default();
            let some = !scores.is_empty();
            let (mean, std) = (some.then(|| stats::mean(&scores)), some.then(|| stats::std(&scores)));
            let (env, algo, omega, seeds) = (env.clone(), g.algo, variant_key(&g.variant), scores.len());
            out.push(OmegaPoint { env, algo, omega, step, seeds, mean, std });
        }
    }
    out
}
