//! `moderate sweep slurm` on a REAL one-node Slurm cluster (`tests/slurm/mod.rs` starts it from
//! Debian's packages and stops it by PID): the job arrays it writes and submits run the plan's
//! rows, and a task preempted mid-run (`scontrol requeue`) or warned of its time limit (USR1 to
//! the batch shell, as `--signal=B:USR1@margin` sends it) checkpoints, requeues, resumes and
//! ends with the same parameters and metrics as the run trained uninterrupted.
//!
//! Needs root and apt-get (see the harness); without them these tests fail loudly unless
//! `MODERATE_SKIP_SLURM=1` is set.

mod slurm;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn moderate() -> Command {
    Command::new(env!("CARGO_BIN_EXE_moderate"))
}

const SMALL: [&str; 9] = ["learning_starts=200", "batch_size=32", "buffer_size=3000", "actor_hidden=32,32", "critic_hidden=32,32", "eval_every=500", "eval_episodes=1", "log_every=100", "checkpoint_every=500"];

/// A table1 plan of `algos` on Pendulum-v1, seeds 0 and 1, `steps` steps, the small config.
fn plan(out: &Path, algos: &str, steps: u64) {
    let mut c = moderate();
    c.args(["sweep", "plan", "table1", "--envs", "Pendulum-v1", "--algos", algos, "--seeds", "0,1", "--steps", &steps.to_string()]);
    for s in SMALL {
        c.args(["--set", s]);
    }
    ok(&c.arg("--out").arg(out).output().unwrap());
}

