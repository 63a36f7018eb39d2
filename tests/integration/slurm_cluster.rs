//! Smoke tests of the Slurm harness (`tests/integration/slurm/mod.rs`) against a real one-node cluster: a
//! job array, a requeue from outside, the self-requeues that `moderate sweep`'s batch script
//! relies on (after a USR1 trap, and on exit status 75 in an array task), signals at a time
//! limit, and the guard itself (one cluster at a time, stopped also when a test panics).
//!
//! Each scenario checks that Slurm behaves as the sweep assumes, so a change of Slurm version or
//! of the harness's configuration shows up here first. Needs root (see the harness's docs);
//! `MODERATE_SKIP_SLURM=1` skips them. The scenarios, these and `sweep_slurm.rs`'s, run in turn
//! in one test (`a_slurm_cluster_runs_every_scenario_in_turn` in `main.rs`; [`slurm::in_turn`]
//! says why), each reported by name.
use crate::slurm;

use std::fs;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use slurm::Cluster;

/// Set while a test of this binary holds a live cluster: two at once means the mutex failed.
static LIVE: AtomicBool = AtomicBool::new(false);

/// A cluster plus the check that no other test of this binary holds one at the same time.
struct Live(Cluster);

impl Live {
    fn start_or_skip() -> Option<Live> {
        let cluster = Cluster::start_or_skip()?;
        assert!(!LIVE.swap(true, Ordering::SeqCst), "two Slurm clusters live at once in one test binary");
        Some(Live(cluster))
    }
}

impl Drop for Live {
    fn drop(&mut self) {
        LIVE.store(false, Ordering::SeqCst);
    }
}

impl std::ops::Deref for Live {
    type Target = Cluster;
    fn deref(&self) -> &Cluster {
        &self.0
    }
}

fn write_script(path: &Path, body: &str) {
    fs::write(path, format!("#!/bin/bash\n{body}")).unwrap();
}

fn read(path: &Path) -> String {
    fs::read_to_string(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()))
}

/// Lines of a job's output that start with `prefix`.
fn lines_with<'a>(text: &'a str, prefix: &str) -> Vec<&'a str> {
    text.lines().filter(|l| l.starts_with(prefix)).collect()
}

/// The number after `key=` in a line such as `run restart=1 at=1797417531.54`.
fn field(line: &str, key: &str) -> String {
    let prefix = format!("{key}=");
    line.split_whitespace()
        .find_map(|t| t.strip_prefix(prefix.as_str()))
        .unwrap_or_else(|| panic!("no {key}= in {line:?}"))
        .to_string()
}

fn secs(line: &str, key: &str) -> f64 {
    field(line, key).parse().unwrap_or_else(|_| panic!("{key}= is not a time in {line:?}"))
}

/// Records each distinct (states, Reason) the job passes through while `wait_until` polls.
struct Timeline {
    seen: Vec<(f64, String, String)>,
    t0: Instant,
}

impl Timeline {
    fn new() -> Timeline {
        Timeline { seen: Vec::new(), t0: Instant::now() }
    }

    fn note(&mut self, cluster: &Cluster, id: &str, states: &[(String, String)]) {
        let reasons: Vec<String> =
            cluster.job_info(id).map(|r| r.iter().map(|j| j.get("Reason").to_string()).collect()).unwrap_or_default();
        let (st, re) = (format!("{states:?}"), reasons.join(","));
        if self.seen.last().map(|(_, s, r)| (s, r)) != Some((&st, &re)) {
            self.seen.push((self.t0.elapsed().as_secs_f64(), st, re));
        }
    }

    fn print(&self, what: &str) {
        eprintln!("{what}:");
        for (t, s, r) in &self.seen {
            eprintln!("  {t:6.1} s  {s}  Reason={r}");
        }
    }

    fn saw_reason(&self, reason: &str) -> bool {
        self.seen.iter().any(|(_, _, r)| r.split(',').any(|x| x == reason))
    }
}

