//! The `moderate` binary on bad input: every mistake is a clear error naming what is wrong,
//! given before any work (no run directory is created), never a panic. Plus eval/export on a
//! real (tiny) run, and refusals of corrupt or mismatched checkpoints.

use crate::small;
use std::path::Path;
use std::process::{Command, Output};

fn moderate(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_moderate")).args(args).current_dir(cwd).output().expect("the binary runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

/// Fails with a message containing every `needle`, and leaves `cwd` empty.
fn refused(args: &[&str], needles: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let o = moderate(args, dir.path());
    let err = stderr(&o);
    assert!(!o.status.success(), "{args:?} succeeded");
    assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
    for n in needles {
        assert!(err.contains(n), "{args:?}: error does not mention `{n}`:\n{err}");
    }
    let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert!(left.is_empty(), "{args:?} left files behind: {left:?}");
}

#[test]
fn bad_training_input_is_refused_before_any_work() {
    refused(&["train", "--algo", "sacc", "--env", "Hopper-v4"], &["sacc", "mpg-sd"]);
    refused(&["train", "--algo", "sac", "--env", "Hoper-v4"], &["Hoper-v4", "Hopper-v4"]);
    refused(&["train", "--algo", "mac", "--env", "Hopper-v4", "--omega", "1.5"], &["omega", "1.5"]);
    refused(&["train", "--algo", "mac", "--env", "Hopper-v4", "--omega", "-0.1"], &["omega"]);
    refused(&["train", "--algo", "mac", "--env", "Hopper-v4", "--expectile", "1"], &["expectile"]);
    refused(&["train", "--algo", "mac", "--env", "Hopper-v4", "--expectile", "0"], &["expectile"]);
    // A field the algorithm does not read: it would change the run's config and nothing else.
    refused(
        &["train", "--algo", "td3", "--env", "Hopper-v4", "--omega", "0.2"],
        &["omega = 0.2 has no effect on td3", "--algo mpg-sd"],
    );
    refused(
        &["train", "--algo", "sac", "--env", "Hopper-v4", "--batch-size", "512", "--learning-starts", "100"],
        &["batch_size", "learning_starts"],
    );
    refused(
        &["train", "--algo", "sac", "--env", "Hopper-v4", "--batch-size", "512", "--buffer-size", "100"],
        &["batch_size"],
    );
    refused(&["train", "--env", "Hopper-v4"], &["--algo"]);
    refused(
        &["train", "--algo", "sac", "--env", "Hopper-v4", "--env-options", "ctrl_cost_weigth=0.1"],
        &["ctrl_cost_weigth"],
    );
}

#[test]
fn a_config_file_with_an_unknown_key_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("bad.toml");
    std::fs::write(&cfg, "algo = \"mac\"\nenv = \"Hopper-v4\"\nomegaa = 0.3\n").unwrap();
    let o = moderate(
        &["train", "--config", cfg.to_str().unwrap(), "--out", dir.path().join("run").to_str().unwrap()],
        dir.path(),
    );
    let err = stderr(&o);
    assert!(!o.status.success());
    assert!(err.contains("omegaa") && err.contains("bad.toml"), "{err}");
    assert!(!dir.path().join("run").exists());
}

