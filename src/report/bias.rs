//! The true-bias table: per task and Table 1 row, each seed's mean bias Q - G (`bias.csv`'s
//! `mean_bias`) at its last bias evaluation at or before the task's comparison step, and over
//! the seeds their mean, sample std (n - 1: the spread a new seed would show, where Table 1's ±
//! is the paper's population std) and a 95% percentile-bootstrap interval of the mean. The
//! per-seed values are there to check a note's claims (every seed below another row's lowest).
//! Also the protester table: how far each moderate row's V_psi(s) sits below its target Q.

use super::runs::Run;
use super::stats::{self, Estimate};
use super::{Group, ScoreTable};
use crate::config::Algo;
use serde::Serialize;

/// How the table's ± and interval are computed, as index.md and report.json say it.
pub const STD_CONVENTION: &str = "sample standard deviation over seeds (divided by n - 1)";
pub const INTERVAL: &str = "95% percentile bootstrap of the mean over seeds (seeds resampled with replacement)";

#[derive(Clone, Debug, Serialize)]
pub struct BiasCell {
    /// The bias evaluation step the values are from (each seed's latest at or before the
    /// task's comparison step; the largest of them).
    pub step: u64,
    pub seeds: Vec<u64>,
    /// Each seed's mean bias, in `seeds` order.
    pub per_seed: Vec<f64>,
    pub mean: Estimate,
    /// [`STD_CONVENTION`]; NaN for one seed.
    pub std: f64,
    /// The mean over seeds of the normalised bias (bias / |mean G|).
    pub normalised_mean: f64,
}

/// One Table 1 row's cells of a per-task table, one per task (`None`: no run for it).
#[derive(Clone, Debug, Serialize)]
pub struct TaskRow<C> {
    pub label: String,
    pub cells: Vec<Option<C>>,
}

#[derive(Clone, Debug, Serialize)]
pub struct BiasTable {
    pub tasks: Vec<String>,
    /// The comparison step of each task (Table 1's).
    pub compared_at: Vec<Option<u64>>,
    pub std: &'static str,
    pub interval: &'static str,
    pub rows: Vec<TaskRow<BiasCell>>,
}

/// The sample standard deviation (n - 1); NaN for fewer than two values.
pub fn sample_std(x: &[f64]) -> f64 {
    if x.len() < 2 {
        return f64::NAN;
    }
    let m = stats::mean(x);
    (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (x.len() - 1) as f64).sqrt()
}

/// The table over Table 1's groups and comparison steps; `None` where no run measured a bias.
pub fn bias_table(all: &[Run], gs: &[Group], table1: &ScoreTable, reps: usize, seed: u64) -> Option<BiasTable> {
    let rows = task_rows(gs, table1, |_| true, |g, at| cell(g, all, at, reps, seed))?;
    let (tasks, compared_at) = (table1.tasks.clone(), table1.compared_at.clone());
    Some(BiasTable { tasks, compared_at, std: STD_CONVENTION, interval: INTERVAL, rows })
}

/// One row per Table 1 row that `keep` takes, its cell on each task from that task's group and
/// comparison step; `None` where no row has a cell.
fn task_rows<C>(
    gs: &[Group],
    table1: &ScoreTable,
    keep: impl Fn(&Algo) -> bool,
    cell: impl Fn(&Group, u64) -> Option<C>,
) -> Option<Vec<TaskRow<C>>> {
    let rows: Vec<TaskRow<C>> = table1
        .rows
        .iter()
        .filter(|r| keep(&r.algo))
        .map(|row| TaskRow {
            label: row.label.clone(),
            cells: table1
                .tasks
                .iter()
                .zip(&table1.compared_at)
                .map(|(task, at)| cell(gs.iter().find(|g| &g.env == task && g.label() == row.label)?, (*at)?))
                .collect(),
        })
        .collect();
    rows.iter().any(|r| r.cells.iter().any(Option::is_some)).then_some(rows)
}

