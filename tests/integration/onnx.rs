//! The exported policy in its two host forms against the compiled actor: `--format onnx` checked
//! and run by the ONNX reference implementation (the `onnx` package of scripts/deps.lock, through
//! `onnx_reference.py`: `onnx.checker`'s full check, then `onnx.reference`, code this crate does
//! not otherwise share), and `moderate::policy::Policy`
//! (ndarray), each on a batch of observations, for a deterministic actor on Pendulum-v1 (bounds
//! [-2, 2], so the map to the env's bounds is checked) and a stochastic one on Hopper-v4 (bounds
//! [-1, 1], a MuJoCo env); both kinds of actor end in the same tanh and map to the bounds. Every
//! algorithm's checkpoint exports its actor in `train.rs`. The CLI's side (flags, errors,
//! `eval --policy`) is in `cli_io.rs`.

use crate::small;
use moderate::config::{Algo, TrainConfig};
use moderate::episodes::unscale;
use moderate::export::{export_as, Format};
use moderate::policy::Policy;
use moderate::train::{act, Trainer};
use moderate::trained_actor::load_actor;
use ndarray::Array2;
use std::path::Path;
use std::process::Command;

/// A tiny run: 100 updates of 32-unit networks, enough to move the actor off its init. The
/// networks and batch are those of `train.rs`'s small runs, whose compiled programs the suite
/// then compiles once (`GRAPHS_COMPILE_CACHE`).
fn tiny(algo: Algo, env: &str) -> TrainConfig {
    let mut c = small::config(algo, env, 300);
    c.buffer_size = 1000;
    c.seeds = vec![5];
    c
}

/// `n` observations of width `obs`, of mixed signs and magnitudes up to ~3 (beyond a
/// pendulum's cos/sin, within its angular velocity), so that ReLUs both pass and cut.
fn observations(n: usize, obs: usize) -> Array2<f64> {
    Array2::from_shape_fn((n, obs), |(i, j)| 3.0 * ((i * obs + j) as f64 * 0.37 + 0.1).sin())
}

