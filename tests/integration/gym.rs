//! Runs on `gym:` envs, through the Python worker the run owns (envs/src/gym): a run trains,
//! evaluates and repeats itself bit for bit on Gymnasium's Pendulum-v1; an env class of the
//! user's (`gym:module:Class`, found on PYTHONPATH) that raises or is killed ends the run with
//! an error naming the env, the step and the Python's last words, the last checkpoint intact
//! and resumable; what cannot be trained on is refused before the run directory exists.

use crate::small;
use std::path::Path;
use std::process::{Command, Output};

/// A user's own module: `Faulty` fails at its `fail_at`-th step since it was made, by raising
/// (`mode=1`), by killing its own process (`mode=2`, the worker dies as under `kill -9`) or by
/// hanging (`mode=3`);
/// with `stochastic=true` its observations ignore the reset's seed. `Unbounded` has an action
/// Box without bounds.
const USER_ENVS: &str = r#"
import os, signal, time
import numpy as np
import gymnasium as gym

class Faulty(gym.Env):
    def __init__(self, fail_at=10**9, mode=1, stochastic=False):
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
        self.action_space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
        self.fail_at, self.mode, self.t = int(fail_at), int(mode), 0
        self.stochastic = stochastic

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        if self.stochastic:
            self.np_random = np.random.default_rng()
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), {}

    def step(self, action):
        self.t += 1
        # What an env prints, from Python or from C, must not reach the frames.
        print("a line on stdout")
        os.write(1, b"bytes on file descriptor 1\n")
        if self.t == self.fail_at:
            if self.mode == 1:
                raise RuntimeError("the env broke on purpose")
            if self.mode == 3:
                while True:
                    time.sleep(1)
            os.kill(os.getpid(), signal.SIGKILL)
        obs = self.np_random.uniform(-1, 1, 3).astype(np.float32)
        return obs, float(-abs(action[0])), False, False, {}

class Unbounded(Faulty):
    def __init__(self):
        super().__init__()
        self.action_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)

gym.register(id="UserReach-v0", entry_point="user_envs:Faulty", max_episode_steps=20)

class Keyed(Faulty):
    def __init__(self):
        super().__init__()
        self.observation_space = gym.spaces.Dict({"x": gym.spaces.Box(-1.0, 1.0, (3,), np.float32)})
"#;

fn moderate(python_path: Option<&Path>, args: &[String]) -> Output {
    command(python_path, args).output().unwrap()
}

fn command(python_path: Option<&Path>, args: &[String]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_moderate"));
    c.args(args);
    if let Some(p) = python_path {
        c.env("PYTHONPATH", p);
    }
    c
}

fn text_of(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn a_run_on_gymnasiums_pendulum_trains_evaluates_and_repeats_bit_for_bit() {
    let tmp = tempfile::tempdir().unwrap();
    let run = |name: &str| {
        let out = tmp.path().join(name);
        let over = [("--out", out.to_str().unwrap()), ("--checkpoint-every", "400")];
        let o = moderate(None, &small::train_args("sac", "gym:Pendulum-v1", 400, &over));
        assert!(o.status.success(), "{}", stderr(&o));
        out
    };
    let (a, b) = (run("a"), run("b"));
    // Two seeds in one worker: seed 0's first episode (random actions, learning starts at
    // step 200) is the single-seed run's, seed 1's another.
    let two = tmp.path().join("two");
    let over = [("--out", two.to_str().unwrap()), ("--seeds", "0,1")];
    let o = moderate(None, &small::train_args("sac", "gym:Pendulum-v1", 200, &over));
    assert!(o.status.success(), "{}", stderr(&o));
    let first_episode = |d: &Path, seed: &str| -> String {
        let text = std::fs::read_to_string(d.join("metrics.csv")).unwrap();
        let row = text.lines().find(|l| l.starts_with(&format!("200,{seed},"))).unwrap_or_else(|| panic!("{text}"));
        row.split(',').nth(2).unwrap().to_string()
    };
    assert_eq!(first_episode(&two, "0"), first_episode(&a, "0"));
    assert_ne!(first_episode(&two, "1"), first_episode(&a, "0"));
    // metrics.csv without its last two columns, the timings (perf/updates_per_s, perf/env_steps_per_s).
    let metrics = |d: &Path| -> Vec<String> {
        let text = std::fs::read_to_string(d.join("metrics.csv")).unwrap();
        text.lines().map(|l| l.rsplitn(3, ',').nth(2).unwrap().to_string()).collect()
    };
    assert!(metrics(&a).len() > 2 && metrics(&a)[0].ends_with("train/mean_protester_v"), "{:?}", metrics(&a));
    let config = std::fs::read_to_string(a.join("config.toml")).unwrap();
    assert!(config.contains("env = \"gym:Pendulum-v1\""), "{config}");
    // Seeded resets and a deterministic env: the second run is the first.
    assert_eq!(metrics(&a), metrics(&b));
    // The run records what ran its env: the Python, the versions it reported, the spaces.
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("summary.json")).unwrap()).unwrap();
    let gym = &summary["gym"];
    assert!(gym["python"].as_str().unwrap().ends_with("gym-python/bin/python"), "{gym}");
    assert_eq!(gym["gymnasium"], "1.4.0", "{gym}");
    assert!(gym["python_version"].as_str().unwrap().starts_with("3."), "{gym}");
    assert_eq!(gym["spaces"]["gym:Pendulum-v1"]["action"], "Box(-2.0, 2.0, (1,), float32)", "{gym}");
    let ckpt = a.join("checkpoints/latest.safetensors");
    let eval = ["eval", "--checkpoint", ckpt.to_str().unwrap(), "--episodes", "2"].map(String::from);
    let o = moderate(None, &eval);
    assert!(o.status.success(), "{}", stderr(&o));
    let j: serde_json::Value = serde_json::from_slice(o.stdout.rsplit(|&c| c == b'\n').nth(1).unwrap()).unwrap();
    assert_eq!(j["episodes"], 2, "{j}");
    assert!(j["mean_return"].as_f64().unwrap() < 0.0, "{j}");
    // A classic-control env draws with pygame, at its own size, which the video must take.
    let mp4 = tmp.path().join("pendulum.mp4");
    let mut video = eval.to_vec();
    video.extend(["--video", mp4.to_str().unwrap()].map(String::from));
    let o = moderate(None, &video);
    let e = stderr(&o);
    assert!(!o.status.success() && e.contains("draws 500x500 frames") && e.contains("--video-size 500x500"), "{e}");
    video.extend(["--video-size", "500x500"].map(String::from));
    let o = moderate(None, &video);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(crate::video::decode(&mp4).frames.len(), 2 * 201, "two 200-step episodes and their first frames");
}

