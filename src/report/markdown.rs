//! `index.md`: the report's tables as markdown, each figure embedded and linked, the notes on
//! the data first. Every number here is also in `report.json` (`mod.rs`).

use super::bias::{BiasTable, ProtesterTable, TaskRow};
use super::stats::Estimate;
use super::{Report, ReportArgs, ScoreTable};
use std::fmt::Write as _;

fn num(v: f64) -> String {
    format!("{v:.1}")
}

fn est(e: &Estimate) -> String {
    format!("{:.3} [{:.3}, {:.3}]", e.value, e.low, e.high)
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".into(), |v| format!("{v:.digits$}"))
}

/// `part` as a percentage of `whole`: whole percents, one decimal below 10%, two below 1%.
fn percent(part: u64, whole: u64) -> String {
    let p = 100.0 * part as f64 / whole.max(1) as f64;
    match p {
        p if p >= 10.0 || p.fract() == 0.0 => format!("{p:.0}%"),
        p if p >= 1.0 => format!("{p:.1}%"),
        p => format!("{p:.2}%"),
    }
}

fn score_table_md(md: &mut String, t: &ScoreTable) {
    let budget: Vec<String> = t
        .tasks
        .iter()
        .enumerate()
        .map(|(k, task)| {
            let paper = t.paper_steps[k];
            let at = t.compared_at[k].map_or("no evaluation yet".into(), |s| {
                format!("compared at step {s}, {} of the paper's {paper} steps", percent(s, paper))
            });
            let seeds = t.seeds[k];
            format!("{task}: {at} ({} planned), {seeds} seed{}", t.planned[k], if seeds == 1 { "" } else { "s" })
        })
        .collect();
    let _ = writeln!(md, "Budget run: {}.\n", budget.join("; "));
    let _ = writeln!(md, "Each cell: mean over seeds +- population std over seeds (divided by n, as the paper's tables) of the final evaluation (this report), then the paper's value and the difference (this - paper). **Bold**: best of the table on the task. `missing`: a run of the inputs (planned or started) without an evaluation to compare yet. `-`: no run of the inputs is for the cell.\n");
    let _ = writeln!(md, "| | {} | Average |", t.tasks.join(" | "));
    let _ = writeln!(md, "|---|{}---|", "---|".repeat(t.tasks.len()));
    for r in &t.rows {
        let cells: Vec<String> = r
            .cells
            .iter()
            .zip(&r.paper)
            .zip(&r.has_run)
            .map(|((c, p), has_run)| match c {
                None if !has_run => "-".into(),
                None => p.map_or("missing".into(), |(m, s)| format!("missing<br>paper {} ± {}", num(m), num(s))),
                Some(c) => {
                    let own = format!("{} ± {}", num(c.mean), num(c.std));
                    let own = if c.best { format!("**{own}**") } else { own };
                    match (c.paper_mean, c.paper_std, c.diff) {
                        (Some(m), Some(s), Some(d)) => format!("{own}<br>paper {} ± {} ({:+.1})", num(m), num(s), d),
                        _ => format!("{own}<br>paper: -"),
                    }
                }
            })
            .collect();
        let (n, of) = (t.tasks.len(), r.average_tasks);
        let part = if of < n { format!(" ({of} of {n} tasks)") } else { String::new() };
        let avg = r.average.map_or("-".into(), |(m, s)| format!("{m:.2} ± {s:.2}{part}"));
        let pavg = r.paper_average.map_or(String::new(), |(m, s)| format!("<br>paper {m:.2} ± {s:.2}"));
        let _ = writeln!(md, "| {} | {} | {avg}{pavg} |", r.label, cells.join(" | "));
    }
    md.push('\n');
}

