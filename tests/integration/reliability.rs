//! Issue 24: no command writes over a run's files, every count is bounded, a stop signal is
//! honoured between updates, a foreign best actor is refused, reports name what is wrong
//! (non-finite scores, a damaged run) instead of printing NaN or ending, `XLA_FLAGS` values are
//! checked before the plugin sees them, errors name the bad field and leave nothing behind (run
//! directories of older versions, issue 22, are `older_runs.rs`, on this file's run). Tiny runs
//! on Pendulum-v1 keep every compile short; the report cases use hand-made run directories.
//! (The ETA by phase is tested beside it, in `src/train/bar.rs`.)

use crate::cli_output::{ok, refused, stderr};
use moderate::checkpoint::Checkpoint;
use moderate::config::{default_config, Algo};
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

fn cmd(args: &[&str], cwd: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_moderate"));
    c.args(args).current_dir(cwd).env_remove("XLA_FLAGS");
    c
}

pub(crate) fn moderate(args: &[&str], cwd: &Path) -> Output {
    cmd(args, cwd).output().expect("the binary runs")
}

pub(crate) fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

pub(crate) fn read(path: impl AsRef<Path>) -> String {
    std::fs::read_to_string(path.as_ref()).unwrap_or_else(|e| panic!("{}: {e}", path.as_ref().display()))
}

/// Every file below `dir`, by relative path, with its bytes (the lock file's pid aside).
pub(crate) fn snapshot(dir: &Path) -> Vec<(String, Vec<u8>)> {
    fn walk(root: &Path, d: &Path, out: &mut Vec<(String, Vec<u8>)>) {
        for e in std::fs::read_dir(d).unwrap() {
            let e = e.unwrap();
            let p = e.path();
            if e.file_type().unwrap().is_dir() {
                walk(root, &p, out);
            } else if e.file_name() != ".lock" {
                out.push((p.strip_prefix(root).unwrap().display().to_string(), std::fs::read(&p).unwrap()));
            }
        }
    }
    let mut out = vec![];
    walk(dir, dir, &mut out);
    out.sort();
    out
}

/// `moderate train` of a tiny TD3 on Pendulum-v1 into `root/name`, `set` replacing or adding
/// flags. No bias evaluations, as in a run of a build before them.
fn train(root: &Path, name: &str, set: &[(&str, &str)]) -> PathBuf {
    let out = root.join(name);
    let small = [
        ("--algo", "td3"),
        ("--env", "Pendulum-v1"),
        ("--steps", "300"),
        ("--learning-starts", "200"),
        ("--batch-size", "16"),
        ("--buffer-size", "1000"),
        ("--actor-hidden", "8"),
        ("--critic-hidden", "8"),
        ("--eval-every", "100"),
        ("--eval-episodes", "1"),
        ("--bias-every", "0"),
    ];
    let mut args = vec!["train", "--quiet", "--out", s(&out)];
    for (flag, value) in small.iter().filter(|(f, _)| !set.iter().any(|(g, _)| g == f)).chain(set) {
        args.extend([*flag, *value]);
    }
    ok(&moderate(&args, root));
    assert!(out.join("checkpoints/best_actors.safetensors").exists());
    out
}

/// One tiny run shared by the tests that only read it (each copies it before changing it).
pub(crate) struct Shared {
    _dir: tempfile::TempDir,
    root: PathBuf,
    pub(crate) run: PathBuf,
}

pub(crate) fn shared() -> &'static Shared {
    static RUN: OnceLock<Shared> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().to_path_buf();
        let run = train(&root, "run", &[]);
        Shared { _dir: dir, root, run }
    })
}

pub(crate) fn latest(run: &Path) -> PathBuf {
    run.join("checkpoints/latest.safetensors")
}

pub(crate) fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Item 1: export never writes over a run's files
// ---------------------------------------------------------------------------------------------

