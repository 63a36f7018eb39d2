//! Episodes of a fixed policy: the reset seed of every episode, the normalised-to-env action
//! map, and the lockstep episode runner shared by the trainer's periodic evaluation and
//! `moderate eval`.
//!
//! Not here: which policy runs (the act programs, `train.rs`), where results go (`metrics.rs`).

use crate::replay::Rng;
use anyhow::Result;
use envs::{Env, Space};

/// What an episode is for: each kind draws its reset seeds from a stream of its own, so training
/// episodes, periodic evaluations, bias evaluations and `moderate eval` never share a reset.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EpisodeKind {
    /// Training episodes of the run.
    Train = 1,
    /// The run's periodic (and final) evaluations.
    Eval = 2,
    /// `moderate eval` on a checkpoint, without `--env-seed`.
    CheckpointEval = 3,
    /// The run's bias evaluations (`train/bias.rs`), on an env of their own.
    Bias = 4,
}

/// The reset seed of episode `index` of `kind` for `seed`: a draw of its own stream, so episodes
/// of one seed and of different seeds get unrelated resets.
pub fn episode_seed(seed: u64, kind: EpisodeKind, index: u64) -> u64 {
    Rng::from_stream(seed, ((kind as u64) << 56) ^ index).next_u64()
}

/// Normalised action in [-1, 1] -> the env's bounds (SB3's `unscale_action`).
pub fn unscale(a: &[f32], space: &Space) -> Vec<f64> {
    a.iter().enumerate().map(|(i, &x)| space.low[i] + 0.5 * (x as f64 + 1.0) * (space.high[i] - space.low[i])).collect()
}

/// Run `episodes` episodes on every env in lockstep, one `policy` call per step for all envs
/// (`[S][obs]` -> `[S][act]` in [-1, 1]); env k's episode i resets with `reset_seed(k, i)`.
/// Returns each env's undiscounted returns. An env that has finished its episodes waits (its
/// action is computed and ignored), so one compiled call serves every seed at every step.
pub fn run_episodes<E: Env + ?Sized>(
    envs: &mut [Box<E>],
    space: &Space,
    episodes: usize,
    reset_seed: impl Fn(usize, u64) -> u64,
    mut policy: impl FnMut(&[Vec<f64>]) -> Result<Vec<Vec<f32>>>,
) -> Result<Vec<Vec<f64>>> {
    let s = envs.len();
    let mut returns: Vec<Vec<f64>> = vec![vec![]; s];
    let mut current = vec![0.0; s];
    let mut obs: Vec<Vec<f64>> = envs.iter_mut().enumerate().map(|(k, e)| e.reset(reset_seed(k, 0))).collect();
    while returns.iter().any(|r| r.len() < episodes) {
        let actions = policy(&obs)?;
        for k in 0..s {
            if returns[k].len() >= episodes {
                continue;
            }
            let st = envs[k].step(&unscale(&actions[k], space))?;
            current[k] += st.reward;
            if st.terminated || st.truncated {
                returns[k].push(current[k]);
                current[k] = 0.0;
                if returns[k].len() < episodes {
                    obs[k] = envs[k].reset(reset_seed(k, returns[k].len() as u64));
                }
            } else {
                obs[k] = st.obs;
            }
        }
    }
    Ok(returns)
}
