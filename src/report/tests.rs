use super::*;
use crate::config::TrainConfig;
use crate::metrics::EvalRow;
use std::collections::BTreeSet;

#[test]
fn run_directories_below_the_working_directory_are_shown_relative() {
    let cwd = Path::new("/home/u/repo");
    assert_eq!(shown_dir(Path::new("/home/u/repo/runs/a"), Some(cwd)), "runs/a");
    assert_eq!(shown_dir(Path::new("/data/runs/a"), Some(cwd)), "/data/runs/a");
    assert_eq!(shown_dir(Path::new("runs/a"), None), "runs/a");
}

fn table1(all: &[Run]) -> ScoreTable {
    score_table(all, &groups(all, "table1"), |g| paper::table1(g.algo, &g.env))
}

/// A `summary.json` of a run at `steps`, interrupted unless `done`.
fn summary(steps: u64, done: bool) -> crate::train::Summary {
    serde_json::from_value(serde_json::json!({
        "steps": steps, "updates": 0, "final_eval": [], "interrupted": !done,
        "compiles": 0, "startup_compiles": 0, "compile_s": 0.0
    }))
    .unwrap()
}

fn run(algo: Algo, env: &str, variant: &str, study: &str, steps: u64, evals: &[(u64, u64, f64)]) -> Run {
    let seeds: BTreeSet<u64> = evals.iter().map(|e| e.1).collect();
    let seeds = if seeds.is_empty() { vec![0, 1] } else { seeds.into_iter().collect() };
    let cells = vec![(study.into(), env.into(), algo, variant.into())];
    let name = format!("{algo}-{env}");
    let cfg = TrainConfig { seeds, steps, ..crate::config::default_config(algo, env) };
    let mut r = Run::unread(PathBuf::from(&name), name, &cfg, cells);
    r.evals = evals
        .iter()
        .map(|&(step, seed, r)| EvalRow { step, seed, mean_return: r, std_return: 0.0, episodes: 1 })
        .collect();
    r
}

#[test]
fn tables_compare_at_the_last_step_all_reached_and_mark_missing_cells() {
    let all = vec![
        // MPG reached 200 on both seeds; MAC only 100 (still running); SAC has nothing yet.
        run(Algo::Mpg, "Hopper-v4", "", "table1", 300, &[(100, 0, 1.0), (100, 1, 3.0), (200, 0, 10.0), (200, 1, 20.0)]),
        run(Algo::Mac, "Hopper-v4", "", "table1", 300, &[(100, 0, 5.0), (100, 1, 7.0)]),
        run(Algo::Sac, "Hopper-v4", "", "table1", 300, &[]),
        run(Algo::Mpg, "Ant-v4", "", "table1", 300, &[(300, 0, 2.0), (300, 1, 4.0)]),
    ];
    let t = table1(&all);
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
    let (gs, t) = (groups(&all, "table1"), table1(&all));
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
    let t = table1(&all);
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
    let mut done = run(Algo::Mpg, "Hopper-v4", "", "table1", 300, &[(300, 0, 1.0), (300, 1, 2.0)]);
    done.summary = Some(summary(300, true));
    let mut stopped = run(Algo::Ddpg, "Hopper-v4", "", "table1", 300, &[(100, 0, 1.0), (100, 1, 2.0)]);
    stopped.summary = Some(summary(150, false));
    let running = run(Algo::Mac, "Hopper-v4", "", "table1", 300, &[]);
    let mut all = vec![done, stopped, running];
    let notes = leave_out_unfinished(&mut all);
    assert_eq!(notes.len(), 2, "{notes:?}");
    assert!(notes[0].contains("ddpg-Hopper-v4") && notes[0].contains("step 100"), "{}", notes[0]);
    assert!(notes[1].contains("mac-Hopper-v4") && notes[1].contains("no evaluation yet"), "{}", notes[1]);
    assert_eq!(all.iter().map(|r| r.evals.len()).collect::<Vec<_>>(), [2, 0, 0]);
    // The table then compares at the finished run's last step, not the stopped one's, and
    // keeps the rows of the others with their cells missing.
    let t = table1(&all);
    assert_eq!(t.compared_at, [Some(300)]);
    let ddpg = t.rows.iter().find(|r| r.algo == Algo::Ddpg).unwrap();
    assert!(ddpg.cells[0].is_none());
}