#[test]
fn export_refuses_every_file_of_a_run_and_everything_in_its_checkpoints_and_tb() {
    let r = shared();
    let before = snapshot(&r.run);
    let ck = latest(&r.run);
    let seed_dir = std::fs::read_dir(r.run.join("tb")).unwrap().next().unwrap().unwrap().path();
    let event_file = std::fs::read_dir(&seed_dir).unwrap().next().unwrap().unwrap().path();
    let targets = [
        r.run.join("config.toml"),
        r.run.join("metrics.csv"),
        r.run.join("metrics.jsonl"),
        r.run.join("evaluations.csv"),
        r.run.join("bias.csv"),
        r.run.join("summary.json"),
        r.run.join(".lock"),
        event_file,
        seed_dir.join("new.safetensors"),
        r.run.join("checkpoints/new.onnx"),
        r.run.join("checkpoints/../config.toml"),
    ];
    for out in &targets {
        for format in ["safetensors", "onnx"] {
            let o = moderate(&["export", "--checkpoint", s(&ck), "--out", s(out), "--format", format], &r.root);
            refused(&o, &["--out", "is a file of the run in", s(&std::fs::canonicalize(&r.run).unwrap())]);
        }
    }
    assert!(snapshot(&r.run) == before, "a refused export changed the run's files");
    // A relative path from inside the run, and a symlink to a run's file, are the same paths.
    let o = moderate(&["export", "--checkpoint", "checkpoints/latest.safetensors", "--out", "config.toml"], &r.run);
    refused(&o, &["is a file of the run"]);
    let link = r.root.join("into-run");
    let _ = std::os::unix::fs::symlink(r.run.join("summary.json"), &link);
    refused(&moderate(&["export", "--checkpoint", s(&ck), "--out", s(&link)], &r.root), &["is a file of the run"]);
    assert!(snapshot(&r.run) == before);
    // The run still resumes from what it had (a copy: the shared run stays as it is).
    let copy = r.root.join("export-resume");
    copy_dir(&r.run, &copy);
    ok(&moderate(&["train", "--quiet", "--resume", s(&copy), "--steps", "350"], &r.root));
    // A new file beside the run's files, or outside the run, is written.
    for fine in [copy.join("actor.safetensors"), r.root.join("actor.safetensors")] {
        ok(&moderate(&["export", "--checkpoint", s(&ck), "--out", s(&fine)], &r.root));
    }
}

// ---------------------------------------------------------------------------------------------
// Item 2: bounds on every count; a signal honoured between updates
// ---------------------------------------------------------------------------------------------

/// `train` with `flags` is refused naming `needles`, and `out` is not created.
fn refused_before_the_directory(flags: &[&str], needles: &[&str]) {
    let root = tempfile::tempdir().unwrap();
    let out = root.path().join("run");
    let mut args = vec!["train", "--algo", "sac", "--env", "Pendulum-v1", "--out", s(&out)];
    args.extend_from_slice(flags);
    refused(&moderate(&args, root.path()), needles);
    assert!(!out.exists(), "{flags:?}: the refused run left {}", out.display());
}

#[test]
fn every_count_has_an_upper_bound_named_in_its_error() {
    let cases: &[(&[&str], &str)] = &[
        (&["--gradient-steps", "1000000000"], "gradient_steps = 1000000000 is outside [1, 10000]"),
        (&["--steps", "1e10"], "steps = 10000000000 is outside [1, 1000000000]"),
        (&["--eval-episodes", "1000000"], "eval_episodes = 1000000 is outside [1, 1000]"),
        (&["--train-freq", "1e12"], "train_freq = 1000000000000 is outside"),
        (&["--policy-delay", "100000"], "policy_delay = 100000 is outside [1, 1000]"),
        (&["--n-quantiles", "100000"], "n_quantiles = 100000 is outside [1, 1000]"),
        (&["--log-every", "1e12"], "log_every = 1000000000000 is outside"),
        (&["--eval-every", "1e12"], "eval_every = 1000000000000 is outside"),
        (&["--bias-every", "1e12"], "bias_every = 1000000000000 is outside"),
        (&["--checkpoint-every", "1e12"], "checkpoint_every = 1000000000000 is outside"),
        (&["--learning-starts", "1e12"], "learning_starts = 1000000000000 is outside"),
        (&["--bias-pairs-per-episode", "1e9"], "bias_pairs_per_episode = 1000000000 is outside"),
    ];
    for (flags, needle) in cases {
        refused_before_the_directory(flags, &[needle]);
    }
    let seeds: Vec<String> = (0..1001).map(|k| k.to_string()).collect();
    refused_before_the_directory(&["--seeds", &seeds.join(",")], &["seeds lists 1001 seeds", "1000"]);
    // eval's own count.
    let o = moderate(&["eval", "--checkpoint", "none.safetensors", "--episodes", "1000000"], Path::new("."));
    refused(&o, &["--episodes", "1000000"]);
}

