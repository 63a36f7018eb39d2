//! `moderate eval` and `moderate export`: a trained policy out of a checkpoint, and `moderate
//! eval --policy` of an exported one ([`evaluate_policy`]; both share one episode loop).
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
//! holds `kind`, `algo`, `env`, `env_options` (the run's `key=value` options, a JSON list;
//! absent from older exports, read as none), `seed`, `action_low`, `action_high` (JSON lists).
//! [`Policy`] reads such a file back and acts with it on the host; `--format onnx` writes the
//! same network as an ONNX model instead (`onnx.rs`).
//!
//! The file is not a checkpoint: it has no `format_version` and no checksum, on purpose, so
//! that `eval --checkpoint` and `train --resume` refuse it by name, and so that its metadata is
//! only what the format above lists for other tools. The output path is checked before writing
//! ([`check_out`]): an export must never take the place of a checkpoint, of a run's file or of
//! a non-file.

use crate::agents::{make_agent, Dims};
use crate::atomic::write_atomic;
use crate::checkpoint::{is_checkpoint, write_target, Checkpoint, HostTensor};
use crate::config::TrainConfig;
use crate::eval::{episode_seed, run_episodes, EpisodeKind};
use crate::metrics::mean_std;
use crate::policy::Policy;
use crate::train::best::{read_record, BestRecord};
use crate::train::rundir::run_owning;
use crate::train::{act, compile_act};
use anyhow::{anyhow, bail, Context, Result};
use envs::{Env, Space};
use graphs::pjrt::{Client, DeviceBuffer, Executable};
use graphs::Tree;
use std::collections::BTreeMap;
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

/// One seed's actor from a checkpoint: its config, index among the run's seeds, and the
/// actor's tensors (seed axis removed) by name without the `actor.` prefix.
pub struct Actor {
    /// The run's configuration.
    pub cfg: TrainConfig,
    /// The seed whose actor this is.
    pub seed: u64,
    /// The checkpoint file it was read from.
    pub source: PathBuf,
    /// `name -> (shape, data)`.
    pub tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    /// When read from `best_actors.safetensors`: the evaluation that made it the seed's best.
    pub best: Option<BestRecord>,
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
        let all: Vec<f32> = t.to_vec()?;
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
    let best = match read_record(&ck).with_context(|| format!("{}", path.display()))? {
        // The latest checkpoint carries the record too, for resume; only the best-actors file's
        // actors are the recorded ones.
        Some(records) if ck.tensors.keys().all(|n| !n.starts_with("best.")) => {
            let r = records.into_iter().find(|r| r.seed == seed);
            Some(r.ok_or_else(|| anyhow!("{}: no best actor of seed {seed} is recorded", path.display()))?)
        }
        _ => None,
    };
    Ok(Actor { cfg, seed, source: path.to_path_buf(), tensors, best })
}

/// The file that exporting to `out` replaces (a symlink's target), after refusing, with `out`
/// named: what [`write_target`] refuses (a directory, fifo, device, socket, dangling symlink),
/// the `checkpoint` itself under any name (hard links, `..`), a run's own files (its
/// `config.toml`, logs, `summary.json`, anything in `tb/` or `checkpoints/`; a new file beside
/// them is fine), any path in a `checkpoints/` directory holding a `latest.safetensors`, and an
/// existing checkpoint of ours anywhere.
pub fn check_out(checkpoint: &Path, out: &Path) -> Result<PathBuf> {
    let target = write_target(out)?;
    let shown = if target != out {
        format!("--out {} (a symlink to {})", out.display(), target.display())
    } else {
        format!("--out {}", out.display())
    };
    if let (Ok(a), Ok(b)) = (std::fs::metadata(&target), std::fs::metadata(checkpoint)) {
        if (a.dev(), a.ino()) == (b.dev(), b.ino()) {
            bail!("{shown} is the --checkpoint file {}: exporting would overwrite the run's checkpoint; choose another --out", checkpoint.display());
        }
    }
    let parent = match target.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let parent = std::fs::canonicalize(parent)
        .with_context(|| format!("{shown}: cannot open its directory {}", parent.display()))?;
    if let Some(run) = run_owning(&target) {
        bail!("{shown} is a file of the run in {} (its config.toml, logs, summary.json, tb/ and checkpoints/ are written by training alone); choose another path", run.display());
    }
    if parent.file_name().is_some_and(|n| n == "checkpoints") {
        let run = parent.parent().unwrap_or(Path::new("/"));
        if run.join("config.toml").exists() || parent.join("latest.safetensors").exists() {
            bail!("{shown} is inside the checkpoints directory of the run {}, which only training writes; choose a path outside it", run.display());
        }
    }
    if is_checkpoint(&target) {
        bail!("{shown} is a moderate checkpoint: an export does not replace one (remove it first if it is no longer needed)");
    }
    Ok(target)
}

