//! The run directory's life: a run can not be lost (stopped before its first checkpoint,
//! stopped by a signal, killed with SIGKILL at any moment), clobbered (a foreign directory, a
//! foreign checkpoint, a finished run resumed) or shared (the lock). The binary runs as a child
//! process where signals, locks and kills are what is tested; tiny DDPG runs on Pendulum-v1 keep
//! every compile short.

use crate::cli_output::{ok, refused, stderr};
use crate::small;
use crate::tb_reader;

use moderate::checkpoint::Checkpoint;
use moderate::config::{Algo, TrainConfig};
use moderate::train::Trainer;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// DDPG's small run (`small.rs`) of `steps` steps.
fn small(steps: u64) -> TrainConfig {
    small::config(Algo::Ddpg, "Pendulum-v1", steps)
}

fn moderate() -> Command {
    Command::new(env!("CARGO_BIN_EXE_moderate"))
}

/// `moderate train --algo ddpg --env Pendulum-v1 --steps STEPS --quiet --out DIR` with the
/// small config, `set` replacing or adding flags.
fn train_cmd(dir: &Path, steps: u64, set: &[(&str, &str)]) -> Command {
    let mut c = loud_train_cmd(dir, steps, set);
    c.arg("--quiet");
    c
}

/// [`train_cmd`] without `--quiet`: the trainer says when it has compiled.
fn loud_train_cmd(dir: &Path, steps: u64, set: &[(&str, &str)]) -> Command {
    let mut c = moderate();
    c.args(small::train_args("ddpg", "Pendulum-v1", steps, set));
    c.arg("--out").arg(dir);
    c
}

fn resume_cmd(dir: &Path, extra: &[&str]) -> Command {
    let mut c = moderate();
    c.args(["train", "--quiet", "--resume"]).arg(dir).args(extra);
    c
}

fn output(mut c: Command) -> Output {
    c.output().expect("the binary runs")
}

fn summary(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

fn read(path: impl AsRef<Path>) -> String {
    std::fs::read_to_string(path.as_ref()).unwrap_or_else(|e| panic!("{}: {e}", path.as_ref().display()))
}

/// `metrics.csv` without its two wall-clock columns.
fn deterministic_metrics(dir: &Path) -> Vec<String> {
    read(dir.join("metrics.csv"))
        .lines()
        .map(|l| {
            let cells: Vec<&str> = l.split(',').collect();
            cells[..cells.len() - 2].join(",")
        })
        .collect()
}

fn run_library(cfg: TrainConfig, dir: &Path) -> Trainer {
    let mut t = Trainer::new(cfg, dir).unwrap();
    t.progress_bar = false;
    t.run().unwrap();
    t
}

/// Every file of the run, by relative path, but the lock file.
fn snapshot(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = vec![];
    for d in [dir.to_path_buf(), dir.join("checkpoints")] {
        for e in std::fs::read_dir(&d).unwrap() {
            let e = e.unwrap();
            if e.file_type().unwrap().is_file() && e.file_name() != ".lock" {
                out.push((e.path().strip_prefix(dir).unwrap().display().to_string(), std::fs::read(e.path()).unwrap()));
            }
        }
    }
    out.sort();
    out
}

fn temp_files(dir: &Path) -> Vec<PathBuf> {
    [dir.to_path_buf(), dir.join("checkpoints"), dir.join("tb/seed_0")]
        .iter()
        .filter_map(|d| std::fs::read_dir(d).ok())
        .flatten()
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().unwrap().to_string_lossy().contains(".tmp"))
        .collect()
}

fn signal(child: &Child, name: &str) {
    assert!(Command::new("kill").args([&format!("-{name}"), &child.id().to_string()]).status().unwrap().success());
}

