//! The binary's input and output edges: `export --out` never replaces what is not its to
//! replace, a reader that stops early (`| head`) is not a crash, `XLA_FLAGS` from the
//! environment is checked before the plugin can abort on it, repeated list flags and files that
//! are not checkpoints are refused by name; `eval --policy` of an export repeats `eval
//! --checkpoint`, and bad policy files, `--format` values and flag pairs are refused by name.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

fn cmd(args: &[&str], cwd: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_moderate"));
    c.args(args).current_dir(cwd).env_remove("XLA_FLAGS");
    c
}

fn moderate(args: &[&str], cwd: &Path) -> Output {
    cmd(args, cwd).output().expect("the binary runs")
}

/// Runs with stdout a pipe whose reading end is already closed, as after `| head -1` exits.
fn into_closed_pipe(args: &[&str], cwd: &Path) -> Output {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    cmd(args, cwd).stdout(writer).stderr(Stdio::piped()).output().expect("the binary runs")
}

/// Runs, but kills the process after `limit` (an open of a fifo would block forever).
fn with_deadline(args: &[&str], cwd: &Path, limit: Duration) -> Output {
    let mut child = cmd(args, cwd).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed() > limit {
            child.kill().unwrap();
            let o = child.wait_with_output().unwrap();
            panic!("{args:?} still running after {limit:?}; stderr:\n{}", stderr(&o));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

/// Fails with an error that contains every needle, and is no panic.
fn assert_refused(o: &Output, needles: &[&str]) {
    let err = stderr(o);
    assert!(!o.status.success(), "succeeded; stderr:\n{err}");
    assert!(!err.contains("panicked"), "panicked:\n{err}");
    for n in needles {
        assert!(err.contains(n), "error does not mention `{n}`:\n{err}");
    }
}

fn mkfifo(path: &Path) {
    assert!(Command::new("mkfifo").arg(path).status().unwrap().success());
}

fn is_fifo(path: &Path) -> bool {
    use std::os::unix::fs::FileTypeExt;
    std::fs::symlink_metadata(path).unwrap().file_type().is_fifo()
}

/// One tiny TD3 run shared by the tests, trained with stdout closed; its output is kept.
struct Run {
    _dir: tempfile::TempDir,
    root: PathBuf,
    train: Output,
}

impl Run {
    fn dir(&self) -> PathBuf {
        self.root.join("run")
    }
    fn ck(&self) -> PathBuf {
        self.dir().join("checkpoints/latest.safetensors")
    }
}

fn run() -> &'static Run {
    static RUN: OnceLock<Run> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().to_path_buf();
        let out = root.join("run");
        let mut args = crate::small::train_args("td3", "Pendulum-v1", 300, &[("--out", out.to_str().unwrap())]);
        args.push("--quiet".into());
        let train = into_closed_pipe(&args.iter().map(String::as_str).collect::<Vec<_>>(), &root);
        assert!(out.join("checkpoints/latest.safetensors").exists(), "no checkpoint: {}", stderr(&train));
        Run { _dir: dir, root, train }
    })
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

// ---------------------------------------------------------------------------------------------
// Item 1: export --out
// ---------------------------------------------------------------------------------------------

#[test]
fn export_refuses_an_out_that_is_not_a_regular_file() {
    let r = run();
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("null");
    mkfifo(&fifo);
    let o =
        with_deadline(&["export", "--checkpoint", s(&r.ck()), "--out", s(&fifo)], dir.path(), Duration::from_secs(60));
    assert_refused(&o, &[s(&fifo), "fifo"]);
    assert!(is_fifo(&fifo), "the fifo was replaced");
    // Through a symlink, the same.
    let link = dir.path().join("link");
    std::os::unix::fs::symlink(&fifo, &link).unwrap();
    let o =
        with_deadline(&["export", "--checkpoint", s(&r.ck()), "--out", s(&link)], dir.path(), Duration::from_secs(60));
    assert_refused(&o, &[s(&link), "fifo"]);
    assert!(is_fifo(&fifo) && std::fs::symlink_metadata(&link).unwrap().file_type().is_symlink());
    // A directory.
    let o = moderate(&["export", "--checkpoint", s(&r.ck()), "--out", s(dir.path())], dir.path());
    assert_refused(&o, &[s(dir.path()), "directory"]);
    // No temporary file is left anywhere.
    let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(names.len(), 2, "{names:?}");
}