fn ok(o: &Output) {
    assert!(o.status.success(), "exit {:?}:\n{}{}", o.status, String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

fn run_dirs(plan: &Path) -> Vec<PathBuf> {
    let manifest: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(plan.join("plan.json")).unwrap()).unwrap();
    manifest["runs"].as_array().unwrap().iter().map(|r| plan.join("runs").join(r["name"].as_str().unwrap())).collect()
}

fn last_logged_step(dir: &Path) -> u64 {
    std::fs::read_to_string(dir.join("metrics.csv")).unwrap_or_default().lines().rev().find_map(|l| l.split(',').next()?.parse().ok()).unwrap_or(0)
}

/// The final checkpoint's bytes, the evaluations, and the metrics without wall-clock columns.
fn outcome(dir: &Path) -> (Vec<u8>, String, Vec<String>) {
    let metrics = std::fs::read_to_string(dir.join("metrics.csv")).unwrap().lines().map(|l| l.rsplitn(3, ',').nth(2).unwrap().to_string()).collect();
    (std::fs::read(dir.join("checkpoints/latest.safetensors")).unwrap(), std::fs::read_to_string(dir.join("evaluations.csv")).unwrap(), metrics)
}

/// `moderate sweep slurm PLAN --submit` with small requests, through the cluster's env; the
/// job id of its one array (one task: Pendulum-v1).
fn submit(cluster: &slurm::Cluster, plan: &Path) -> u64 {
    let mut c = cluster.command(env!("CARGO_BIN_EXE_moderate"));
    c.args(["sweep", "slurm"]).arg(plan).args(["--time", "00:10:00", "--mem", "2G", "--cpus-per-task", "1", "--signal-margin", "60", "--submit"]);
    let o = c.output().unwrap();
    ok(&o);
    let ids: Vec<u64> = text(&o).lines().filter_map(|l| l.rsplit_once(" as job ")?.1.trim().parse().ok()).collect();
    assert_eq!(ids.len(), 1, "{}", text(&o));
    let script = std::fs::read_to_string(plan.join("slurm/Pendulum-v1.sbatch")).unwrap();
    for line in ["#SBATCH --requeue", "#SBATCH --open-mode=append", "#SBATCH --signal=B:USR1@60", "#SBATCH --array=0-1"] {
        assert!(script.contains(line), "{line} missing from the script:\n{script}");
    }
    ids[0]
}

fn status(cluster: &slurm::Cluster, plan: &Path) -> Output {
    cluster.command(env!("CARGO_BIN_EXE_moderate")).args(["sweep", "status"]).arg(plan).output().unwrap()
}

/// The logs of the plan's array tasks, concatenated.
fn task_logs(plan: &Path) -> String {
    let mut out = String::new();
    for e in std::fs::read_dir(plan.join("slurm/logs")).unwrap() {
        out.push_str(&std::fs::read_to_string(e.unwrap().path()).unwrap());
    }
    out
}

#[test]
fn a_two_task_array_of_pendulum_runs_completes_and_status_says_done() {
    let Some(cluster) = slurm::Cluster::start_or_skip() else { return };
    let root = tempfile::tempdir().unwrap();
    let plan_dir = root.path().join("plan");
    plan(&plan_dir, "ddpg,td3", 600);
    let job = submit(&cluster, &plan_dir);
    let states = cluster.wait_done(job, Duration::from_secs(300)).unwrap();
    assert!(states.len() == 2 && states.iter().all(|(_, s)| s == "COMPLETED"), "{states:?}\n{}\n{}", task_logs(&plan_dir), cluster.log_tail());
    let o = status(&cluster, &plan_dir);
    ok(&o);
    assert!(text(&o).contains("2 runs: 2 done"), "{}", text(&o));
    for dir in run_dirs(&plan_dir) {
        assert_eq!(last_logged_step(&dir), 600, "{}", dir.display());
    }
}

#[test]
fn preempted_and_time_warned_tasks_requeue_resume_and_match_the_uninterrupted_runs() {
    let Some(cluster) = slurm::Cluster::start_or_skip() else { return };
    let root = tempfile::tempdir().unwrap();
    let steps = 4000;
    // The same two runs trained here without interruption.
    let twin = root.path().join("twin");
    plan(&twin, "ddpg,td3", steps);
    ok(&moderate().args(["sweep", "run", "--quiet"]).arg(&twin).output().unwrap());
    let reference: Vec<_> = run_dirs(&twin).iter().map(|d| outcome(d)).collect();

    let plan_dir = root.path().join("plan");
    plan(&plan_dir, "ddpg,td3", steps);
    let dirs = run_dirs(&plan_dir);
    let job = submit(&cluster, &plan_dir);
    // Row 0 is preempted (requeued from outside: Slurm sends SIGTERM); row 1 gets the time-limit
    // warning, USR1 to the batch shell, and requeues itself. Each as soon as its run has a
    // checkpoint and is past step 1100.
    let t0 = Instant::now();
    let mut stopped: Vec<Option<u64>> = vec![None, None];
    while stopped.iter().any(Option::is_none) {
        for (i, dir) in dirs.iter().enumerate() {
            if stopped[i].is_none() && dir.join("checkpoints/latest.safetensors").exists() && last_logged_step(dir) >= 1100 {
                match i {
                    0 => cluster.requeue(&format!("{job}_0")).unwrap(),
                    _ => cluster.signal(&format!("{job}_1"), "USR1", true).unwrap(),
                }
                stopped[i] = Some(last_logged_step(dir));
            }
        }
        assert!(t0.elapsed() < Duration::from_secs(240), "the runs did not get past step 1100: {:?}\n{}\n{}", cluster.job_states(job), task_logs(&plan_dir), cluster.log_tail());
        std::thread::sleep(Duration::from_millis(20));
    }
    let states = cluster.wait_done(job, Duration::from_secs(400)).unwrap();
    let logs = task_logs(&plan_dir);
    assert!(states.iter().all(|(_, s)| s == "COMPLETED"), "{states:?}\n{logs}\n{}", cluster.log_tail());
    for task in 0..2 {
        let info = cluster.job_info(&format!("{job}_{task}")).unwrap();
        // Once each: a task's requeue must not requeue the array's other tasks.
        assert_eq!(info[0].get("Restarts"), "1", "task {task}: {:?}\n{logs}", info[0].fields);
        assert!(logs.contains(&format!("task {job}_{task} (row {task}, restart 1)")), "task {task}: no second start in the logs:\n{logs}");
        assert!(logs.contains(&format!("[{task}/2]")) && logs.contains("resuming at step"), "{logs}");
    }
    assert!(logs.contains("stopped with its checkpoint saved; requeueing it"), "{logs}");
    // The warned task requeued itself (the preempted one was requeued by Slurm already).
    assert!(!logs.contains(&format!("task {job}_1: not requeued")), "{logs}");
    for (i, dir) in dirs.iter().enumerate() {
        assert!(stopped[i].unwrap() < steps - 500, "row {i} was nearly finished when it was stopped");
        assert!(outcome(dir) == reference[i], "row {i}: the requeued run differs from the uninterrupted one\n{logs}");
    }
    let o = status(&cluster, &plan_dir);
    ok(&o);
    assert!(text(&o).contains("2 runs: 2 done"), "{}", text(&o));
    eprintln!("stopped at steps {stopped:?}; the tasks' logs:\n{logs}");
}
