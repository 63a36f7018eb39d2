//! `moderate eval`: one entry point, [`evaluate`], for every source of a policy (a checkpoint's
//! seed, a best actor, an exported actor) with or without a video, so that each is evaluated
//! over the same episodes (reset seeds, [`eval_reset_seeds`]) by the same rules.
//!
//! A checkpoint's (or best-actors file's) actor runs compiled by XLA ([`CompiledActor`], at the
//! run's matmul precision, as its evaluations during training did); an exported one runs on the
//! host ([`Policy`]). With a video, the episodes are rendered as they run (`video.rs`): the
//! returns are those of the same evaluation without it.
//!
//! Not here: the episode runner and reset-seed streams (`episodes.rs`), reading a checkpoint's
//! actor (`trained_actor.rs`), the recording (`video.rs`).

use crate::agents::{self, make_agent, Dims};
use crate::episodes::{episode_seed, run_episodes, EpisodeKind};
use crate::metrics::mean_std;
use crate::policy::Policy;
use crate::train::best::BestRecord;
use crate::train::{act, compile_act};
use crate::trained_actor::{load_actor, TrainedActor};
use crate::video::{check_out, record_episodes, renderable, VideoSummary};
use anyhow::{bail, Context, Result};
use envs::Env;
use graphs::pjrt::{Client, DeviceBuffer, Executable};
use graphs::pytree::{self, Pytree};
use std::path::Path;

/// Where the policy comes from.
#[derive(Clone, Copy, Debug)]
pub enum Source<'a> {
    /// Trained seed `agent_seed` (default: the run's first) of a checkpoint or best-actors file.
    Checkpoint { path: &'a Path, agent_seed: Option<u64> },
    /// An exported actor (`moderate export`), run on the host.
    Policy(&'a Path),
}

/// A video of the evaluation's episodes: the MP4 file and its frame size (width, height) in
/// pixels.
#[derive(Clone, Copy, Debug)]
pub struct Video<'a> {
    pub out: &'a Path,
    pub size: (usize, usize),
    /// Replace an existing file that is not an MP4 video (`--overwrite`).
    pub overwrite: bool,
}

/// `moderate eval`: the deterministic policy of `source` over `episodes` episodes (reset seeds
/// of [`eval_reset_seeds`]; an exported actor gets those of its checkpoint's seed, so its
/// evaluation repeats that one), recorded to `video` when given. Returns the evaluation and
/// what the video holds.
pub fn evaluate(
    source: Source,
    episodes: usize,
    env_seed: Option<u64>,
    video: Option<Video>,
) -> Result<(Evaluation, Option<VideoSummary>)> {
    if episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if let Some(v) = video {
        // Before any compile or episode: a video that cannot be written is refused first, and
        // never in place of the file the policy comes from.
        let input = match source {
            Source::Checkpoint { path, .. } => ("--checkpoint", path),
            Source::Policy(path) => ("--policy", path),
        };
        check_out(v.out, &[input], v.overwrite)?;
    }
    let size = video.map(|v| v.size);
    // Each source gives its env, trained seed, best record and one-observation policy.
    type Act<'a> = Box<dyn FnMut(&[f64]) -> Result<Vec<f32>> + 'a>;
    let (mut env, agent_seed, best, mut act): (_, _, _, Act) = match source {
        Source::Checkpoint { path, agent_seed } => {
            let actor = load_actor(path, agent_seed)?;
            let cfg = &actor.cfg;
            cfg.use_gym_python();
            let options = envs::parse_options(&cfg.env_options)?;
            let env = match size {
                Some(size) if envs::gym::is_gym_id(&cfg.env) => envs::gym::make_for_video(&cfg.env, &options, size)?,
                _ => envs::make(&cfg.env, &options)?,
            };
            if video.is_some() {
                renderable(env.as_ref(), &cfg.env)?;
            }
            let compiled = CompiledActor::new(&actor, env.observation_space().size(), env.action_space().size())?;
            (env, actor.seed, actor.best, Box::new(move |obs| compiled.act(obs)))
        }
        Source::Policy(path) => {
            let policy = Policy::load(path)?;
            let env = env_of_policy(&policy, size)?;
            if video.is_some() {
                renderable(env.as_ref(), policy.env())?;
            }
            let seed = policy.seed();
            let act = move |obs: &[f64]| -> Result<Vec<f32>> {
                let row = ndarray::ArrayView2::from_shape((1, obs.len()), obs)?;
                Ok(policy.normalised_actions(row).iter().map(|&x| x as f32).collect())
            };
            (env, seed, None, Box::new(act))
        }
    };
    let reset_seeds = eval_reset_seeds(agent_seed, env_seed, episodes);
    let (returns, recorded) = match video {
        None => {
            let space = env.action_space().clone();
            let policy = |obs: &[Vec<f64>]| obs.iter().map(|o| act(o)).collect();
            (run_episodes(&mut [env], &space, episodes, |_, i: u64| reset_seeds[i as usize], policy)?.remove(0), None)
        }
        Some(v) => {
            let recorded = record_episodes(env.as_mut(), &reset_seeds, None, v.size, v.out, act)?;
            (recorded.returns.clone(), Some(recorded))
        }
    };
    let (mean_return, std_return) = mean_std(&returns);
    Ok((Evaluation { agent_seed, reset_seeds, returns, mean_return, std_return, best }, recorded))
}

