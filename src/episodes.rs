//! Episodes of a fixed policy: the reset seed of every episode, the normalised-to-env action
//! map, and the one episode runner ([`run_lockstep`], with a hook on every reset and step) that
//! the trainer's periodic evaluation, `moderate eval`, the bias evaluation and the video
//! recorder run their episodes with.
//!
//! Not here: which policy runs (the act programs, `train.rs`), where results go (`metrics.rs`).

use anyhow::Result;
use envs::rng::Rng;
use envs::{Env, Space, Step};
use std::ops::DerefMut;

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

/// What a [`run_lockstep`] hook sees of env k.
pub enum Event<'a, E: ?Sized, X> {
    /// Env k was reset for its next episode, at `obs`.
    Reset { k: usize, env: &'a E, obs: &'a [f64] },
    /// Env k took `action` (in [-1, 1]; `extra` is what the policy call returned beside the
    /// actions of every env) at `obs`, and the env returned `step`.
    Step { k: usize, env: &'a E, obs: &'a [f64], action: &'a [f32], extra: &'a X, step: &'a Step },
}

/// What env k does after a hook's event.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Then {
    /// Go on: the next step, or after a terminal step the next episode.
    Go,
    /// End the episode here, terminal or not, and start the next (a cap on its steps).
    EndEpisode,
    /// Run no further step on env k.
    Stop,
}

/// Runs episodes on every env in lockstep, one `policy` call per step for all the envs still
/// running (`[S][obs]` -> `[S][act]` in [-1, 1] and anything else the hook needs), the actions
/// mapped to each env's bounds; env k's episode i resets with `reset_seed(k, i)`. `hook` sees
/// every reset and every step and says what env k does next; the run ends when every env is
/// stopped. An env that has stopped waits (its action is computed and ignored), so one
/// compiled call serves every seed at every step. Episodes end at termination or truncation
/// (the env's TimeLimit), or where the hook ends them.
pub fn run_lockstep<B, E, X>(
    envs: &mut [B],
    space: &Space,
    reset_seed: impl Fn(usize, u64) -> u64,
    mut policy: impl FnMut(&[Vec<f64>]) -> Result<(Vec<Vec<f32>>, X)>,
    mut hook: impl FnMut(Event<'_, E, X>) -> Result<Then>,
) -> Result<()>
where
    B: DerefMut<Target = E>,
    E: Env + ?Sized,
{
    let s = envs.len();
    let mut episode = vec![0u64; s];
    let mut running = vec![true; s];
    let mut obs = Vec::with_capacity(s);
    for (k, env) in envs.iter_mut().enumerate() {
        let o = env.reset(reset_seed(k, 0))?;
        running[k] = hook(Event::Reset { k, env: &**env, obs: &o })? != Then::Stop;
        obs.push(o);
    }
    while running.iter().any(|&r| r) {
        let (actions, extra) = policy(&obs)?;
        for k in 0..s {
            if !running[k] {
                continue;
            }
            let step = envs[k].step(&unscale(&actions[k], space))?;
            let then =
                hook(Event::Step { k, env: &*envs[k], obs: &obs[k], action: &actions[k], extra: &extra, step: &step })?;
            if then == Then::Stop {
                running[k] = false;
            } else if then == Then::EndEpisode || step.terminated || step.truncated {
                episode[k] += 1;
                obs[k] = envs[k].reset(reset_seed(k, episode[k]))?;
                running[k] = hook(Event::Reset { k, env: &*envs[k], obs: &obs[k] })? != Then::Stop;
            } else {
                obs[k] = step.obs;
            }
        }
    }
    Ok(())
}

/// Each env's undiscounted returns over `episodes` episodes of `policy` ([`run_lockstep`]).
pub fn run_episodes<B, E>(
    envs: &mut [B],
    space: &Space,
    episodes: usize,
    reset_seed: impl Fn(usize, u64) -> u64,
    mut policy: impl FnMut(&[Vec<f64>]) -> Result<Vec<Vec<f32>>>,
) -> Result<Vec<Vec<f64>>>
where
    B: DerefMut<Target = E>,
    E: Env + ?Sized,
{
    let mut returns: Vec<Vec<f64>> = vec![vec![]; envs.len()];
    if episodes == 0 {
        return Ok(returns);
    }
    let mut current = vec![0.0; envs.len()];
    run_lockstep(
        envs,
        space,
        reset_seed,
        |obs| Ok((policy(obs)?, ())),
        |event| {
            let Event::Step { k, step, .. } = event else { return Ok(Then::Go) };
            current[k] += step.reward;
            if !(step.terminated || step.truncated) {
                return Ok(Then::Go);
            }
            returns[k].push(std::mem::take(&mut current[k]));
            Ok(if returns[k].len() == episodes { Then::Stop } else { Then::Go })
        },
    )?;
    Ok(returns)
}