/// The training command of the long-update-phase runs: two update phases of 10000 updates.
fn long_phases(out: &Path, quiet: bool) -> Command {
    let over = [
        ("--gradient-steps", "10000"),
        ("--bias-every", "0"),
        ("--log-every", "1"),
        ("--progress-every", "0"),
        ("--out", s(out)),
    ];
    let args = crate::small::train_args("ddpg", "Pendulum-v1", 202, &over);
    let mut c = cmd(&args.iter().map(String::as_str).collect::<Vec<_>>(), out.parent().unwrap());
    if quiet {
        c.arg("--quiet");
    }
    c
}

/// Every tensor of a checkpoint, by name (its metadata holds wall-clock-free provenance only).
fn tensors(path: &Path) -> Vec<(String, Vec<u8>)> {
    let ck = Checkpoint::load(path).unwrap();
    ck.tensors.iter().map(|(n, t)| (n.clone(), t.bytes().unwrap().to_vec())).collect()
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

#[test]
fn sigterm_inside_a_long_update_phase_stops_between_updates_and_the_resume_continues_exactly() {
    let root = tempfile::tempdir().unwrap();
    let (full, cut) = (root.path().join("full"), root.path().join("cut"));
    ok(&long_phases(&full, true).output().unwrap());

    let mut child = long_phases(&cut, false).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    let lines = std::io::BufReader::new(child.stderr.take().unwrap()).lines();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in lines.map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    // The progress line of the last warm-up step comes just before the first update phase of
    // 10000 updates (seconds); a moment later the trainer is inside it.
    let t0 = Instant::now();
    loop {
        let line = rx.recv_timeout(Duration::from_secs(300)).expect("the trainer's progress lines");
        if line.starts_with("progress step=200/202") {
            break;
        }
    }
    std::thread::sleep(Duration::from_millis(200));
    assert!(Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap().success());
    let signalled = Instant::now();
    let status = child.wait().unwrap();
    let stopped_after = signalled.elapsed();
    assert_eq!(status.code(), Some(75), "not stopped as resumable ({:?} after the start)", t0.elapsed());
    let summary: serde_json::Value = serde_json::from_str(&read(cut.join("summary.json"))).unwrap();
    let (steps, updates) = (summary["steps"].as_u64().unwrap(), summary["updates"].as_u64().unwrap());
    eprintln!("stopped at step {steps} after {updates} updates, {stopped_after:?} after SIGTERM");
    assert!(
        updates % 10_000 != 0,
        "stopped at step {steps} after {updates} updates, {stopped_after:?} after SIGTERM: at the end of an update phase, not inside it"
    );
    let ck = Checkpoint::load(&latest(&cut)).unwrap();
    assert_eq!(
        (ck.step().unwrap(), ck.get("trainer.n_updates").unwrap().to_scalar::<u64>().unwrap()),
        (steps, updates)
    );
    drop(ck);

    // The resumed run owes the rest of that phase, and ends as the uninterrupted one.
    let o = cmd(&["train", "--quiet", "--resume", s(&cut)], root.path()).output().unwrap();
    ok(&o);
    let done: serde_json::Value = serde_json::from_str(&read(cut.join("summary.json"))).unwrap();
    assert_eq!(
        (done["steps"].as_u64(), done["updates"].as_u64(), done["interrupted"].as_bool()),
        (Some(202), Some(20_000), Some(false))
    );
    assert!(
        tensors(&latest(&cut)) == tensors(&latest(&full)),
        "the resumed run's final checkpoint differs from the uninterrupted run's"
    );
    assert_eq!(read(cut.join("evaluations.csv")), read(full.join("evaluations.csv")));
    assert_eq!(deterministic_metrics(&cut), deterministic_metrics(&full));
}

// ---------------------------------------------------------------------------------------------
// Item 3: eval --best checks the best actors against the run
// ---------------------------------------------------------------------------------------------

#[test]
fn eval_and_export_best_refuse_another_runs_best_actors() {
    let r = shared();
    let root = tempfile::tempdir().unwrap();
    let mine = root.path().join("mine");
    copy_dir(&r.run, &mine);
    let other = train(root.path(), "other", &[("--actor-hidden", "16,16"), ("--tau", "0.01")]);
    let best = mine.join("checkpoints/best_actors.safetensors");
    ok(&moderate(&["eval", "--checkpoint", s(&latest(&mine)), "--best", "--episodes", "1"], root.path()));
    std::fs::copy(other.join("checkpoints/best_actors.safetensors"), &best).unwrap();
    let o = moderate(&["eval", "--checkpoint", s(&latest(&mine)), "--best", "--episodes", "1"], root.path());
    refused(
        &o,
        &[
            "--best",
            "best_actors.safetensors",
            "do not belong to the run",
            "actor_hidden",
            "[16,16]",
            "[8]",
            "tau",
            "0.01",
        ],
    );
    assert!(!stderr(&o).contains("gamma"), "{}", stderr(&o));
    let out = root.path().join("best.safetensors");
    let o = moderate(&["export", "--checkpoint", s(&latest(&mine)), "--best", "--out", s(&out)], root.path());
    refused(&o, &["do not belong to the run", "actor_hidden"]);
    assert!(!out.exists());
    // Given directly, the best-actors file is checked against the run's config.toml, with
    // --best or without it.
    let o = moderate(&["eval", "--checkpoint", s(&best), "--best", "--episodes", "1"], root.path());
    refused(&o, &["do not belong to the run", "config.toml", "tau"]);
    let o = moderate(&["eval", "--checkpoint", s(&best), "--episodes", "1"], root.path());
    refused(&o, &["do not belong to the run", "config.toml", "tau"]);
    let o = moderate(&["export", "--checkpoint", s(&best), "--out", s(&out)], root.path());
    refused(&o, &["do not belong to the run", "config.toml", "tau"]);
    assert!(!out.exists());
}

// ---------------------------------------------------------------------------------------------
// Items 4, 5 and 6: report
// ---------------------------------------------------------------------------------------------

/// A run directory as training leaves it, made by hand: `config.toml` of `algo` on `env` with
/// `seeds` and `steps`, and `evaluations.csv` with `rows` (step, seed, mean return).
fn hand_made_run(dir: &Path, algo: Algo, env: &str, seeds: &[u64], rows: &[(u64, u64, f64)]) {
    std::fs::create_dir_all(dir.join("checkpoints")).unwrap();
    let mut c = default_config(algo, env);
    c.seeds = seeds.to_vec();
    c.steps = 300;
    std::fs::write(dir.join("config.toml"), c.to_toml_string().unwrap()).unwrap();
    std::fs::write(dir.join(".lock"), "").unwrap();
    let mut csv = "step,seed,mean_return,std_return,episodes\n".to_string();
    for (step, seed, r) in rows {
        csv += &format!("{step},{seed},{r},0,1\n");
    }
    std::fs::write(dir.join("evaluations.csv"), csv).unwrap();
}

pub(crate) fn report(inputs: &[&Path], out: &Path) -> Output {
    let mut args = vec!["report".to_string()];
    args.extend(inputs.iter().map(|p| s(p).to_string()));
    args.extend(["--out".into(), s(out).into(), "--bootstrap-reps".into(), "200".into()]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    moderate(&args, Path::new("."))
}

pub(crate) fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&read(path)).unwrap()
}