fn wait_for(what: &str, timeout_s: u64, mut done: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !done() {
        assert!(t0.elapsed().as_secs() < timeout_s, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Training rows (with a critic loss) in `dir`'s metrics.csv.
fn training_rows(dir: &Path) -> usize {
    std::fs::read_to_string(dir.join("metrics.csv"))
        .unwrap_or_default()
        .lines()
        .filter(|l| l.split(',').nth(4).is_some_and(|c| !c.is_empty()))
        .count()
}

// ---- item 4: a run stopped before its first checkpoint

#[test]
fn a_run_without_a_checkpoint_resumes_from_step_0_with_its_config() {
    let root = tempfile::tempdir().unwrap();
    let (full, stuck) = (root.path().join("full"), root.path().join("stuck"));
    run_library(small(500), &full);
    // What kill -9, OOM or a failed compile leaves: config.toml and empty logs, no checkpoint.
    drop(Trainer::new(small(500), &stuck).unwrap());
    assert!(!stuck.join("checkpoints/latest.safetensors").exists());
    let o = output(resume_cmd(&stuck, &[]));
    ok(&o);
    assert!(stderr(&o).contains("no checkpoint yet") && stderr(&o).contains("step 0"), "{}", stderr(&o));
    assert_eq!(summary(&stuck)["steps"], 500);
    assert_eq!(deterministic_metrics(&stuck), deterministic_metrics(&full));
    assert_eq!(read(stuck.join("evaluations.csv")), read(full.join("evaluations.csv")));
    // A fresh start into it is still refused, and points to --resume.
    refused(&output(train_cmd(&stuck, 500, &[])), &["already holds a run", "--resume"]);
}

// ---- item 5: SIGINT, SIGTERM, SIGUSR1 and SIGHUP

/// Starts a long training in `dir`, sends `sig` once `ready` holds, and returns its output.
fn stop_with(dir: &Path, sig: &str, ready: impl Fn(&Path) -> bool) -> Output {
    let child = train_cmd(dir, 1_000_000, &[]).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    wait_for("the trainer to get ready", 120, || ready(dir));
    signal(&child, sig);
    child.wait_with_output().unwrap()
}

fn assert_interrupted(dir: &Path, o: &Output, sig: &str) -> u64 {
    assert_eq!(o.status.code(), Some(75), "{sig}: exit {:?}\n{}", o.status, stderr(o));
    assert!(stderr(o).contains(&format!("interrupted by {sig}")) && stderr(o).contains("--resume"), "{}", stderr(o));
    let s = summary(dir);
    assert_eq!(s["interrupted"], true, "{s}");
    assert_eq!(s["signal"], sig, "{s}");
    let last: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&o.stdout).lines().last().unwrap()).unwrap();
    assert_eq!(last, s, "the last stdout line is the summary");
    s["steps"].as_u64().unwrap()
}

#[test]
fn sigterm_sigusr1_and_sighup_checkpoint_write_the_summary_and_exit_75() {
    let root = tempfile::tempdir().unwrap();
    for sig in ["TERM", "USR1", "HUP"] {
        let dir = root.path().join(sig);
        let o = stop_with(&dir, sig, |d| training_rows(d) >= 2);
        let stopped = assert_interrupted(&dir, &o, &format!("SIG{sig}"));
        assert!(stopped > 200, "{sig}: stopped at {stopped}");
        let ck = Checkpoint::load(&dir.join("checkpoints/latest.safetensors")).unwrap();
        assert_eq!(ck.step().unwrap(), stopped);
        assert!(temp_files(&dir).is_empty());
    }
    // And the run goes on from there.
    let dir = root.path().join("TERM");
    let stopped = summary(&dir)["steps"].as_u64().unwrap();
    ok(&output(resume_cmd(&dir, &["--steps", &(stopped + 100).to_string()])));
    assert_eq!(summary(&dir)["steps"].as_u64().unwrap(), stopped + 100);
    assert_eq!(summary(&dir)["interrupted"], false);
}

/// A run started with SIGHUP ignored (`nohup`) keeps ignoring it: it trains on after one, and
/// stops on the SIGTERM after.
#[test]
fn a_run_started_under_nohup_trains_on_through_a_sighup() {
    use std::os::unix::process::CommandExt;
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("run");
    let mut cmd = train_cmd(&dir, 1_000_000, &[]);
    // SAFETY: only signal(2), async-signal-safe, between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            libc::signal(libc::SIGHUP, libc::SIG_IGN);
            Ok(())
        });
    }
    let child = cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    wait_for("the trainer to get ready", 120, || training_rows(&dir) >= 2);
    signal(&child, "HUP");
    let rows = training_rows(&dir);
    wait_for("the trainer to log after the SIGHUP", 120, || training_rows(&dir) > rows);
    signal(&child, "TERM");
    let o = child.wait_with_output().unwrap();
    assert_interrupted(&dir, &o, "SIGTERM");
}

#[test]
fn ctrl_c_during_start_up_stops_before_the_first_step_and_the_run_resumes() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("run");
    // config.toml is written before anything compiles.
    let o = stop_with(&dir, "INT", |d| d.join("config.toml").exists());
    let stopped = assert_interrupted(&dir, &o, "SIGINT");
    assert!(stopped < 1000, "stopped at {stopped}");
    let o = output(resume_cmd(&dir, &["--steps", "300"]));
    ok(&o);
    assert_eq!(summary(&dir)["steps"], 300);
}

// ---- item 6: one trainer per run directory

