//! The best actor of every seed: at every evaluation, a seed whose mean evaluation return beats
//! its best so far has its actor copied to the host, and `checkpoints/best_actors.safetensors`
//! is rewritten (atomically) with every seed's best actor.
//!
//! Per seed and not per run, because the seeds of a run are independent agents that peak at
//! different steps: row k of each `state.actor.*` tensor is seed k's actor from the step recorded
//! for it. The file is a checkpoint (format version, checksum, the run's config) holding only
//! actor tensors, so `eval --checkpoint` and `export --checkpoint` read it as they read
//! `latest.safetensors` (`--best` picks it), and its [`BEST`] metadata lists, per seed, the step
//! and the evaluation that made it the best: `[{"seed":0,"step":25000,"mean_return":..,
//! "std_return":..}, ...]`. Ties keep the earlier step.
//!
//! Resume: the latest checkpoint carries the same record and actors (`best.actor.*` tensors and
//! the [`BEST`] key), and a resumed run rewrites the file from them, so the file never holds an
//! actor from after the checkpoint that the resumed run redoes differently. A checkpoint of a
//! build before best actors has neither: the resumed run starts its record afresh.

use crate::agents::Actor;
use crate::checkpoint::{Checkpoint, DType, HostTensor};
use crate::config::TrainConfig;
use anyhow::{anyhow, bail, ensure, Context, Result};
use graphs::pjrt::DeviceBuffer;
use graphs::pytree;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The metadata key of the per-seed record, in `best_actors.safetensors` and in the latest
/// checkpoint.
pub const BEST: &str = "best";

/// The file name, inside the run's `checkpoints/` directory.
pub const BEST_ACTORS: &str = "best_actors.safetensors";

/// The prefix of the best actors' tensors inside the latest checkpoint (apart from the current
/// actor's `state.actor.`).
const IN_CHECKPOINT: &str = "best.actor.";

/// The prefix of the actors' tensors in `best_actors.safetensors`: the latest checkpoint's, so
/// that readers of a checkpoint's actor read this file unchanged.
const IN_FILE: &str = "state.actor.";

/// `RUN_DIR/checkpoints/best_actors.safetensors`.
pub fn best_actors_path(run_dir: &Path) -> PathBuf {
    run_dir.join("checkpoints").join(BEST_ACTORS)
}

/// The evaluation that made an actor its seed's best.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BestRecord {
    /// The trained seed.
    pub seed: u64,
    /// The env step of the evaluation.
    pub step: u64,
    /// Its mean return.
    pub mean_return: f64,
    /// Its standard deviation over the episodes.
    pub std_return: f64,
}

/// Every seed's best actor so far, on the host.
#[derive(Clone, Debug, Default)]
pub struct BestActors {
    /// Per seed (in the run's order), its best evaluation; `None` before its first.
    pub records: Vec<Option<BestRecord>>,
    /// Actor tensor name (without prefix) -> dtype, shape `[S, ...]` and bytes, row k = seed k's
    /// best actor.
    tensors: BTreeMap<String, (DType, Vec<usize>, Vec<u8>)>,
}

impl BestActors {
    /// No evaluation yet, for `seeds` seeds.
    pub fn new(seeds: usize) -> BestActors {
        BestActors { records: vec![None; seeds], tensors: BTreeMap::new() }
    }

    /// Takes the evaluation `evals` (per seed: mean, std) at `step` of the current `actor`
    /// (`[S, ...]` leaves): the seeds that beat their best get their row of every actor tensor
    /// copied. True when one did (the file is then out of date).
    pub fn observe(
        &mut self,
        seeds: &[u64],
        step: u64,
        evals: &[(f64, f64)],
        actor: &Actor<DeviceBuffer>,
    ) -> Result<bool> {
        // A seed's first evaluation is its best unless NaN; ties keep the earlier step.
        let improved: Vec<usize> = (0..seeds.len())
            .filter(|&k| self.records[k].as_ref().map_or(!evals[k].0.is_nan(), |best| evals[k].0 > best.mean_return))
            .collect();
        if improved.is_empty() {
            return Ok(false);
        }
        let s = seeds.len();
        for (name, buf) in pytree::named(actor) {
            let a = buf.aval();
            let bytes = buf.to_host_bytes()?;
            let row = bytes.len() / s;
            let (_, _, kept) = self.tensors.entry(name).or_insert_with(|| (a.dtype, a.shape.clone(), bytes.clone()));
            for &k in &improved {
                kept[k * row..(k + 1) * row].copy_from_slice(&bytes[k * row..(k + 1) * row]);
            }
        }
        for &k in &improved {
            self.records[k] =
                Some(BestRecord { seed: seeds[k], step, mean_return: evals[k].0, std_return: evals[k].1 });
        }
        Ok(true)
    }

    /// Puts the actors (their names prefixed with `prefix`) and the record into `ck`.
    fn fill(&self, ck: &mut Checkpoint<'_>, prefix: &str) -> Result<()> {
        for (name, (dtype, shape, bytes)) in &self.tensors {
            ck.insert(format!("{prefix}{name}"), HostTensor::new(*dtype, shape.clone(), bytes.clone())?);
        }
        let records: Vec<&BestRecord> = self.records.iter().flatten().collect();
        ck.metadata.insert(BEST.into(), serde_json::to_string(&records)?);
        Ok(())
    }

    /// Adds the record and the actors to the latest checkpoint `ck` (nothing before the first
    /// evaluation).
    pub fn add_to_checkpoint(&self, ck: &mut Checkpoint<'_>) -> Result<()> {
        if self.tensors.is_empty() {
            return Ok(());
        }
        self.fill(ck, IN_CHECKPOINT)
    }