fn bias_table_md(md: &mut String, t: &BiasTable) {
    let _ = writeln!(md, "## True bias\n");
    let at: Vec<String> = t
        .tasks
        .iter()
        .zip(&t.compared_at)
        .map(|(task, s)| format!("{task}: {}", s.map_or("no evaluation yet".into(), |s| format!("step {s}"))))
        .collect();
    let (at, std, interval) = (at.join("; "), t.std, t.interval);
    let _ = writeln!(md, "The critics' Q(s, a) minus the discounted Monte-Carlo return of the same pairs (`bias.csv`), each seed's mean at the last bias evaluation at or before its task's comparison step ({at}). Each cell: the mean over seeds ± the {std}, its {interval} in brackets, and each seed's value. (Table 1's ± is the population std, as the paper's tables.)\n");
    task_table(md, &t.tasks, &t.rows, |c| {
        let seeds: Vec<String> = c.per_seed.iter().map(|v| num(*v)).collect();
        // One seed has no spread between seeds to show.
        let std = if c.std.is_finite() { num(c.std) } else { "- (one seed)".into() };
        let (mean, low, high, seeds) = (num(c.mean.value), num(c.mean.low), num(c.mean.high), seeds.join(", "));
        format!("{mean} ± {std} [{low}, {high}]<br>seeds: {seeds}")
    });
}

fn protester_table_md(md: &mut String, t: &ProtesterTable) {
    let _ = writeln!(md, "## The protester against the target\n");
    let window = t.window;
    let _ = writeln!(md, "The moderate rows' mean protester value V_psi(s) at their batches' states and mean TD target y of the same batches (`metrics.csv`: `train/mean_protester_v`, `train/mean_target_q`), each the mean over seeds of a seed's mean over {window}; then V / y - 1. A rough scale of how far the protester sits below the values it mixes into the target with weight omega (y also holds the reward and the discount).\n");
    task_table(md, &t.tasks, &t.rows, |c| {
        let (v, y) = (num(c.protester_v), num(c.target_q));
        format!("V {v} against y {y} ({:+.1}%), steps {}-{}", c.gap_percent, c.from, c.to)
    });
}

/// A table of one column per task and one row per Table 1 row, `-` where a row has no cell,
/// then a blank line.
fn task_table<C>(md: &mut String, tasks: &[String], rows: &[TaskRow<C>], cell: impl Fn(&C) -> String) {
    let _ = writeln!(md, "| | {} |", tasks.join(" | "));
    let _ = writeln!(md, "|---|{}", "---|".repeat(tasks.len()));
    for r in rows {
        let cells: Vec<String> = r.cells.iter().map(|c| c.as_ref().map_or_else(|| "-".into(), &cell)).collect();
        let _ = writeln!(md, "| {} | {} |", r.label, cells.join(" | "));
    }
    md.push('\n');
}

