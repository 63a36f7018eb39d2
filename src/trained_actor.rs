//! One seed's trained actor out of a checkpoint or a best-actors file, as its type
//! ([`Actor`](crate::agents::Actor) of host tensors without the seed axis): what `moderate eval --checkpoint`
//! compiles and `moderate export` writes.

use crate::agents::Actor;
use crate::checkpoint::Checkpoint;
use crate::config::TrainConfig;
use crate::train::best::{read_record, BestRecord};
use anyhow::{anyhow, bail, Context, Result};
use graphs::Tree;
use std::path::{Path, PathBuf};

/// A host tensor of one seed's actor: its shape and row-major values.
pub type HostLeaf = (Vec<usize>, Vec<f32>);

/// One seed's actor from a checkpoint, with the run it came from.
pub struct TrainedActor {
    pub cfg: TrainConfig,
    pub seed: u64,
    /// The checkpoint file it was read from.
    pub source: PathBuf,
    /// The network, of the kind the run's algorithm has.
    pub actor: Actor<HostLeaf>,
    /// When read from `best_actors.safetensors`: the evaluation that made it the seed's best.
    pub best: Option<BestRecord>,
}

/// Read seed `seed`'s actor (default: the run's first seed) from a checkpoint file. Refused,
/// naming the file: a seed the run did not train, a file without actor tensors, an actor
/// tensor without the seed axis, one the algorithm's actor lacks or does not use.
pub fn load_actor(path: &Path, seed: Option<u64>) -> Result<TrainedActor> {
    // The replay is most of the file and is never read here: deferring its check leaves its
    // pages untouched.
    let ck = Checkpoint::load_deferring(path, |name| name.starts_with("replay."))?;
    let cfg = ck.config()?;
    let seed = seed.unwrap_or(cfg.seeds[0]);
    let Some(k) = cfg.seeds.iter().position(|&s| s == seed) else {
        bail!("seed {seed} was not trained in {} (its seeds: {:?})", path.display(), cfg.seeds);
    };
    let mut tensors: Tree<HostLeaf> = Tree::new();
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
    let origin = || format!("{}: the actor of seed {seed}", path.display());
    let actor = Actor::take(&mut tensors, "", cfg.algo.is_deterministic()).with_context(origin)?;
    if let Some(extra) = tensors.names().next() {
        bail!("{} has a tensor `actor.{extra}` that {}'s actor does not use", origin(), cfg.algo);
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
    Ok(TrainedActor { cfg, seed, source: path.to_path_buf(), actor, best })
}
