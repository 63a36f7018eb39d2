//! What a user sees: `moderate train`'s progress lines when stderr is not a terminal (their
//! interval in steps and their fields), its end-of-run summary, `--quiet`, and `moderate eval`'s
//! `--env-seed` and `--agent-seed` (alias `--seed`).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

fn moderate(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_moderate"))
        .args(args)
        .current_dir(cwd)
        .env_remove("XLA_FLAGS")
        .output()
        .expect("the binary runs")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).to_string()
}

/// A tiny two-seed run of the small config: 300 steps, a log row (and so a progress line,
/// with `--progress-every 0`) every 50, `over` adding flags.
fn tiny(over: &[(&str, &str)]) -> Vec<String> {
    let mut flags =
        vec![("--seeds", "0,1"), ("--learning-starts", "100"), ("--log-every", "50"), ("--progress-every", "0")];
    flags.extend(over);
    crate::small::train_args("td3", "Pendulum-v1", 300, &flags)
}

struct Run {
    _dir: tempfile::TempDir,
    root: PathBuf,
    train: Output,
}

impl Run {
    fn ck(&self) -> String {
        self.root.join("run/checkpoints/latest.safetensors").to_str().unwrap().to_string()
    }
}

/// The run every test here reads (trained once, not quiet, stderr a pipe).
fn run() -> &'static Run {
    static RUN: OnceLock<Run> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().to_path_buf();
        // Evaluations every 100 steps, bias evaluations every 150.
        let args = tiny(&[("--out", "run"), ("--eval-every", "100"), ("--bias-every", "150")]);
        let train = moderate(&args.iter().map(String::as_str).collect::<Vec<_>>(), &root);
        assert!(train.status.success(), "{}", text(&train.stderr));
        Run { _dir: dir, root, train }
    })
}

/// `key=value` fields of a progress line.
fn fields(line: &str) -> Vec<(&str, &str)> {
    let rest = line.strip_prefix("progress ").expect("a progress line");
    rest.split(' ')
        .map(|f| f.split_once('=').unwrap_or_else(|| panic!("field {f:?} of {line:?} is not key=value")))
        .collect()
}

fn field<'a>(f: &[(&str, &'a str)], key: &str) -> Option<&'a str> {
    f.iter().find(|(k, _)| *k == key).map(|(_, v)| *v)
}

fn is_duration(s: &str) -> bool {
    let parts: Vec<&str> = s.split(':').collect();
    (2..=3).contains(&parts.len())
        && parts.iter().all(|p| !p.is_empty() && p.chars().all(|c| c.is_ascii_digit()))
        && parts[1..].iter().all(|p| p.len() == 2)
}

#[test]
fn progress_lines_come_every_log_every_steps_and_parse() {
    let err = text(&run().train.stderr);
    let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("progress ")).collect();
    let steps: Vec<u64> = lines
        .iter()
        .map(|l| {
            let f = fields(l);
            let (done, total) = field(&f, "step").unwrap().split_once('/').unwrap();
            assert_eq!(total, "300", "{l}");
            done.parse().unwrap()
        })
        .collect();
    assert_eq!(steps, vec![50, 100, 150, 200, 250, 300], "{err}");
    for l in &lines {
        let f = fields(l);
        let keys: Vec<&str> = f.iter().map(|(k, _)| *k).collect();
        assert_eq!(&keys[..6], ["step", "elapsed", "eta", "env_steps_per_s", "updates_per_s", "return"], "{l}");
        assert!(is_duration(field(&f, "elapsed").unwrap()), "{l}");
        let eta = field(&f, "eta").unwrap();
        assert!(eta == "?" || is_duration(eta), "{l}");
        for k in ["env_steps_per_s", "updates_per_s"] {
            let v = field(&f, k).unwrap();
            assert!(v == "?" || v.parse::<f64>().is_ok_and(|x| x >= 0.0), "{k}: {l}");
        }
        // One value per seed, in seed order; Pendulum's episodes last 200 steps.
        let returns: Vec<&str> = field(&f, "return").unwrap().split(',').collect();
        assert_eq!(returns.len(), 2, "{l}");
        let step: u64 = field(&f, "step").unwrap().split('/').next().unwrap().parse().unwrap();
        for r in returns {
            assert_eq!(r == "-", step < 200, "{l}");
            assert!(r == "-" || r.parse::<f64>().is_ok(), "{l}");
        }
        // The last evaluation (every 100 steps before the end) and bias evaluation (every 150).
        let eval_step = field(&f, "eval_step").map(|s| s.parse::<u64>().unwrap());
        assert_eq!(eval_step, (step >= 100).then(|| (step / 100 * 100).min(200)), "{l}");
        if eval_step.is_some() {
            assert_eq!(field(&f, "eval").unwrap().split(',').filter(|v| v.parse::<f64>().is_ok()).count(), 2, "{l}");
        }
        let bias_step = field(&f, "bias_step").map(|s| s.parse::<u64>().unwrap());
        assert_eq!(bias_step, (step >= 150).then(|| step / 150 * 150), "{l}");
        if bias_step.is_some() {
            for k in ["bias", "normalised_bias"] {
                assert_eq!(
                    field(&f, k).unwrap().split(',').filter(|v| v.parse::<f64>().is_ok()).count(),
                    2,
                    "{k}: {l}"
                );
            }
        }
    }
}