    /// The record and actors a checkpoint carries (see [`BestActors::add_to_checkpoint`]), for
    /// `seeds`; none in a checkpoint from before the first evaluation or from an older build.
    pub fn from_checkpoint(ck: &Checkpoint<'_>, seeds: &[u64]) -> Result<BestActors> {
        let mut best = BestActors::new(seeds.len());
        let Some(json) = ck.metadata.get(BEST) else { return Ok(best) };
        let records: Vec<BestRecord> =
            serde_json::from_str(json).with_context(|| format!("the `{BEST}` metadata of the checkpoint"))?;
        for r in records {
            let k = seeds.iter().position(|&s| s == r.seed).ok_or_else(|| {
                anyhow!("the checkpoint's best actor record names seed {}, which the run does not train", r.seed)
            })?;
            best.records[k] = Some(r);
        }
        for (name, t) in &ck.tensors {
            if let Some(rest) = name.strip_prefix(IN_CHECKPOINT) {
                let s = seeds.len();
                ensure!(
                    t.shape.first() == Some(&s),
                    "checkpoint tensor {name} has shape {:?}, expected a leading seed axis of {s}",
                    t.shape
                );
                best.tensors.insert(rest.to_string(), (t.dtype, t.shape.clone(), t.bytes()?.to_vec()));
            }
        }
        if best.tensors.is_empty() {
            bail!("the checkpoint records best actors (`{BEST}` metadata) but holds no {IN_CHECKPOINT}* tensors");
        }
        Ok(best)
    }

    /// Writes `RUN_DIR/checkpoints/best_actors.safetensors` (atomically), stamped with the step
    /// of the latest of its actors.
    pub fn write(&self, cfg: &TrainConfig, run_dir: &Path) -> Result<()> {
        let step = self.records.iter().flatten().map(|r| r.step).max().unwrap_or(0);
        let mut ck = Checkpoint::new(cfg, step);
        self.fill(&mut ck, IN_FILE)?;
        ck.save_atomic(&best_actors_path(run_dir))
    }
}

/// The per-seed record of a checkpoint file written by [`BestActors::write`] (None for another
/// checkpoint), for `eval --best` and `export --best` to say which step they read.
pub fn read_record(ck: &Checkpoint<'_>) -> Result<Option<Vec<BestRecord>>> {
    let json = ck.metadata.get(BEST);
    json.map(|json| serde_json::from_str(json).with_context(|| format!("the `{BEST}` metadata"))).transpose()
}

/// The best-actors file of the run that `checkpoint` (a file in a run's `checkpoints/`) belongs
/// to, for `--best`; an error says why there is none. The file beside the checkpoint is checked
/// against it as a resumed checkpoint is against `config.toml`: a config that differs in
/// anything but `steps` (another run's file copied there) is refused, listing the fields. The
/// checkpoint given being that file itself, it is checked against the run's `config.toml`.
pub fn best_actors_beside(checkpoint: &Path) -> Result<PathBuf> {
    let dir = checkpoint.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let path = dir.join(BEST_ACTORS);
    if checkpoint.file_name().is_some_and(|n| n == BEST_ACTORS) {
        belongs_to_its_run(checkpoint).context("--best")?;
        return Ok(checkpoint.to_path_buf());
    }
    if !path.is_file() {
        let (p, c) = (path.display(), checkpoint.display());
        bail!("--best: {p} does not exist: the run of --checkpoint {c} has had no evaluation yet, or was trained by a build before best actors were kept");
    }
    let ours = config_of(checkpoint).with_context(|| format!("--checkpoint {}", checkpoint.display()))?;
    refuse_foreign(&path, &ours, checkpoint).context("--best")?;
    Ok(path)
}

/// Refuses a best-actors file `best` inside a run's `checkpoints/` whose config is not that
/// run's `config.toml` (another run's file copied there), with or without `--best`: its actors
/// would be reported as the best of this run. A file outside a run directory passes.
pub fn belongs_to_its_run(best: &Path) -> Result<()> {
    let run_cfg = best.parent().and_then(Path::parent).map(|run| run.join("config.toml")).filter(|p| p.is_file());
    if let Some(run_cfg) = run_cfg {
        let text = std::fs::read_to_string(&run_cfg).with_context(|| format!("cannot read {}", run_cfg.display()))?;
        let ours = TrainConfig::from_toml_str(&text).with_context(|| format!("{}", run_cfg.display()))?;
        refuse_foreign(best, &ours, &run_cfg)?;
    }
    Ok(())
}

/// The config in a checkpoint file's metadata, without checking any tensor.
fn config_of(path: &Path) -> Result<TrainConfig> {
    Checkpoint::load_deferring(path, |_| true)?.config()
}

/// Refuses the best-actors file `best` unless its config is `ours` (that of `reference`) but for
/// `steps`.
fn refuse_foreign(best: &Path, ours: &TrainConfig, reference: &Path) -> Result<()> {
    let theirs = config_of(best).with_context(|| format!("the best actors {}", best.display()))?;
    let diffs = crate::train::rundir::named_config_differences(("best actors", &theirs), ("run", ours), &["steps"]);
    if !diffs.is_empty() {
        let (b, r, d) = (best.display(), reference.display(), diffs.join("\n  "));
        bail!("the best actors {b} do not belong to the run of {r}: their config differs from the run's:\n  {d}\n(another run's file? its best actors would be reported as this run's)");
    }
    Ok(())
}