pub(crate) fn array_of_two_tasks_completes() {
    let Some(cluster) = Live::start_or_skip() else { return };
    let out = cluster.dir().join("out");
    fs::create_dir_all(&out).unwrap();
    let t0 = Instant::now();
    let wrap = format!("echo task $SLURM_ARRAY_TASK_ID > {}/$SLURM_ARRAY_TASK_ID.txt", out.display());
    let id = cluster.sbatch_wrap(&wrap, &["--array=0-1", "--mem=50M", "-o", "/dev/null"]).unwrap();
    let states = cluster.wait_done(id, Duration::from_secs(60)).unwrap();
    eprintln!("array {id} done in {:.1} s: {states:?}", t0.elapsed().as_secs_f64());
    let want: Vec<(String, String)> = (0..2).map(|t| (format!("{id}_{t}"), "COMPLETED".to_string())).collect();
    assert_eq!(states, want, "{}", cluster.log_tail());
    for t in 0..2 {
        assert_eq!(read(&out.join(format!("{t}.txt"))), format!("task {t}\n"));
    }
}

/// `scontrol requeue` of a running job: it is killed, waits PENDING (Reason=BeginTime) for
/// cred_expire + 1 s, runs again with SLURM_RESTART_COUNT=1, and appends to the same output.
pub(crate) fn requeue_from_outside_runs_the_job_again() {
    let Some(cluster) = Live::start_or_skip() else { return };
    let script = cluster.dir().join("work/requeue.sh");
    write_script(
        &script,
        "echo \"run restart=${SLURM_RESTART_COUNT:-unset} at=$(date +%s.%N)\"\n\
         if [ \"${SLURM_RESTART_COUNT:-0}\" = 0 ]; then sleep 30; fi\n",
    );
    let out = cluster.dir().join("work/requeue.out");
    let output = format!("--output={}", out.display());
    let id = cluster.sbatch(&script, &["--requeue", "--open-mode=append", "--mem=50M", &output]).unwrap();
    let mut timeline = Timeline::new();
    let running = |s: &[(String, String)]| s.iter().any(|(_, st)| st == "RUNNING");
    cluster.wait_until(id, Duration::from_secs(30), running).unwrap();
    // The first run has printed its line once the file holds it.
    let t_wait = Instant::now();
    while lines_with(&fs::read_to_string(&out).unwrap_or_default(), "run ").is_empty() {
        assert!(t_wait.elapsed() < Duration::from_secs(10), "the first run printed nothing");
        std::thread::sleep(Duration::from_millis(100));
    }
    let t_requeue = Instant::now();
    cluster.requeue(&id.to_string()).unwrap();
    let job = id.to_string();
    let states = cluster
        .wait_until(id, Duration::from_secs(60), |s| {
            timeline.note(&cluster, &job, s);
            !s.is_empty() && s.iter().all(|(_, st)| slurm::is_terminal(st))
        })
        .unwrap();
    let took = t_requeue.elapsed().as_secs_f64();
    timeline.print(&format!("job {id} after scontrol requeue ({took:.1} s to COMPLETED)"));
    assert_eq!(states, vec![(job.clone(), "COMPLETED".to_string())]);
    let info = &cluster.job_info(&job).unwrap()[0];
    assert_eq!((info.get("Restarts"), info.get("ExitCode")), ("1", "0:0"));
    assert!(timeline.saw_reason("BeginTime"), "never pending on BeginTime: {:?}", timeline.seen);
    assert!(took >= slurm::CRED_EXPIRE_S as f64, "restarted after {took:.1} s, before cred_expire");

    let text = read(&out);
    let runs = lines_with(&text, "run ");
    assert_eq!(runs.len(), 2, "output of both runs expected (append mode):\n{text}");
    assert_eq!((field(runs[0], "restart"), field(runs[1], "restart")), ("unset".into(), "1".into()));
    assert!(text.contains("DUE TO JOB REQUEUE"), "slurmstepd's requeue note is missing:\n{text}");
}