#[test]
fn report_names_non_finite_scores_as_problems_and_leaves_them_out_of_the_statistics() {
    let root = tempfile::tempdir().unwrap();
    let runs = root.path().join("runs");
    // DDPG: seed 0 ends in NaN; seed 1 is inf at an earlier step. MPG: finite.
    hand_made_run(
        &runs.join("ddpg"),
        Algo::Ddpg,
        "Pendulum-v1",
        &[0, 1],
        &[(100, 0, -900.0), (100, 1, f64::INFINITY), (300, 0, f64::NAN), (300, 1, -300.0)],
    );
    hand_made_run(
        &runs.join("mpg"),
        Algo::Mpg,
        "Pendulum-v1",
        &[0, 1],
        &[(100, 0, -800.0), (100, 1, -700.0), (300, 0, -200.0), (300, 1, -250.0)],
    );
    // SAC on Hopper: every final score is NaN.
    hand_made_run(&runs.join("sac"), Algo::Sac, "Hopper-v4", &[0], &[(300, 0, f64::NAN)]);
    let out = root.path().join("report");
    let o = report(&[&runs], &out);
    ok(&o);
    let md = read(out.join("index.md"));
    // The problems name the values (`(NaN)`); no statistic is one.
    for bad in ["NaN ±", "± NaN", "NaN [", "[NaN", "inf ..", ".. -inf", "± inf"] {
        assert!(!md.contains(bad), "index.md shows `{bad}`:\n{md}");
    }
    let j = json(&out.join("report.json"));
    let problems =
        |name: &str| j["runs"].as_array().unwrap().iter().find(|r| r["name"] == name).unwrap()["problems"].to_string();
    let ddpg = problems("ddpg");
    assert!(
        ddpg.contains("seed 0") && ddpg.contains("step 300 (NaN)") && ddpg.contains("not a finite number"),
        "{ddpg}"
    );
    assert!(ddpg.contains("seed 1") && ddpg.contains("step 100 (inf)"), "{ddpg}");
    assert!(problems("sac").contains("step 300 (NaN)"));
    assert_eq!(problems("mpg"), "[]");
    // DDPG's Pendulum cell is seed 1's score alone, at the step every run reached.
    let rows = j["table1"]["rows"].as_array().unwrap();
    let pendulum = j["table1"]["tasks"].as_array().unwrap().iter().position(|t| t == "Pendulum-v1").unwrap();
    let cell = &rows.iter().find(|r| r["algo"] == "ddpg").unwrap()["cells"][pendulum];
    assert_eq!(
        (cell["step"].as_u64(), cell["seeds"].to_string(), cell["mean"].as_f64()),
        (Some(300), "[1]".into(), Some(-300.0))
    );
    // SAC has no finite score: a missing cell, and a note.
    let hopper = j["table1"]["tasks"].as_array().unwrap().iter().position(|t| t == "Hopper-v4").unwrap();
    assert!(rows.iter().find(|r| r["algo"] == "sac").unwrap()["cells"][hopper].is_null());
    assert!(j["notes"].to_string().contains("not a finite number"), "{}", j["notes"]);
    // Every number of the intervals is finite.
    for e in
        j["intervals"]["per_task"].as_array().unwrap().iter().chain(j["intervals"]["aggregate"].as_array().unwrap())
    {
        for k in ["iqm", "mean"] {
            assert!(e[k]["value"].is_f64() && e[k]["low"].is_f64() && e[k]["high"].is_f64(), "{e}");
        }
    }
    // Curves: no non-finite point is drawn.
    for f in j["figures"].as_array().unwrap() {
        assert!(!f["panels"].to_string().contains("null"), "{}", f["title"]);
    }
}