fn cell(g: &Group, all: &[Run], at: u64, reps: usize, seed: u64) -> Option<BiasCell> {
    let (mut seeds, mut per_seed, mut normalised, mut step) = (vec![], vec![], vec![], 0);
    for (run, s) in g.run_seeds(all) {
        let usable = run.bias.iter().filter(|b| b.seed == s && b.step <= at && b.mean_bias.is_finite());
        if let Some(b) = usable.max_by_key(|b| b.step) {
            seeds.push(s);
            per_seed.push(b.mean_bias);
            normalised.push(b.mean_normalised_bias);
            step = step.max(b.step);
        }
    }
    if per_seed.is_empty() {
        return None;
    }
    let mean = stats::bootstrap(std::slice::from_ref(&per_seed), |m| stats::mean(&m[0]), reps, seed);
    let (std, normalised_mean) = (sample_std(&per_seed), stats::mean(&normalised));
    Some(BiasCell { step, seeds, per_seed, mean, std, normalised_mean })
}

/// What the protester table averages over.
pub const PROTESTER_WINDOW: &str =
    "the logged rows of each seed in the last tenth of the steps up to the comparison step";

/// One moderate row on one task: how far its protester V_psi(s) sits below the TD targets of
/// the same batches (`train/mean_target_q`).
#[derive(Clone, Debug, Serialize)]
pub struct ProtesterCell {
    /// The window's steps, (from, to].
    pub from: u64,
    pub to: u64,
    /// Means over the seeds of each seed's window mean of `train/mean_protester_v` and of
    /// `train/mean_target_q`.
    pub protester_v: f64,
    pub target_q: f64,
    /// protester_v / target_q - 1, in percent.
    pub gap_percent: f64,
}

/// How far each moderate row's protester sits below its target Q: whether the moderate target
/// (1 - omega) Q + omega V can move Q at all.
#[derive(Clone, Debug, Serialize)]
pub struct ProtesterTable {
    pub tasks: Vec<String>,
    pub window: &'static str,
    pub rows: Vec<TaskRow<ProtesterCell>>,
}

/// The table; `None` where no moderate run logged its protester.
pub fn protester_table(all: &[Run], gs: &[Group], table1: &ScoreTable) -> Option<ProtesterTable> {
    let rows = task_rows(gs, table1, |a| a.is_moderate(), |g, at| protester_cell(g, all, at))?;
    Some(ProtesterTable { tasks: table1.tasks.clone(), window: PROTESTER_WINDOW, rows })
}

fn protester_cell(g: &Group, all: &[Run], at: u64) -> Option<ProtesterCell> {
    let from = at - at / 10;
    let window_mean = |rows: &[(u64, u64, f64)], seed: u64| {
        let v: Vec<f64> =
            rows.iter().filter(|r| r.1 == seed && r.0 > from && r.0 <= at && r.2.is_finite()).map(|r| r.2).collect();
        (!v.is_empty()).then(|| stats::mean(&v))
    };
    let (mut vs, mut qs) = (vec![], vec![]);
    for (run, s) in g.run_seeds(all) {
        if let (Some(v), Some(q)) = (window_mean(&run.protester_v, s), window_mean(&run.target_q, s)) {
            vs.push(v);
            qs.push(q);
        }
    }
    if vs.is_empty() {
        return None;
    }
    let (protester_v, target_q) = (stats::mean(&vs), stats::mean(&qs));
    Some(ProtesterCell { from, to: at, protester_v, target_q, gap_percent: 100.0 * (protester_v / target_q - 1.0) })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_std_divides_by_n_minus_1_and_one_seed_has_none() {
        // 1, 2, 3, 4: mean 2.5, squares 2.25 + 0.25 + 0.25 + 2.25 = 5; 5 / 3 against 5 / 4.
        assert!((sample_std(&[1.0, 2.0, 3.0, 4.0]) - (5.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert!((stats::std(&[1.0, 2.0, 3.0, 4.0]) - (5.0f64 / 4.0).sqrt()).abs() < 1e-12);
        assert!(sample_std(&[7.0]).is_nan());
    }
}