#[test]
fn a_locked_run_directory_is_refused_for_train_and_resume() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("run");
    std::fs::create_dir_all(&dir).unwrap();
    // The documented contract: an flock on RUN_DIR/.lock.
    let held = std::fs::File::create(dir.join(".lock")).unwrap();
    held.try_lock().unwrap();
    refused(&output(train_cmd(&dir, 300, &[])), &["in use", ".lock"]);
    assert!(!dir.join("config.toml").exists(), "a refused start wrote into the directory");
    drop(held);

    // A trainer alive in this process holds the lock: resume and a second start are refused.
    let t = Trainer::new(small(300), &dir).unwrap();
    refused(&output(resume_cmd(&dir, &[])), &["in use", &format!("process {}", std::process::id())]);
    let err = Trainer::resume(&dir, None).err().unwrap().to_string();
    assert!(err.contains("in use"), "{err}");
    // Removing (or replacing) the lock file does not sidestep the lock: the directory itself is
    // locked too, and `sweep status` still sees the trainer.
    std::fs::remove_file(dir.join(".lock")).unwrap();
    refused(&output(resume_cmd(&dir, &[])), &["in use"]);
    assert!(moderate::train::rundir::is_locked(&dir).unwrap());
    drop(t);
    // Released with the trainer (and by the kernel, however the process ends).
    ok(&output(resume_cmd(&dir, &[])));
    assert_eq!(summary(&dir)["steps"], 300);
}

#[test]
fn two_trainers_started_at_once_on_one_directory_one_is_refused() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("run");
    let spawn = || train_cmd(&dir, 300, &[]).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let (a, b) = (spawn(), spawn());
    let (a, b) = (a.wait_with_output().unwrap(), b.wait_with_output().unwrap());
    let (won, lost) = if a.status.success() { (a, b) } else { (b, a) };
    ok(&won);
    let err = stderr(&lost);
    assert!(!lost.status.success(), "both trainers ran in one directory");
    assert!(err.contains("in use") || err.contains("already holds a run"), "{err}");
}

// ---- item 7: the whole config of a checkpoint must be the run's

#[test]
fn a_checkpoint_whose_config_differs_from_config_toml_is_refused_with_the_fields() {
    let root = tempfile::tempdir().unwrap();
    let (run, other) = (root.path().join("run"), root.path().join("other"));
    run_library(small(300), &run);
    let mut foreign = small(300);
    foreign.actor_hidden = vec![16, 16];
    foreign.critic_hidden = vec![16];
    run_library(foreign, &other);
    let own = std::fs::read(run.join("checkpoints/latest.safetensors")).unwrap();
    std::fs::copy(other.join("checkpoints/latest.safetensors"), run.join("checkpoints/latest.safetensors")).unwrap();
    let o = output(resume_cmd(&run, &["--steps", "400"]));
    refused(&o, &["actor_hidden", "[16,16]", "[32,32]", "critic_hidden", "config.toml"]);
    assert!(!stderr(&o).contains("gamma"), "{}", stderr(&o));

    // A hand-edited config.toml that disagrees with the run's own checkpoint.
    std::fs::write(run.join("checkpoints/latest.safetensors"), own).unwrap();
    let toml = read(run.join("config.toml"));
    std::fs::write(run.join("config.toml"), toml.replace("gamma = 0.99", "gamma = 0.9")).unwrap();
    refused(&output(resume_cmd(&run, &["--steps", "400"])), &["gamma", "0.99", "0.9"]);
    std::fs::write(run.join("config.toml"), &toml).unwrap();
    ok(&output(resume_cmd(&run, &["--steps", "400"])));
}

// ---- item 9: finished runs, --steps, evaluation seeds

#[test]
fn a_finished_run_resumed_changes_nothing_and_an_extension_is_recorded() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("run");
    let mut cfg = small(400);
    cfg.eval_every = 200;
    run_library(cfg, &dir);
    let before = snapshot(&dir);
    let o = output(resume_cmd(&dir, &[]));
    ok(&o);
    assert!(stderr(&o).contains("nothing to do"), "{}", stderr(&o));
    let last: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&o.stdout).lines().last().unwrap()).unwrap();
    assert_eq!(last["steps"], 400);
    assert_eq!(last["final_eval"], summary(&dir)["final_eval"]);
    ok(&output(resume_cmd(&dir, &["--steps", "400"])));
    assert!(snapshot(&dir) == before, "resuming a finished run changed its files");

    refused(&output(resume_cmd(&dir, &["--steps", "300"])), &["--steps 300", "400"]);
    assert!(snapshot(&dir) == before);

    // Killed between the final checkpoint and summary.json: the summary is rebuilt.
    std::fs::remove_file(dir.join("summary.json")).unwrap();
    ok(&output(resume_cmd(&dir, &[])));
    let rebuilt = summary(&dir);
    assert_eq!((rebuilt["steps"].clone(), rebuilt["final_eval"].clone()), (400.into(), last["final_eval"].clone()));

    ok(&output(resume_cmd(&dir, &["--steps", "600"])));
    assert!(read(dir.join("config.toml")).contains("steps = 600"), "{}", read(dir.join("config.toml")));
    assert_eq!(summary(&dir)["steps"], 600);
    let evals: Vec<String> =
        read(dir.join("evaluations.csv")).lines().skip(1).map(|l| l.split(',').next().unwrap().to_string()).collect();
    assert_eq!(evals, ["200", "400", "600"], "one evaluation per step");
}

