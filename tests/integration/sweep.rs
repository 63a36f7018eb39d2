//! `moderate sweep` end to end on this machine: plans refused before anything is written, a
//! sweep that goes on past a failed run, and sweep tasks stopped by SIGTERM or killed with
//! SIGKILL that resume from their checkpoints and end as the same runs trained uninterrupted.
//! (Plan contents are tested beside the planner, `src/sweep/mod.rs`; Slurm in `sweep_slurm.rs`.)
//! Tiny DDPG-family runs on Pendulum-v1 keep every compile short.

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use crate::sweep_common;

use sweep_common::{last_logged_step, moderate, ok, outcome, plan, run_dirs, text};

fn sweep(args: &[&str], plan: &Path) -> Output {
    let mut c = moderate();
    c.arg("sweep").arg(args[0]).arg(plan).args(&args[1..]);
    c.output().unwrap()
}

fn wait_for(what: &str, timeout_s: u64, mut done: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !done() {
        assert!(t0.elapsed().as_secs() < timeout_s, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn bad_plans_are_refused_before_anything_is_written() {
    let root = tempfile::tempdir().unwrap();
    let out = root.path().join("plan");
    let cases: [(&[&str], &str); 7] = [
        (&["table2"], "unknown study `table2`"),
        (&["table4", "--algos", "sac"], "the table4 study has no sac"),
        (&["table1", "--algos", "sac3"], "sac3"),
        (&["table1", "--envs", "Hopper-v9"], "Hopper-v9"),
        (&["table1", "--set", "batch_sise=64"], "`batch_sise` is not a config field"),
        (&["table1", "--envs", "Pendulum-v1", "--set", "batch_size=0"], "batch_size = 0"),
        // A field DDPG does not read, set for every algorithm of table1.
        (&["table1", "--envs", "Pendulum-v1", "--set", "omega=0.3"], "ddpg: config: omega = 0.3 has no effect on ddpg"),
    ];
    for (args, needle) in cases {
        let o = moderate().args(["sweep", "plan"]).args(args).arg("--out").arg(&out).output().unwrap();
        assert!(!o.status.success() && text(&o).contains(needle), "{args:?}: {}", text(&o));
        assert!(!out.exists(), "{args:?} wrote {}", out.display());
    }
    // A directory that is not a plan is not written into; another plan is only replaced on request.
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("notes.txt"), "mine").unwrap();
    let o = plan(&out, "ddpg", 600);
    assert!(!o.status.success() && text(&o).contains("not a plan directory"), "{}", text(&o));
    std::fs::remove_file(out.join("notes.txt")).unwrap();
    ok(&plan(&out, "ddpg", 600));
    ok(&plan(&out, "ddpg", 600));
    let o = plan(&out, "ddpg,td3", 600);
    assert!(!o.status.success() && text(&o).contains("--replace"), "{}", text(&o));
    // A task submitted with the old plan's id refuses the replaced plan.
    let old_id = serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(out.join("plan.json")).unwrap())
        .unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let mut c = moderate();
    c.args(["sweep", "plan", "table1", "--replace", "--envs", "Pendulum-v1", "--algos", "td3", "--out"]).arg(&out);
    ok(&c.output().unwrap());
    let o = sweep(&["run", "--index", "0", "--expect-plan", &old_id], &out);
    assert!(!o.status.success() && text(&o).contains("was replaced"), "{}", text(&o));
    let o = sweep(&["run", "--index", "7"], &out);
    assert!(!o.status.success() && text(&o).contains("--index 7: the plan"), "{}", text(&o));
}

/// The values `sweep slurm` writes into its scripts' `#SBATCH` lines are Slurm's formats or
/// refused by flag, before the plan's slurm/ folder exists: a line break cannot smuggle in a
/// directive of its own.
#[test]
fn slurm_script_values_are_refused_by_flag_before_anything_is_written() {
    let root = tempfile::tempdir().unwrap();
    let p = root.path().join("plan");
    ok(&plan(&p, "ddpg", 600));
    for (flag, value) in [
        ("--partition", "cpu\n#SBATCH --wrap=rm"),
        ("--time", "99:99:99"),
        ("--time", "2h"),
        ("--mem", "lots"),
        ("--mem", "16G\n#SBATCH --wrap=rm"),
    ] {
        let o = sweep(&["slurm", flag, value], &p);
        assert!(!o.status.success(), "{flag} {value:?} was accepted");
        assert!(text(&o).contains(flag), "{flag} {value:?}: {}", text(&o));
        assert!(!p.join("slurm").exists(), "{flag} {value:?}: wrote {}", p.join("slurm").display());
    }
    let o = sweep(&["slurm", "--partition", "cpu,gpu", "--time", "1-12", "--mem", "2G"], &p);
    ok(&o);
    let script = std::fs::read_to_string(p.join("slurm/Pendulum-v1.sbatch")).unwrap();
    for line in ["#SBATCH --partition=cpu,gpu\n", "#SBATCH --time=1-12\n", "#SBATCH --mem=2G\n"] {
        assert!(script.contains(line), "{line:?} not in\n{script}");
    }
}

#[test]
fn a_failed_run_is_reported_and_the_rest_go_on() {
    let root = tempfile::tempdir().unwrap();
    let out = root.path().join("plan");
    ok(&plan(&out, "ddpg,td3,mpg", 600));
    let dirs = run_dirs(&out);
    // Row 1's directory holds someone else's metrics.csv: that run must refuse to overwrite it.
    std::fs::create_dir_all(&dirs[1]).unwrap();
    std::fs::write(dirs[1].join("metrics.csv"), "not ours\n").unwrap();
    let o = sweep(&["run", "--quiet"], &out);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(text(&o).contains("1 failed (rows [1]"), "{}", text(&o));
    let status = sweep(&["status"], &out);
    assert_eq!(status.status.code(), Some(4), "{}", text(&status));
    let table = text(&status);
    for (i, state) in [(0, "done"), (1, "failed"), (2, "done")] {
        let line = table.lines().find(|l| l.starts_with(&format!("{i} "))).unwrap();
        assert!(line.contains(state) && (state != "done" || line.contains("600/600")), "{table}");
    }
    assert!(table.contains("row 1: ") && table.contains("metrics.csv but no config.toml"), "{table}");
    assert_eq!(std::fs::read_to_string(dirs[1].join("metrics.csv")).unwrap(), "not ours\n");
    // Fixed by hand, the next sweep trains only that run.
    std::fs::remove_file(dirs[1].join("metrics.csv")).unwrap();
    let o = sweep(&["run", "--quiet"], &out);
    ok(&o);
    assert!(text(&o).contains("3 done (1 trained now)"), "{}", text(&o));
    let status = sweep(&["status"], &out);
    ok(&status);
    assert!(text(&status).contains("3 runs: 3 done"), "{}", text(&status));
    assert!(!dirs[1].join("sweep-failure.json").exists());
}

#[test]
fn sweep_tasks_stopped_by_sigterm_or_killed_resume_and_match_the_uninterrupted_run() {
    let root = tempfile::tempdir().unwrap();
    let steps = 2500;
    let twin = root.path().join("twin");
    ok(&plan(&twin, "ddpg", steps));
    ok(&sweep(&["run", "--quiet"], &twin));
    let reference = outcome(&run_dirs(&twin)[0]);

    for sig in ["TERM", "KILL"] {
        let out = root.path().join(sig);
        ok(&plan(&out, "ddpg", steps));
        let dir = run_dirs(&out)[0].clone();
        let mut child = moderate()
            .args(["sweep", "run", "--quiet", "--index", "0"])
            .arg(&out)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        wait_for("a checkpoint past step 1000", 120, || {
            dir.join("checkpoints/latest.safetensors").exists() && last_logged_step(&dir) >= 1100
        });
        assert!(Command::new("kill").args([&format!("-{sig}"), &child.id().to_string()]).status().unwrap().success());
        let logged = last_logged_step(&dir);
        let status = child.wait().unwrap();
        let status_table = text(&sweep(&["status"], &out));
        assert!(status_table.contains("interrupted"), "{sig}: {status_table}");
        if sig == "TERM" {
            assert_eq!(status.code(), Some(75), "SIGTERM: exit 75 (resumable)");
        }
        let o = sweep(&["run", "--index", "0", "--quiet"], &out);
        ok(&o);
        let resumed_at: u64 = text(&o)
            .split("resuming at step ")
            .nth(1)
            .and_then(|t| t.split_whitespace().next()?.parse().ok())
            .unwrap_or_else(|| panic!("{sig}: {}", text(&o)));
        // At most one checkpoint interval (500 steps) lost, counted from the last checkpoint
        // step the run had reached (a kill during that checkpoint's write keeps the one
        // before); SIGTERM loses nothing.
        assert!(resumed_at + 500 >= logged - logged % 500, "{sig}: resumed at {resumed_at}, had logged {logged}");
        if sig == "TERM" {
            assert!(resumed_at >= logged, "SIGTERM: resumed at {resumed_at}, had logged {logged}");
        }
        assert!(outcome(&dir) == reference, "{sig}: the resumed run differs from the uninterrupted one");
        ok(&sweep(&["status"], &out));
    }
}

#[test]
fn two_sweeps_on_one_plan_share_its_runs_without_failures() {
    let root = tempfile::tempdir().unwrap();
    let out = root.path().join("plan");
    ok(&plan(&out, "ddpg,td3,mpg", 600));
    let spawn = || {
        moderate()
            .args(["sweep", "run", "--quiet"])
            .arg(&out)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (a, b) = (spawn(), spawn());
    let (a, b) = (a.wait_with_output().unwrap(), b.wait_with_output().unwrap());
    ok(&a);
    ok(&b);
    let both = format!("{}{}", text(&a), text(&b));
    // Each run was trained to its end by one of them; the other skipped it while it ran (also
    // after losing the race to start it), or found it done.
    assert_eq!(both.matches(": done at step 600").count(), 3, "{both}");
    // Neither ends before the plan does: one that skipped a row running elsewhere waited for it.
    for o in [&a, &b] {
        assert!(text(o).contains(" 3 done ("), "{}", text(o));
    }
    for dir in run_dirs(&out) {
        assert!(!dir.join("sweep-failure.json").exists(), "{}: {both}", dir.display());
    }
    ok(&sweep(&["status"], &out));

    // A finished run's directory that holds another run (row 1's config.toml in row 0's) or a
    // config.toml that does not read is a named failure, not done, for `sweep status` and for
    // `sweep run`, which trains neither and changes none of their files.
    let dirs = run_dirs(&out);
    std::fs::copy(dirs[1].join("config.toml"), dirs[0].join("config.toml")).unwrap();
    std::fs::write(dirs[2].join("config.toml"), "algo = [\n").unwrap();
    let checkpoints: Vec<Vec<u8>> =
        dirs.iter().map(|d| std::fs::read(d.join("checkpoints/latest.safetensors")).unwrap()).collect();
    let status = sweep(&["status"], &out);
    let said = text(&status);
    assert_eq!(status.status.code(), Some(4), "{said}");
    assert!(said.contains("2 failed") && said.contains("1 done"), "{said}");
    assert!(
        said.contains("holds another run than row 0 of the plan")
            && said.contains("algo: run directory \"mpg\", plan \"ddpg\""),
        "{said}"
    );
    assert!(said.contains("cannot be checked against row 2 of the plan"), "{said}");
    // `report` of the plan shows neither as a cell: each is left out with the reason.
    let report = root.path().join("report");
    let o = moderate().arg("report").arg(&out).arg("--out").arg(&report).output().unwrap();
    ok(&o);
    let index = std::fs::read_to_string(report.join("index.md")).unwrap();
    assert!(index.contains("left out: ") && index.contains("holds another run than row 0 of the plan"), "{index}");
    assert!(index.contains("cannot be checked against row 2 of the plan"), "{index}");
    let again = sweep(&["run", "--quiet"], &out);
    assert!(!again.status.success() && text(&again).contains("holds another run than row 0"), "{}", text(&again));
    for (dir, before) in dirs.iter().zip(&checkpoints) {
        assert_eq!(&std::fs::read(dir.join("checkpoints/latest.safetensors")).unwrap(), before, "{}", dir.display());
    }
}

/// `sweep run` side by side (`--jobs 2`, one pinned single-threaded worker per row) gives every
/// row the bits the same plan gets run in order (`--jobs 1`); a SIGTERM to the sweep alone stops
/// every worker with its checkpoint (exit 75), and a second `sweep run` ends the runs as the
/// uninterrupted ones.
#[test]
fn side_by_side_runs_match_runs_in_order_and_resume_from_a_sigterm() {
    let root = tempfile::tempdir().unwrap();
    // Two rows of about equal cost (MPG is DDPG with a protester), and steps enough that the
    // row whose programs were ready first is still training when the other passes step 1100.
    let steps = 6000;
    let in_order = root.path().join("in-order");
    ok(&plan(&in_order, "ddpg,mpg", steps));
    ok(&sweep(&["run", "--quiet", "--jobs", "1"], &in_order));
    let reference: Vec<_> = run_dirs(&in_order).iter().map(|d| outcome(d)).collect();

    let side = root.path().join("side");
    ok(&plan(&side, "ddpg,mpg", steps));
    let dirs = run_dirs(&side);
    let child = moderate()
        .args(["sweep", "run", "--quiet", "--jobs", "2"])
        .arg(&side)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_for("both runs' checkpoints past step 1000", 180, || {
        dirs.iter().all(|d| d.join("checkpoints/latest.safetensors").exists() && last_logged_step(d) >= 1100)
    });
    assert!(Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap().success());
    let stopped = child.wait_with_output().unwrap();
    let said = text(&stopped);
    assert_eq!(stopped.status.code(), Some(75), "{said}");
    assert!(said.contains("2 side by side, each on 1 thread(s) pinned to CPUs"), "{said}");
    assert!(said.contains(&format!("moderate sweep run {}", side.display())), "{said}");
    let status = text(&sweep(&["status"], &side));
    assert!(status.contains("2 runs: 2 interrupted"), "{status}");
    for d in &dirs {
        assert!(last_logged_step(d) < steps, "{}: finished before the SIGTERM", d.display());
    }

    let resumed = sweep(&["run", "--quiet", "--jobs", "2"], &side);
    ok(&resumed);
    assert!(text(&resumed).contains("2 done (2 trained now)"), "{}", text(&resumed));
    for (d, want) in dirs.iter().zip(&reference) {
        assert!(outcome(d) == *want, "{}: side by side differs from the run in order", d.display());
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d.join("summary.json")).unwrap()).unwrap();
        assert_eq!(summary["matmuls"]["xla_threads"], 1, "{summary}");
        assert_eq!(summary["matmuls"]["cpu_affinity"].as_array().map(Vec::len), Some(1), "{summary}");
    }
}