#[test]
fn one_damaged_run_is_a_problem_of_the_report_and_the_others_are_reported() {
    let root = tempfile::tempdir().unwrap();
    let runs = root.path().join("runs");
    hand_made_run(&runs.join("ddpg"), Algo::Ddpg, "Pendulum-v1", &[0], &[(300, 0, -300.0)]);
    hand_made_run(&runs.join("mpg"), Algo::Mpg, "Pendulum-v1", &[0], &[(300, 0, -200.0)]);
    hand_made_run(&runs.join("broken"), Algo::Sac, "Pendulum-v1", &[0], &[(300, 0, -100.0)]);
    std::fs::write(runs.join("broken/config.toml"), b"\x00garbage = = [\n").unwrap();
    let out = root.path().join("report");
    let o = report(&[&runs], &out);
    ok(&o);
    let said = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(said.contains("broken") && said.contains("config.toml"), "{said}");
    let j = json(&out.join("report.json"));
    let broken =
        j["runs"].as_array().unwrap().iter().find(|r| r["name"] == "broken").expect("the damaged run is listed");
    assert!(broken["problems"].to_string().contains("config.toml") && broken["algo"].is_null(), "{broken}");
    assert_eq!(j["table1"]["rows"].as_array().unwrap().len(), 2);
    assert!(read(out.join("index.md")).contains("| `broken` | ? |"));
    // Nothing readable at all is still an error naming the file.
    let o = report(&[&runs.join("broken")], &root.path().join("nothing"));
    refused(&o, &["no run could be read", "broken/config.toml"]);
}

#[test]
fn report_out_inside_a_run_directory_is_refused_and_writes_nothing() {
    let root = tempfile::tempdir().unwrap();
    let run = root.path().join("run");
    hand_made_run(&run, Algo::Ddpg, "Pendulum-v1", &[0], &[(300, 0, -300.0)]);
    let before = snapshot(&run);
    for out in [run.clone(), run.join("rep"), run.join("checkpoints"), run.join("checkpoints/deeper/rep")] {
        let o = report(&[&run], &out);
        refused(&o, &["--out", "inside the run directory"]);
    }
    assert!(snapshot(&run) == before, "a refused report changed the run directory");
    assert!(!run.join("rep").exists() && !run.join("checkpoints/deeper").exists());
    ok(&report(&[&run], &root.path().join("report")));
}