/// The ONNX reference implementation on the model at `path`, after `onnx.checker`'s full check
/// (`onnx_reference.py`): what the model declares, and its actions for each batch of `batches`
/// (`"actions"`: one `[batch][act]` list per batch).
fn reference(path: &Path, batches: &[Array2<f64>]) -> serde_json::Value {
    let dir = tempfile::tempdir().unwrap();
    let mut args = vec![];
    for (i, obs) in batches.iter().enumerate() {
        let file = dir.path().join(format!("obs{i}.f32"));
        let bytes: Vec<u8> = obs.iter().flat_map(|&x| (x as f32).to_le_bytes()).collect();
        std::fs::write(&file, bytes).unwrap();
        args.push(format!("{}:{}:{}", file.display(), obs.nrows(), obs.ncols()));
    }
    let deps = graphs::deps::deps_dir();
    let site = ["onnx", "numpy", "protobuf"].map(|p| deps.join(p).display().to_string()).join(":");
    let o = Command::new("python3")
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/integration/onnx_reference.py"))
        .arg(path)
        .args(args)
        .env("PYTHONPATH", site)
        .output()
        .expect("python3 runs (scripts/setup needs it too)");
    assert!(o.status.success(), "onnx_reference.py {}: {}", path.display(), String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

/// Batch `i` of [`reference`]'s actions, `[batch, act]`.
fn actions(declared: &serde_json::Value, i: usize) -> Array2<f64> {
    let rows: Vec<Vec<f64>> = serde_json::from_value(declared["actions"][i].clone()).unwrap();
    let (n, m) = (rows.len(), rows.first().map_or(0, Vec::len));
    Array2::from_shape_vec((n, m), rows.into_iter().flatten().collect()).unwrap()
}

#[test]
fn onnx_and_policy_give_the_compiled_actors_actions() {
    for (algo, env) in [(Algo::Td3, "Pendulum-v1"), (Algo::Sac, "Hopper-v4")] {
        let dir = tempfile::tempdir().unwrap();
        let mut t = Trainer::new(tiny(algo, env), dir.path()).unwrap();
        t.progress_bar = false;
        t.run().unwrap_or_else(|e| panic!("{algo}: {e:#}"));
        let actor = load_actor(&dir.path().join("checkpoints/latest.safetensors"), None).unwrap();
        let (st, onnx) = (dir.path().join("actor.safetensors"), dir.path().join("actor.onnx"));
        export_as(&actor, &st, Format::Safetensors).unwrap();
        export_as(&actor, &onnx, Format::Onnx).unwrap();
        let policy = Policy::load(&st).unwrap();
        let probe = envs::make(env, &Default::default()).unwrap();
        let space = probe.action_space().clone();
        let obs = observations(16, probe.observation_space().size());

        // The compiled deterministic actor (the trainer's own act program), one row at a time.
        let compiled: Vec<Vec<f64>> = obs
            .outer_iter()
            .map(|o| {
                let a =
                    act(t.client(), &t.programs().act_det, &t.state().unwrap().actor.params, &[o.to_vec()], &[0, 0])
                        .unwrap();
                unscale(&a[0], &space)
            })
            .collect();
        let from_policy = policy.act_batch(obs.view());
        // One batch of 16 and one of another size through the same model.
        let declared = reference(&onnx, &[obs.clone(), obs.slice(ndarray::s![5..8, ..]).to_owned()]);
        let from_onnx = actions(&declared, 0);
        assert_eq!(from_onnx.dim(), (16, space.size()), "{algo}");
        for (i, want) in compiled.iter().enumerate() {
            for (j, &w) in want.iter().enumerate() {
                let (p, o) = (from_policy[[i, j]], from_onnx[[i, j]]);
                assert!((p - w).abs() < 1e-5, "{algo} {env}: obs {i} action {j}: Policy {p} vs compiled {w}");
                assert!((o - w).abs() < 1e-5, "{algo} {env}: obs {i} action {j}: ONNX {o} vs compiled {w}");
                assert!(space.low[j] <= p && p <= space.high[j], "{algo}: {p} outside the bounds");
            }
        }
        // The comparison has something to compare: actions that vary and are not at the bounds,
        // so a missing rescale ([-1, 1] for [-2, 2]) or a dropped layer would show.
        let spread = from_policy.iter().fold(f64::NEG_INFINITY, |m, &x| m.max(x))
            - from_policy.iter().fold(f64::INFINITY, |m, &x| m.min(x));
        assert!(spread > 0.05, "{algo}: actions barely vary ({spread})");
        assert!(from_policy.iter().any(|&x| x.abs() < 0.99 * space.high[0]), "{algo}: every action saturated");
        // One observation, and the batch of 3.
        assert_eq!(policy.act(obs.row(3)), from_policy.row(3));
        let three = actions(&declared, 1);
        assert_eq!(three.dim(), (3, space.size()), "{algo}");
        for (a, b) in three.iter().zip(from_onnx.slice(ndarray::s![5..8, ..]).iter()) {
            assert!((a - b).abs() < 1e-6, "{algo}: batch of 3 {a} vs batch of 16 {b}");
        }
        assert_eq!(
            (policy.obs_dim(), policy.act_dim(), policy.env(), policy.algo(), policy.seed()),
            (obs.ncols(), space.size(), env, algo, 5)
        );
    }
}

#[test]
fn the_onnx_model_declares_its_opset_io_and_provenance() {
    let dir = tempfile::tempdir().unwrap();
    let mut t = Trainer::new(tiny(Algo::Sac, "Pendulum-v1"), dir.path()).unwrap();
    t.progress_bar = false;
    t.run().unwrap();
    let actor = load_actor(&dir.path().join("checkpoints/latest.safetensors"), None).unwrap();
    let path = dir.path().join("actor.onnx");
    export_as(&actor, &path, Format::Onnx).unwrap();
    let d = reference(&path, &[]);
    assert_eq!(d["ir_version"], 7);
    assert_eq!(d["producer_name"], "moderate");
    assert_eq!(d["opset_import"], serde_json::json!([["", 13]]));
    let meta = serde_json::json!([["algo", "sac"], ["env", "Pendulum-v1"], ["env_options", "[]"], ["seed", "5"]]);
    assert_eq!(d["metadata_props"], meta);
    assert_eq!((&d["inputs"], &d["outputs"]), (&serde_json::json!(["obs"]), &serde_json::json!(["action"])));
    // The stochastic actor's log_std head is not in the deterministic policy.
    let inits: Vec<String> = serde_json::from_value(d["initializers"].clone()).unwrap();
    assert!(inits.iter().any(|n| n == "mu.w") && inits.iter().any(|n| n == "trunk.l1.b"), "{inits:?}");
    assert!(!inits.iter().any(|n| n.starts_with("log_std")), "{inits:?}");
    let ops =
        serde_json::json!(["MatMul", "Add", "Relu", "MatMul", "Add", "Relu", "MatMul", "Add", "Tanh", "Mul", "Add"]);
    assert_eq!(d["ops"], ops);
}

/// Every env here has bounds symmetric about 0; a made-up actor with bounds [-1, 3] and
/// [0.5, 0.75] checks the offset of the map too, in both forms.
#[test]
fn asymmetric_bounds_map_the_same_in_onnx_and_policy() {
    use moderate::checkpoint::{Checkpoint, HostTensor};
    let mut file = Checkpoint::default();
    let w0: Vec<f32> = (0..12).map(|i| ((i as f32) * 0.7).sin()).collect();
    let w1: Vec<f32> = (0..8).map(|i| ((i as f32) * 1.3).cos()).collect();
    file.insert("l0.w", HostTensor::from_slice(vec![3, 4], &w0));
    file.insert("l0.b", HostTensor::from_slice(vec![4], &[0.1f32, -0.2, 0.3, 0.0]));
    file.insert("l1.w", HostTensor::from_slice(vec![4, 2], &w1));
    file.insert("l1.b", HostTensor::from_slice(vec![2], &[0.05f32, -0.1]));
    for (k, v) in [
        ("kind", "deterministic"),
        ("algo", "ddpg"),
        ("env", "Made-up-v0"),
        ("seed", "2"),
        ("action_low", "[-1.0, 0.5]"),
        ("action_high", "[3.0, 0.75]"),
    ] {
        file.metadata.insert(k.into(), v.into());
    }
    let policy = Policy::from_bytes(&file.to_bytes().unwrap(), Path::new("made-up.safetensors")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("made-up.onnx");
    std::fs::write(&path, moderate::onnx::policy_model(&policy)).unwrap();
    let obs = observations(32, 3);
    let (from_policy, from_onnx) =
        (policy.act_batch(obs.view()), actions(&reference(&path, std::slice::from_ref(&obs)), 0));
    for ((i, &p), &o) in from_policy.indexed_iter().zip(from_onnx.iter()) {
        assert!((p - o).abs() < 1e-5, "{i:?}: Policy {p} vs ONNX {o}");
        // In the bounds, and by the formula of docs/export.md from the normalised action.
        let a = policy.normalised_actions(obs.view())[i];
        let (low, high) = ([-1.0, 0.5][i.1], [3.0, 0.75][i.1]);
        assert!((p - (low + (a + 1.0) / 2.0 * (high - low))).abs() < 1e-12 && low <= p && p <= high);
    }
    // The actions spread inside the bounds (not all saturated at one of them).
    let col0 = from_policy.column(0);
    let spread = col0.fold(f64::NEG_INFINITY, |m, &x| m.max(x)) - col0.fold(f64::INFINITY, |m, &x| m.min(x));
    assert!(spread > 0.5, "{from_policy}");
}
