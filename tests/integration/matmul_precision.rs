//! `matmul_precision = "bf16"`: a run trains with bf16 matmul operands (its losses differ from
//! the f32 run's, and stay finite), records the field in config.toml, and resumes with it.

use std::path::Path;
use std::process::Command;

fn train(dir: &Path, extra: &[&str]) -> std::process::Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_moderate"));
    c.args([
        "train",
        "--algo",
        "sac",
        "--env",
        "Pendulum-v1",
        "--steps",
        "400",
        "--learning-starts",
        "100",
        "--batch-size",
        "32",
        "--buffer-size",
        "1000",
        "--actor-hidden",
        "32,32",
        "--critic-hidden",
        "32,32",
        "--eval-every",
        "0",
        "--eval-episodes",
        "1",
        "--log-every",
        "100",
        "--quiet",
        "--tensorboard",
        "false",
        "--out",
    ]);
    c.arg(dir).args(extra);
    c.output().unwrap()
}

/// The critic loss column of metrics.csv, per logged row.
fn critic_losses(dir: &Path) -> Vec<f64> {
    let text = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = header.iter().position(|h| *h == "losses/critic_loss").expect("a critic loss column");
    lines.filter_map(|l| l.split(',').nth(col).and_then(|v| v.parse().ok())).collect()
}

#[test]
fn a_bf16_run_trains_records_its_precision_and_differs_from_f32() {
    let tmp = tempfile::tempdir().unwrap();
    let (f32_dir, bf16_dir) = (tmp.path().join("f32"), tmp.path().join("bf16"));
    for (dir, extra) in [(&f32_dir, &[][..]), (&bf16_dir, &["--matmul-precision", "bf16"][..])] {
        let o = train(dir, extra);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let config = std::fs::read_to_string(bf16_dir.join("config.toml")).unwrap();
    assert!(config.contains("matmul_precision = \"bf16\""), "{config}");
    assert!(!std::fs::read_to_string(f32_dir.join("config.toml")).unwrap().contains("matmul_precision"));
    let (a, b) = (critic_losses(&f32_dir), critic_losses(&bf16_dir));
    assert!(!a.is_empty() && a.len() == b.len(), "{a:?} {b:?}");
    assert!(b.iter().all(|x| x.is_finite()));
    assert_ne!(a, b, "bf16 operands change the losses");
    // Resume keeps the run's precision (it is part of the config the checkpoint carries).
    let o = Command::new(env!("CARGO_BIN_EXE_moderate"))
        .args(["train", "--quiet", "--resume"])
        .arg(&bf16_dir)
        .args(["--steps", "500"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(std::fs::read_to_string(bf16_dir.join("config.toml")).unwrap().contains("matmul_precision = \"bf16\""));
}
