//! An exported actor as a plain-Rust policy: [`Policy::load`] reads the safetensors file that
//! `moderate export` writes (layout in `export.rs`'s module doc and docs/export.md), checks it, and
//! [`Policy::act`] / [`Policy::act_batch`] give the deterministic action in the env's bounds
//! with `ndarray`: no XLA, no plugin, no agent code.
//!
//! The weights are f32 in the file and f64 here (exactly), and the observation is rounded to
//! f32 first, as the format says, so the forward pass is the file's network evaluated in f64:
//! it differs from the compiled f32 actor by the latter's rounding (~1e-7 relative), not more.
//!
//! The file is read by the checkpoint module ([`Checkpoint::from_bytes_of`]) and its network by
//! the training state's own [`Actor`] (`agents/state.rs`), under the same names.
//!
//! Not here: writing the file (`export.rs`), running episodes (`moderate eval --policy` is
//! [`crate::eval::evaluate`]), the ONNX form of the same network
//! (`onnx.rs`, built from a [`Policy`] so that both compute one network).

use crate::agents::Actor;
use crate::checkpoint::{is_checkpoint, Checkpoint, DType};
use crate::config::Algo;
use anyhow::{anyhow, bail, Context, Result};
use graphs::Tree;
use ndarray::{Array1, Array2, ArrayView1, ArrayView2, Axis};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Which actor the file holds, as its `kind` metadata says.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PolicyKind {
    /// `l0 .. l{n}`: ReLU between layers, tanh on the output (DDPG and TD3 families).
    Deterministic,
    /// `trunk.l{i}` with ReLU after each, heads `mu` and `log_std`; the deterministic action
    /// is tanh(mu) (SAC and TQC families).
    SquashedGaussian,
}

impl PolicyKind {
    /// The actor `algo` trains.
    pub fn of(algo: Algo) -> PolicyKind {
        if algo.is_deterministic() {
            PolicyKind::Deterministic
        } else {
            PolicyKind::SquashedGaussian
        }
    }

    /// The `kind` metadata value.
    pub fn name(self) -> &'static str {
        match self {
            PolicyKind::Deterministic => "deterministic",
            PolicyKind::SquashedGaussian => "squashed_gaussian",
        }
    }
}

/// The metadata of an exported actor file: what `export.rs` writes and [`Policy`] reads, one
/// definition of its keys and values for both (safetensors metadata is a string map).
#[derive(Clone, Debug, PartialEq)]
pub struct ExportMeta {
    /// Which actor the file holds (`kind`).
    pub kind: PolicyKind,
    /// The algorithm that trained it (`algo`).
    pub algo: Algo,
    /// The env id it was trained on (`env`).
    pub env: String,
    /// The run's env options, `key=value` (`env_options`, a JSON list; absent in exports that
    /// predate them, which read as none).
    pub env_options: Vec<String>,
    /// The trained seed whose actor this is (`seed`).
    pub seed: u64,
    /// The env's action bounds (`action_low`, `action_high`, JSON lists).
    pub action_low: Vec<f64>,
    /// See [`ExportMeta::action_low`].
    pub action_high: Vec<f64>,
}

