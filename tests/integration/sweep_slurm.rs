//! `moderate sweep slurm` on a REAL one-node Slurm cluster (`tests/integration/slurm/mod.rs` starts it from
//! Debian's packages and stops it by PID): the job arrays it writes and submits run the plan's
//! rows, and a task preempted mid-run (`scontrol requeue`) or warned of its time limit (USR1 to
//! the batch shell, as `--signal=B:USR1@margin` sends it) checkpoints, requeues, resumes and
//! ends with the same parameters and metrics as the run trained uninterrupted.
//!
//! Needs root, and apt-get when the packages are missing (see the harness); without them these
//! scenarios fail loudly unless `MODERATE_SKIP_SLURM=1` is set. They run in turn with the
//! harness's own, in `a_slurm_cluster_runs_every_scenario_in_turn` (`main.rs`).

use crate::slurm;
use crate::sweep_common;

use std::path::Path;
use std::process::Output;
use std::time::{Duration, Instant};
use sweep_common::{last_logged_step, moderate, ok, outcome, run_dirs, text};

/// [`sweep_common::plan`], which must succeed.
fn plan(out: &Path, algos: &str, steps: u64) {
    ok(&sweep_common::plan(out, algos, steps));
}

/// `moderate sweep slurm PLAN --submit` with small requests, through the cluster's env; the
/// job id of its one array (one task: Pendulum-v1).
fn submit(cluster: &slurm::Cluster, plan: &Path) -> u64 {
    let mut c = cluster.command(env!("CARGO_BIN_EXE_moderate"));
    c.args(["sweep", "slurm"]).arg(plan).args([
        "--time",
        "00:10:00",
        "--mem",
        // Two tasks side by side must fit the node's RealMemory (90% of what is free when the
        // cluster starts): 2G each did not on a small or busy machine. Nothing enforces it here.
        "256M",
        "--cpus-per-task",
        "1",
        "--signal-margin",
        "60",
        "--submit",
    ]);
    let o = c.output().unwrap();
    ok(&o);
    let ids: Vec<u64> = text(&o).lines().filter_map(|l| l.rsplit_once(" as job ")?.1.trim().parse().ok()).collect();
    assert_eq!(ids.len(), 1, "{}", text(&o));
    let script = std::fs::read_to_string(plan.join("slurm/Pendulum-v1.sbatch")).unwrap();
    for line in ["#SBATCH --requeue", "#SBATCH --open-mode=append", "#SBATCH --signal=B:USR1@60", "#SBATCH --array=0-1"]
    {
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

pub(crate) fn a_two_task_array_of_pendulum_runs_completes_and_status_says_done() {
    let Some(cluster) = slurm::Cluster::start_or_skip() else { return };
    let root = tempfile::tempdir().unwrap();
    let plan_dir = root.path().join("plan");
    plan(&plan_dir, "ddpg,td3", 600);
    let job = submit(&cluster, &plan_dir);
    let states = cluster.wait_done(job, Duration::from_secs(300)).unwrap();
    assert!(
        states.len() == 2 && states.iter().all(|(_, s)| s == "COMPLETED"),
        "{states:?}\n{}\n{}",
        task_logs(&plan_dir),
        cluster.log_tail()
    );
    let o = status(&cluster, &plan_dir);
    ok(&o);
    assert!(text(&o).contains("2 runs: 2 done"), "{}", text(&o));
    for dir in run_dirs(&plan_dir) {
        assert_eq!(last_logged_step(&dir), 600, "{}", dir.display());
    }
}

pub(crate) fn preempted_and_time_warned_tasks_requeue_resume_and_match_the_uninterrupted_runs() {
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
            if stopped[i].is_none()
                && dir.join("checkpoints/latest.safetensors").exists()
                && last_logged_step(dir) >= 1100
            {
                match i {
                    0 => cluster.requeue(&format!("{job}_0")).unwrap(),
                    _ => cluster.signal(&format!("{job}_1"), "USR1", true).unwrap(),
                }
                stopped[i] = Some(last_logged_step(dir));
            }
        }
        assert!(
            t0.elapsed() < Duration::from_secs(240),
            "the runs did not get past step 1100: {:?}\n{}\n{}",
            cluster.job_states(job),
            task_logs(&plan_dir),
            cluster.log_tail()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let states = cluster.wait_done(job, Duration::from_secs(400)).unwrap();
    let logs = task_logs(&plan_dir);
    assert!(states.iter().all(|(_, s)| s == "COMPLETED"), "{states:?}\n{logs}\n{}", cluster.log_tail());
    for task in 0..2 {
        let info = cluster.job_info(&format!("{job}_{task}")).unwrap();
        // Once each: a task's requeue must not requeue the array's other tasks.
        assert_eq!(info[0].get("Restarts"), "1", "task {task}: {:?}\n{logs}", info[0].fields);
        assert!(
            logs.contains(&format!("task {job}_{task} (row {task}, restart 1)")),
            "task {task}: no second start in the logs:\n{logs}"
        );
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