/// One seed's deterministic actor compiled by XLA (CPU): what `moderate eval --checkpoint`
/// runs, and the reference the exported forms are tested against.
pub struct CompiledActor {
    client: Client,
    exe: Executable,
    params: agents::Actor<DeviceBuffer>,
}

impl CompiledActor {
    /// Compiles the act program of `actor`'s algorithm for one observation of `obs_dim` values.
    pub fn new(actor: &TrainedActor, obs_dim: usize, act_dim: usize) -> Result<CompiledActor> {
        let cfg = &actor.cfg;
        let dims = Dims { seeds: 1, obs: obs_dim, act: act_dim, batch: cfg.batch_size };
        let agent = make_agent(cfg, dims);
        let client = Client::cpu()?;
        let uploaded = pytree::leaves(&actor.actor).into_iter().map(|(shape, data)| {
            let with_seed_axis: Vec<usize> = std::iter::once(1).chain(shape.iter().copied()).collect();
            client.buffer(data, &with_seed_axis)
        });
        let params = pytree::rebuild(&actor.actor, uploaded.collect::<Result<Vec<_>>>()?)?;
        let avals = params.map_ref(&mut |b| b.aval().clone());
        // With the run's matmul settings, so that it acts as the run's evaluations did.
        let matmuls = crate::train::Matmuls::resolve(cfg, &client);
        let exe = matmuls.apply(|| compile_act(&client, agent.as_ref(), &avals, 1, dims.obs, true))?;
        Ok(CompiledActor { client, exe, params })
    }

    /// The deterministic action in [-1, 1] for one raw observation.
    pub fn act(&self, obs: &[f64]) -> Result<Vec<f32>> {
        Ok(act(&self.client, &self.exe, &self.params, &[obs.to_vec()], &[0, 0])?.remove(0))
    }
}

/// What `moderate eval` found: one seed's deterministic policy over some episodes.
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation {
    /// The trained seed whose actor ran.
    pub agent_seed: u64,
    pub reset_seeds: Vec<u64>,
    /// Each episode's undiscounted return.
    pub returns: Vec<f64>,
    pub mean_return: f64,
    /// Population standard deviation of the returns.
    pub std_return: f64,
    /// The evaluation during training that made this actor its seed's best (a best-actors file).
    pub best: Option<BestRecord>,
}

/// The env (with its options) that an exported policy's metadata names, after checking that
/// the policy's sizes and action bounds are the env's; a `gym:` env made to draw frames of
/// `video_size` where it is for a video.
pub fn env_of_policy(policy: &Policy, video_size: Option<(usize, usize)>) -> Result<Box<dyn Env + Send>> {
    let origin = format!("policy {}", policy.source().display());
    let options =
        envs::parse_options(policy.env_options()).with_context(|| format!("{origin}: metadata `env_options`"))?;
    let env = match video_size {
        Some(size) if envs::gym::is_gym_id(policy.env()) => envs::gym::make_for_video(policy.env(), &options, size),
        _ => envs::make(policy.env(), &options),
    };
    let env = env.with_context(|| format!("{origin}: metadata `env`"))?;
    let (space, id) = (env.action_space(), policy.env());
    let (obs, act) = (env.observation_space().size(), space.size());
    if (obs, act) != (policy.obs_dim(), policy.act_dim()) {
        let (o, a) = (policy.obs_dim(), policy.act_dim());
        bail!("{origin} takes {o} observations and gives {a} actions, but {id} has {obs} and {act}");
    }
    let (low, high) = (policy.action_low(), policy.action_high());
    if low.to_vec() != space.low || high.to_vec() != space.high {
        bail!("{origin}: its action bounds {low} .. {high} are not {id}'s, {:?} .. {:?}", space.low, space.high);
    }
    Ok(env)
}

/// The reset seeds of `moderate eval`'s `episodes` episodes of trained seed `agent_seed`:
/// `env_seed, env_seed + 1, ...` (wrapping) when given, so that `--env-seed N` picks the
/// episodes and episode i of `--env-seed N` is episode 0 of `--env-seed N+i`; otherwise
/// [`episode_seed`]`(agent_seed, CheckpointEval, i)`, as before `--env-seed` existed.
pub fn eval_reset_seeds(agent_seed: u64, env_seed: Option<u64>, episodes: usize) -> Vec<u64> {
    let seed =
        |i| env_seed.map_or_else(|| episode_seed(agent_seed, EpisodeKind::CheckpointEval, i), |n| n.wrapping_add(i));
    (0..episodes as u64).map(seed).collect()
}