#[test]
fn export_through_a_symlink_writes_its_target() {
    let r = run();
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("actor.safetensors");
    // Not an exported actor: replaced only when asked (the output guard).
    std::fs::write(&target, b"old").unwrap();
    let link = dir.path().join("link.safetensors");
    std::os::unix::fs::symlink("actor.safetensors", &link).unwrap();
    let o = moderate(&["export", "--checkpoint", s(&r.ck()), "--out", s(&link), "--overwrite"], dir.path());
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(std::fs::symlink_metadata(&link).unwrap().file_type().is_symlink(), "the symlink was replaced");
    let a = moderate::checkpoint::Checkpoint::load_any(&target).unwrap();
    assert_eq!(a.metadata["kind"], "deterministic");
    // A symlink to nothing is refused, naming both.
    let dangling = dir.path().join("dangling");
    std::os::unix::fs::symlink("nowhere/actor.safetensors", &dangling).unwrap();
    let o = moderate(&["export", "--checkpoint", s(&r.ck()), "--out", s(&dangling)], dir.path());
    assert_refused(&o, &[s(&dangling), "nowhere/actor.safetensors"]);
}

#[test]
fn export_never_overwrites_a_checkpoint() {
    let r = run();
    let before = std::fs::read(r.ck()).unwrap();
    let o = moderate(&["export", "--checkpoint", s(&r.ck()), "--out", s(&r.ck())], &r.root);
    assert_refused(&o, &["latest.safetensors", "--checkpoint"]);
    // The same file by another name (relative path, hard link).
    let o = moderate(
        &["export", "--checkpoint", s(&r.ck()), "--out", "run/checkpoints/../checkpoints/latest.safetensors"],
        &r.root,
    );
    assert_refused(&o, &["latest.safetensors"]);
    let hard = r.root.join("hard.safetensors");
    std::fs::hard_link(r.ck(), &hard).unwrap();
    let o = moderate(&["export", "--checkpoint", s(&r.ck()), "--out", s(&hard)], &r.root);
    assert_refused(&o, &["hard.safetensors"]);
    std::fs::remove_file(&hard).unwrap();
    // A new file in a run's checkpoints/ directory.
    let beside = r.dir().join("checkpoints/actor.safetensors");
    let o = moderate(&["export", "--checkpoint", s(&r.ck()), "--out", s(&beside)], &r.root);
    assert_refused(&o, &["checkpoints", "actor.safetensors"]);
    assert!(!beside.exists());
    // A copy of a checkpoint elsewhere.
    let copy = r.root.join("copy.safetensors");
    std::fs::copy(r.ck(), &copy).unwrap();
    let o = moderate(&["export", "--checkpoint", s(&r.ck()), "--out", s(&copy)], &r.root);
    assert_refused(&o, &["copy.safetensors", "checkpoint"]);
    assert_eq!(std::fs::read(&copy).unwrap(), before);
    assert_eq!(std::fs::read(r.ck()).unwrap(), before, "the training checkpoint changed");
    // The run still resumes.
    let o = moderate(&["train", "--resume", s(&r.dir()), "--steps", "300", "--quiet"], &r.root);
    assert!(o.status.success(), "{}", stderr(&o));
    // An earlier export is replaced.
    let actor = r.root.join("again.safetensors");
    for _ in 0..2 {
        let o = moderate(&["export", "--checkpoint", s(&r.ck()), "--out", s(&actor)], &r.root);
        assert!(o.status.success(), "{}", stderr(&o));
    }
}

// ---------------------------------------------------------------------------------------------
// Item 10: XLA_FLAGS
// ---------------------------------------------------------------------------------------------

#[test]
fn an_unknown_xla_flag_is_refused_by_name_before_the_plugin_aborts() {
    let r = run();
    let ck = r.ck();
    let eval = ["eval", "--checkpoint", s(&ck), "--episodes", "1"];
    let o =
        cmd(&eval, &r.root).env("XLA_FLAGS", "--xla_cpu_enable_fast_math=false --xla_bogus_flag=1").output().unwrap();
    assert_refused(&o, &["XLA_FLAGS", "--xla_bogus_flag", "unset XLA_FLAGS"]);
    assert!(!stderr(&o).contains("xla_cpu_enable_fast_math"), "a known flag was named:\n{}", stderr(&o));
    // Known flags pass.
    let o = cmd(&eval, &r.root).env("XLA_FLAGS", "--xla_cpu_enable_fast_math=false").output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
}

// ---------------------------------------------------------------------------------------------
// Item 12: a closed stdout
// ---------------------------------------------------------------------------------------------

/// Exits 0 with nothing on stderr.
fn assert_quiet(o: &Output, what: &str) {
    assert!(o.status.success() && o.stderr.is_empty(), "{what}: {:?}\n{}", o.status, stderr(o));
}