#[test]
fn a_worker_that_raises_dies_or_hangs_ends_the_run_naming_the_env_and_the_step_and_the_resume_goes_on() {
    let tmp = tempfile::tempdir().unwrap();
    std::fs::write(tmp.path().join("user_envs.py"), USER_ENVS).unwrap();
    let cases = [
        ("1", false, "RuntimeError: the env broke on purpose"),
        ("2", false, "killed by signal 9"),
        ("1", true, "RuntimeError: the env broke on purpose"),
        ("3", false, "no reply within 5 s (MODERATE_GYM_TIMEOUT_S); the worker was killed"),
    ];
    for (mode, stochastic, said) in cases {
        let out = tmp.path().join(format!("run{mode}{stochastic}"));
        let mut args = small::train_args(
            "sac",
            "gym:user_envs:Faulty",
            400,
            &[("--out", out.to_str().unwrap()), ("--checkpoint-every", "200")],
        );
        // 70-step episodes: the checkpoint at step 200 is 60 steps into the third.
        let options = format!("fail_at=300,mode={mode},stochastic={stochastic},max_episode_steps=70");
        args.extend(["--env-options".to_string(), options]);
        let o = command(Some(tmp.path()), &args).env("MODERATE_GYM_TIMEOUT_S", "5").output().unwrap();
        let e = stderr(&o);
        assert!(!o.status.success(), "mode {mode}: the run went on");
        assert!(e.contains("gym:user_envs:Faulty") && e.contains(said) && e.contains("step"), "mode {mode}: {e}");
        // The checkpoint before the fault is intact, and the run resumes from it on a fresh
        // worker (whose env fails only at its own 300th step, past the run's end): replaying
        // the interrupted episode where the env is deterministic, in a fresh one, saying so,
        // where it is not.
        assert!(out.join("checkpoints/latest.safetensors").is_file(), "mode {mode}");
        let o = moderate(Some(tmp.path()), &["train".into(), "--resume".into(), out.to_str().unwrap().into()]);
        assert!(o.status.success(), "mode {mode}: {}", stderr(&o));
        let fresh = stderr(&o).contains("did not reproduce its interrupted episode 2");
        assert_eq!(fresh, stochastic, "mode {mode}, stochastic {stochastic}: {}", stderr(&o));
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
        assert_eq!(summary["steps"], 400, "mode {mode}: {summary}");
    }
}

