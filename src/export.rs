//! `moderate export`: one seed's trained actor out of a checkpoint
//! ([`crate::trained_actor::load_actor`], which `moderate eval` uses too), written as a file;
//! this module only writes files (evaluating is `eval.rs`).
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
use crate::out_guard::{Kind, Output};
use crate::policy::{ExportMeta, Policy, PolicyKind};
use crate::trained_actor::TrainedActor;
use anyhow::Result;
use graphs::pytree::{self, Pytree};
use std::path::Path;

/// What `moderate export --format` writes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// The actor's tensors as plain safetensors (layout in this module's doc).
    #[default]
    Safetensors,
    /// The deterministic policy as an ONNX model (layout in `onnx.rs`'s module doc).
    Onnx,
}

/// [`export_to`] in safetensors (layout in this module's doc), without `--overwrite`.
pub fn export(actor: &TrainedActor, out: &Path) -> Result<()> {
    export_as(actor, out, Format::Safetensors)
}

/// [`export_to`] without `--overwrite`.
pub fn export_as(actor: &TrainedActor, out: &Path, format: Format) -> Result<()> {
    export_to(actor, out, format, false)
}

/// Write the actor to `out` in `format`, once the output guard allows it (`overwrite`: also in
/// place of a file of another kind). The ONNX model is built from the [`Policy`] of the same
/// tensors and metadata, so it passes the checks an exported file passes when read.
pub fn export_to(actor: &TrainedActor, out: &Path, format: Format, overwrite: bool) -> Result<()> {
    let kind = match format {
        Format::Safetensors => Kind::Safetensors,
        Format::Onnx => Kind::Onnx,
    };
    let target =
        Output { flag: "--out", path: out, kind, inputs: &[("--checkpoint", &actor.source)], overwrite }.check()?;
    let meta = export_meta(actor)?;
    match format {
        Format::Safetensors => {
            let mut file = Checkpoint::plain(meta.to_metadata());
            for (name, (shape, data)) in pytree::names(&actor.actor).into_iter().zip(pytree::leaves(&actor.actor)) {
                file.insert(name, HostTensor::from_slice(shape.clone(), data));
            }
            file.save_atomic(&target)
        }
        Format::Onnx => {
            let in_f64 =
                actor.actor.map_ref(&mut |(shape, data)| (shape.clone(), data.iter().map(|&x| f64::from(x)).collect()));
            let policy = Policy::from_actor(meta, in_f64, &actor.source)?;
            write_atomic(&target, &crate::onnx::policy_model(&policy))
        }
    }
}

/// The exported file's metadata (this module's doc), the action bounds of the run's env.
fn export_meta(actor: &TrainedActor) -> Result<ExportMeta> {
    actor.cfg.use_gym_python();
    let probe = envs::make(&actor.cfg.env, &envs::parse_options(&actor.cfg.env_options)?)?;
    let space = probe.action_space();
    Ok(ExportMeta {
        kind: PolicyKind::of(actor.cfg.algo),
        algo: actor.cfg.algo,
        env: actor.cfg.env.clone(),
        env_options: actor.cfg.env_options.clone(),
        seed: actor.seed,
        action_low: space.low.clone(),
        action_high: space.high.clone(),
    })
}