#[test]
fn a_closed_stdout_ends_each_command_quietly() {
    let r = run();
    assert_quiet(&r.train, "train");
    assert!(r.dir().join("summary.json").exists());
    assert_quiet(&into_closed_pipe(&["env", "list"], &r.root), "env list");
    assert_quiet(&into_closed_pipe(&["env", "info", "Hopper-v4"], &r.root), "env info");
    assert_quiet(&into_closed_pipe(&["eval", "--checkpoint", s(&r.ck()), "--episodes", "1"], &r.root), "eval");
    let actor = r.root.join("piped.safetensors");
    assert_quiet(&into_closed_pipe(&["export", "--checkpoint", s(&r.ck()), "--out", s(&actor)], &r.root), "export");
    assert_quiet(&into_closed_pipe(&["eval", "--policy", s(&actor), "--episodes", "1"], &r.root), "eval --policy");
}

// ---------------------------------------------------------------------------------------------
// Item 13: repeated list flags, files that are not checkpoints
// ---------------------------------------------------------------------------------------------

#[test]
fn a_list_flag_given_twice_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    // The env is misspelt so that, were the flags accepted, the run would stop right after.
    let base = ["train", "--algo", "sac", "--env", "Hoper-v4"];
    for extra in [
        &["--seed", "1", "--seeds", "2"][..],
        &["--seeds", "1", "--seeds", "2"],
        &["--actor-hidden", "8", "--actor-hidden", "8"],
        &["--critic-hidden", "8", "--critic-hidden", "8"],
        &["--env-options", "ctrl_cost_weight=0.1", "--env-options", "reset_noise_scale=0.1"],
    ] {
        let args: Vec<&str> = base.iter().chain(extra).copied().collect();
        let o = moderate(&args, dir.path());
        assert_refused(&o, &[extra[0].trim_end_matches('s'), "multiple times"]);
    }
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

#[test]
fn a_directory_fifo_or_exported_actor_is_no_checkpoint() {
    let r = run();
    let dir = tempfile::tempdir().unwrap();
    let o = moderate(&["eval", "--checkpoint", s(&r.dir())], dir.path());
    assert_refused(&o, &[s(&r.dir()), "is a directory", "checkpoints/latest.safetensors"]);
    assert!(!stderr(&o).contains("os error 19"), "{}", stderr(&o));
    let fifo = dir.path().join("fifo");
    mkfifo(&fifo);
    let o = with_deadline(
        &["export", "--checkpoint", s(&fifo), "--out", "a.safetensors"],
        dir.path(),
        Duration::from_secs(60),
    );
    assert_refused(&o, &[s(&fifo), "fifo"]);
    // An exported actor is plain safetensors, without the checksum and format version.
    let actor = dir.path().join("actor.safetensors");
    let o = moderate(&["export", "--checkpoint", s(&r.ck()), "--out", s(&actor)], dir.path());
    assert!(o.status.success(), "{}", stderr(&o));
    let o = moderate(&["eval", "--checkpoint", s(&actor)], dir.path());
    assert_refused(&o, &[s(&actor), "format_version", "checksum"]);
}

// ---------------------------------------------------------------------------------------------
// Issue 13: eval --policy, export --format
// ---------------------------------------------------------------------------------------------

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).to_string()
}

/// The last line of an eval's stdout, as JSON.
fn eval_json(o: &Output) -> serde_json::Value {
    assert!(o.status.success(), "{}", stderr(o));
    serde_json::from_str(stdout(o).lines().last().expect("a line")).expect("the last line is JSON")
}

fn exported(r: &Run, dir: &Path) -> PathBuf {
    let actor = dir.join("actor.safetensors");
    let o = moderate(&["export", "--checkpoint", s(&r.ck()), "--out", s(&actor)], dir);
    assert!(o.status.success(), "{}", stderr(&o));
    actor
}