/// The side-by-side flags' contradictions and a thread count XLA cannot run are refused by name,
/// before a run directory exists.
#[test]
fn bad_side_by_side_flags_and_thread_counts_are_refused_by_name() {
    let root = tempfile::tempdir().unwrap();
    let p = root.path().join("plan");
    ok(&plan(&p, "ddpg", 600));
    for (args, needle) in [
        (&["run", "--jobs", "2", "--index", "0"][..], "--jobs 2 runs several rows side by side, but --index 0"),
        (&["run", "--jobs", "0"][..], "--jobs"),
        (&["run", "--threads", "0"][..], "--threads"),
        (&["run", "--worker"][..], "--index"),
    ] {
        let o = sweep(args, &p);
        assert!(!o.status.success() && text(&o).contains(needle), "{args:?}: {}", text(&o));
    }
    assert!(!p.join("runs").exists() || std::fs::read_dir(p.join("runs")).unwrap().next().is_none());
    let out = root.path().join("run");
    for value in ["0", "two", "-1"] {
        let o = moderate()
            .args(["train", "--env", "Pendulum-v1", "--algo", "ddpg", "--steps", "300", "--out"])
            .arg(&out)
            .env("PJRT_NPROC", value)
            .output()
            .unwrap();
        assert!(!o.status.success() && text(&o).contains("PJRT_NPROC"), "PJRT_NPROC={value}: {}", text(&o));
        assert!(!out.exists(), "PJRT_NPROC={value}: wrote {}", out.display());
    }
}