impl ExportMeta {
    /// The metadata map of the file.
    pub fn to_metadata(&self) -> BTreeMap<String, String> {
        [
            ("kind", self.kind.name().to_string()),
            ("algo", self.algo.name().to_string()),
            ("env", self.env.clone()),
            ("env_options", serde_json::to_string(&self.env_options).expect("strings serialise")),
            ("seed", self.seed.to_string()),
            ("action_low", serde_json::to_string(&self.action_low).expect("numbers serialise")),
            ("action_high", serde_json::to_string(&self.action_high).expect("numbers serialise")),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect()
    }

    /// Reads and checks the metadata of the file `origin` names; an error names the key at
    /// fault (the bounds are checked against the network by [`Policy::from_bytes`]).
    pub fn from_metadata(metadata: &BTreeMap<String, String>, origin: &str) -> Result<ExportMeta> {
        let meta = |key: &str| -> Result<&str> {
            metadata.get(key).map(String::as_str).ok_or_else(|| {
                anyhow!("{origin} has no `{key}` in its metadata: it is not an actor written by `moderate export`")
            })
        };
        let kind = match meta("kind")? {
            "deterministic" => PolicyKind::Deterministic,
            "squashed_gaussian" => PolicyKind::SquashedGaussian,
            other => bail!("{origin}: metadata `kind` is `{other}`, expected `deterministic` or `squashed_gaussian`"),
        };
        let algo: Algo = meta("algo")?.parse().with_context(|| format!("{origin}: metadata `algo`"))?;
        let expected = PolicyKind::of(algo);
        if kind != expected {
            bail!("{origin}: metadata `kind` is `{}`, but {algo}'s actor is `{}`", kind.name(), expected.name());
        }
        let env = meta("env")?.to_string();
        if env.is_empty() {
            bail!("{origin}: metadata `env` is empty");
        }
        let seed: u64 = meta("seed")?.parse().map_err(|_| {
            anyhow!("{origin}: metadata `seed` is `{}`, not an unsigned integer", meta("seed").unwrap_or(""))
        })?;
        let env_options: Vec<String> = match metadata.get("env_options") {
            None => vec![],
            Some(s) => serde_json::from_str(s)
                .map_err(|_| anyhow!("{origin}: metadata `env_options` is `{s}`, not a JSON list of strings"))?,
        };
        let bound = |key: &str| -> Result<Vec<f64>> {
            let s = meta(key)?;
            let v: Vec<f64> = serde_json::from_str(s)
                .map_err(|_| anyhow!("{origin}: metadata `{key}` is `{s}`, not a JSON list of numbers"))?;
            if v.iter().any(|x| !x.is_finite()) {
                bail!("{origin}: metadata `{key}` has a bound that is not finite: {s}");
            }
            Ok(v)
        };
        let (action_low, action_high) = (bound("action_low")?, bound("action_high")?);
        Ok(ExportMeta { kind, algo, env, env_options, seed, action_low, action_high })
    }
}

/// One dense layer, `x @ w + b`.
#[derive(Clone, Debug)]
pub struct Dense {
    /// The file's name of the layer (`l0`, `trunk.l1`, `mu`).
    pub name: String,
    /// `[inputs, outputs]`.
    pub w: Array2<f64>,
    /// `[outputs]`.
    pub b: Array1<f64>,
}

impl Dense {
    /// Layer `name` of the file `origin` from its `w` [in, out] and `b` [out], checking their
    /// shapes.
    fn new(name: String, layer: graphs::nn::Dense<(Vec<usize>, Vec<f64>)>, origin: &str) -> Result<Dense> {
        let ((ws, w), (bs, b)) = (layer.w, layer.b);
        for (suffix, shape, rank) in [("w", &ws, 2), ("b", &bs, 1)] {
            if shape.len() != rank {
                bail!("{origin}: tensor `{name}.{suffix}` has shape {shape:?}, expected rank {rank}");
            }
        }
        if bs[0] != ws[1] {
            bail!("{origin}: tensor `{name}.b` has shape {bs:?}, but `{name}.w` {ws:?} has {} outputs", ws[1]);
        }
        let w = Array2::from_shape_vec((ws[0], ws[1]), w).expect("the shape was read with the data");
        Ok(Dense { name, w, b: Array1::from(b) })
    }

