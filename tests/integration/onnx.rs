//! The exported policy in its two host forms against the compiled actor: `--format onnx` run by
//! tract (an ONNX runtime this crate does not otherwise use), and `moderate::policy::Policy`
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
use tract_onnx::prelude::*;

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

/// The model at `path` run by tract on `obs` (`[batch, obs]` f32): `[batch, act]`.
fn run_onnx(model: &Arc<TypedRunnableModel>, obs: &Array2<f64>) -> Array2<f32> {
    let input: Tensor = obs.mapv(|x| x as f32).into();
    let out = model.run(tvec!(input.into_tvalue())).expect("tract runs the model");
    let a = out[0].to_plain_array_view::<f32>().expect("f32 output");
    a.into_dimensionality::<ndarray::Ix2>().expect("[batch, act]").to_owned()
}

/// Loads the ONNX file without fixing the batch size: `batch` stays symbolic.
fn load_onnx(path: &Path) -> Arc<TypedRunnableModel> {
    tract_onnx::onnx()
        .model_for_path(path)
        .and_then(|m| m.into_optimized())
        .and_then(|m| m.into_runnable())
        .unwrap_or_else(|e| panic!("tract cannot load {}: {e:?}", path.display()))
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
        let model = load_onnx(&onnx);
        let from_onnx = run_onnx(&model, &obs);
        assert_eq!(from_onnx.dim(), (16, space.size()), "{algo}");
        for (i, want) in compiled.iter().enumerate() {
            for (j, &w) in want.iter().enumerate() {
                let (p, o) = (from_policy[[i, j]], from_onnx[[i, j]] as f64);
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
        // One observation, and a batch of another size through the same loaded model.
        assert_eq!(policy.act(obs.row(3)), from_policy.row(3));
        let three = run_onnx(&model, &obs.slice(ndarray::s![5..8, ..]).to_owned());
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
    let proto = tract_onnx::onnx().proto_model_for_path(&path).unwrap();
    assert_eq!(proto.ir_version, 7);
    assert_eq!(proto.producer_name, "moderate");
    let opsets: Vec<(&str, i64)> = proto.opset_import.iter().map(|o| (o.domain.as_str(), o.version)).collect();
    assert_eq!(opsets, [("", 13)]);
    let meta: Vec<(&str, &str)> = proto.metadata_props.iter().map(|p| (p.key.as_str(), p.value.as_str())).collect();
    assert_eq!(meta, [("algo", "sac"), ("env", "Pendulum-v1"), ("env_options", "[]"), ("seed", "5")]);
    let graph = proto.graph.as_ref().unwrap();
    let names = |v: &[tract_onnx::pb::ValueInfoProto]| v.iter().map(|i| i.name.clone()).collect::<Vec<_>>();
    assert_eq!((names(&graph.input), names(&graph.output)), (vec!["obs".to_string()], vec!["action".to_string()]));
    // The stochastic actor's log_std head is not in the deterministic policy.
    let inits: Vec<&str> = graph.initializer.iter().map(|t| t.name.as_str()).collect();
    assert!(inits.contains(&"mu.w") && inits.contains(&"trunk.l1.b"), "{inits:?}");
    assert!(!inits.iter().any(|n| n.starts_with("log_std")), "{inits:?}");
    let ops: Vec<&str> = graph.node.iter().map(|n| n.op_type.as_str()).collect();
    assert_eq!(ops, ["MatMul", "Add", "Relu", "MatMul", "Add", "Relu", "MatMul", "Add", "Tanh", "Mul", "Add"]);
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
    let (from_policy, from_onnx) = (policy.act_batch(obs.view()), run_onnx(&load_onnx(&path), &obs));
    for ((i, &p), &o) in from_policy.indexed_iter().zip(from_onnx.iter()) {
        assert!((p - o as f64).abs() < 1e-5, "{i:?}: Policy {p} vs ONNX {o}");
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