// ---------------------------------------------------------------------------------------------
// Item 7: XLA_FLAGS values and --flagfile
// ---------------------------------------------------------------------------------------------

#[test]
fn xla_flag_values_and_flag_files_are_checked_before_the_plugin_sees_them() {
    let r = shared();
    let ck = latest(&r.run);
    let eval = ["eval", "--checkpoint", s(&ck), "--episodes", "1"];
    let with = |flags: &str| cmd(&eval, &r.root).env("XLA_FLAGS", flags).output().unwrap();
    refused(
        &with("--xla_cpu_enable_fast_math=notabool"),
        &["XLA_FLAGS", "--xla_cpu_enable_fast_math=notabool", "true or false"],
    );
    refused(
        &with("--xla_force_host_platform_device_count=two"),
        &["--xla_force_host_platform_device_count=two", "whole number"],
    );
    refused(&with("--xla_force_host_platform_device_count"), &["--xla_force_host_platform_device_count", "a value"]);
    // XLA knows only `--name`: one dash (here inside a flag file too), three, or no name abort it.
    let one_dash = r.root.join("one-dash.flags");
    std::fs::write(&one_dash, "--xla_cpu_enable_fast_math=false\n-xla_cpu_multi_thread_eigen=false\n").unwrap();
    refused(&with(s(&one_dash)), &["`-xla_cpu_multi_thread_eigen=false`", "two dashes"]);
    for bad in ["-xla_cpu_enable_fast_math=false", "--", "--=x", "---xla_cpu_enable_fast_math"] {
        refused(&with(bad), &[&format!("holds `{bad}`, which is no flag of XLA's")]);
    }
    // `train` refuses them before its run directory exists.
    let out = r.root.join("refused-by-xla-flags");
    let train = ["train", "--algo", "sac", "--env", "Pendulum-v1", "--out", s(&out)];
    refused(
        &cmd(&train, &r.root).env("XLA_FLAGS", "-xla_cpu_enable_fast_math=false").output().unwrap(),
        &["two dashes"],
    );
    assert!(!out.exists(), "a run refused for its XLA_FLAGS left {}", out.display());
    refused(
        &with("--xla_cpu_experimental_onednn_fusion_type=dot,matmul"),
        &["--xla_cpu_experimental_onednn_fusion_type", "LIBRARY_FUSION_TYPE_DOT"],
    );
    let file = r.root.join("xla.flags");
    std::fs::write(&file, "--xla_cpu_enable_fast_math=false\n").unwrap();
    refused(
        &with(&format!("--flagfile={}", s(&file))),
        &["--flagfile", "reads no --flagfile", "XLA_FLAGS to the file's path"],
    );
    refused(&with("/no/such/xla.flags"), &["/no/such/xla.flags", "cannot be read"]);
    // What XLA accepts passes: bools in any case, the bare flag, a file of flags, enum names.
    for good in [
        "--xla_cpu_enable_fast_math=FALSE --xla_cpu_multi_thread_eigen",
        s(&file),
        "--xla_cpu_experimental_onednn_fusion_type=dot",
    ] {
        ok(&with(good));
    }
}

// ---------------------------------------------------------------------------------------------
// Item 8: errors that name the bad field, and leave nothing behind
// ---------------------------------------------------------------------------------------------

#[test]
fn errors_name_the_field_at_fault_and_a_refused_run_leaves_nothing() {
    refused_before_the_directory(
        &["--steps", "18446744073709551615"],
        &["steps = 18446744073709551615 is outside [1, 1000000000]"],
    );
    let o = {
        let root = tempfile::tempdir().unwrap();
        moderate(
            &["train", "--algo", "sac", "--env", "Hopper-v4", "--n-critics", "100000", "--out", "run"],
            root.path(),
        )
    };
    refused(&o, &["n_critics = 100000"]);
    assert!(!stderr(&o).contains("batch_size"), "{}", stderr(&o));
    // An existing empty directory stays empty (no .lock, no checkpoints/).
    let root = tempfile::tempdir().unwrap();
    let empty = root.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let o = moderate(
        &["train", "--algo", "sac", "--env", "Pendulum-v1", "--steps", "18446744073709551615", "--out", s(&empty)],
        root.path(),
    );
    refused(&o, &["steps"]);
    assert_eq!(std::fs::read_dir(&empty).unwrap().count(), 0);
}