pub(super) fn index(r: &Report, args: &ReportArgs) -> String {
    let mut md = String::new();
    let _ = writeln!(md, "# moderate report\n");
    let _ = writeln!(md, "Made by `moderate report` from {} ({} runs). The paper's numbers: {}. All numbers are also in [report.json](report.json).\n", r.inputs.join(", "), r.runs.len(), r.paper_source);
    if let Some(note) = &r.note {
        let _ = writeln!(md, "## About this study\n\n{}\n", note.trim_end());
    }
    if !r.notes.is_empty() {
        let _ = writeln!(md, "## Notes on the data\n");
        for n in &r.notes {
            let _ = writeln!(md, "- {n}");
        }
        md.push('\n');
    }
    let _ = writeln!(md, "## Table 1: final evaluation\n");
    match &r.table1 {
        Some(t) => score_table_md(&mut md, t),
        None => md.push_str("No Table 1 runs in the input.\n\n"),
    }
    if let Some(iv) = &r.intervals {
        let _ = writeln!(md, "## Interval estimates\n");
        let _ = writeln!(md, "95% stratified-bootstrap percentile intervals: {} resamples from seed {}, runs resampled with replacement within each task. IQM: the mean of the middle 50% of the pooled run x task scores (floor(n/4) trimmed from each end). Probability of improvement P(moderate > base): Mann-Whitney U / (n_x n_y) per task (ties count 1/2), averaged over tasks.\n", iv.reps, iv.seed);
        let _ = writeln!(md, "Normalisation: {}\n", iv.normalisation);
        let _ = writeln!(md, "| task | reference |\n|---|---|");
        for (t, v) in &iv.references {
            let _ = writeln!(md, "| {t} | {v} |");
        }
        let _ = writeln!(md, "\n### Raw scores per task\n");
        let _ = writeln!(md, "| task | algo | runs | IQM [95% CI] | mean [95% CI] |\n|---|---|---|---|---|");
        for e in &iv.per_task {
            let _ = writeln!(md, "| {} | {} | {} | {} | {} |", e.env, e.algo, e.runs, est(&e.iqm), est(&e.mean));
        }
        let _ = writeln!(md, "\n### Normalised scores over tasks\n");
        let _ = writeln!(md, "| algo | tasks | IQM [95% CI] | mean [95% CI] |\n|---|---|---|---|");
        for a in &iv.aggregate {
            let _ = writeln!(md, "| {} | {} | {} | {} |", a.algo, a.tasks.join(", "), est(&a.iqm), est(&a.mean));
        }
        let _ = writeln!(md, "\n### Probability of improvement\n\n| moderate vs base | tasks | per task | P(moderate > base) [95% CI] |\n|---|---|---|---|");
        for p in &iv.improvement {
            let per: Vec<String> = p.per_task.iter().map(|v| format!("{v:.2}")).collect();
            let (tasks, per, probability) = (p.tasks.join(", "), per.join(", "), est(&p.probability));
            let _ = writeln!(md, "| {} vs {} | {tasks} | {per} | {probability} |", p.moderate, p.base);
        }
        if iv.improvement.is_empty() {
            md.push_str("| (no moderate variant with its base on a common task) | | | |\n");
        }
        md.push('\n');
        if !args.improvement_at.is_empty() {
            improvement_over_steps_md(&mut md, &r.improvement_over_steps);
        }
    }
    if let Some(b) = &r.true_bias {
        bias_table_md(&mut md, b);
    }
    if let Some(p) = &r.protester {
        protester_table_md(&mut md, p);
    }
    let _ = writeln!(md, "## Figures\n");
    for f in &r.figures {
        let _ = writeln!(md, "### {}\n\n![{}]({})\n\n[PNG]({}) · [SVG]({})\n", f.title, f.title, f.png, f.png, f.svg);
    }
    if r.figures.is_empty() {
        md.push_str("No figures: no run has data yet.\n\n");
    }
    let _ = writeln!(md, "## Table 3: resources\n");
    let _ = writeln!(md, "Wall time of the training loop (summed over a resumed run's sessions; start-up compilation apart), updates per second (updates / wall time, else the mean of metrics.csv's perf/updates_per_s), peak RSS of the training process (all seeds of a run share one process; CPU memory, where the paper reports GPU memory). The paper's Table 3 is for Ant-v4 on a GPU.\n");
    let _ = writeln!(md, "| algo | task | run | seeds | steps | wall s | compile s | updates/s | peak RSS MB | paper time s | paper GPU MB |\n|---|---|---|---|---|---|---|---|---|---|---|");
    for x in &r.table3 {
        let steps = x.steps.map_or("-".into(), |s| s.to_string());
        let (wall, compile, ups) = (opt(x.wall_s, 0), opt(x.compile_s, 1), opt(x.updates_per_s, 1));
        let (rss, paper_s, paper_mb) = (opt(x.peak_rss_mb, 0), opt(x.paper_time_s, 0), opt(x.paper_gpu_mb, 1));
        let (algo, env, run, seeds) = (x.algo, &x.env, &x.run, x.seeds);
        let _ = writeln!(
            md,
            "| {algo} | {env} | `{run}` | {seeds} | {steps} | {wall} | {compile} | {ups} | {rss} | {paper_s} | {paper_mb} |"
        );
    }
    md.push('\n');
    if let Some(t) = &r.table4 {
        let _ = writeln!(md, "## Table 4: TQC with N critics against MQC\n");
        score_table_md(&mut md, t);
    }
    if !r.omega.is_empty() {
        let _ = writeln!(md, "## Omega ablation\n");
        let _ = writeln!(md, "| task | algo | omega | step | seeds | mean ± std |\n|---|---|---|---|---|---|");
        for p in &r.omega {
            let v = match (p.mean, p.std) {
                (Some(m), Some(s)) => format!("{} ± {}", num(m), num(s)),
                _ => "missing".into(),
            };
            let step = p.step.map_or("-".into(), |s| s.to_string());
            let _ = writeln!(md, "| {} | {} | {} | {step} | {} | {v} |", p.env, p.algo, p.omega, p.seeds);
        }
        md.push('\n');
    }
    let _ = writeln!(md, "## Runs\n\n| run | algo | task | seeds | last step / planned | cells | problems |\n|---|---|---|---|---|---|---|");
    for x in &r.runs {
        let seeds: Vec<String> = x.seeds.iter().map(|s| s.to_string()).collect();
        let (algo, env) = (x.algo.map_or("?".into(), |a| a.to_string()), x.env.as_deref().unwrap_or("?"));
        let planned = x.steps_planned.map_or("?".into(), |s| s.to_string());
        let (seeds, last, cells) =
            (seeds.join(","), x.last_step.map_or("-".into(), |s| s.to_string()), x.cells.join(" "));
        let problems = if x.problems.is_empty() { "-".into() } else { x.problems.join("; ") };
        let _ = writeln!(md, "| `{}` | {algo} | {env} | {seeds} | {last} / {planned} | {cells} | {problems} |", x.name);
    }
    let (reps, seed, smooth) = (args.bootstrap_reps, args.seed, args.smooth);
    let _ = writeln!(md, "\nMade with `--bootstrap-reps {reps} --seed {seed} --smooth {smooth}`.");
    md
}

