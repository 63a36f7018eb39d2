//! Best actors: `checkpoints/best_actors.safetensors` holds, per seed, the actor of the step with
//! the highest mean evaluation return (from evaluations.csv), bit for bit the actor a run stopped
//! at that step has; it survives a resume without keeping actors from after the checkpoint; and
//! `eval --best` / `export --best` read it. Tiny DDPG runs on Pendulum-v1.

use crate::small;
use moderate::config::{Algo, TrainConfig};
use moderate::metrics::RunLog;
use moderate::train::best::{best_actors_path, BestRecord};
use moderate::train::Trainer;
use moderate::trained_actor::load_actor;
use std::path::Path;
use std::process::Command;

fn small() -> TrainConfig {
    let mut c = small::config(Algo::Ddpg, "Pendulum-v1", 1400);
    c.seeds = vec![0, 1];
    c.eval_every = 200;
    c.bias_every = 0;
    c
}

fn trainer(cfg: TrainConfig, dir: &Path) -> Trainer {
    let mut t = Trainer::new(cfg, dir).unwrap();
    t.progress_bar = false;
    t
}

/// Per seed, the evaluation with the highest mean return, the earliest on ties.
fn argmax_evaluations(dir: &Path, seeds: &[u64]) -> Vec<(u64, f64)> {
    let rows = RunLog::read_evaluations(dir).unwrap();
    seeds
        .iter()
        .map(|&s| {
            let mut best: Option<(u64, f64)> = None;
            for r in rows.iter().filter(|r| r.seed == s) {
                if best.is_none_or(|(_, m)| r.mean_return > m) {
                    best = Some((r.step, r.mean_return));
                }
            }
            best.unwrap()
        })
        .collect()
}

/// Seed k's row of every actor tensor of the trainer's current state, by name (the file's order).
fn actor_row(t: &Trainer, k: usize) -> Vec<(String, Vec<f32>)> {
    let s = t.config().seeds.len();
    let mut rows: Vec<(String, Vec<f32>)> = graphs::pytree::named(&t.state().unwrap().actor.params)
        .into_iter()
        .map(|(name, buf)| {
            let all: Vec<f32> = buf.to_host().unwrap();
            let per = all.len() / s;
            (name, all[k * per..(k + 1) * per].to_vec())
        })
        .collect();
    rows.sort_by(|a, b| a.0.cmp(&b.0));
    rows
}

fn best_file_row(dir: &Path, seed: u64) -> (Vec<(String, Vec<f32>)>, BestRecord) {
    let actor = load_actor(&best_actors_path(dir), Some(seed)).unwrap();
    let names = graphs::pytree::names(&actor.actor);
    let mut rows: Vec<_> =
        names.into_iter().zip(graphs::pytree::into_leaves(actor.actor).into_iter().map(|(_, d)| d)).collect();
    rows.sort_by(|a, b| a.0.cmp(&b.0));
    (rows, actor.best.expect("a best-actors file names its evaluation"))
}

#[test]
fn the_best_actor_of_each_seed_is_the_one_of_its_highest_evaluation() {
    let tmp = tempfile::tempdir().unwrap();
    let (full, replay) = (tmp.path().join("full"), tmp.path().join("replay"));
    let cfg = small();
    trainer(cfg.clone(), &full).run().unwrap();
    let argmax = argmax_evaluations(&full, &cfg.seeds);
    // Shown with --nocapture: where the best is an earlier evaluation than the last, the actor
    // check below also tells the best actor from the latest.
    let steps: Vec<u64> = argmax.iter().map(|(s, _)| *s).collect();
    eprintln!("best steps per seed: {steps:?}");

    // A second, identical run stopped at each seed's best step has that seed's best actor.
    let mut order: Vec<usize> = (0..cfg.seeds.len()).collect();
    order.sort_by_key(|&k| argmax[k].0);
    let mut again = trainer(cfg.clone(), &replay);
    for k in order {
        let (step, mean) = argmax[k];
        again.run_until(step).unwrap();
        assert_eq!(again.step(), step);
        let (rows, record) = best_file_row(&full, cfg.seeds[k]);
        assert_eq!(
            (record.step, record.mean_return),
            (step, mean),
            "seed {}: the recorded best is not evaluations.csv's highest",
            cfg.seeds[k]
        );
        assert_eq!(rows, actor_row(&again, k), "seed {}: the best actor is not the actor of step {step}", cfg.seeds[k]);
    }
    let records: Vec<BestRecord> = again.best_records().iter().flatten().cloned().collect();
    assert!(!records.is_empty());
}