#[test]
fn eval_of_an_exported_policy_repeats_eval_of_its_checkpoint() {
    let r = run();
    let dir = tempfile::tempdir().unwrap();
    let actor = exported(r, dir.path());
    let ck = r.ck();
    for env_seed in [None, Some("7")] {
        let mut from_ck = vec!["eval", "--checkpoint", s(&ck), "--episodes", "2"];
        let mut from_policy = vec!["eval", "--policy", s(&actor), "--episodes", "2"];
        if let Some(n) = env_seed {
            from_ck.extend(["--env-seed", n]);
            from_policy.extend(["--env-seed", n]);
        }
        let (ck, policy) = (moderate(&from_ck, dir.path()), moderate(&from_policy, dir.path()));
        let (a, b) = (eval_json(&ck), eval_json(&policy));
        for key in ["agent_seed", "env_seed", "reset_seeds", "episodes"] {
            assert_eq!(a[key], b[key], "{key} ({env_seed:?})");
        }
        assert_eq!(a["returns"].as_array().unwrap().len(), 2);
        // The policy runs in f64 from the f32 weights, the compiled actor in f32; the actions
        // differ by f32 rounding, far below what changes a return at this precision.
        for (x, y) in a["returns"].as_array().unwrap().iter().zip(b["returns"].as_array().unwrap()) {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!((x - y).abs() <= 1e-6 * x.abs().max(1.0), "returns {x} (checkpoint) vs {y} (policy), {env_seed:?}");
        }
        // The per-episode lines name the same episodes.
        let heads =
            |o: &Output| stdout(o).lines().map(|l| l.split(':').next().unwrap().to_string()).collect::<Vec<_>>();
        assert_eq!(heads(&ck), heads(&policy));
        assert!(stdout(&policy).starts_with("episode 0 (reset seed "), "{}", stdout(&policy));
    }
    // Other env seeds give other episodes (the comparison above is not of constants).
    let other = moderate(&["eval", "--policy", s(&actor), "--episodes", "2", "--env-seed", "8"], dir.path());
    let base = moderate(&["eval", "--policy", s(&actor), "--episodes", "2", "--env-seed", "7"], dir.path());
    assert_ne!(eval_json(&other)["returns"][0], eval_json(&base)["returns"][0]);
}

#[test]
fn a_bad_policy_or_flag_is_refused_by_name() {
    let r = run();
    let dir = tempfile::tempdir().unwrap();
    let actor = exported(r, dir.path());
    let eval = |path: &Path| moderate(&["eval", "--policy", s(path), "--episodes", "1"], dir.path());
    // A missing file, a checkpoint, a truncated export, a file that is not safetensors.
    let missing = dir.path().join("missing.safetensors");
    assert_refused(&eval(&missing), &[s(&missing)]);
    assert_refused(&eval(&r.ck()), &[s(&r.ck()), "is a moderate checkpoint", "moderate export --checkpoint"]);
    let bytes = std::fs::read(&actor).unwrap();
    let truncated = dir.path().join("truncated.safetensors");
    for n in [4, bytes.len() / 2, bytes.len() - 1] {
        std::fs::write(&truncated, &bytes[..n]).unwrap();
        assert_refused(&eval(&truncated), &[s(&truncated), "truncated"]);
    }
    let garbage = dir.path().join("garbage.safetensors");
    std::fs::write(&garbage, b"these bytes are not a safetensors file").unwrap();
    assert_refused(&eval(&garbage), &[s(&garbage), "safetensors"]);
    let onnx = dir.path().join("actor.onnx");
    let o = moderate(&["export", "--checkpoint", s(&r.ck()), "--out", s(&onnx), "--format", "onnx"], dir.path());
    assert!(o.status.success() && stdout(&o).contains("ONNX"), "{}", stderr(&o));
    assert_eq!(&std::fs::read(&onnx).unwrap()[..2], &[0x08, 0x07], "ModelProto starts with ir_version 7");
    assert_refused(&eval(&onnx), &[s(&onnx), "an ONNX model is for ONNX runtimes"]);
    // Exactly one of --checkpoint and --policy; --agent-seed belongs to --checkpoint.
    let both = moderate(&["eval", "--policy", s(&actor), "--checkpoint", s(&r.ck())], dir.path());
    assert_refused(&both, &["--policy", "--checkpoint", "cannot be used with"]);
    assert_refused(&moderate(&["eval", "--episodes", "1"], dir.path()), &["--checkpoint", "required"]);
    let seed = moderate(&["eval", "--policy", s(&actor), "--agent-seed", "0"], dir.path());
    assert_refused(&seed, &["--policy", "--agent-seed"]);
    // An unknown format, and an ONNX export over the checkpoint.
    let o = moderate(&["export", "--checkpoint", s(&r.ck()), "--out", "a.tflite", "--format", "tflite"], dir.path());
    assert_refused(&o, &["tflite", "--format", "safetensors", "onnx"]);
    let before = std::fs::read(r.ck()).unwrap();
    let o = moderate(&["export", "--checkpoint", s(&r.ck()), "--out", s(&r.ck()), "--format", "onnx"], dir.path());
    assert_refused(&o, &["latest.safetensors", "--checkpoint"]);
    assert_eq!(std::fs::read(r.ck()).unwrap(), before, "the checkpoint changed");
}