#[test]
fn evaluation_seeds_depend_on_the_step_not_on_earlier_evaluations() {
    let root = tempfile::tempdir().unwrap();
    let (often, once) = (root.path().join("often"), root.path().join("once"));
    let mut cfg = small(400);
    cfg.eval_every = 100;
    run_library(cfg.clone(), &often);
    cfg.eval_every = 0;
    run_library(cfg, &once);
    let last = |d: &Path| read(d.join("evaluations.csv")).lines().last().unwrap().to_string();
    assert!(last(&once).starts_with("400,"));
    assert_eq!(last(&often), last(&once), "the final evaluation depends on how many ran before it");
}

// ---- item 11: temporary files of a killed writer

#[test]
fn stale_temporary_files_are_removed_at_start() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("run");
    let mut t = Trainer::new(small(400), &dir).unwrap();
    t.progress_bar = false;
    t.run_until(300).unwrap();
    drop(t);
    let ck = dir.join("checkpoints/latest.safetensors");
    std::fs::write(dir.join("checkpoints/.latest.safetensors.tmp4242"), b"").unwrap();
    std::fs::copy(&ck, dir.join("checkpoints/.latest.safetensors.tmp4343")).unwrap();
    std::fs::write(dir.join(".summary.json.tmp4444"), b"{").unwrap();
    std::fs::write(dir.join("notes.txt.tmp"), b"not ours").unwrap();
    let o = output(resume_cmd(&dir, &[]));
    ok(&o);
    assert!(stderr(&o).contains(".latest.safetensors.tmp4343"), "{}", stderr(&o));
    let left: Vec<String> =
        temp_files(&dir).iter().map(|p| p.file_name().unwrap().to_string_lossy().into_owned()).collect();
    assert_eq!(left, ["notes.txt.tmp"]);
}

// ---- item 13: a directory that is not a run; learning_starts beyond steps

#[test]
fn a_foreign_directory_with_a_metrics_csv_is_not_overwritten() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("results");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("metrics.csv"), "someone else's data\n").unwrap();
    refused(&output(train_cmd(&dir, 300, &[])), &["metrics.csv", "config.toml", "--out"]);
    assert_eq!(read(dir.join("metrics.csv")), "someone else's data\n");
    let left: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(left.len(), 1, "{left:?}");
}

#[test]
fn learning_starts_at_or_above_steps_warns() {
    let root = tempfile::tempdir().unwrap();
    let o = output(train_cmd(&root.path().join("run"), 300, &[("--learning-starts", "300")]));
    ok(&o);
    assert!(
        stderr(&o).contains("warning: learning_starts = 300") && stderr(&o).contains("no gradient updates"),
        "{}",
        stderr(&o)
    );
    assert_eq!(summary(&root.path().join("run"))["updates"], 0);
}

// ---- all of it at once: SIGKILL at random moments

/// SplitMix64: a seeded stream for the kill schedule.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: u64) -> u64 {
        self.next() % n.max(1)
    }
}