#[test]
fn what_cannot_be_trained_on_is_refused_before_the_run_directory_exists() {
    let tmp = tempfile::tempdir().unwrap();
    std::fs::write(tmp.path().join("user_envs.py"), USER_ENVS).unwrap();
    let cases = [
        ("gym:CartPole-v1", "action space is Discrete(2)"),
        ("gym:user_envs:Unbounded", "unbounded at index 0"),
        ("gym:user_envs:Faulty", "no time limit (its spec names no max_episode_steps and no TimeLimit wraps it): give it one with --env-options max_episode_steps=N"),
        ("gym:user_envs:Keyed", "observation space is Dict("),
        ("gym:NoSuchEnv-v0", "NameNotFound"),
    ];
    for (env, said) in cases {
        let out = tmp.path().join("never");
        let o = moderate(Some(tmp.path()), &small::train_args("sac", env, 400, &[("--out", out.to_str().unwrap())]));
        let e = stderr(&o);
        assert!(!o.status.success() && e.contains(env) && e.contains(said), "{env}: {e}");
        assert!(!out.exists(), "{env}: the run directory was made");
    }
    // An id the user's module registers when imported (`module:Id`), its TimeLimit its own.
    let o = moderate(Some(tmp.path()), &["env", "info", "gym:user_envs:UserReach-v0"].map(String::from));
    assert!(o.status.success() && text_of(&o).contains("max_episode_steps: 20"), "{}", stderr(&o));
    // A missing Python, named by the environment variable or by the config field's flag.
    let never = tmp.path().join("never");
    let args = small::train_args("sac", "gym:Pendulum-v1", 400, &[("--out", never.to_str().unwrap())]);
    let o = command(None, &args).env(envs::gym::PYTHON_ENV, tmp.path().join("no-python")).output().unwrap();
    let e = stderr(&o);
    assert!(!o.status.success() && e.contains("no-python") && e.contains("does not exist"), "{e}");
    let flag = tmp.path().join("no-python-flag");
    let mut with_flag = args.clone();
    with_flag.extend(["--gym-python".to_string(), flag.to_str().unwrap().to_string()]);
    let o = moderate(None, &with_flag);
    let e = stderr(&o);
    assert!(!o.status.success() && e.contains("no-python-flag") && e.contains("does not exist"), "{e}");
    // A program that is not a Python with gymnasium: it dies before its hello.
    let fake = tmp.path().join("fake-python");
    std::fs::write(&fake, "#!/bin/sh\necho 'not a python' >&2\nexit 3\n").unwrap();
    std::fs::set_permissions(&fake, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let o = command(None, &args).env(envs::gym::PYTHON_ENV, &fake).output().unwrap();
    let e = stderr(&o);
    assert!(!o.status.success() && e.contains("exited with status 3") && e.contains("not a python"), "{e}");
    assert!(!never.exists());
}

#[test]
fn a_video_of_gymnasiums_hopper_is_its_renders_of_the_evaluations_own_episodes() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let o = moderate(None, &small::train_args("sac", "gym:Hopper-v4", 300, &[("--out", out.to_str().unwrap())]));
    assert!(o.status.success(), "{}", stderr(&o));
    let ckpt = out.join("checkpoints/latest.safetensors");
    let eval = |extra: &[&str]| -> serde_json::Value {
        let mut args: Vec<String> =
            ["eval", "--checkpoint", ckpt.to_str().unwrap(), "--episodes", "1"].map(String::from).into();
        args.extend(extra.iter().map(|s| s.to_string()));
        let o = moderate(None, &args);
        assert!(o.status.success(), "{}", stderr(&o));
        serde_json::from_slice(o.stdout.rsplit(|&c| c == b'\n').nth(1).unwrap()).unwrap()
    };
    let plain = eval(&[]);
    let mp4 = tmp.path().join("hopper.mp4");
    let filmed = eval(&["--video", mp4.to_str().unwrap(), "--video-size", "96x64"]);
    // The same episode with and without the video, rendered by Gymnasium in the worker.
    assert_eq!(filmed["returns"], plain["returns"], "{filmed}");
    let steps = filmed["video"]["steps"][0].as_u64().unwrap();
    let d = crate::video::decode(&mp4);
    assert_eq!((d.size, d.frames.len() as u64), ((96, 64), steps + 1));
    assert!(d.frames.windows(2).any(|w| w[0] != w[1]), "every frame is the same picture");
    // At Hopper's rate, one frame per dt = 0.008 s.
    assert_eq!(filmed["video"]["fps"], 125.0, "{filmed}");
    // The exported policy films the same episode.
    let onnx = tmp.path().join("hopper.onnx");
    let o = moderate(
        None,
        &["export", "--checkpoint", ckpt.to_str().unwrap(), "--out", onnx.to_str().unwrap()].map(String::from),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let mp4 = tmp.path().join("policy.mp4");
    let mut args: Vec<String> =
        ["eval", "--policy", onnx.to_str().unwrap(), "--episodes", "1"].map(String::from).into();
    args.extend(["--video", mp4.to_str().unwrap(), "--video-size", "96x64"].map(String::from));
    let o = moderate(None, &args);
    assert!(o.status.success(), "{}", stderr(&o));
    let by_policy: serde_json::Value =
        serde_json::from_slice(o.stdout.rsplit(|&c| c == b'\n').nth(1).unwrap()).unwrap();
    assert_eq!(by_policy["video"]["steps"], filmed["video"]["steps"], "{by_policy}");
    assert_eq!(crate::video::decode(&mp4).frames.len() as u64, steps + 1);
}
