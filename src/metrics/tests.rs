use super::*;

fn episode(step: u64, seed: u64) -> MetricsRow {
    MetricsRow { step, seed, episode_return: Some(step as f64 * 0.1), episode_length: Some(step), ..Default::default() }
}

fn losses(step: u64) -> MetricsRow {
    MetricsRow {
        step,
        seed: 0,
        update: UpdateMetrics {
            critic_loss: Some(0.1 + 0.2),
            actor_loss: Some(-3.5),
            protester_loss: Some(f64::NAN),
            alpha: Some(1e-7),
            ..Default::default()
        },
        updates_per_s: Some(123.0),
        ..Default::default()
    }
}

/// A run that logs episodes and losses every 10 steps and evaluates every 20.
fn write_steps(log: &mut RunLog, from: u64, to: u64) {
    for step in (from..=to).filter(|s| s % 10 == 0) {
        log.log(&episode(step, 0)).unwrap();
        log.log(&losses(step)).unwrap();
        if step % 20 == 0 {
            log.log_eval(&EvalRow { step, seed: 0, mean_return: step as f64, std_return: 0.5, episodes: 5 }).unwrap();
            log.log_bias(&bias(step, 0)).unwrap();
        }
    }
}

fn bias(step: u64, seed: u64) -> BiasRow {
    BiasRow {
        step,
        seed,
        episodes: 3,
        pairs: 1050,
        alpha: (seed == 0).then_some(0.1 + 0.2),
        mean_q: -120.5,
        mean_q_min: None,
        mean_return: -130.25,
        mean_bias: 9.75,
        std_bias: 2.0,
        mean_abs_bias: 10.0,
        mean_normalised_bias: 0.075,
        std_normalised_bias: 1e-3,
    }
}

fn read_all(dir: &Path) -> [String; 4] {
    [RunLog::METRICS_CSV, RunLog::METRICS_JSONL, RunLog::EVALUATIONS_CSV, RunLog::BIAS_CSV]
        .map(|f| std::fs::read_to_string(dir.join(f)).unwrap())
}

#[test]
fn rows_have_fixed_columns() {
    let dir = tempfile::tempdir().unwrap();
    let mut log = RunLog::create(dir.path()).unwrap();
    log.log(&episode(1000, 3)).unwrap();
    log.log(&losses(1000)).unwrap();
    log.log_eval(&EvalRow { step: 1000, seed: 3, mean_return: -12.25, std_return: 1.5, episodes: 5 }).unwrap();
    let with_min = BiasRow { mean_q_min: Some(-125.0), ..bias(1000, 3) };
    log.log_bias(&with_min).unwrap();
    log.log_bias(&bias(1000, 0)).unwrap();
    let [csv, jsonl, eval, bias_csv] = read_all(dir.path());
    assert_eq!(
        bias_csv,
        "step,seed,episodes,pairs,alpha,mean_q,mean_q_min,mean_return,mean_bias,std_bias,mean_abs_bias,mean_normalised_bias,std_normalised_bias\n\
         1000,3,3,1050,,-120.5,-125,-130.25,9.75,2,10,0.075,0.001\n\
         1000,0,3,1050,0.30000000000000004,-120.5,,-130.25,9.75,2,10,0.075,0.001\n"
    );
    assert_eq!(RunLog::read_bias(dir.path()).unwrap(), vec![with_min, bias(1000, 0)]);
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines[0], "step,seed,charts/episodic_return,charts/episodic_length,losses/critic_loss,losses/actor_loss,losses/protester_loss,losses/alpha_loss,train/alpha,train/entropy,train/mean_target_q,train/mean_protester_v,perf/updates_per_s,perf/env_steps_per_s");
    assert_eq!(lines[1], "1000,3,100,1000,,,,,,,,,,");
    assert_eq!(lines[2], "1000,0,,,0.30000000000000004,-3.5,NaN,,0.0000001,,,,123,");
    assert!(lines.iter().all(|l| l.split(',').count() == metric_columns().len()));
    let j: Vec<serde_json::Value> = jsonl.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(j[0]["charts/episodic_length"], 1000);
    assert_eq!(j[1]["losses/critic_loss"].as_f64(), Some(0.1 + 0.2));
    assert!(j[1]["losses/protester_loss"].is_null());
    assert!(j[1].get("losses/alpha_loss").is_none());
    assert_eq!(eval, "step,seed,mean_return,std_return,episodes\n1000,3,-12.25,1.5,5\n");
    let back = RunLog::read_evaluations(dir.path()).unwrap();
    assert_eq!(back.len(), 1);
    assert_eq!((back[0].step, back[0].seed, back[0].mean_return), (1000, 3, -12.25));
}