/// Kills a training process with SIGKILL at seeded random moments (during start-up and compile,
/// between and during checkpoint writes, logs and evaluations), resumes it until it finishes,
/// and checks that its logs and final checkpoint equal an uninterrupted run's and that no
/// temporary file remains. Three kinds of kill: at a random delay after the start, at a random
/// delay after compilation ended (the trainer's "compiled" line), and as soon as a checkpoint's
/// temporary file appears. Should a run finish before 20 kills, another run takes the rest.
#[test]
fn sigkill_at_random_moments_loses_and_leaves_nothing() {
    const KILLS: usize = 20;
    const STEPS: u64 = 5000;
    let t0 = Instant::now();
    let root = tempfile::tempdir().unwrap();
    let flags = [("--checkpoint-every", "50"), ("--eval-every", "1000"), ("--buffer-size", "4000")];
    let launch = |dir: &Path, log: &Path| -> Child {
        let mut c = if dir.join("config.toml").exists() {
            let mut c = moderate();
            c.args(["train", "--resume"]).arg(dir);
            c
        } else {
            loud_train_cmd(dir, STEPS, &flags)
        };
        c.stdout(Stdio::null()).stderr(std::fs::File::create(log).unwrap()).spawn().unwrap()
    };
    let reference = root.path().join("reference");
    let o = output(train_cmd(&reference, STEPS, &flags));
    ok(&o);
    let startup_s = summary(&reference)["compile_s"].as_f64().unwrap() + 0.3;

    let mut rng = Rng(0x5eed_0008);
    let (mut kills, mut launches, mut cleaned, mut fresh_from_0) = (0, 0, 0, 0);
    let mut dirs = vec![];
    while kills < KILLS {
        let dir = root.path().join(format!("killed{}", dirs.len()));
        dirs.push(dir.clone());
        loop {
            let log = root.path().join(format!("launch{launches}.txt"));
            launches += 1;
            let mut child = launch(&dir, &log);
            if kills < KILLS {
                let kind = rng.below(20);
                if kind < 9 {
                    std::thread::sleep(Duration::from_micros(rng.below((1.2e6 * startup_s) as u64)));
                } else {
                    wait_for("compilation", 120, || {
                        child.try_wait().unwrap().is_some() || read(&log).contains("compiled in")
                    });
                    if kind < 12 {
                        // While a checkpoint is being written: its temporary file exists.
                        let t = Instant::now();
                        while t.elapsed() < Duration::from_secs(2) && temp_files(&dir).is_empty() {}
                    } else {
                        std::thread::sleep(Duration::from_micros(rng.below(300_000)));
                    }
                }
                if child.try_wait().unwrap().is_none() {
                    child.kill().unwrap();
                    child.wait().unwrap();
                    kills += 1;
                    let err = read(&log);
                    cleaned += err.contains("removed ") as usize;
                    fresh_from_0 += err.contains("no checkpoint yet") as usize;
                    continue;
                }
            }
            let status = child.wait().unwrap();
            let err = read(&log);
            cleaned += err.contains("removed ") as usize;
            fresh_from_0 += err.contains("no checkpoint yet") as usize;
            assert!(status.success(), "launch {launches}: {status:?}\n{err}");
            let s = summary(&dir);
            if s["steps"] == STEPS && s["interrupted"] == false {
                break;
            }
        }
    }
    for dir in &dirs {
        assert_eq!(deterministic_metrics(dir), deterministic_metrics(&reference), "{}: metrics differ", dir.display());
        assert_eq!(read(dir.join("evaluations.csv")), read(reference.join("evaluations.csv")), "{}", dir.display());
        let (a, b) = (
            Checkpoint::load(&dir.join("checkpoints/latest.safetensors")).unwrap(),
            Checkpoint::load(&reference.join("checkpoints/latest.safetensors")).unwrap(),
        );
        let state = |c: &Checkpoint| -> Vec<(String, Vec<u8>)> {
            c.tensors
                .iter()
                .filter(|(n, _)| n.starts_with("state."))
                .map(|(n, t)| (n.clone(), t.bytes().unwrap().to_vec()))
                .collect()
        };
        assert!(state(&a) == state(&b), "{}: final parameters differ", dir.display());
        assert_eq!(
            std::fs::read(dir.join("checkpoints/latest.safetensors")).unwrap(),
            std::fs::read(reference.join("checkpoints/latest.safetensors")).unwrap(),
            "{}: checkpoint bytes",
            dir.display()
        );
        let (sa, sb) = (summary(dir), summary(&reference));
        for k in ["steps", "updates", "final_eval"] {
            assert_eq!(sa[k], sb[k], "{}: summary {k}", dir.display());
        }
        assert!(temp_files(dir).is_empty(), "{}: {:?}", dir.display(), temp_files(dir));
        // The event files: every record intact, the CSVs' cells, the reference's steps.
        let tb = tb_reader::read_tb(dir, &[0]);
        assert_eq!(tb, tb_reader::read_csvs(dir), "{}: event files against the CSVs", dir.display());
        assert_eq!(
            tb_reader::deterministic(&tb),
            tb_reader::deterministic(&tb_reader::read_tb(&reference, &[0])),
            "{}: event files",
            dir.display()
        );
    }
    eprintln!(
        "{kills} kills over {launches} launches in {} run(s): {cleaned} launches removed stale temporary files, {fresh_from_0} restarted a run without a checkpoint; {:.1} s",
        dirs.len(),
        t0.elapsed().as_secs_f64()
    );
}
