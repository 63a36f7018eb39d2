//! `moderate env ...` end to end: the built binary, run from a scratch working directory (it must
//! find libmujoco and the model XMLs from anywhere, and leave no MUJOCO_LOG.TXT behind).
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("moderate-env-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn moderate(cwd: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_moderate"))
        .args(args)
        .current_dir(cwd)
        .env_remove("LD_LIBRARY_PATH")
        .output()
        .expect("the moderate binary runs")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).to_string()
}
fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

/// Fails showing the whole text unless it contains `want`.
fn assert_contains(text: &str, want: &str) {
    assert!(text.contains(want), "{want:?} not in\n{text}");
}

#[test]
fn list_prints_every_gymnasium_id() {
    let dir = scratch("list");
    let o = moderate(&dir, &["env", "list"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let ids: Vec<String> = stdout(&o).lines().map(str::to_string).collect();
    for id in ["Hopper-v4", "Walker2d-v5", "HalfCheetah-v4", "Ant-v5", "Humanoid-v4", "Pendulum-v1"] {
        assert!(ids.iter().any(|l| l == id), "{id} missing from {ids:?}");
    }
    assert_eq!(ids.len(), 11);
}

#[test]
fn info_shows_spaces_dt_and_defaults_without_littering_the_cwd() {
    let dir = scratch("info");
    let o = moderate(&dir, &["env", "info", "HalfCheetah-v4"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    for want in ["observation: shape [17]", "action: shape [6]", "dt: 0.05", "frame_skip: 5", "ctrl_cost_weight = 0.1"]
    {
        assert_contains(&text, want);
    }
    // half_cheetah.xml's deprecation warning goes through the log handler, not into a file.
    assert!(!dir.join("MUJOCO_LOG.TXT").exists());
    let o = moderate(&dir, &["env", "info", "Ant-v4", "--opt", "use_contact_forces=true"]);
    assert_contains(&stdout(&o), "observation: shape [111]");
}

#[test]
fn unknown_id_fails_listing_the_known_ones() {
    let dir = scratch("unknown");
    let o = moderate(&dir, &["env", "info", "Hopper-v3"]);
    assert!(!o.status.success());
    assert_contains(&stderr(&o), "known ids: Hopper-v4");
}

/// The replay writes the same numbers as the library, in floats that parse back exactly.
#[test]
fn replay_matches_the_library_and_stops_after_termination() {
    let dir = scratch("replay");
    let qpos = [0.0, 1.25, 0.0, 0.0, 0.0, 0.0];
    let qvel = [0.0, 0.0, 0.0, 0.0, 0.0, 0.1];
    std::fs::write(dir.join("init.json"), serde_json::json!({"qpos": qpos, "qvel": qvel}).to_string()).unwrap();
    // Full-range actions topple the hopper well within 400 steps.
    let actions: Vec<Vec<f64>> = (0..400).map(|t| vec![1.0, -1.0, if t % 2 == 0 { 1.0 } else { -0.3 }]).collect();
    std::fs::write(dir.join("actions.json"), serde_json::to_string(&actions).unwrap()).unwrap();
    let o = moderate(
        &dir,
        &[
            "env",
            "replay",
            "--env",
            "Hopper-v4",
            "--init",
            "init.json",
            "--actions",
            "actions.json",
            "--out",
            "out.jsonl",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(dir.join("out.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(lines.len() < 400, "the episode should terminate early");
    assert_eq!(lines.last().unwrap()["terminated"], true);

    let mut env = envs::make("Hopper-v4", &Default::default()).unwrap();
    env.set_state(&qpos, &qvel).unwrap();
    for (t, line) in lines.iter().enumerate() {
        let step = env.step(&actions[t]).unwrap();
        let obs: Vec<f64> = line["obs"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        assert_eq!(obs, step.obs, "step {t}");
        assert_eq!(line["reward"].as_f64().unwrap().to_bits(), step.reward.to_bits(), "step {t}");
        assert_eq!(line["info"]["x_velocity"].as_f64().unwrap(), step.info["x_velocity"], "step {t}");
        assert_eq!(line["truncated"], false);
    }
}

#[test]
fn replay_bad_inputs_name_the_problem() {
    let dir = scratch("bad");
    std::fs::write(dir.join("init.json"), r#"{"qpos": [0, 1.25, 0, 0, 0, 0], "qvel": [0, 0, 0, 0, 0, 0]}"#).unwrap();
    std::fs::write(dir.join("short.json"), "[[0.1, 0.2, 0.3], [1.0, 1.0]]").unwrap();
    let replay = |init: &str, actions: &str| {
        let args = ["env", "replay", "--env", "Hopper-v4"];
        moderate(&dir, &[&args[..], &["--init", init, "--actions", actions]].concat())
    };
    let o = replay("init.json", "short.json");
    assert!(!o.status.success());
    assert_contains(&stderr(&o), "action 1");
    assert_contains(&stderr(&o), "Hopper-v4");
    let o = replay("init.json", "missing.json");
    assert_contains(&stderr(&o), "missing.json");
    std::fs::write(dir.join("bad_init.json"), r#"{"qpos": [0, 1], "qvel": []}"#).unwrap();
    let o = replay("bad_init.json", "short.json");
    assert!(!o.status.success());
    assert_contains(&stderr(&o), "6 qpos");
}

#[test]
fn bench_runs_for_one_env() {
    let dir = scratch("bench");
    let o = moderate(&dir, &["env", "bench", "--env", "Pendulum-v1", "--steps", "200"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).lines().any(|l| l.starts_with("Pendulum-v1")), "{}", stdout(&o));
}