#[test]
fn eval_export_and_checkpoint_refusals_on_a_tiny_run() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let run_s = run.to_str().unwrap();
    let small = |algo: &str, out: &str| {
        let mut args = small::train_args(algo, "Pendulum-v1", 300, &[("--out", out)]);
        args.push("--quiet".into());
        args
    };
    let td3 = small("td3", run_s);
    let args: Vec<&str> = td3.iter().map(String::as_str).collect();
    // At XLA's default thread count (one per CPU of the affinity mask), which users run and
    // `scripts/test` sets aside for its other processes (PJRT_NPROC=1 there).
    let mut default_threads = Command::new(env!("CARGO_BIN_EXE_moderate"));
    default_threads.args(&args).current_dir(dir.path()).env_remove("PJRT_NPROC").env_remove("NPROC");
    let o = default_threads.output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["matmuls"]["xla_threads"], graphs::pjrt::threads::affinity().len(), "{summary}");
    for f in [
        "config.toml",
        "metrics.csv",
        "metrics.jsonl",
        "evaluations.csv",
        "summary.json",
        "checkpoints/latest.safetensors",
    ] {
        assert!(run.join(f).exists(), "run directory lacks {f}");
    }
    // A second train into the same directory is refused (it would mix two runs).
    let o = moderate(&args, dir.path());
    assert!(!o.status.success() && stderr(&o).contains("already holds a run"), "{}", stderr(&o));

    let ck = run.join("checkpoints/latest.safetensors");
    let ck_s = ck.to_str().unwrap();
    let o = moderate(&["eval", "--checkpoint", ck_s, "--episodes", "2"], dir.path());
    assert!(o.status.success(), "{}", stderr(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    let last: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert_eq!(last["episodes"], 2);
    assert!(last["mean_return"].as_f64().unwrap().is_finite());
    let o = moderate(&["eval", "--checkpoint", ck_s, "--seed", "9"], dir.path());
    assert!(!o.status.success() && stderr(&o).contains("seed 9"), "{}", stderr(&o));

    let actor = dir.path().join("actor.safetensors");
    let o = moderate(&["export", "--checkpoint", ck_s, "--out", actor.to_str().unwrap()], dir.path());
    assert!(o.status.success(), "{}", stderr(&o));
    let a = moderate::checkpoint::Checkpoint::load_any(&actor).unwrap();
    assert_eq!(a.tensors["l0.w"].shape, vec![3, 32]);
    assert_eq!(a.metadata["kind"], "deterministic");

    // A corrupt checkpoint is refused by name, for eval and for resume.
    let mut bytes = std::fs::read(&ck).unwrap();
    let n = bytes.len();
    bytes[n - 10] ^= 0x40;
    let bad = dir.path().join("bad.safetensors");
    std::fs::write(&bad, &bytes).unwrap();
    let o = moderate(&["eval", "--checkpoint", bad.to_str().unwrap()], dir.path());
    assert!(!o.status.success() && stderr(&o).contains("bad.safetensors"), "{}", stderr(&o));
    let truncated = dir.path().join("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..n / 2]).unwrap();
    let o = moderate(&["eval", "--checkpoint", truncated.to_str().unwrap()], dir.path());
    assert!(!o.status.success() && stderr(&o).contains("truncated"), "{}", stderr(&o));

    // A checkpoint of another algorithm placed in this run is refused, naming both.
    let other = dir.path().join("other");
    let sac = small("sac", other.to_str().unwrap());
    assert!(moderate(&sac.iter().map(String::as_str).collect::<Vec<_>>(), dir.path()).status.success());
    std::fs::copy(other.join("checkpoints/latest.safetensors"), &ck).unwrap();
    let o = moderate(&["train", "--resume", run_s, "--steps", "400"], dir.path());
    let err = stderr(&o);
    assert!(!o.status.success() && err.contains("sac") && err.contains("td3"), "{err}");
    // Resume takes no other config flags.
    let o = moderate(&["train", "--resume", other.to_str().unwrap(), "--omega", "0.5"], dir.path());
    assert!(!o.status.success() && stderr(&o).contains("only --steps"), "{}", stderr(&o));
    // Extending a finished run continues it.
    let o = moderate(&["train", "--resume", other.to_str().unwrap(), "--steps", "400", "--quiet"], dir.path());
    assert!(o.status.success(), "{}", stderr(&o));
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(other.join("summary.json")).unwrap()).unwrap();
    assert_eq!(s["steps"], 400);
}

#[test]
fn ctrl_c_writes_a_checkpoint_and_the_run_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let child = Command::new(env!("CARGO_BIN_EXE_moderate"))
        .args(small::train_args(
            "sac",
            "Pendulum-v1",
            1_000_000,
            &[("--learning-starts", "100"), ("--log-every", "50")],
        ))
        .args(["--quiet", "--out"])
        .arg(&run)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Wait until it is training (training rows appear), then interrupt it as Ctrl-C does.
    let t0 = std::time::Instant::now();
    loop {
        let rows = std::fs::read_to_string(run.join("metrics.csv")).unwrap_or_default();
        if rows.lines().filter(|l| l.split(',').nth(4).is_some_and(|c| !c.is_empty())).count() >= 2 {
            break;
        }
        assert!(t0.elapsed().as_secs() < 120, "training did not start");
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    let status = Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap();
    assert!(status.success());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(75), "exit after Ctrl-C: {err}");
    assert!(err.contains("interrupted by SIGINT at step"), "{err}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["interrupted"], true);
    let stopped = summary["steps"].as_u64().unwrap();
    assert!(stopped > 100 && stopped < 1_000_000);
    let o = moderate(
        &["train", "--resume", run.to_str().unwrap(), "--steps", &(stopped + 50).to_string(), "--quiet"],
        dir.path(),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["steps"].as_u64().unwrap(), stopped + 50);
    assert_eq!(summary["interrupted"], false);
}
