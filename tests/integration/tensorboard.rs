//! TensorBoard event files end to end, read back by `tb_reader/` (written from the format's
//! description: a bitwise CRC32C and a protobuf decoder of its own; nothing of
//! `src/tensorboard.rs`): one directory per seed, every record's framing and checksums, the
//! `file_version` record, the scalars equal to the CSV cells at the same steps, a resumed run with
//! the steps of an uninterrupted one, and `--tensorboard false`. Tiny DDPG runs on Pendulum-v1
//! keep every compile short.

use crate::small;
use crate::tb_reader;

use moderate::config::{Algo, TrainConfig};
use moderate::train::Trainer;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;
use tb_reader::*;

/// 700 steps of two seeds: training rows every 100 steps from 300 (updates start after 200),
/// episodes end every 200, evaluations at 300, 600 and the final 700, bias evaluations at 300
/// and 600.
fn small() -> TrainConfig {
    let mut c = small::config(Algo::Ddpg, "Pendulum-v1", 700);
    c.seeds = vec![1, 2];
    c.eval_every = 300;
    c.bias_every = 300;
    c.bias_pairs_per_episode = 50;
    c.bias_min_pairs = 50;
    c
}

fn trainer(cfg: TrainConfig, dir: &Path) -> Trainer {
    let mut t = Trainer::new(cfg, dir).unwrap();
    t.progress_bar = false;
    t
}

#[test]
fn the_readers_crc_matches_the_check_value() {
    assert_eq!(crc32c(b"123456789"), 0xe306_9283);
}

#[test]
fn event_files_hold_the_csv_rows_of_each_seed() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small();
    trainer(cfg.clone(), dir.path()).run().unwrap();
    let tb = read_tb(dir.path(), &cfg.seeds);
    let csv = read_csvs(dir.path());
    assert_eq!(tb, csv);
    for &seed in &cfg.seeds {
        assert_eq!(steps(&tb, seed, "eval/mean_return"), [300, 600, 700]);
        assert_eq!(steps(&tb, seed, "eval/std_return"), [300, 600, 700]);
        assert_eq!(steps(&tb, seed, "bias/mean_bias"), [300, 600]);
        assert_eq!(steps(&tb, seed, "charts/episodic_return"), [200, 400, 600]);
        assert_eq!(steps(&tb, seed, "losses/critic_loss"), [300, 400, 500, 600, 700]);
        assert_eq!(steps(&tb, seed, "perf/env_steps_per_s"), [300, 400, 500, 600, 700]);
        assert_eq!(steps(&tb, seed, "perf/updates_per_s"), [300, 400, 500, 600, 700]);
    }
}

#[test]
fn a_resumed_run_has_the_steps_of_an_uninterrupted_one() {
    let cfg = small();
    let full = tempfile::tempdir().unwrap();
    trainer(cfg.clone(), full.path()).run().unwrap();

    // Checkpointed at 300, then killed at 500 (mid-write of a record): the rows of 301..=500
    // are in the event files and redone by the resumed run.
    let cut = tempfile::tempdir().unwrap();
    let latest = cut.path().join("checkpoints/latest.safetensors");
    let mut t = trainer(cfg.clone(), cut.path());
    assert!(t.run_until(300).unwrap().interrupted);
    let at_300 = std::fs::read(&latest).unwrap();
    assert!(t.run_until(500).unwrap().interrupted);
    drop(t);
    std::fs::write(&latest, at_300).unwrap();
    let first_files: Vec<PathBuf> =
        cfg.seeds.iter().map(|s| event_files(&cut.path().join(format!("tb/seed_{s}")))[0].clone()).collect();
    assert_eq!(read_events(&first_files[0]).last().unwrap().step, Some(500));
    let partial = [&40u64.to_le_bytes()[..], &masked(&40u64.to_le_bytes()).to_le_bytes(), &[1, 2, 3]].concat();
    let mut f = std::fs::OpenOptions::new().append(true).open(&first_files[1]).unwrap();
    std::io::Write::write_all(&mut f, &partial).unwrap();
    drop(f);

    let mut t = Trainer::resume(cut.path(), None).unwrap();
    t.progress_bar = false;
    assert_eq!(t.step(), 300);
    t.run().unwrap();
    drop(t);
    for (path, seed) in first_files.iter().zip(&cfg.seeds) {
        let kept = read_events(path);
        assert_eq!(kept.last().unwrap().step, Some(300), "{}: cut back to the checkpoint", path.display());
        assert_eq!(event_files(&cut.path().join(format!("tb/seed_{seed}"))).len(), 2, "a new file per session");
    }
    let (resumed, uninterrupted) = (read_tb(cut.path(), &cfg.seeds), read_tb(full.path(), &cfg.seeds));
    assert_eq!(resumed, read_csvs(cut.path()));
    let tags: BTreeSet<(u64, String)> = uninterrupted.keys().map(|(s, t, _)| (*s, t.clone())).collect();
    for (seed, tag) in &tags {
        assert_eq!(steps(&resumed, *seed, tag), steps(&uninterrupted, *seed, tag), "seed {seed}, {tag}");
    }
    // Resume continues bitwise, so all but the timings agree.
    assert_eq!(deterministic(&resumed), deterministic(&uninterrupted));
}

#[test]
fn the_cli_writes_event_files_unless_told_not_to() {
    let run = |dir: &Path, extra: &[&str]| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_moderate"));
        c.args([
            "train",
            "--quiet",
            "--algo",
            "ddpg",
            "--env",
            "Pendulum-v1",
            "--steps",
            "300",
            "--learning-starts",
            "200",
        ]);
        c.args(["--batch-size", "32", "--buffer-size", "1000", "--actor-hidden", "16", "--critic-hidden", "16"]);
        c.args(["--eval-every", "0", "--eval-episodes", "1", "--log-every", "100", "--checkpoint-every", "0"]);
        c.arg("--out").arg(dir).args(extra);
        let o = c.output().expect("the binary runs");
        assert!(o.status.success(), "exit {:?}:\n{}", o.status, String::from_utf8_lossy(&o.stderr));
    };
    let tmp = tempfile::tempdir().unwrap();
    let (on, off) = (tmp.path().join("on"), tmp.path().join("off"));
    run(&off, &["--tensorboard", "false"]);
    assert!(off.join("metrics.csv").is_file());
    assert!(!off.join("tb").exists(), "--tensorboard false wrote {}", off.join("tb").display());
    run(&on, &[]);
    let tb = read_tb(&on, &[0]);
    assert_eq!(tb, read_csvs(&on));
    assert_eq!(steps(&tb, 0, "eval/mean_return"), [300]);
}