#[test]
fn finished_only_compares_the_finished_seeds_of_a_group_whose_other_seeds_are_left_out() {
    // One run per seed, as a study's plans make them: seed 0 of each algorithm finished,
    // seed 1 of each still running.
    let seed_run = |algo, seed: u64, evals: &[(u64, f64)], done: bool| {
        let rows: Vec<(u64, u64, f64)> = evals.iter().map(|&(step, r)| (step, seed, r)).collect();
        let mut r = run(algo, "HalfCheetah-v4", "", "table1", 300, &rows);
        r.seeds = vec![seed];
        r.summary = done.then(|| summary(300, true));
        r
    };
    let mut all = vec![
        seed_run(Algo::Sac, 0, &[(100, 1.0), (300, 5.0)], true),
        seed_run(Algo::Sac, 1, &[(100, 2.0)], false),
        seed_run(Algo::Mac, 0, &[(100, 3.0), (300, 7.0)], true),
        seed_run(Algo::Mac, 1, &[], false),
    ];
    assert_eq!(leave_out_unfinished(&mut all).len(), 2);
    let t = table1(&all);
    assert_eq!(t.compared_at, [Some(300)]);
    assert_eq!(t.seeds, [1]);
    let means: Vec<f64> = t.rows.iter().map(|r| r.cells[0].as_ref().unwrap().mean).collect();
    assert_eq!(means, [5.0, 7.0]);
}

#[test]
fn table4_rows_are_ordered_by_critics_and_look_up_the_paper() {
    let e = |r: f64| [(100, 0, r), (100, 1, r + 1.0)];
    let all = vec![
        run(Algo::Tqc, "Ant-v4", "N=5", "table4", 100, &e(5.0)),
        run(Algo::Tqc, "Ant-v4", "N=1", "table4", 100, &e(1.0)),
        run(Algo::Mqc, "Ant-v4", "N=2", "table4", 100, &e(9.0)),
    ];
    let t = score_table(&all, &groups(&all, "table4"), table4_paper);
    let labels: Vec<&str> = t.rows.iter().map(|r| r.label.as_str()).collect();
    assert_eq!(labels, ["tqc(N=1)", "tqc(N=5)", "mqc(N=2)"]);
    assert_eq!(t.rows[1].cells[0].as_ref().unwrap().paper_mean, Some(3645.9));
    assert_eq!(t.rows[2].cells[0].as_ref().unwrap().paper_mean, Some(4861.3));
}

#[test]
fn the_probability_of_improvement_is_given_at_each_asked_step_up_to_the_comparison_step() {
    let all = vec![
        run(Algo::Mpg, "Ant-v4", "", "table1", 300, &[(100, 0, 1.0), (100, 1, 3.0), (200, 0, 10.0), (200, 1, 20.0)]),
        run(Algo::Ddpg, "Ant-v4", "", "table1", 300, &[(100, 0, 2.0), (100, 1, 0.0), (200, 0, 5.0), (200, 1, 30.0)]),
        // No base: no row.
        run(Algo::Mac, "Ant-v4", "", "table1", 300, &[(100, 0, 1.0), (200, 0, 2.0)]),
    ];
    let (gs, t) = (groups(&all, "table1"), table1(&all));
    assert_eq!(t.compared_at, [Some(200)]);
    let rows = improvement_over_steps(&all, &gs, &t, &[100, 50, 300, 100], 200, 0);
    assert_eq!(rows.len(), 1);
    let r = &rows[0];
    assert_eq!((r.moderate.as_str(), r.base.as_str(), r.env.as_str()), ("mpg", "ddpg", "Ant-v4"));
    // Asked steps sorted and once each, then the comparison step.
    assert_eq!(r.at.iter().map(|a| a.step).collect::<Vec<_>>(), [50, 100, 300, 200]);
    // Step 50: no evaluation yet; 300: past the step every run reached.
    assert!(r.at[0].probability.is_none() && r.at[0].seeds == (0, 0));
    assert!(r.at[2].probability.is_none());
    // Step 100: MPG (1, 3) against DDPG (2, 0) wins 3 of 4 pairs; step 200: (10, 20) against
    // (5, 30) wins 2 of 4.
    for (j, value) in [(1, 0.75), (3, 0.5)] {
        let p = r.at[j].probability.as_ref().unwrap();
        assert_eq!((p.value, r.at[j].seeds), (value, (2, 2)));
        assert!(p.low <= p.value && p.value <= p.high && (0.0..=1.0).contains(&p.low) && p.high <= 1.0, "{p:?}");
    }
    // The comparison step's value is the probability of improvement table's.
    let iv = intervals(&t, 200, 0);
    assert_eq!(iv.improvement[0].probability.value, r.at[3].probability.as_ref().unwrap().value);
}
