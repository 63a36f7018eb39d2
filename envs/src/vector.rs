//! [`VecEnv`]: S environments of one task, one seed each, stepped together on a thread pool.
//!
//! Autoreset follows Gymnasium's `AutoresetMode.SAME_STEP` (not the NEXT_STEP default of
//! Gymnasium 1.x vector envs, which spends an extra step returning the reset observation with a
//! zero reward): when env i's episode ends (terminated or truncated) in a step, it is reset inside
//! that same step with `reset_unseeded` (its generator's stream continues). The returned
//! [`Step`] keeps the *true* final observation in `obs` — what a trainer stores as next_obs —
//! and [`VecStep::next_obs`] gives the observation to act on next (the reset one).
//!
//! Determinism: env i is seeded with `seeds[i]` at [`VecEnv::reset`] and only ever touched by
//! one worker per step, so results are identical for any thread count.
use crate::{make, Env, Options, Space, Step};
use anyhow::{bail, Context, Result};
use rayon::prelude::*;

/// The result of one vector step.
#[derive(Clone, Debug)]
pub struct VecStep {
    /// One step per env; `obs` is the true next observation, also at an episode end.
    pub steps: Vec<Step>,
    /// For envs whose episode ended in this step, the first observation of the new episode.
    pub reset_obs: Vec<Option<Vec<f64>>>,
}

impl VecStep {
    /// The observation env `i` acts on next: the reset observation after an episode end.
    pub fn next_obs(&self, i: usize) -> &[f64] {
        self.reset_obs[i].as_deref().unwrap_or(&self.steps[i].obs)
    }
}

/// S envs of one task stepped in parallel.
pub struct VecEnv {
    envs: Vec<Box<dyn Env + Send>>,
    seeds: Vec<u64>,
    /// None when one thread was asked for: stepping then stays on the caller's thread.
    pool: Option<rayon::ThreadPool>,
}

impl VecEnv {
    /// `seeds.len()` envs of `id` built with `options`, stepped on `threads` worker threads.
    pub fn new(id: &str, options: &Options, seeds: &[u64], threads: usize) -> Result<VecEnv> {
        if seeds.is_empty() {
            bail!("{id}: a vector env needs at least one seed");
        }
        let envs = seeds.iter().map(|_| make(id, options)).collect::<Result<Vec<_>>>()?;
        let pool = if threads > 1 {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .thread_name(|i| format!("envs-{i}"))
                .build()
                .context("could not start the env thread pool")?;
            Some(pool)
        } else {
            None
        };
        Ok(VecEnv { envs, seeds: seeds.to_vec(), pool })
    }

    pub fn num_envs(&self) -> usize {
        self.envs.len()
    }
    pub fn observation_space(&self) -> &Space {
        self.envs[0].observation_space()
    }
    pub fn action_space(&self) -> &Space {
        self.envs[0].action_space()
    }
    /// The envs themselves (e.g. to `set_state` one of them).
    pub fn envs_mut(&mut self) -> &mut [Box<dyn Env + Send>] {
        &mut self.envs
    }

    /// Seed env i with `seeds[i]` and reset all; returns the S first observations.
    pub fn reset(&mut self) -> Result<Vec<Vec<f64>>> {
        let seeds = self.seeds.clone();
        self.run(|i, env| env.reset(seeds[i])).into_iter().collect()
    }

    /// Step every env with its action (`actions[i]` for env i), autoresetting ended episodes.
    pub fn step(&mut self, actions: &[Vec<f64>]) -> Result<VecStep> {
        self.check_actions(actions)?;
        let results = self.run(|i, env| -> Result<(Step, Option<Vec<f64>>)> {
            let step = env.step(&actions[i]).with_context(|| format!("vector env {i}"))?;
            let reset = match step.terminated || step.truncated {
                true => Some(env.reset_unseeded().with_context(|| format!("vector env {i}"))?),
                false => None,
            };
            Ok((step, reset))
        });
        let (steps, reset_obs) = results.into_iter().collect::<Result<Vec<_>>>()?.into_iter().unzip();
        Ok(VecStep { steps, reset_obs })
    }

    /// Step every env with its action and leave ended episodes as they are: the caller restarts
    /// them (the trainer resets each episode with a seed of its own, so that an episode can be
    /// replayed on resume, where `step` continues the generator's stream).
    pub fn step_each(&mut self, actions: &[Vec<f64>]) -> Result<Vec<Step>> {
        self.check_actions(actions)?;
        self.run(|i, env| env.step(&actions[i]).with_context(|| format!("vector env {i}"))).into_iter().collect()
    }

    fn check_actions(&self, actions: &[Vec<f64>]) -> Result<()> {
        if actions.len() != self.envs.len() {
            bail!("{}: {} actions for {} envs", self.envs[0].id(), actions.len(), self.envs.len());
        }
        Ok(())
    }

    /// Apply `f(i, env_i)` to every env, on the pool when there is one; results in env order.
    fn run<T: Send>(&mut self, f: impl Fn(usize, &mut Box<dyn Env + Send>) -> T + Sync) -> Vec<T> {
        match &self.pool {
            None => self.envs.iter_mut().enumerate().map(|(i, e)| f(i, e)).collect(),
            Some(pool) => {
                let envs = &mut self.envs;
                pool.install(|| envs.par_iter_mut().enumerate().map(|(i, e)| f(i, e)).collect())
            }
        }
    }
}