#[test]
fn csv_rows_write_floats_as_display_and_none_as_an_empty_cell() {
    let eval = EvalRow { step: 5000, seed: 2, mean_return: f64::NAN, std_return: 1e-7, episodes: 10 };
    let eval_text = csv_text(&eval, true).unwrap();
    assert_eq!(eval_text, "step,seed,mean_return,std_return,episodes\n5000,2,NaN,0.0000001,10\n");
    let row = BiasRow {
        alpha: None,
        mean_q: 3.0,
        mean_q_min: Some(f64::NEG_INFINITY),
        mean_return: f64::INFINITY,
        ..bias(5000, 2)
    };
    let line = csv_text(&row, false).unwrap();
    assert_eq!(line, "5000,2,3,1050,,3,-inf,inf,9.75,2,10,0.075,0.001\n");
    let tags = csv_scalars(BIAS_TAG_PREFIX, &csv_header::<BiasRow>().unwrap(), &line);
    assert_eq!(tags[..3], [("bias/episodes".into(), 3.0), ("bias/pairs".into(), 1050.0), ("bias/mean_q".into(), 3.0)]);

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(RunLog::BIAS_CSV);
    std::fs::write(&path, format!("{}\n{line}", csv_header::<BiasRow>().unwrap())).unwrap();
    assert_eq!(read_rows::<BiasRow>(&path, false).unwrap(), [row]);
    let path = dir.path().join(RunLog::EVALUATIONS_CSV);
    std::fs::write(&path, &eval_text).unwrap();
    let back = read_rows::<EvalRow>(&path, false).unwrap();
    assert!(back[0].mean_return.is_nan() && back[0].std_return == 1e-7 && back[0].episodes == 10);
}

#[test]
fn resume_reproduces_an_uninterrupted_run() {
    let full = tempfile::tempdir().unwrap();
    let mut log = RunLog::create(full.path()).unwrap();
    write_steps(&mut log, 0, 100);
    drop(log);

    let cut = tempfile::tempdir().unwrap();
    let mut log = RunLog::create(cut.path()).unwrap();
    write_steps(&mut log, 0, 70); // ran past the checkpoint at 50, then died
    drop(log);
    // ... mid-write: partial last lines.
    for f in [RunLog::METRICS_CSV, RunLog::METRICS_JSONL, RunLog::EVALUATIONS_CSV, RunLog::BIAS_CSV] {
        OpenOptions::new().append(true).open(cut.path().join(f)).unwrap().write_all(b"80,0,1.").unwrap();
    }
    let mut log = RunLog::resume(cut.path(), 50).unwrap();
    write_steps(&mut log, 51, 100);
    drop(log);
    assert_eq!(read_all(cut.path()), read_all(full.path()));
}

#[test]
fn resume_without_files_starts_fresh_and_wrong_columns_error() {
    let dir = tempfile::tempdir().unwrap();
    let mut log = RunLog::resume(dir.path(), 10).unwrap();
    log.log(&episode(20, 0)).unwrap();
    assert!(read_all(dir.path())[0].starts_with("step,seed,"));
    std::fs::write(dir.path().join(RunLog::METRICS_CSV), "step,seed,return\n1,0,2\n").unwrap();
    crate::assert_contains(RunLog::resume(dir.path(), 10).err().unwrap(), &["metrics.csv", "step,seed,return"]);
    std::fs::write(dir.path().join(RunLog::METRICS_CSV), format!("{}\nabc,0\n", metric_columns().join(","))).unwrap();
    crate::assert_contains(RunLog::resume(dir.path(), 10).err().unwrap(), &["line 2"]);
}

#[test]
fn read_bias_names_a_bad_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    crate::assert_contains(RunLog::read_bias(dir.path()).unwrap_err(), &["bias.csv"]);
    std::fs::write(dir.path().join(RunLog::BIAS_CSV), "step,seed,bias\n").unwrap();
    crate::assert_contains(RunLog::read_bias(dir.path()).unwrap_err(), &["step,seed,bias"]);
    let header = csv_header::<BiasRow>().unwrap();
    std::fs::write(dir.path().join(RunLog::BIAS_CSV), format!("{header}\n1,0,2,3\n")).unwrap();
    crate::assert_contains(RunLog::read_bias(dir.path()).unwrap_err(), &["line 2", "1,0,2,3"]);
}

#[test]
fn mean_std_population() {
    assert_eq!(mean_std(&[1.0, 3.0]), (2.0, 1.0));
    assert_eq!(mean_std(&[5.0]), (5.0, 0.0));
}

/// A full disk names the file it could not write: here the header of a new log, on /dev/full
/// (every write to it fails with ENOSPC, as on a file system with no space left).
#[test]
fn a_full_disk_names_the_file_it_could_not_write() {
    let err = LineLog::create(PathBuf::from("/dev/full"), Some("step,seed")).err().expect("a write to /dev/full fails");
    crate::assert_contains(format!("{err:#}"), &["cannot write /dev/full", "No space left on device"]);
}