/// The batch shell traps USR1 (sent with `scancel --signal=USR1 --batch`), requeues its own job
/// and exits 75: the job is neither held nor failed; it waits on BeginTime and runs again.
pub(crate) fn job_requeues_itself_from_a_usr1_trap() {
    let Some(cluster) = Live::start_or_skip() else { return };
    let script = cluster.dir().join("work/trap.sh");
    write_script(
        &script,
        "echo \"run restart=${SLURM_RESTART_COUNT:-unset} at=$(date +%s.%N)\"\n\
         if [ \"${SLURM_RESTART_COUNT:-0}\" != 0 ]; then exit 0; fi\n\
         on_usr1() {\n\
           echo \"usr1 at=$(date +%s.%N)\"\n\
           kill $child\n\
           echo requeueing\n\
           scontrol requeue $SLURM_JOB_ID\n\
           exit 75\n\
         }\n\
         trap on_usr1 USR1\n\
         echo ready\n\
         sleep 60 & child=$!\n\
         wait\n\
         echo \"no signal\"\n",
    );
    let out = cluster.dir().join("work/trap.out");
    let output = format!("--output={}", out.display());
    let id = cluster.sbatch(&script, &["--requeue", "--open-mode=append", "--mem=50M", &output]).unwrap();
    let job = id.to_string();
    let t_wait = Instant::now();
    // Signal only once the trap is set.
    while !fs::read_to_string(&out).unwrap_or_default().contains("ready") {
        assert!(t_wait.elapsed() < Duration::from_secs(30), "the job never got ready\n{}", cluster.log_tail());
        std::thread::sleep(Duration::from_millis(100));
    }
    cluster.signal(&job, "USR1", true).unwrap();
    let mut timeline = Timeline::new();
    let states = cluster
        .wait_until(id, Duration::from_secs(60), |s| {
            timeline.note(&cluster, &job, s);
            !s.is_empty() && s.iter().all(|(_, st)| slurm::is_terminal(st))
        })
        .unwrap();
    timeline.print(&format!("job {id} after scancel --signal=USR1 --batch"));
    assert_eq!(states, vec![(job.clone(), "COMPLETED".to_string())]);
    let info = &cluster.job_info(&job).unwrap()[0];
    assert_eq!((info.get("Restarts"), info.get("ExitCode")), ("1", "0:0"));
    assert!(timeline.saw_reason("BeginTime"), "never pending on BeginTime: {:?}", timeline.seen);
    for held in ["JobHeldUser", "JobHeldAdmin"] {
        assert!(!timeline.saw_reason(held), "a self-requeued job was held: {:?}", timeline.seen);
    }

    let text = read(&out);
    let runs = lines_with(&text, "run ");
    assert_eq!(runs.len(), 2, "{text}");
    assert_eq!(field(runs[1], "restart"), "1", "{text}");
    // What follows `scontrol requeue` may not run: Slurm kills the batch shell at once.
    assert_eq!(lines_with(&text, "requeueing").len(), 1, "{text}");
    assert!(!text.contains("no signal"), "{text}");
    let usr1 = lines_with(&text, "usr1 ")[0];
    let gap = secs(runs[1], "at") - secs(usr1, "at");
    eprintln!("second run started {gap:.1} s after the self-requeue");
    assert!(gap >= slurm::CRED_EXPIRE_S as f64, "restarted after {gap:.1} s, before cred_expire:\n{text}");
    assert!(cluster.job_processes().is_empty(), "job processes left: {:?}", cluster.job_processes());
}

/// The sweep's pattern: an array task whose work exits 75 requeues itself
/// (`scontrol requeue $SLURM_JOB_ID`, the task's own job id); only that task runs again. The
/// requeue kills the batch shell at once, so the script may not get past that line: its exit
/// status is never seen, and anything it must do has to come before.
pub(crate) fn array_task_requeues_itself_on_exit_75() {
    let Some(cluster) = Live::start_or_skip() else { return };
    let script = cluster.dir().join("work/exit75.sh");
    write_script(
        &script,
        "echo \"run task=$SLURM_ARRAY_TASK_ID job=$SLURM_JOB_ID array=$SLURM_ARRAY_JOB_ID \
         restart=${SLURM_RESTART_COUNT:-unset}\"\n\
         if [ \"$SLURM_ARRAY_TASK_ID\" = 0 ] && [ -z \"$SLURM_RESTART_COUNT\" ]; then (exit 75); else true; fi\n\
         rc=$?\n\
         if [ $rc = 75 ]; then echo requeueing; scontrol requeue $SLURM_JOB_ID; fi\n\
         exit $rc\n",
    );
    let dir = cluster.dir().join("work");
    let output = format!("--output={}/exit75_%a.out", dir.display());
    let id =
        cluster.sbatch(&script, &["--array=0-1", "--requeue", "--open-mode=append", "--mem=50M", &output]).unwrap();
    let mut timeline = Timeline::new();
    let job = id.to_string();
    let states = cluster
        .wait_until(id, Duration::from_secs(60), |s| {
            timeline.note(&cluster, &job, s);
            s.len() == 2 && s.iter().all(|(_, st)| slurm::is_terminal(st))
        })
        .unwrap();
    timeline.print(&format!("array {id}, task 0 exits 75 and requeues itself"));
    let want: Vec<(String, String)> = (0..2).map(|t| (format!("{id}_{t}"), "COMPLETED".to_string())).collect();
    assert_eq!(states, want);
    let info = cluster.job_info(&job).unwrap();
    let restarts: Vec<&str> = info.iter().map(|r| r.get("Restarts")).collect();
    assert_eq!(restarts, ["1", "0"], "{info:?}");

    let task0 = read(&dir.join("exit75_0.out"));
    let runs = lines_with(&task0, "run ");
    assert_eq!(runs.len(), 2, "{task0}");
    assert_eq!((field(runs[0], "restart"), field(runs[1], "restart")), ("unset".into(), "1".into()));
    // Same task id and job id on both runs; the job id is the task's own, not the array's.
    assert_eq!(field(runs[0], "job"), field(runs[1], "job"), "{task0}");
    assert_eq!(field(runs[0], "array"), job, "{task0}");
    assert_eq!(lines_with(&task0, "requeueing").len(), 1, "{task0}");
    let task1 = read(&dir.join("exit75_1.out"));
    assert_eq!(lines_with(&task1, "run ").len(), 1, "{task1}");
}