    fn forward(&self, x: &Array2<f64>) -> Array2<f64> {
        x.dot(&self.w) + &self.b
    }
}

/// A checked exported actor, ready to act.
#[derive(Clone, Debug)]
pub struct Policy {
    source: PathBuf,
    meta: ExportMeta,
    /// ReLU after each.
    hidden: Vec<Dense>,
    /// tanh after it: the action in [-1, 1].
    output: Dense,
}

impl Policy {
    /// Reads and checks an exported actor. Refuses, naming the file and the tensor or metadata
    /// key at fault: a missing or non-regular file, a moderate checkpoint (with the `moderate
    /// export` command that makes a policy of it), a truncated or corrupt file, a missing or
    /// malformed `kind`, `algo`, `env`, `seed`, `action_low`, `action_high`, a `kind` the
    /// algorithm does not have, a tensor that is not f32, a layer missing from the sequence or
    /// an unknown tensor, shapes that do not chain, bounds of the wrong length or not finite.
    pub fn load(path: &Path) -> Result<Policy> {
        let origin = format!("policy {}", path.display());
        if !std::fs::metadata(path).with_context(|| format!("cannot open {origin}"))?.is_file() {
            bail!("{origin} is not a regular file (an exported actor is one file, written by `moderate export`)");
        }
        if is_checkpoint(path) {
            let p = path.display();
            bail!(
                "{origin} is a moderate checkpoint, not an exported policy: export one seed's actor with \
                 `moderate export --checkpoint {p} --out actor.safetensors`, or evaluate the checkpoint with \
                 `moderate eval --checkpoint {p}`"
            );
        }
        Policy::from_bytes(&std::fs::read(path).with_context(|| format!("cannot read {origin}"))?, path).map_err(|e| {
            if path.extension().is_some_and(|x| x.eq_ignore_ascii_case("onnx")) {
                anyhow!("{e:#} (an ONNX model is for ONNX runtimes: give the safetensors export, `moderate export` without `--format onnx`)")
            } else {
                e
            }
        })
    }

    /// [`Policy::load`] of bytes already in memory; `source` names them in errors.
    pub fn from_bytes(bytes: &[u8], source: &Path) -> Result<Policy> {
        let origin = format!("policy {}", source.display());
        let file = Checkpoint::from_bytes_of(bytes, &origin)?;
        let meta = ExportMeta::from_metadata(&file.metadata, &origin)?;
        let kind = meta.kind;
        let mut tensors: Tree<(Vec<usize>, Vec<f64>)> = Tree::new();
        for (name, t) in &file.tensors {
            if t.dtype != DType::F32 {
                bail!("{origin}: tensor `{name}` is {:?}, an exported actor's tensors are F32", t.dtype);
            }
            tensors.insert(name.clone(), (t.shape.clone(), t.to_vec::<f32>()?.into_iter().map(f64::from).collect()));
        }
        // The network is the training state's actor (`agents::Actor`), read by the same names.
        let actor = Actor::take(&mut tensors, "", kind == PolicyKind::Deterministic).map_err(|e| {
            let hint = match kind {
                PolicyKind::Deterministic => " (a deterministic actor's layers are l0, l1, ...)",
                PolicyKind::SquashedGaussian => "",
            };
            anyhow!("{origin}: tensor {e}{hint}")
        })?;
        if let Some(name) = tensors.names().next() {
            bail!("{origin}: unexpected tensor `{name}` (layer names must run l0, l1, ... without a gap)");
        }
        Policy::from_actor(meta, actor, source)
    }

