//! Where a run stands on the host: counters, each seed's current episode and exploration RNG.
//! With the device state and the replay it is everything a checkpoint holds, and this file is
//! the one place that names its tensors (`trainer.*`), both ways.

use crate::checkpoint::{Checkpoint, HostTensor};
use anyhow::{ensure, Result};
use envs::rng::Rng;

/// The stream id of each seed's exploration RNG in [`Rng::from_stream`] ("action").
const STREAM_ACTIONS: u64 = 0x6163_7469_6f6e;

pub(super) struct Progress {
    /// Env steps per seed done.
    pub step: u64,
    /// Gradient updates done (the TD3 delay counts on it).
    pub n_updates: u64,
    /// Per seed: the current training episode's index, return and length so far.
    pub episode_index: Vec<u64>,
    pub episode_return: Vec<f64>,
    pub episode_length: Vec<u64>,
    /// Per seed: the current episode's actions, `[len * act]`, to replay it on resume.
    pub episode_actions: Vec<Vec<f32>>,
    /// Per seed: warm-up actions and exploration noise.
    pub action_rng: Vec<Rng>,
}

fn key(field: &str) -> String {
    format!("trainer.{field}")
}

impl Progress {
    pub fn new(seeds: &[u64]) -> Progress {
        let s = seeds.len();
        Progress {
            step: 0,
            n_updates: 0,
            episode_index: vec![0; s],
            episode_return: vec![0.0; s],
            episode_length: vec![0; s],
            episode_actions: vec![vec![]; s],
            action_rng: seeds.iter().map(|&k| Rng::from_stream(k, STREAM_ACTIONS)).collect(),
        }
    }

    /// The checkpoint tensors (`trainer.*`); `act` is the action width.
    pub fn to_tensors(&self, act: usize) -> Vec<(String, HostTensor<'static>)> {
        let s = self.episode_index.len();
        let rng: Vec<u64> = self.action_rng.iter().flat_map(|r| r.state()).collect();
        let mut out = vec![
            (key("step"), HostTensor::scalar(self.step)),
            (key("n_updates"), HostTensor::scalar(self.n_updates)),
            (key("episode_index"), HostTensor::from_slice(vec![s], &self.episode_index)),
            (key("episode_return"), HostTensor::from_slice(vec![s], &self.episode_return)),
            (key("episode_length"), HostTensor::from_slice(vec![s], &self.episode_length)),
            (key("action_rng"), HostTensor::from_slice(vec![s, 4], &rng)),
        ];
        for (k, a) in self.episode_actions.iter().enumerate() {
            out.push((key(&format!("episode_actions.{k}")), HostTensor::from_slice(vec![a.len() / act, act], a)));
        }
        out
    }

    /// The gradient updates done by the checkpoint `ck` (its `trainer.n_updates`), read without
    /// taking anything out of it.
    pub fn updates_in(ck: &Checkpoint<'_>) -> Result<u64> {
        ck.get(&key("n_updates"))?.to_scalar()
    }

    /// The progress [`Progress::to_tensors`] wrote, for `seeds` seeds, taken out of `ck`. (Files
    /// of earlier builds also hold `trainer.evals_done`, which evaluation seeds no longer use.)
    pub fn from_checkpoint(ck: &mut Checkpoint<'_>, seeds: usize, act: usize) -> Result<Progress> {
        let mut take = |field: &str| ck.take(&key(field));
        let step = take("step")?.to_scalar()?;
        let n_updates = take("n_updates")?.to_scalar()?;
        let episode_index: Vec<u64> = take("episode_index")?.to_vec()?;
        let episode_return = take("episode_return")?.to_vec()?;
        let episode_length = take("episode_length")?.to_vec()?;
        let rng: Vec<u64> = take("action_rng")?.to_vec()?;
        ensure!(
            episode_index.len() == seeds && rng.len() == 4 * seeds,
            "checkpoint trainer state is for another number of seeds"
        );
        let action_rng = rng.chunks(4).map(|c| Rng::from_state([c[0], c[1], c[2], c[3]])).collect::<Result<_>>()?;
        let mut episode_actions = vec![];
        for k in 0..seeds {
            let name = key(&format!("episode_actions.{k}"));
            let t = ck.take(&name)?;
            let shape = &t.shape;
            ensure!(shape.len() == 2 && shape[1] == act, "tensor `{name}` has shape {shape:?}, expected [len, {act}]");
            episode_actions.push(t.to_vec()?);
        }
        Ok(Progress { step, n_updates, episode_index, episode_return, episode_length, episode_actions, action_rng })
    }
}
