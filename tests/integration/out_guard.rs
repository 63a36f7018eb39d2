//! Issue 38 item 1: every command that writes a file beside runs (`export`, `eval --video`,
//! `env replay --out`) goes through one output guard (`src/out_guard.rs`), here as one table
//! over the commands, on the tiny run that `reliability.rs` shares.

use crate::cli_output::{ok, refused};
use crate::reliability::{latest, moderate, read, s, shared, snapshot};

/// Issue 38 item 1: `export` (both formats), `eval --video` and `env replay --out` go through one
/// output guard. Each refuses, naming its flag: a link (under the command's own extension) to a
/// run's checkpoint, config or log; a run's file named through `..`; a copy of a checkpoint
/// under that extension; a file the command reads; and an existing file of another kind unless
/// `--overwrite`. No refused command changes a byte; `--overwrite` replaces only the foreign file.
#[test]
fn every_command_that_writes_a_file_refuses_what_the_output_guard_refuses() {
    let r = shared();
    let root = tempfile::tempdir().unwrap();
    let d = root.path();
    let ck = latest(&r.run);
    let before = snapshot(&r.run);
    let init = d.join("init.json");
    let actions = d.join("actions.json");
    std::fs::write(&init, r#"{"qpos": [0, 1.25, 0, 0, 0, 0], "qvel": [0, 0, 0, 0, 0, 0]}"#).unwrap();
    std::fs::write(&actions, "[[0, 0, 0], [0.5, -0.5, 0]]").unwrap();
    let replay = ["env", "replay", "--env", "Hopper-v4", "--init", s(&init), "--actions", s(&actions)];
    let commands: [(&str, Vec<&str>, &str, &str); 4] = [
        ("safetensors", vec!["export", "--checkpoint", s(&ck)], "--out", "a safetensors file"),
        ("onnx", vec!["export", "--checkpoint", s(&ck), "--format", "onnx"], "--out", "an ONNX model"),
        ("mp4", vec!["eval", "--checkpoint", s(&ck), "--episodes", "1"], "--video", "an MP4 video"),
        ("jsonl", replay.to_vec(), "--out", "JSON lines"),
    ];
    let foreign = b"my notes, not a model\n";
    for (ext, prefix, flag, kind) in &commands {
        let at = |name: &str| d.join(format!("{name}.{ext}"));
        let best = r.run.join("checkpoints/best_actors.safetensors");
        for (name, to) in [
            ("to-input", ck.clone()),
            ("to-checkpoint", best),
            ("to-config", r.run.join("config.toml")),
            ("to-log", r.run.join("metrics.csv")),
        ] {
            std::os::unix::fs::symlink(&to, at(name)).unwrap();
        }
        std::fs::copy(&ck, at("copy")).unwrap();
        std::fs::write(at("notes"), foreign).unwrap();
        let through_dots = r.run.join(format!("checkpoints/../checkpoints/new.{ext}"));
        let input = if *ext == "jsonl" { "is a file of the run in" } else { "is the --checkpoint file" };
        let mut cases = vec![
            (at("to-input"), input),
            (at("to-checkpoint"), "is a file of the run in"),
            (at("to-config"), "is a file of the run in"),
            (at("to-log"), "is a file of the run in"),
            (through_dots, "is a file of the run in"),
            (at("copy"), "is a moderate checkpoint"),
            (at("notes"), "add --overwrite"),
        ];
        if *ext == "jsonl" {
            cases.push((init.clone(), "is the --init file"));
        }
        for (out, needle) in &cases {
            let mut args = prefix.clone();
            args.extend([*flag, s(out)]);
            let o = moderate(&args, d);
            refused(&o, &[flag, needle]);
            if *needle == "add --overwrite" {
                refused(&o, &[kind]);
            }
        }
        assert_eq!(std::fs::read(at("notes")).unwrap(), foreign, "{ext}: a refused command changed a file");
        assert_eq!(
            std::fs::read(at("copy")).unwrap(),
            std::fs::read(&ck).unwrap(),
            "{ext}: the checkpoint copy changed"
        );
    }
    assert!(snapshot(&r.run) == before, "a refused command changed the run's files");
    assert!(read(&init).contains("qpos"));
    // Asked, the foreign file is replaced (a video needs a renderable task: not Pendulum's run).
    for (ext, prefix, flag, _) in commands.iter().filter(|c| c.0 != "mp4") {
        let out = d.join(format!("notes.{ext}"));
        let mut args = prefix.clone();
        args.extend([*flag, s(&out), "--overwrite"]);
        ok(&moderate(&args, d));
        assert_ne!(std::fs::read(&out).unwrap(), foreign, "{ext}: --overwrite left the file");
        // And again without asking: now the file is the command's own kind.
        ok(&moderate(&args[..args.len() - 1], d));
    }
    assert!(snapshot(&r.run) == before);
}
