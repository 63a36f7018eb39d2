//! `moderate bench backends`: every candidate is measured in a child process of its own and
//! checked against Eigen at its own precision; `bench train` compares variants side by side;
//! bad flags are clear errors.

use std::process::Command;

fn moderate() -> Command {
    Command::new(env!("CARGO_BIN_EXE_moderate"))
}

#[test]
fn backends_measures_each_candidate_at_both_precisions_in_its_own_process() {
    let o = moderate()
        .args(["bench", "backends", "--seeds", "1", "--iters", "2", "--only", "xnnpack,onednn_custom_call"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(j["isolation"], "each candidate in its own process");
    let rows = j["rows"].as_array().unwrap();
    let got: Vec<(String, String, String)> = rows
        .iter()
        .map(|r| {
            (
                r["candidate"].as_str().unwrap().into(),
                r["matmul_precision"].as_str().unwrap().into(),
                r["status"].as_str().unwrap().into(),
            )
        })
        .collect();
    let want: Vec<(String, String, String)> = [
        ("eigen", "f32"),
        ("onednn_custom_call", "f32"),
        ("xnnpack", "f32"),
        ("eigen", "bf16"),
        ("onednn_custom_call", "bf16"),
        ("xnnpack", "bf16"),
    ]
    .iter()
    .map(|(c, p)| (c.to_string(), p.to_string(), "ok".to_string()))
    .collect();
    assert_eq!(got, want);
    for r in rows {
        assert!(r["update_ms"].as_f64().unwrap() > 0.0 && r["matmuls_gflops_per_s"].as_f64().unwrap() > 0.0, "{r}");
        assert!(
            r["max_relative_difference_after_3_updates"].as_f64().unwrap() <= j["tolerance"].as_f64().unwrap(),
            "{r}"
        );
    }
    // Eigen at f32 is the reference itself; bf16 operands move the state away from f32's, and
    // the row says by how much.
    assert_eq!(rows[0]["max_relative_difference_after_3_updates"], 0.0);
    assert!(rows[3]["max_relative_difference_from_f32_eigen"].as_f64().unwrap() > 1e-4, "{}", rows[3]);
    // Our custom call names the oneDNN kernels it ran.
    for r in [&rows[1], &rows[4]] {
        let kernels = r["onednn_kernels"].as_array().unwrap();
        assert!(!kernels.is_empty() && kernels.iter().all(|k| k.as_str().is_some_and(|k| !k.is_empty())), "{r}");
    }
}

#[test]
fn train_compares_dot_backends_and_records_what_ran() {
    let args = ["bench", "train", "--env", "Pendulum-v1", "--updates", "10", "--dot-backend", "xla,onednn"];
    let o = moderate().args(args).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let runs = j["runs"].as_array().unwrap();
    let backends: Vec<&str> = runs.iter().map(|r| r["matmuls"]["backend"].as_str().unwrap()).collect();
    assert_eq!(backends, ["xla", "onednn"], "{j}");
    assert_eq!(runs[0]["matmuls"]["onednn_kernels"].as_array().unwrap().len(), 0, "{j}");
    assert!(!runs[1]["matmuls"]["onednn_kernels"].as_array().unwrap().is_empty(), "{j}");
}

#[test]
fn backends_and_seed_groups_refuse_bad_flags_by_name() {
    let o = moderate().args(["bench", "backends", "--only", "cublas"]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("--only: no backend candidate named \"cublas\"")
            && err.contains("onednn_fusion_dot"),
        "{err}"
    );
    let o = moderate().args(["bench", "backends", "--precisions", "fp8"]).output().unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("fp8"));
    let o = moderate().args(["bench", "seed-groups", "--seeds", "3", "--groups", "2"]).output().unwrap();
    assert!(
        !o.status.success()
            && String::from_utf8_lossy(&o.stderr).contains("--seeds 3 must be a positive multiple of --groups 2")
    );
}

#[test]
fn train_compares_precisions_and_seed_groups_side_by_side() {
    let args = [
        "bench",
        "train",
        "--env",
        "Pendulum-v1",
        "--seeds",
        "0,1",
        "--updates",
        "10",
        "--matmul-precision",
        "f32,bf16",
        "--seed-groups",
        "1,2",
    ];
    let o = moderate().args(args).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        (j["bench"].as_str(), j["rounds"].as_u64(), j["updates_per_round"].as_u64()),
        (Some("train_compare"), Some(5), Some(2))
    );
    let runs = j["runs"].as_array().unwrap();
    let got: Vec<(&str, u64)> =
        runs.iter().map(|r| (r["matmul_precision"].as_str().unwrap(), r["seed_groups"].as_u64().unwrap())).collect();
    assert_eq!(got, [("f32", 1), ("f32", 2), ("bf16", 1), ("bf16", 2)]);
    assert_eq!(runs[0]["median_over_first"], 1.0);
    for r in runs {
        assert_eq!(r["updates_per_s_rounds"].as_array().unwrap().len(), 5, "{r}");
        assert!(r["updates_per_s_median"].as_f64().unwrap() > 0.0, "{r}");
    }
    // More groups than seeds is refused by the config's rule, by name.
    let o = moderate()
        .args(["bench", "train", "--env", "Pendulum-v1", "--updates", "10", "--seed-groups", "2"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("seed_groups = 2 is more than the 1 seed(s)"), "{err}");
}

#[test]
fn graphs_reports_the_donation_cost_at_three_buffer_counts() {
    let o = moderate().args(["bench", "graphs", "--iters", "3"]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(j["bench"], "graphs");
    let positive = |v: &serde_json::Value| v.as_f64().is_some_and(|x| x > 0.0);
    assert!(positive(&j["donated_chain_150xf32[4]_us_per_call"]), "{j}");
    let fewer = &j["donated_chain_us_per_call_with_fewer_buffers"];
    assert!(positive(&fewer["1"]) && positive(&fewer["50"]), "{j}");
    assert!(positive(&j["sac_update_ms"]) && positive(&j["sac_update_matmuls_alone_ms"]), "{j}");
}
