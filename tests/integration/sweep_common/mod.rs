//! Helpers of the `moderate sweep` tests (`sweep.rs`, `sweep_slurm.rs`): tiny Pendulum-v1
//! plans, their run directories, and what must equal between a run and its uninterrupted twin.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn moderate() -> Command {
    Command::new(env!("CARGO_BIN_EXE_moderate"))
}

/// The small config of every run here, as `--set` flags.
pub const SMALL: [&str; 9] = [
    "learning_starts=200",
    "batch_size=32",
    "buffer_size=3000",
    "actor_hidden=32,32",
    "critic_hidden=32,32",
    "eval_every=500",
    "eval_episodes=1",
    "log_every=100",
    "checkpoint_every=500",
];

/// `moderate sweep plan table1 --envs Pendulum-v1 --algos ALGOS --seeds 0,1 --steps STEPS` with
/// the small config, written to `out`.
pub fn plan(out: &Path, algos: &str, steps: u64) -> Output {
    let mut c = moderate();
    c.args([
        "sweep",
        "plan",
        "table1",
        "--envs",
        "Pendulum-v1",
        "--algos",
        algos,
        "--seeds",
        "0,1",
        "--steps",
        &steps.to_string(),
    ]);
    for s in SMALL {
        c.args(["--set", s]);
    }
    c.arg("--out").arg(out);
    c.output().unwrap()
}

pub fn ok(o: &Output) {
    assert!(
        o.status.success(),
        "exit {:?}:\n{}{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

pub fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// The run directories of a plan, in row order.
pub fn run_dirs(plan: &Path) -> Vec<PathBuf> {
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(plan.join("plan.json")).unwrap()).unwrap();
    manifest["runs"].as_array().unwrap().iter().map(|r| plan.join("runs").join(r["name"].as_str().unwrap())).collect()
}

pub fn last_logged_step(dir: &Path) -> u64 {
    std::fs::read_to_string(dir.join("metrics.csv"))
        .unwrap_or_default()
        .lines()
        .rev()
        .find_map(|l| l.split(',').next()?.parse().ok())
        .unwrap_or(0)
}

/// What must equal between a run and its uninterrupted twin: the final checkpoint's bytes, the
/// evaluations, and the training metrics without their two wall-clock columns.
pub fn outcome(dir: &Path) -> (Vec<u8>, String, Vec<String>) {
    let metrics = std::fs::read_to_string(dir.join("metrics.csv"))
        .unwrap()
        .lines()
        .map(|l| l.rsplitn(3, ',').nth(2).unwrap().to_string())
        .collect();
    (
        std::fs::read(dir.join("checkpoints/latest.safetensors")).unwrap(),
        std::fs::read_to_string(dir.join("evaluations.csv")).unwrap(),
        metrics,
    )
}