#[test]
fn the_end_of_run_summary_is_on_stderr_and_stdout_is_the_json_line() {
    let r = run();
    let out = text(&r.train.stdout);
    assert_eq!(out.lines().count(), 1, "stdout: {out}");
    let summary: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let err = text(&r.train.stderr);
    for (k, seed) in [0, 1].into_iter().enumerate() {
        let mean = summary["final_eval"][k][1].as_f64().unwrap();
        assert!(
            err.contains(&format!("seed {seed} {mean:.1} ±")),
            "seed {seed}'s final evaluation {mean:.1} not in:\n{err}"
        );
    }
    let head =
        format!("td3 on Pendulum-v1, seed(s) 0,1: finished at step 300/300 per seed, {} updates", summary["updates"]);
    assert!(err.contains(&head), "{head:?} not in:\n{err}");
    for part in [
        "final evaluation (1 episode per seed)",
        "wall time ",
        "updates/s",
        "peak RSS ",
        "metrics.csv",
        "bias.csv",
        "moderate eval --checkpoint ",
    ] {
        assert!(err.contains(part), "{part:?} not in:\n{err}");
    }
}

#[test]
fn quiet_shows_neither_progress_nor_the_summary() {
    let dir = tempfile::tempdir().unwrap();
    let mut args = tiny(&[("--out", "run")]);
    args.push("--quiet".into());
    let o = moderate(&args.iter().map(String::as_str).collect::<Vec<_>>(), dir.path());
    assert!(o.status.success(), "{}", text(&o.stderr));
    let err = text(&o.stderr);
    assert!(!err.contains("progress ") && !err.contains("final evaluation") && !err.contains("wall time"), "{err}");
    assert_eq!(text(&o.stdout).lines().count(), 1);
}

#[test]
fn a_bad_progress_interval_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let o = moderate(&["train", "--algo", "td3", "--env", "Pendulum-v1", "--progress-every", "-1"], dir.path());
    let err = text(&o.stderr);
    assert!(!o.status.success() && err.contains("--progress-every") && err.contains("-1"), "{err}");
    assert!(std::fs::read_dir(dir.path()).unwrap().next().is_none(), "a run directory was created");
}

/// `moderate eval` on the run's checkpoint: (stdout, the JSON line).
fn eval(args: &[&str]) -> (String, serde_json::Value) {
    let r = run();
    let ck = r.ck();
    let mut all = vec!["eval", "--checkpoint", &ck];
    all.extend(args);
    let o = moderate(&all, &r.root);
    assert!(o.status.success(), "{args:?}: {}", text(&o.stderr));
    let out = text(&o.stdout);
    let json = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    (out, json)
}

fn returns(json: &serde_json::Value) -> Vec<f64> {
    json["returns"].as_array().unwrap().iter().map(|r| r.as_f64().unwrap()).collect()
}

#[test]
fn env_seed_picks_the_episodes_and_the_same_value_repeats_them() {
    let (a, ja) = eval(&["--episodes", "2", "--env-seed", "5"]);
    let (b, _) = eval(&["--episodes", "2", "--env-seed", "5"]);
    assert_eq!(a, b, "the same --env-seed gave other episodes");
    assert_eq!(ja["reset_seeds"], serde_json::json!([5, 6]));
    assert_eq!(ja["env_seed"], 5);
    // Episode i of --env-seed N is episode 0 of --env-seed N+i.
    let (_, jc) = eval(&["--episodes", "1", "--env-seed", "6"]);
    assert_eq!(returns(&jc)[0], returns(&ja)[1]);
    // Another value, other episodes.
    let (_, jd) = eval(&["--episodes", "2", "--env-seed", "7"]);
    assert_ne!(returns(&jd), returns(&ja));
    // Without it, the seeds are as before it existed: derived from the agent seed.
    let (_, je) = eval(&["--episodes", "2"]);
    let before: Vec<u64> = (0..2)
        .map(|i| moderate::episodes::episode_seed(0, moderate::episodes::EpisodeKind::CheckpointEval, i))
        .collect();
    assert_eq!(je["reset_seeds"], serde_json::json!(before));
    assert_eq!(je["env_seed"], serde_json::Value::Null);
}

#[test]
fn agent_seed_picks_the_trained_seed_and_seed_is_its_alias() {
    let (a, ja) = eval(&["--episodes", "1", "--env-seed", "3", "--agent-seed", "1"]);
    let (b, _) = eval(&["--episodes", "1", "--env-seed", "3", "--seed", "1"]);
    assert_eq!(a, b, "--seed is not --agent-seed");
    assert_eq!(ja["agent_seed"], 1);
    let (_, j0) = eval(&["--episodes", "1", "--env-seed", "3", "--agent-seed", "0"]);
    assert_eq!(j0["agent_seed"], 0);
    assert_ne!(returns(&j0), returns(&ja), "seed 0's actor and seed 1's gave the same return");
    let r = run();
    for flag in ["--agent-seed", "--seed"] {
        let o = moderate(&["eval", "--checkpoint", &r.ck(), flag, "9"], &r.root);
        assert!(
            !o.status.success() && text(&o.stderr).contains("seed 9 was not trained"),
            "{flag}: {}",
            text(&o.stderr)
        );
    }
}
