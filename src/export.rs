//! `moderate eval` and `moderate export`: a trained policy out of a checkpoint.
//!
//! Export writes ONE seed's actor as a plain safetensors file, without the seed axis, under
//! these names (all f32, weights stored input-major so that a layer is `x @ w + b`):
//! - deterministic actors (DDPG, DDPG(min-Q), MPG, TD3, MPG-SD): `l0.w` [obs, h1], `l0.b` [h1],
//!   ..., `l{n}.w` [h_n, act], `l{n}.b` [act]; forward: ReLU after every layer but the last,
//!   tanh on the output;
//! - stochastic actors (SAC, MAC, TQC, MQC): `trunk.l{i}.w/b` (ReLU after EVERY trunk layer),
//!   heads `mu.w/b` and `log_std.w/b`; the deterministic action is tanh(h @ mu.w + mu.b).
//!
//! The action in [-1, 1] maps to the env's bounds as low + (a + 1) / 2 (high - low); metadata
//! holds `kind`, `algo`, `env`, `seed`, `action_low`, `action_high` (JSON lists).

use crate::agents::{make_agent, Dims};
use crate::checkpoint::{Checkpoint, HostTensor};
use crate::config::TrainConfig;
use crate::metrics::mean_std;
use crate::train::{act, episode_seed, unscale};
use anyhow::{bail, Context, Result};
use graphs::pjrt::{Client, DeviceBuffer};
use graphs::{Aval, DType, Graph, Tree};
use std::collections::BTreeMap;
use std::path::Path;

/// One seed's actor from a checkpoint: its config, index among the run's seeds, and the
/// actor's tensors (seed axis removed) by name without the `actor.` prefix.
pub struct Actor {
    /// The run's configuration.
    pub cfg: TrainConfig,
    /// The seed whose actor this is.
    pub seed: u64,
    /// `name -> (shape, data)`.
    pub tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
}

/// Read seed `seed`'s actor (default: the run's first seed) from a checkpoint file.
pub fn load_actor(path: &Path, seed: Option<u64>) -> Result<Actor> {
    // The replay is most of the file and is never read here: deferring its check leaves its
    // pages untouched.
    let ck = Checkpoint::load_deferring(path, |name| name.starts_with("replay."))?;
    let cfg = ck.config()?;
    let seed = seed.unwrap_or(cfg.seeds[0]);
    let Some(k) = cfg.seeds.iter().position(|&s| s == seed) else {
        bail!("seed {seed} was not trained in {} (its seeds: {:?})", path.display(), cfg.seeds);
    };
    let mut tensors = BTreeMap::new();
    for (name, t) in ck.tensors.iter() {
        let Some(rest) = name.strip_prefix("state.actor.") else { continue };
        let all: Vec<f32> = t.to_vec().with_context(|| format!("{}: tensor {name}", path.display()))?;
        let s = cfg.seeds.len();
        if t.shape.first() != Some(&s) {
            bail!("{}: tensor {name} has shape {:?}, expected a leading seed axis of {s}", path.display(), t.shape);
        }
        let per = all.len() / s;
        tensors.insert(rest.to_string(), (t.shape[1..].to_vec(), all[k * per..(k + 1) * per].to_vec()));
    }
    if tensors.is_empty() {
        bail!("{}: no actor tensors (state.actor.*) in this checkpoint", path.display());
    }
    Ok(Actor { cfg, seed, tensors })
}