#[test]
fn a_resumed_run_keeps_the_checkpoints_best_and_ends_as_an_uninterrupted_one() {
    let tmp = tempfile::tempdir().unwrap();
    let (full, cut) = (tmp.path().join("full"), tmp.path().join("cut"));
    let mut cfg = small();
    cfg.checkpoint_every = 600;
    trainer(cfg.clone(), &full).run().unwrap();
    {
        let mut t = trainer(cfg.clone(), &cut);
        t.run_until(700).unwrap();
    }
    // As if killed after later evaluations: the file is ahead of the checkpoint (step 700).
    std::fs::copy(best_actors_path(&full), best_actors_path(&cut)).unwrap();
    let mut t = Trainer::resume(&cut, None).unwrap();
    t.progress_bar = false;
    for seed in &cfg.seeds {
        let (_, record) = best_file_row(&cut, *seed);
        assert!(
            record.step <= 700,
            "seed {seed}: after resume the file still holds the best of step {} from after the checkpoint",
            record.step
        );
    }
    t.run().unwrap();
    drop(t);
    assert_eq!(
        std::fs::read(best_actors_path(&cut)).unwrap(),
        std::fs::read(best_actors_path(&full)).unwrap(),
        "the resumed run's best actors differ from the uninterrupted run's"
    );
}

fn moderate(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_moderate")).args(args).output().unwrap()
}

#[test]
fn eval_and_export_best_read_the_best_actor_and_say_which_step() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    let mut cfg = small();
    cfg.seeds = vec![3];
    trainer(cfg.clone(), &dir).run().unwrap();
    let (step, _) = argmax_evaluations(&dir, &cfg.seeds)[0];
    let latest = dir.join("checkpoints/latest.safetensors");
    let latest = latest.to_str().unwrap();

    let o = moderate(&["eval", "--checkpoint", latest, "--best", "--episodes", "1"]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.contains(&format!("from step {step}")), "{out}");
    let json: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert_eq!(json["best_step"], step);
    let plain = moderate(&["eval", "--checkpoint", latest, "--episodes", "1"]);
    let json_latest: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&plain.stdout).lines().last().unwrap()).unwrap();
    assert!(json_latest["best_step"].is_null());

    let out_file = tmp.path().join("best_actor.safetensors");
    let o = moderate(&["export", "--checkpoint", latest, "--best", "--out", out_file.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains(&format!("from step {step}")));
    let exported = moderate::checkpoint::Checkpoint::load_any(&out_file).unwrap();
    let (rows, _) = best_file_row(&dir, 3);
    for (name, data) in rows {
        assert_eq!(exported.tensors[&name].to_vec::<f32>().unwrap(), data, "{name}");
    }
}

#[test]
fn best_without_any_evaluation_is_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    let mut cfg = small();
    cfg.eval_every = 0;
    trainer(cfg, &dir).run_until(300).unwrap();
    let latest = dir.join("checkpoints/latest.safetensors");
    let o = moderate(&["eval", "--checkpoint", latest.to_str().unwrap(), "--best"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && !err.contains("panicked"), "{err}");
    assert!(err.contains("best_actors.safetensors") && err.contains("no evaluation yet"), "{err}");
}