/// `--signal=B:USR1@50 --time=1`: the batch shell gets USR1 once less than 50 s are left, that
/// is 10 s after the start at the earliest, late by up to slurmctld's time-limit check period.
pub(crate) fn time_limit_signal_reaches_the_batch_shell() {
    let Some(cluster) = Live::start_or_skip() else { return };
    let script = cluster.dir().join("work/signal.sh");
    write_script(
        &script,
        "echo \"start at=$(date +%s.%N)\"\n\
         trap 'echo \"usr1 at=$(date +%s.%N)\"; kill $child; exit 0' USR1\n\
         sleep 100 & child=$!\n\
         wait\n",
    );
    let out = cluster.dir().join("work/signal.out");
    let output = format!("--output={}", out.display());
    let id = cluster.sbatch(&script, &["--time=1", "--signal=B:USR1@50", "--mem=50M", &output]).unwrap();
    let states = cluster.wait_done(id, Duration::from_secs(90)).unwrap();
    assert_eq!(states, vec![(id.to_string(), "COMPLETED".to_string())], "{}", read(&out));
    let text = read(&out);
    let after = secs(lines_with(&text, "usr1 ")[0], "at") - secs(lines_with(&text, "start ")[0], "at");
    eprintln!("USR1 reached the batch shell {after:.1} s after the start (asked: 10 s)");
    assert!((10.0..60.0).contains(&after), "USR1 after {after:.1} s:\n{text}");
}

/// A scenario that panics with a live cluster: its guard still stops the daemons, and the poisoned
/// mutex does not stop the next cluster from starting.
pub(crate) fn a_panicking_scenario_stops_its_cluster_and_the_next_one_starts() {
    if std::env::var("MODERATE_SKIP_SLURM").as_deref() == Ok("1") {
        let _ = Cluster::start_or_skip(); // says that it is skipped
        return;
    }
    let (tx, rx) = std::sync::mpsc::channel();
    let panicked = std::thread::spawn(move || {
        let cluster = Live::start_or_skip().expect("not skipped");
        let pids: Vec<i32> = ["run/slurmctld.pid", "run/slurmd.pid", "munge/run/munged.pid"]
            .iter()
            .map(|f| fs::read_to_string(cluster.dir().join(f)).unwrap().trim().parse().unwrap())
            .collect();
        assert!(pids.iter().all(|&p| slurm::process_alive(p)), "daemons {pids:?} not all running");
        tx.send((pids, cluster.dir().to_path_buf())).unwrap();
        panic!("on purpose, with a live cluster");
    })
    .join();
    assert!(panicked.is_err(), "the thread should have panicked");
    let (pids, kept_dir) = rx.recv().unwrap();
    for pid in pids {
        assert!(!slurm::process_alive(pid), "daemon {pid} outlived the panic");
    }
    // A failing test keeps its dir for the logs; this failure was on purpose.
    fs::remove_dir_all(&kept_dir).unwrap();

    let cluster = Live::start_or_skip().expect("not skipped");
    let id = cluster.sbatch_wrap("true", &["-o", "/dev/null"]).unwrap();
    let states = cluster.wait_done(id, Duration::from_secs(30)).unwrap();
    assert_eq!(states, vec![(id.to_string(), "COMPLETED".to_string())]);
}