/// The exported forward pass in plain Rust (no XLA): the deterministic action in [-1, 1].
pub fn forward(actor: &Actor, obs: &[f64]) -> Vec<f32> {
    let layer = |x: &[f32], name: &str| -> Vec<f32> {
        let (ws, w) = &actor.tensors[&format!("{name}.w")];
        let (_, b) = &actor.tensors[&format!("{name}.b")];
        let (n_in, n_out) = (ws[0], ws[1]);
        (0..n_out).map(|j| (0..n_in).fold(b[j], |acc, i| acc + x[i] * w[i * n_out + j])).collect()
    };
    let relu = |v: Vec<f32>| v.into_iter().map(|x| x.max(0.0)).collect::<Vec<_>>();
    let mut h: Vec<f32> = obs.iter().map(|&x| x as f32).collect();
    if actor.cfg.algo.is_deterministic() {
        let n = (0..).take_while(|i| actor.tensors.contains_key(&format!("l{i}.w"))).count();
        for i in 0..n {
            h = layer(&h, &format!("l{i}"));
            if i + 1 < n {
                h = relu(h);
            }
        }
        h.into_iter().map(f32::tanh).collect()
    } else {
        let n = (0..).take_while(|i| actor.tensors.contains_key(&format!("trunk.l{i}.w"))).count();
        for i in 0..n {
            h = relu(layer(&h, &format!("trunk.l{i}")));
        }
        layer(&h, "mu").into_iter().map(f32::tanh).collect()
    }
}

/// Write the actor as a standalone safetensors file (layout in this module's doc).
pub fn export(actor: &Actor, out: &Path) -> Result<()> {
    let probe = envs::make(&actor.cfg.env, &envs::parse_options(&actor.cfg.env_options)?)?;
    let space = probe.action_space();
    let mut ck = Checkpoint::new(&actor.cfg, 0);
    ck.metadata.clear();
    let kind = if actor.cfg.algo.is_deterministic() { "deterministic" } else { "squashed_gaussian" };
    for (k, v) in [
        ("kind", kind.to_string()),
        ("algo", actor.cfg.algo.name().to_string()),
        ("env", actor.cfg.env.clone()),
        ("seed", actor.seed.to_string()),
        ("action_low", serde_json::to_string(&space.low)?),
        ("action_high", serde_json::to_string(&space.high)?),
    ] {
        ck.metadata.insert(k.to_string(), v);
    }
    for (name, (shape, data)) in &actor.tensors {
        ck.insert(name.clone(), HostTensor::from_slice(shape.clone(), data));
    }
    ck.save_atomic(out)
}

/// Evaluate one seed's deterministic policy from a checkpoint: (mean, std) over `episodes`.
/// Episodes reset with seeds derived from `seed` apart from those of training and of the
/// periodic evaluations.
pub fn evaluate_checkpoint(path: &Path, episodes: usize, seed: Option<u64>) -> Result<(f64, f64, Vec<f64>)> {
    if episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let actor = load_actor(path, seed)?;
    let cfg = &actor.cfg;
    let mut env = envs::make(&cfg.env, &envs::parse_options(&cfg.env_options)?)?;
    let space = env.action_space().clone();
    let dims = Dims { seeds: 1, obs: env.observation_space().size(), act: space.size(), batch: cfg.batch_size };
    let agent = make_agent(cfg, dims);
    let client = Client::cpu()?;
    let mut state: Tree<DeviceBuffer> = Tree::new();
    for (name, (shape, data)) in &actor.tensors {
        let mut s = vec![1];
        s.extend(shape);
        state.insert(format!("actor.{name}"), client.buffer(data, &s)?);
    }
    let g = Graph::new();
    let params = Tree::from_pairs(actor.tensors.iter().map(|(n, (shape, _))| {
        let mut s = vec![1];
        s.extend(shape);
        (n.clone(), g.input_aval(&Aval::new(DType::F32, &s)))
    }));
    let obs_in = g.input(DType::F32, &[1, dims.obs]);
    let key_in = g.input(DType::U32, &[1, 2]);
    let a = agent.act(&params, &obs_in, &key_in, true);
    let exe = graphs::jit::compile(&client, &g, &[a], &[])?;
    let mut returns = vec![];
    for e in 0..episodes {
        let mut obs = env.reset(episode_seed(actor.seed, 3, e as u64));
        let mut total = 0.0;
        loop {
            let a = act(&client, &exe, &state, &[obs.clone()], &[0, 0])?;
            let st = env.step(&unscale(&a[0], &space))?;
            total += st.reward;
            if st.terminated || st.truncated {
                break;
            }
            obs = st.obs;
        }
        returns.push(total);
    }
    let (m, s) = mean_std(&returns);
    Ok((m, s, returns))
}
