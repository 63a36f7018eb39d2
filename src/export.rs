//! `moderate export`: one seed's trained actor out of a checkpoint ([`load_actor`], which
//! `moderate eval` uses too), written as a file; this module only writes files (evaluating
//! is `eval.rs`).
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
//! by [`out_guard`](crate::out_guard): an export never takes the place of its checkpoint, of a
//! run's file, of a checkpoint or of a non-file.

use crate::atomic::write_atomic;
use crate::checkpoint::{Checkpoint, HostTensor};
use crate::config::TrainConfig;
use crate::out_guard::{Kind, Output};
use crate::policy::{ExportMeta, Policy, PolicyKind};
use crate::train::best::{read_record, BestRecord};
use anyhow::{anyhow, bail, Context, Result};
use std::collections::BTreeMap;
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
            crate::train::best::belongs_to_its_run(path)?;
            let r = records.into_iter().find(|r| r.seed == seed);
            Some(r.ok_or_else(|| anyhow!("{}: no best actor of seed {seed} is recorded", path.display()))?)
        }
        _ => None,
    };
    Ok(Actor { cfg, seed, source: path.to_path_buf(), tensors, best })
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
/// once the output guard allows it.
pub fn export(actor: &Actor, out: &Path) -> Result<()> {
    export_as(actor, out, Format::Safetensors)
}

/// [`export_to`] without `--overwrite`.
pub fn export_as(actor: &Actor, out: &Path, format: Format) -> Result<()> {
    export_to(actor, out, format, false)
}

/// Write the actor to `out` in `format`, once the output guard allows it (`overwrite`: also in
/// place of a file of another kind). The ONNX model is built from the safetensors form read
/// back as a [`Policy`], so both formats pass the same checks and compute the same network.
pub fn export_to(actor: &Actor, out: &Path, format: Format, overwrite: bool) -> Result<()> {
    let kind = match format {
        Format::Safetensors => Kind::Safetensors,
        Format::Onnx => Kind::Onnx,
    };
    let target =
        Output { flag: "--out", path: out, kind, inputs: &[("--checkpoint", &actor.source)], overwrite }.check()?;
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
    let meta = ExportMeta {
        kind: PolicyKind::of(actor.cfg.algo),
        algo: actor.cfg.algo,
        env: actor.cfg.env.clone(),
        env_options: actor.cfg.env_options.clone(),
        seed: actor.seed,
        action_low: space.low.clone(),
        action_high: space.high.clone(),
    };
    let mut ck = Checkpoint::plain(meta.to_metadata());
    for (name, (shape, data)) in &actor.tensors {
        ck.insert(name.clone(), HostTensor::from_slice(shape.clone(), data));
    }
    Ok(ck)
}