    /// The policy of `actor` (f64 values) with `meta`, checked as [`Policy::load`] checks a file:
    /// finite values, shapes that chain, bounds of the actions' count and in order. `source`
    /// names it in errors.
    pub fn from_actor(meta: ExportMeta, actor: Actor<(Vec<usize>, Vec<f64>)>, source: &Path) -> Result<Policy> {
        let origin = format!("policy {}", source.display());
        for (name, (_, data)) in graphs::pytree::names(&actor).iter().zip(graphs::pytree::leaves(&actor)) {
            if let Some(i) = data.iter().position(|x| !x.is_finite()) {
                bail!("{origin}: tensor `{name}` has a value that is not finite ({} at index {i})", data[i]);
            }
        }
        let (action_low, action_high) = (&meta.action_low, &meta.action_high);
        let dense = |name: String, layer: graphs::nn::Dense<(Vec<usize>, Vec<f64>)>| Dense::new(name, layer, &origin);
        let mlp = |prefix: &str, mlp: graphs::nn::Mlp<_>| -> Result<Vec<Dense>> {
            mlp.layers.into_iter().enumerate().map(|(i, l)| dense(format!("{prefix}l{i}"), l)).collect()
        };
        let (layers, output) = match actor {
            Actor::Deterministic(m) => {
                let mut layers = mlp("", m)?;
                let output = layers.pop().expect("an MLP has a layer");
                (layers, output)
            }
            Actor::Gaussian(g) => {
                let layers = mlp("trunk.", g.trunk)?;
                let mu = dense("mu".into(), g.mu)?;
                let log_std = dense("log_std".into(), g.log_std)?;
                let (shape, mu_shape) = (log_std.w.shape(), mu.w.shape());
                if shape != mu_shape {
                    bail!("{origin}: tensor `log_std.w` has shape {shape:?}, but `mu.w` has {mu_shape:?}");
                }
                (layers, mu)
            }
        };
        let mut inputs = layers.first().unwrap_or(&output).w.nrows();
        for layer in layers.iter().chain([&output]) {
            if layer.w.nrows() != inputs {
                bail!(
                    "{origin}: tensor `{}.w` has shape {:?}, but its input is {inputs} wide (the previous layer's outputs)",
                    layer.name,
                    layer.w.shape()
                );
            }
            inputs = layer.w.ncols();
        }
        let act = output.w.ncols();
        for (key, bound) in [("action_low", action_low), ("action_high", action_high)] {
            if bound.len() != act {
                let (n, name) = (bound.len(), &output.name);
                bail!(
                    "{origin}: metadata `{key}` has {n} bounds, but the actor's output (`{name}.w`) has {act} actions"
                );
            }
        }
        if let Some(i) = (0..act).find(|&i| action_low[i] > action_high[i]) {
            let (low, high) = (action_low[i], action_high[i]);
            bail!("{origin}: action {i}'s bounds are reversed: action_low {low} > action_high {high}");
        }
        Ok(Policy { source: source.to_path_buf(), meta, hidden: layers, output })
    }

    /// Observation size (the first layer's inputs).
    pub fn obs_dim(&self) -> usize {
        self.hidden.first().unwrap_or(&self.output).w.nrows()
    }

    pub fn act_dim(&self) -> usize {
        self.output.w.ncols()
    }

    /// The env id the actor was trained on.
    pub fn env(&self) -> &str {
        &self.meta.env
    }

    /// The env options of the run (`key=value`; empty for an export that predates them).
    pub fn env_options(&self) -> &[String] {
        &self.meta.env_options
    }

    pub fn algo(&self) -> Algo {
        self.meta.algo
    }

    /// The trained seed whose actor this is.
    pub fn seed(&self) -> u64 {
        self.meta.seed
    }

    /// The file it was read from.
    pub fn source(&self) -> &Path {
        &self.source
    }

    /// Lower action bounds of the env.
    pub fn action_low(&self) -> ArrayView1<'_, f64> {
        ArrayView1::from(&self.meta.action_low)
    }