/// P(moderate > base) per task at the `--improvement-at` steps and the comparison step.
fn improvement_over_steps_md(md: &mut String, rows: &[super::ImprovementOverSteps]) {
    let _ = writeln!(md, "### Probability of improvement during training\n\nPer task, P(moderate > base) from each seed's latest evaluation at or before the step (`--improvement-at`), then at the task's comparison step (the table above), each with its 95% percentile bootstrap interval (the seeds of each side resampled with replacement) and the seeds of each side. `-`: a step past the task's comparison step, or a side without a score there.\n");
    let Some(first) = rows.first() else {
        md.push_str("(no moderate variant with its base on a common task)\n\n");
        return;
    };
    let asked = &first.at[..first.at.len() - 1];
    let heads: Vec<String> = asked.iter().map(|a| format!("at {}", a.step)).collect();
    let _ = writeln!(md, "| moderate vs base | task | {} | at the comparison step |", heads.join(" | "));
    let _ = writeln!(md, "|---|---|{}---|", "---|".repeat(asked.len()));
    for row in rows {
        let cells: Vec<String> = (row.at.iter().enumerate())
            .map(|(j, a)| {
                let at_step = if j + 1 == row.at.len() { format!(", step {}", a.step) } else { String::new() };
                match &a.probability {
                    Some(p) => format!("{} ({} vs {} seeds{at_step})", est(p), a.seeds.0, a.seeds.1),
                    None => "-".to_string(),
                }
            })
            .collect();
        let _ = writeln!(md, "| {} vs {} | {} | {} |", row.moderate, row.base, row.env, cells.join(" | "));
    }
    md.push('\n');
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::bias::{BiasCell, STD_CONVENTION};
    use crate::report::stats::Estimate;

    #[test]
    fn a_bias_cell_of_one_seed_shows_no_spread_instead_of_nan() {
        let cell = |per_seed: Vec<f64>, std: f64| BiasCell {
            step: 200000,
            seeds: (0..per_seed.len() as u64).collect(),
            mean: Estimate { value: per_seed[0], low: per_seed[0], high: per_seed[0] },
            per_seed,
            std,
            normalised_mean: 0.0,
        };
        let t = BiasTable {
            tasks: vec!["HalfCheetah-v4".into()],
            compared_at: vec![Some(200000)],
            std: STD_CONVENTION,
            interval: "interval",
            rows: vec![
                TaskRow { label: "sac".into(), cells: vec![Some(cell(vec![-93.6], f64::NAN))] },
                TaskRow { label: "mac".into(), cells: vec![Some(cell(vec![-90.0, -80.0], 7.1))] },
            ],
        };
        let mut md = String::new();
        bias_table_md(&mut md, &t);
        assert!(md.contains("| sac | -93.6 ± - (one seed) [-93.6, -93.6]"), "{md}");
        assert!(md.contains("| mac | -90.0 ± 7.1 ["), "{md}");
        assert!(!md.contains("NaN"), "{md}");
    }
}