/// What `moderate export --format` writes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// The actor's tensors as plain safetensors (layout in this module's doc).
    #[default]
    Safetensors,
    /// The deterministic policy as an ONNX model (layout in `onnx.rs`'s module doc).
    Onnx,
}

/// Write the actor as a standalone safetensors file (layout in this module's doc), to `out`
/// once [`check_out`] allows it.
pub fn export(actor: &Actor, out: &Path) -> Result<()> {
    export_as(actor, out, Format::Safetensors)
}

/// Write the actor to `out` in `format`, once [`check_out`] allows it. The ONNX model is built
/// from the safetensors form read back as a [`Policy`], so both formats pass the same checks
/// and compute the same network.
pub fn export_as(actor: &Actor, out: &Path, format: Format) -> Result<()> {
    let target = check_out(&actor.source, out)?;
    let file = actor_file(actor)?;
    match format {
        Format::Safetensors => file.save_atomic(&target),
        Format::Onnx => {
            let policy = Policy::from_bytes(&file.to_bytes()?, &actor.source)?;
            write_atomic(&target, &crate::onnx::policy_model(&policy))
        }
    }
}

/// The exported actor file in memory: its tensors and metadata (this module's doc).
fn actor_file(actor: &Actor) -> Result<Checkpoint<'static>> {
    let probe = envs::make(&actor.cfg.env, &envs::parse_options(&actor.cfg.env_options)?)?;
    let space = probe.action_space();
    let mut ck = Checkpoint::new(&actor.cfg, 0);
    ck.metadata.clear();
    let kind = crate::policy::PolicyKind::of(actor.cfg.algo).name();
    for (k, v) in [
        ("kind", kind.to_string()),
        ("algo", actor.cfg.algo.name().to_string()),
        ("env", actor.cfg.env.clone()),
        ("env_options", serde_json::to_string(&actor.cfg.env_options)?),
        ("seed", actor.seed.to_string()),
        ("action_low", serde_json::to_string(&space.low)?),
        ("action_high", serde_json::to_string(&space.high)?),
    ] {
        ck.metadata.insert(k.to_string(), v);
    }
    for (name, (shape, data)) in &actor.tensors {
        ck.insert(name.clone(), HostTensor::from_slice(shape.clone(), data));
    }
    Ok(ck)
}

/// One seed's deterministic actor compiled by XLA (CPU): what `moderate eval --checkpoint`
/// runs, and the reference the exported forms are tested against.
pub struct CompiledActor {
    client: Client,
    exe: Executable,
    params: Tree<DeviceBuffer>,
}

impl CompiledActor {
    /// Compiles the act program of `actor`'s algorithm for one observation of `obs_dim` values.
    pub fn new(actor: &Actor, obs_dim: usize, act_dim: usize) -> Result<CompiledActor> {
        let cfg = &actor.cfg;
        let dims = Dims { seeds: 1, obs: obs_dim, act: act_dim, batch: cfg.batch_size };
        let agent = make_agent(cfg, dims);
        let client = Client::cpu()?;
        let mut params: Tree<DeviceBuffer> = Tree::new();
        for (name, (shape, data)) in &actor.tensors {
            let with_seed_axis: Vec<usize> = std::iter::once(1).chain(shape.iter().copied()).collect();
            params.insert(name.clone(), client.buffer(data, &with_seed_axis)?);
        }
        let avals = params.map(|_, b| b.aval().clone());
        // At the run's matmul precision, so that it acts as the run's evaluations did.
        let exe = graphs::ops::with_matmul_precision(cfg.matmul_precision.into(), || {
            compile_act(&client, agent.as_ref(), &avals, 1, dims.obs, true)
        })?;
        Ok(CompiledActor { client, exe, params })
    }

    /// The deterministic action in [-1, 1] for one raw observation.
    pub fn act(&self, obs: &[f64]) -> Result<Vec<f32>> {
        Ok(act(&self.client, &self.exe, &self.params, &[obs.to_vec()], &[0, 0])?.remove(0))
    }
}

/// What `moderate eval` found: one seed's deterministic policy over some episodes.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckpointEvaluation {
    /// The trained seed whose actor ran.
    pub agent_seed: u64,
    /// Each episode's reset seed.
    pub reset_seeds: Vec<u64>,
    /// Each episode's undiscounted return.
    pub returns: Vec<f64>,
    /// Mean of the returns.
    pub mean_return: f64,
    /// Population standard deviation of the returns.
    pub std_return: f64,
    /// The evaluation during training that made this actor its seed's best (a best-actors file).
    pub best: Option<BestRecord>,
}