    /// Upper action bounds of the env.
    pub fn action_high(&self) -> ArrayView1<'_, f64> {
        ArrayView1::from(&self.meta.action_high)
    }

    /// The layers with a ReLU after them, in order, then the output layer (tanh after it).
    pub fn layers(&self) -> (&[Dense], &Dense) {
        (&self.hidden, &self.output)
    }

    /// The deterministic action for one raw observation, in the env's bounds. Panics if `obs`
    /// is not [`Policy::obs_dim`] long.
    pub fn act<'a>(&self, obs: impl Into<ArrayView1<'a, f64>>) -> Array1<f64> {
        let obs = obs.into();
        self.act_batch(obs.insert_axis(Axis(0))).remove_axis(Axis(0))
    }

    /// [`Policy::act`] of each row: `[batch, obs]` -> `[batch, act]`.
    pub fn act_batch(&self, obs: ArrayView2<'_, f64>) -> Array2<f64> {
        let half_range = (&self.action_high() - &self.action_low()) * 0.5;
        (self.normalised_actions(obs) + 1.0) * &half_range + self.action_low()
    }

    /// The deterministic actions in [-1, 1], before the map to the env's bounds (what the
    /// episode runner takes): `[batch, obs]` -> `[batch, act]`. Panics on a wrong obs width.
    pub fn normalised_actions(&self, obs: ArrayView2<'_, f64>) -> Array2<f64> {
        assert_eq!(
            obs.ncols(),
            self.obs_dim(),
            "{}: observations of {} values for a policy of {}",
            self.source.display(),
            obs.ncols(),
            self.obs_dim()
        );
        // The compiled actor sees the observation as f32 (the format says so too).
        let mut h = obs.mapv(|x| x as f32 as f64);
        for layer in &self.hidden {
            h = layer.forward(&h).mapv(|x| x.max(0.0));
        }
        self.output.forward(&h).mapv(f64::tanh)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::array;

    /// A safetensors file of f32 `tensors` and `metadata`, written by the checkpoint writer.
    fn file(tensors: &[(&str, Vec<usize>, Vec<f32>)], metadata: &[(&str, &str)]) -> Vec<u8> {
        let mut ck = crate::checkpoint::Checkpoint::default();
        for (name, shape, data) in tensors {
            ck.insert(*name, crate::checkpoint::HostTensor::from_slice(shape.clone(), data));
        }
        ck.metadata = metadata.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        ck.to_bytes().unwrap()
    }

    const META: [(&str, &str); 6] = [
        ("kind", "deterministic"),
        ("algo", "td3"),
        ("env", "Pendulum-v1"),
        ("seed", "3"),
        ("action_low", "[-1.0]"),
        ("action_high", "[3.0]"),
    ];

    /// obs 2 -> 3 hidden -> 1 action.
    fn two_layers() -> Vec<(&'static str, Vec<usize>, Vec<f32>)> {
        vec![
            ("l0.w", vec![2, 3], vec![1.0, -1.0, 0.5, 2.0, 0.0, -0.5]),
            ("l0.b", vec![3], vec![0.0, 0.1, -0.2]),
            ("l1.w", vec![3, 1], vec![0.3, -0.7, 1.1]),
            ("l1.b", vec![1], vec![0.05]),
        ]
    }

    fn load(bytes: &[u8]) -> Result<Policy> {
        Policy::from_bytes(bytes, Path::new("p.safetensors"))
    }

    fn error(bytes: &[u8]) -> String {
        format!("{:#}", load(bytes).unwrap_err())
    }

    #[test]
    fn the_forward_pass_is_the_formats_worked_by_hand() {
        let p = load(&file(&two_layers(), &META)).unwrap();
        assert_eq!((p.obs_dim(), p.act_dim(), p.env(), p.algo(), p.seed()), (2, 1, "Pendulum-v1", Algo::Td3, 3));
        // h = relu([1, 2] @ l0.w + l0.b) = relu([5, -0.9, -0.7]) = [5, 0, 0]; u = 5 * 0.3 + 0.05.
        let a = (1.55f64).tanh();
        let got = p.act(&[1.0, 2.0][..]);
        // low + (a + 1)/2 (high - low), with low -1, high 3.
        // (1e-6: 0.3, 0.05 and the rest are the nearest f32s in the file, not the decimals.)
        assert!((got[0] - (-1.0 + (a + 1.0) * 2.0)).abs() < 1e-6, "{got}");
        // Batched rows equal single calls.
        let batch = p.act_batch(array![[1.0, 2.0], [-0.3, 0.4]].view());
        assert_eq!(batch.row(0), got);
        assert_eq!(batch.row(1), p.act(array![-0.3, 0.4].view()));
    }

    #[test]
    fn a_squashed_gaussian_actor_acts_with_tanh_of_mu() {
        let t = vec![
            ("trunk.l0.w", vec![1, 2], vec![1.0, -1.0]),
            ("trunk.l0.b", vec![2], vec![0.0, 0.0]),
            ("mu.w", vec![2, 1], vec![0.5, 2.0]),
            ("mu.b", vec![1], vec![0.25]),
            ("log_std.w", vec![2, 1], vec![9.0, 9.0]),
            ("log_std.b", vec![1], vec![9.0]),
        ];
        let mut m = META;
        (m[0], m[1]) = (("kind", "squashed_gaussian"), ("algo", "sac"));
        // h = relu([-2, 2]) = [0, 2]; mu = 4.25; low + (tanh + 1) / 2 * (high - low).
        let want = -1.0 + ((4.25f64).tanh() + 1.0) * 2.0;
        assert!((load(&file(&t, &m)).unwrap().act(&[-2.0][..])[0] - want).abs() < 1e-12);
    }

    #[test]
    fn each_malformed_file_is_refused_by_the_key_at_fault() {
        let good = two_layers();
        fn with<'a>(key: &str, value: &'a str) -> Vec<(&'a str, &'a str)> {
            META.iter().map(|&(k, v)| if k == key { (k, value) } else { (k, v) }).collect()
        }
        let without = |key: &str| -> Vec<(&str, &str)> { META.iter().copied().filter(|(k, _)| *k != key).collect() };
        for (key, needle) in [("kind", "`kind`"), ("seed", "`seed`"), ("action_low", "`action_low`"), ("env", "`env`")]
        {
            let e = error(&file(&good, &without(key)));
            assert!(e.contains("p.safetensors") && e.contains(needle), "{key}: {e}");
        }
        for (key, value, needle) in [
            ("kind", "gaussian", "`kind` is `gaussian`"),
            ("kind", "squashed_gaussian", "td3's actor is `deterministic`"),
            ("algo", "ppo", "unknown algorithm `ppo`"),
            ("seed", "-1", "`seed` is `-1`"),
            ("action_low", "[-2.0, -2.0]", "`action_low` has 2 bounds"),
            ("action_high", "2.0", "`action_high` is `2.0`, not a JSON list"),
            ("action_low", "[4.0]", "reversed"),
        ] {
            let e = error(&file(&good, &with(key, value)));
            assert!(e.contains("p.safetensors") && e.contains(needle), "{key}={value}: {e}");
        }
        // A gap in the layer names, a missing bias, shapes that do not chain, another dtype.
        let mut gap = good.clone();
        for t in gap.iter_mut().filter(|t| t.0.starts_with("l1")) {
            t.0 = if t.0 == "l1.w" { "l2.w" } else { "l2.b" };
        }
        assert!(error(&file(&gap, &META)).contains("unexpected tensor `l2.b`"), "{}", error(&file(&gap, &META)));
        let no_bias: Vec<_> = good.iter().filter(|t| t.0 != "l1.b").cloned().collect();
        assert!(error(&file(&no_bias, &META)).contains("`l1.b` is missing"));
        let mut wide = good.clone();
        wide[2] = ("l1.w", vec![2, 1], vec![0.3, -0.7]);
        crate::assert_contains(error(&file(&wide, &META)), &["`l1.w` has shape [2, 1]", "3 wide"]);
        let mut ck = crate::checkpoint::Checkpoint::default();
        ck.insert("l0.w", crate::checkpoint::HostTensor::from_slice(vec![1, 1], &[1.0f64]));
        ck.metadata = META.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        assert!(error(&ck.to_bytes().unwrap()).contains("`l0.w` is F64"));
        // No layers at all.
        assert!(error(&file(&[], &META)).contains("`l0.w` is missing"));
    }

    #[test]
    fn a_truncated_or_corrupt_file_is_an_error_not_a_panic() {
        let bytes = file(&two_layers(), &META);
        for n in [0, 5, 8, 20, bytes.len() / 2, bytes.len() - 1] {
            let e = error(&bytes[..n]);
            assert!(
                e.contains("p.safetensors") && (e.contains("truncated") || e.contains("corrupt")),
                "{n} bytes: {e}"
            );
        }
        let mut flipped = bytes.clone();
        flipped[10] = b'\xff';
        assert!(error(&flipped).contains("p.safetensors"));
    }
}
