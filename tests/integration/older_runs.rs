//! Run directories of older versions (issue 22) read with the defaults of their time: the
//! report reads them, `eval --best` evaluates their best actors and `train --resume` extends
//! them. The older layouts are made from `reliability.rs`'s shared run by removing the fields
//! each lacked, from `config.toml` and from the checkpoints' config JSON alike.

use crate::cli_output::ok;
use crate::reliability::{copy_dir, json, latest, moderate, read, report, s, shared};
use moderate::checkpoint::{meta, Checkpoint};
use moderate::config::TrainConfig;

/// The fields each older layout of `config.toml` (and of the checkpoint's config JSON) lacks:
/// before the bias evaluations (070ab52), and the first layout (dc6890a, before env_options).
const BEFORE_BIAS: &[&str] =
    &["bias_every", "bias_pairs_per_episode", "bias_min_pairs", "matmul_precision", "seed_groups"];
const FIRST_LAYOUT: &[&str] =
    &["env_options", "bias_every", "bias_pairs_per_episode", "bias_min_pairs", "matmul_precision", "seed_groups"];

fn without_toml_keys(toml: &str, keys: &[&str]) -> String {
    toml.lines().filter(|l| !keys.iter().any(|k| l.starts_with(&format!("{k} =")))).map(|l| format!("{l}\n")).collect()
}

#[test]
fn run_directories_of_older_versions_read_with_the_defaults_of_their_time() {
    let r = shared();
    let root = tempfile::tempdir().unwrap();
    for (name, keys) in [("before-bias", BEFORE_BIAS), ("first", FIRST_LAYOUT)] {
        let old = root.path().join(name);
        copy_dir(&r.run, &old);
        let toml = without_toml_keys(&read(old.join("config.toml")), keys);
        assert!(!toml.contains("bias_every") && toml.contains("gamma = "), "{toml}");
        std::fs::write(old.join("config.toml"), &toml).unwrap();
        // The checkpoints carry the same config as JSON, written by the same old build.
        for file in ["latest.safetensors", "best_actors.safetensors"] {
            let path = old.join("checkpoints").join(file);
            let mut ck = Checkpoint::load(&path).unwrap();
            let mut cfg: serde_json::Map<String, serde_json::Value> =
                serde_json::from_str(&ck.metadata[meta::CONFIG]).unwrap();
            for k in keys {
                cfg.remove(*k);
            }
            ck.metadata.insert(meta::CONFIG.into(), serde_json::to_string(&cfg).unwrap());
            ck.metadata.remove(meta::CHECKSUM);
            let bytes = ck.to_bytes().unwrap();
            drop(ck);
            std::fs::write(&path, bytes).unwrap();
        }
        let cfg = TrainConfig::from_toml_str(&toml).unwrap();
        // Those runs had no bias evaluations, Gymnasium's env defaults, f32 and one program.
        assert_eq!(
            (cfg.bias_every, cfg.bias_pairs_per_episode, cfg.bias_min_pairs, cfg.seed_groups),
            (0, 350, 1000, 1)
        );
        assert!(cfg.env_options.is_empty());

        let out = root.path().join(format!("report-{name}"));
        ok(&report(&[&old], &out));
        assert_eq!(json(&out.join("report.json"))["runs"][0]["problems"].to_string(), "[]");
        ok(&moderate(&["eval", "--checkpoint", s(&latest(&old)), "--best", "--episodes", "1"], root.path()));
        let o = moderate(&["train", "--quiet", "--resume", s(&old), "--steps", "400"], root.path());
        ok(&o);
        let summary: serde_json::Value = serde_json::from_str(&read(old.join("summary.json"))).unwrap();
        assert_eq!(summary["steps"], 400);
        assert!(
            !old.join("bias.csv").exists() || read(old.join("bias.csv")).lines().count() <= 1,
            "a run without bias evaluations got some"
        );
    }
}