/// Evaluate the deterministic policy of trained seed `agent_seed` (default: the run's first)
/// from a checkpoint over `episodes` episodes. Episode i resets with seed `env_seed + i` when
/// `env_seed` is given, and otherwise with a seed of its own kind
/// ([`EpisodeKind::CheckpointEval`]), apart from those of training and of the periodic
/// evaluations (see [`eval_reset_seeds`]).
pub fn evaluate_checkpoint(
    path: &Path,
    episodes: usize,
    agent_seed: Option<u64>,
    env_seed: Option<u64>,
) -> Result<CheckpointEvaluation> {
    if episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let actor = load_actor(path, agent_seed)?;
    let cfg = &actor.cfg;
    let env = envs::make(&cfg.env, &envs::parse_options(&cfg.env_options)?)?;
    let space = env.action_space().clone();
    let compiled = CompiledActor::new(&actor, env.observation_space().size(), space.size())?;
    let mut evaluation =
        evaluate(env, &space, actor.seed, episodes, env_seed, |obs| obs.iter().map(|o| compiled.act(o)).collect())?;
    evaluation.best = actor.best;
    Ok(evaluation)
}

/// [`evaluate_checkpoint`] of an exported actor ([`Policy::load`]): its deterministic policy on
/// the env (and env options) its metadata names, without XLA. Without `env_seed`, the reset
/// seeds are those `evaluate_checkpoint` uses for the policy's seed, so the evaluation of an
/// export repeats that of its checkpoint's seed.
pub fn evaluate_policy(path: &Path, episodes: usize, env_seed: Option<u64>) -> Result<CheckpointEvaluation> {
    if episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let policy = Policy::load(path)?;
    let env = env_of_policy(&policy)?;
    let space = env.action_space().clone();
    let obs_dim = policy.obs_dim();
    evaluate(env, &space, policy.seed(), episodes, env_seed, |obs| {
        let rows = ndarray::Array2::from_shape_fn((obs.len(), obs_dim), |(i, j)| obs[i][j]);
        Ok(policy.normalised_actions(rows.view()).outer_iter().map(|a| a.iter().map(|&x| x as f32).collect()).collect())
    })
}

/// The env (with its options) that an exported policy's metadata names, after checking that
/// the policy's sizes and action bounds are the env's.
pub fn env_of_policy(policy: &Policy) -> Result<Box<dyn Env + Send>> {
    let origin = format!("policy {}", policy.source().display());
    let options =
        envs::parse_options(policy.env_options()).with_context(|| format!("{origin}: metadata `env_options`"))?;
    let env = envs::make(policy.env(), &options).with_context(|| format!("{origin}: metadata `env`"))?;
    let space = env.action_space().clone();
    let obs_dim = env.observation_space().size();
    if obs_dim != policy.obs_dim() || space.size() != policy.act_dim() {
        bail!(
            "{origin} takes {} observations and gives {} actions, but {} has {obs_dim} and {}",
            policy.obs_dim(),
            policy.act_dim(),
            policy.env(),
            space.size()
        );
    }
    if policy.action_low().to_vec() != space.low || policy.action_high().to_vec() != space.high {
        bail!(
            "{origin}: its action bounds {} .. {} are not {}'s, {:?} .. {:?}",
            policy.action_low(),
            policy.action_high(),
            policy.env(),
            space.low,
            space.high
        );
    }
    Ok(env)
}

/// The episode loop of `moderate eval`: `policy` (`[1][obs]` -> `[1][act]` in [-1, 1]) on `env`
/// over `episodes` episodes with the reset seeds of [`eval_reset_seeds`].
fn evaluate(
    env: Box<dyn Env + Send>,
    space: &Space,
    agent_seed: u64,
    episodes: usize,
    env_seed: Option<u64>,
    policy: impl FnMut(&[Vec<f64>]) -> Result<Vec<Vec<f32>>>,
) -> Result<CheckpointEvaluation> {
    let reset_seeds = eval_reset_seeds(agent_seed, env_seed, episodes);
    let reset_seed = |_, i: u64| reset_seeds[i as usize];
    let mut envs = [env];
    let returns = run_episodes(&mut envs, space, episodes, reset_seed, policy)?.remove(0);
    let (mean_return, std_return) = mean_std(&returns);
    Ok(CheckpointEvaluation { agent_seed, reset_seeds, returns, mean_return, std_return, best: None })
}

/// The reset seeds of `moderate eval`'s `episodes` episodes of trained seed `agent_seed`:
/// `env_seed, env_seed + 1, ...` (wrapping) when given, so that `--env-seed N` picks the
/// episodes and episode i of `--env-seed N` is episode 0 of `--env-seed N+i`; otherwise
/// [`episode_seed`]`(agent_seed, CheckpointEval, i)`, as before `--env-seed` existed.
pub fn eval_reset_seeds(agent_seed: u64, env_seed: Option<u64>, episodes: usize) -> Vec<u64> {
    (0..episodes as u64)
        .map(|i| match env_seed {
            Some(n) => n.wrapping_add(i),
            None => episode_seed(agent_seed, EpisodeKind::CheckpointEval, i),
        })
        .collect()
}
