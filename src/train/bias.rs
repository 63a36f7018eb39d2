//! The true overestimation bias of the critics, measured during training: the critics'
//! estimate Q(s_t, a_t) against the discounted Monte-Carlo return G_t that the policy being
//! learned collects from (s_t, a_t). The protocol is the TD3 paper's (Fujimoto et al. 2018,
//! §4.1) as REDQ's code computes it (Chen et al. 2021). Every `bias_every` env steps, for every
//! seed, on an env of its own:
//! 1. episodes from reset() with the policy being learned: the SAC/TQC families sample from
//!    their actor; the DDPG/TD3 families act with their deterministic actor and no exploration
//!    noise (the target policy, in the off-policy sense: the one their critics evaluate);
//! 2. G_t = sum_k gamma^k r_{t+k} to the episode's end, computed backwards; for the
//!    entropy-regularised families the soft return also subtracts
//!    alpha gamma^k log pi(a_{t+k}|s_{t+k}) for k >= 1, with the current alpha, as their critics'
//!    target does;
//! 3. the first `bias_pairs_per_episode` pairs (s_t, a_t) of each episode are kept, and episodes
//!    run until at least `bias_min_pairs` are;
//! 4. Q_t is the mean over the online critics (over all atoms of all critics for TQC/MQC), and
//!    the min over critics is logged too where there are several; bias_t = Q_t - G_t, and the
//!    normalised bias_t = bias_t / max(|G_t|, 10).
//!
//! Nothing here draws from a training stream: the env is the bias env, its reset seeds are
//! [`EpisodeKind::Bias`]'s, the action samples use keys of their own purpose, and the programs
//! only read the state, so training is bitwise the same with this on or off
//! (tests/integration/bias.rs). Both programs compile at start-up; one call of the Q program
//! estimates every pair of every seed.
//!
//! Here: the returns, the episode runner, the two programs, the statistics and
//! [`Trainer::evaluate_bias`]. Not here: `bias.csv` ([`crate::metrics::BiasRow`]), when it runs
//! (the loop in `mod.rs`).

use super::programs::{keys, run_on_actor};
use super::{act, to_f32, Trainer};
use crate::agents::common::{critic, gaussian_policy_sample, squeeze_axis1};
use crate::agents::state::GaussianActor;
use crate::agents::{AgentState, Dims};
use crate::config::TrainConfig;
use crate::episodes::{episode_seed, run_lockstep, EpisodeKind, Event, Then};
use crate::metrics::{mean_std, BiasRow};
use anyhow::{ensure, Context, Result};
use envs::{Env, Space};
use graphs::nn::Mlp;
use graphs::pjrt::{Client, DeviceBuffer, Executable};
use graphs::pytree::{self, Pytree};
use graphs::{Aval, DType, Graph, Tensor};
use std::ops::DerefMut;
use std::time::Instant;

/// The key purpose of the bias episodes' action samples ("bias"): no training stream uses it.
const PURPOSE_BIAS: u32 = 0x6269_6173;

/// The floor of the normalised bias's denominator, max(|G_t|, 10): returns near zero would
/// otherwise turn small errors into huge ratios.
const NORMALISER_FLOOR: f64 = 10.0;

/// G_t of every step of one episode, computed backwards from its last step:
/// G_t = r_t + gamma (G_{t+1} - alpha log pi(a_{t+1}|s_{t+1})), with nothing after the last
/// step, i.e. sum_k gamma^k r_{t+k} - alpha sum_{k>=1} gamma^k log pi(a_{t+k}|s_{t+k}).
/// `entropy` is (log pi of every step, alpha) for the entropy-regularised families, `None` for
/// the deterministic ones (plain discounted return). A terminated episode and one cut by its
/// time limit are summed alike: the cut loses the tail, which `bias_pairs_per_episode` keeps
/// small.
pub fn monte_carlo_returns(rewards: &[f64], gamma: f64, entropy: Option<(&[f64], f64)>) -> Vec<f64> {
    if let Some((log_probs, _)) = entropy {
        assert_eq!(log_probs.len(), rewards.len(), "one log pi per reward");
    }
    let mut returns = vec![0.0; rewards.len()];
    // What step t + 1 passes back: G_{t+1}, less its entropy term.
    let mut from_next = 0.0;
    for t in (0..rewards.len()).rev() {
        returns[t] = rewards[t] + gamma * from_next;
        from_next = entropy.map_or(returns[t], |(log_probs, alpha)| returns[t] - alpha * log_probs[t]);
    }
    returns
}

/// One bias episode of one seed, as run.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BiasEpisode {
    /// The observations of the kept pairs (the first `bias_pairs_per_episode` steps), as the
    /// critics read them: `[pairs][obs]`.
    pub obs: Vec<Vec<f32>>,
    /// Their actions in [-1, 1]: `[pairs][act]`.
    pub actions: Vec<Vec<f32>>,
    /// The reward of every step, to the episode's end.
    pub rewards: Vec<f64>,
    /// log pi(a_t|s_t) of every step (SAC/TQC families; empty for the deterministic actors).
    pub log_probs: Vec<f64>,
    /// Ended by termination (else by the time limit).
    pub terminated: bool,
}

impl BiasEpisode {
    /// The pairs kept.
    pub fn pairs(&self) -> usize {
        self.obs.len()
    }

    /// G_t of the kept pairs ([`monte_carlo_returns`] over the whole episode, then cut);
    /// `alpha` for the entropy-regularised families.
    pub fn returns(&self, gamma: f64, alpha: Option<f64>) -> Vec<f64> {
        let entropy = alpha.map(|a| (&self.log_probs[..], a));
        let mut g = monte_carlo_returns(&self.rewards, gamma, entropy);
        g.truncate(self.pairs());
        g
    }
}

/// What the bias episodes act with: observations `[S][obs]` and the call's index in this
/// evaluation -> actions `[S][act]` in [-1, 1] and, for a stochastic actor, log pi of each
/// (`[S]`; empty for a deterministic one).
pub type BiasPolicy<'a> = dyn FnMut(&[Vec<f64>], u64) -> Result<(Vec<Vec<f32>>, Vec<f64>)> + 'a;

/// Runs bias episodes on every env in lockstep ([`run_lockstep`]) until each env has kept at
/// least `min_pairs` pairs, `keep` from the start of each episode. Env k's episode i resets
/// with `reset_seed(k, i)`.
pub fn run_bias_episodes<B, E>(
    envs: &mut [B],
    space: &Space,
    keep: usize,
    min_pairs: usize,
    reset_seed: impl Fn(usize, u64) -> u64,
    policy: &mut BiasPolicy<'_>,
) -> Result<Vec<Vec<BiasEpisode>>>
where
    B: DerefMut<Target = E>,
    E: Env + ?Sized,
{
    let s = envs.len();
    let mut done: Vec<Vec<BiasEpisode>> = vec![vec![]; s];
    if min_pairs == 0 {
        return Ok(done);
    }
    let mut pairs = vec![0usize; s];
    let mut current = vec![BiasEpisode::default(); s];
    let mut call = 0;
    let mut calls = |obs: &[Vec<f64>]| {
        call += 1;
        policy(obs, call - 1)
    };
    run_lockstep(envs, space, reset_seed, &mut calls, |event| {
        let Event::Step { k, obs, action, extra: log_probs, step, .. } = event else { return Ok(Then::Go) };
        let episode = &mut current[k];
        if episode.rewards.len() < keep {
            episode.obs.push(to_f32(obs));
            episode.actions.push(action.to_vec());
        }
        episode.rewards.push(step.reward);
        if let Some(&l) = log_probs.get(k) {
            episode.log_probs.push(l);
        }
        if !(step.terminated || step.truncated) {
            return Ok(Then::Go);
        }
        episode.terminated = step.terminated;
        pairs[k] += episode.pairs();
        done[k].push(std::mem::take(episode));
        Ok(if pairs[k] >= min_pairs { Then::Stop } else { Then::Go })
    })?;
    Ok(done)
}

/// The `bias.csv` row of one seed's evaluation: estimates `q` (and the min over critics
/// `q_min`) against returns `g`, pair by pair.
pub fn bias_row(
    step: u64,
    seed: u64,
    episodes: usize,
    alpha: Option<f64>,
    q: &[f64],
    q_min: Option<&[f64]>,
    g: &[f64],
) -> BiasRow {
    let bias: Vec<f64> = q.iter().zip(g).map(|(q, g)| q - g).collect();
    let normalised: Vec<f64> = bias.iter().zip(g).map(|(b, g)| b / g.abs().max(NORMALISER_FLOOR)).collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (mean_bias, std_bias) = mean_std(&bias);
    let (mean_normalised_bias, std_normalised_bias) = mean_std(&normalised);
    BiasRow {
        step,
        seed,
        episodes,
        pairs: q.len(),
        alpha,
        mean_q: mean(q),
        mean_q_min: q_min.map(mean),
        mean_return: mean(g),
        mean_bias,
        std_bias,
        mean_abs_bias: bias.iter().map(|b| b.abs()).sum::<f64>() / bias.len() as f64,
        mean_normalised_bias,
        std_normalised_bias,
    }
}

/// The compiled programs of the bias evaluations.
pub struct BiasPrograms {
    /// `(critic 0's parameters, ..., critic N-1's, obs [S, P, obs], action [S, P, act]) ->
    /// (mean Q [S, P], and for N >= 2 the min over critics [S, P])`.
    pub q: Executable,
    /// P: the pairs per seed one call takes (the most an evaluation keeps).
    pub pairs: usize,
    /// Stochastic actors: `(actor, obs [S, obs], key [S, 2]) -> (action [S, act], log pi [S])`,
    /// a sample as the act program draws it, with its log-probability.
    pub sample: Option<Executable>,
}

/// The most pairs one seed's evaluation keeps: it stops at the first episode end with at least
/// `bias_min_pairs`, so before its last episode it had at most `bias_min_pairs - 1`, and an
/// episode adds at most `bias_pairs_per_episode`, and no more than its time limit.
pub fn max_pairs(cfg: &TrainConfig, max_episode_steps: usize) -> usize {
    cfg.bias_min_pairs - 1 + cfg.bias_pairs_per_episode.min(max_episode_steps.max(1))
}

impl BiasPrograms {
    /// Compiles the programs for a state of these avals; `stochastic` adds the sample program.
    pub fn compile(
        client: &Client,
        state_avals: &AgentState<Aval>,
        dims: Dims,
        pairs: usize,
        stochastic: bool,
    ) -> Result<BiasPrograms> {
        // Q(s, a) `[S, P]` of each critic on concat(obs, action) (`common::critic`): a
        // distributional critic's estimate is its mean atom, a scalar critic's its one output.
        // For TQC/MQC the mean over critics of each critic's mean atom is the mean over all
        // their atoms (every critic has the same number).
        let g = Graph::new();
        let critics: Vec<Mlp<Tensor>> =
            state_avals.critics.iter().map(|c| c.params.map_ref(&mut |a| g.input_aval(a))).collect();
        let obs = g.input(DType::F32, &[dims.seeds, pairs, dims.obs]);
        let action = g.input(DType::F32, &[dims.seeds, pairs, dims.act]);
        let per_critic: Vec<Tensor> = critics.iter().map(|c| critic(c, &obs, &action).mean(&[2])).collect();
        let n = per_critic.len();
        let mean = per_critic.iter().skip(1).fold(per_critic[0].clone(), |acc, q| &acc + q) / n as f64;
        let mut outputs = vec![mean];
        if n >= 2 {
            outputs.push(per_critic.iter().skip(1).fold(per_critic[0].clone(), |acc, q| acc.minimum(q)));
        }
        g.finish().context("tracing the bias Q program")?;
        let q = graphs::jit::compile(client, &g, &outputs, &[]).context("compiling the bias Q program")?;
        let sample =
            stochastic.then(|| compile_sample_with_log_prob(client, state_avals.actor.params.gaussian(), dims));
        Ok(BiasPrograms { q, pairs, sample: sample.transpose()? })
    }
}

/// Compiles the stochastic actor's sample-with-log-probability program for actor parameters of
/// these avals.
fn compile_sample_with_log_prob(client: &Client, actor_avals: &GaussianActor<Aval>, dims: Dims) -> Result<Executable> {
    let g = Graph::new();
    let actor = actor_avals.map_ref(&mut |a| g.input_aval(a));
    let obs = g.input(DType::F32, &[dims.seeds, dims.obs]);
    let key = g.input(DType::U32, &[dims.seeds, 2]);
    let (a, log_prob) = gaussian_policy_sample(&actor, &obs.expand_dims(1), &key); // [S, 1, act], [S, 1]
    let outputs = [squeeze_axis1(&a), log_prob.reshape(&[dims.seeds])];
    g.finish().context("tracing the bias sample program")?;
    graphs::jit::compile(client, &g, &outputs, &[]).context("compiling the bias sample program")
}

/// One seed's bias evaluation: its `bias.csv` row and the episodes it ran, with their kept pairs.
#[derive(Clone, Debug)]
pub struct BiasEvaluation {
    pub row: BiasRow,
    pub episodes: Vec<BiasEpisode>,
}

/// Per seed: (mean Q, min Q where computed), each `[pairs of that seed]`.
pub type QEstimates = (Vec<Vec<f64>>, Option<Vec<Vec<f64>>>);

impl Trainer {
    /// Compiles the bias programs (once) and builds the bias envs (once): at start-up when the
    /// loop will evaluate, otherwise at the first [`Trainer::evaluate_bias`]. Either way the
    /// compiles count as start-up ones, never as the loop's.
    pub(super) fn prepare_bias(&mut self) -> Result<()> {
        if self.bias_envs.is_empty() {
            let options = envs::parse_options(&self.cfg.env_options)?;
            self.bias_envs =
                self.cfg.seeds.iter().map(|_| envs::make(&self.cfg.env, &options)).collect::<Result<_>>()?;
        }
        if self.bias.is_none() {
            let (t0, before) = (Instant::now(), graphs::jit::compile_count());
            let pairs = max_pairs(&self.cfg, self.bias_envs[0].max_episode_steps());
            let stochastic = !self.cfg.algo.is_deterministic();
            let compile =
                || BiasPrograms::compile(&self.client, &self.programs.state_avals, self.dims, pairs, stochastic);
            self.bias = Some(self.matmuls.apply(compile)?);
            let compiled = graphs::jit::compile_count() - before;
            self.startup_compiles += compiled;
            self.compiles_at_start += compiled;
            self.programs.compile_s += t0.elapsed().as_secs_f64();
        }
        Ok(())
    }

    /// The current online critics' estimates of the pairs `obs[k]`, `actions[k]` of each seed k
    /// (at most the Q program's P pairs each), from one call of the compiled Q program.
    pub fn bias_q_estimates(&mut self, obs: &[Vec<Vec<f32>>], actions: &[Vec<Vec<f32>>]) -> Result<QEstimates> {
        self.prepare_bias()?;
        let state = self.state()?;
        self.q_estimates(&state, obs, actions)
    }

    /// [`Trainer::bias_q_estimates`] of the critics of `state` (the bias programs prepared).
    fn q_estimates(
        &self,
        state: &AgentState<DeviceBuffer>,
        obs: &[Vec<Vec<f32>>],
        actions: &[Vec<Vec<f32>>],
    ) -> Result<QEstimates> {
        let Dims { seeds: s, obs: obs_size, act: act_size, .. } = self.dims;
        let programs = self.bias.as_ref().expect("prepared");
        let p = programs.pairs;
        let (n_obs, n_actions) = (obs.len(), actions.len());
        ensure!(
            n_obs == s && n_actions == s,
            "bias Q estimates: {n_obs} observation and {n_actions} action lists for {s} seeds"
        );
        let mut obs_host = vec![0f32; s * p * obs_size];
        let mut action_host = vec![0f32; s * p * act_size];
        for k in 0..s {
            let (n_obs, n_actions) = (obs[k].len(), actions[k].len());
            ensure!(
                n_obs == n_actions && n_obs <= p,
                "bias Q estimates: seed {k} has {n_obs} observations and {n_actions} actions (at most {p} pairs)"
            );
            for (i, (o, a)) in obs[k].iter().zip(&actions[k]).enumerate() {
                let sizes = (o.len(), a.len());
                ensure!(
                    sizes == (obs_size, act_size),
                    "bias Q estimates: pair {i} of seed {k} has sizes {sizes:?}, expected ({obs_size}, {act_size})"
                );
                obs_host[(k * p + i) * obs_size..][..obs_size].copy_from_slice(o);
                action_host[(k * p + i) * act_size..][..act_size].copy_from_slice(a);
            }
        }
        let obs_buf = self.client.buffer(&obs_host, &[s, p, obs_size])?;
        let action_buf = self.client.buffer(&action_host, &[s, p, act_size])?;
        let mut args: Vec<&DeviceBuffer> = state.critics.iter().flat_map(|c| pytree::leaves(&c.params)).collect();
        args.extend([&obs_buf, &action_buf]);
        let outputs = programs.q.execute_borrowed(&args)?;
        let per_seed = |buf: &DeviceBuffer| -> Result<Vec<Vec<f64>>> {
            let host = buf.to_host::<f32>()?;
            Ok((0..s).map(|k| host[k * p..k * p + obs[k].len()].iter().map(|&x| x as f64).collect()).collect())
        };
        Ok((per_seed(&outputs[0])?, outputs.get(1).map(per_seed).transpose()?))
    }

    /// One bias evaluation of every seed at the current step (module doc), its rows appended to
    /// `bias.csv`. Its episodes follow from the step (reset seeds and action keys), so two
    /// evaluations at one step of one state give the same result.
    pub fn evaluate_bias(&mut self) -> Result<Vec<BiasEvaluation>> {
        self.prepare_bias()?;
        let step = self.p.step;
        // Room for 2^24 episodes and policy calls per evaluation.
        let base = step << 24;
        let state = self.updater.state(&self.client)?;
        let alphas = alphas(&state)?;
        let seeds = self.cfg.seeds.clone();
        let episodes = {
            let (client, programs) = (&self.client, &self.programs);
            let bias = self.bias.as_ref().expect("prepared");
            let actor = &state.actor.params;
            let zero_key = vec![0u32; 2 * seeds.len()];
            let mut policy = |obs: &[Vec<f64>], call: u64| -> Result<(Vec<Vec<f32>>, Vec<f64>)> {
                match &bias.sample {
                    None => Ok((act(client, &programs.act_det, actor, obs, &zero_key)?, vec![])),
                    // A sample as the act program draws it, with its log pi `[S]`.
                    Some(sample) => {
                        let out = run_on_actor(client, sample, actor, obs, &keys(&seeds, PURPOSE_BIAS, base + call))?;
                        let actions = out[0].to_host::<f32>()?;
                        let log_probs = out[1].to_host::<f32>()?.into_iter().map(f64::from).collect();
                        Ok((actions.chunks(actions.len() / obs.len()).map(<[f32]>::to_vec).collect(), log_probs))
                    }
                }
            };
            let reset_seed = |k: usize, i: u64| episode_seed(seeds[k], EpisodeKind::Bias, base + i);
            let (keep, min_pairs) = (self.cfg.bias_pairs_per_episode, self.cfg.bias_min_pairs);
            run_bias_episodes(&mut self.bias_envs, &self.space, keep, min_pairs, reset_seed, &mut policy)
                .context("bias evaluation")?
        };
        let pairs = |of: fn(&BiasEpisode) -> &Vec<Vec<f32>>| -> Vec<Vec<Vec<f32>>> {
            episodes.iter().map(|eps| eps.iter().flat_map(|e| of(e).iter().cloned()).collect()).collect()
        };
        let (q, q_min) = self.q_estimates(&state, &pairs(|e| &e.obs), &pairs(|e| &e.actions))?;
        let mut out = vec![];
        for (k, eps) in episodes.into_iter().enumerate() {
            let alpha = alphas.as_ref().map(|a| a[k]);
            let returns: Vec<f64> = eps.iter().flat_map(|e| e.returns(self.cfg.gamma, alpha)).collect();
            let q_min_k = q_min.as_ref().map(|m| &m[k][..]);
            let row = bias_row(step, seeds[k], eps.len(), alpha, &q[k], q_min_k, &returns);
            self.log.log_bias(&row)?;
            out.push(BiasEvaluation { row, episodes: eps });
        }
        Ok(out)
    }
}

/// The temperature of every seed of `state`, exp(log_alpha) (SAC/TQC families; `None`
/// otherwise).
fn alphas(state: &AgentState<DeviceBuffer>) -> Result<Option<Vec<f64>>> {
    let Some(log_alpha) = &state.log_alpha else { return Ok(None) };
    Ok(Some(log_alpha.params.value.to_host::<f32>()?.into_iter().map(|x| (x as f64).exp()).collect()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-12 * (1.0 + b.abs())
    }

    fn assert_all_close(got: &[f64], want: &[f64]) {
        assert_eq!(got.len(), want.len(), "{got:?} vs {want:?}");
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(close(*g, *w), "G_{i}: {g} vs {w}");
        }
    }

    #[test]
    fn discounted_returns_by_hand() {
        // gamma 0.5, rewards 1, 2, 4, then the episode ends (terminated or cut: nothing after):
        // G_2 = 4; G_1 = 2 + 0.5 * 4 = 4; G_0 = 1 + 0.5 * 2 + 0.25 * 4 = 3.
        assert_all_close(&monte_carlo_returns(&[1.0, 2.0, 4.0], 0.5, None), &[3.0, 4.0, 4.0]);
        assert!(monte_carlo_returns(&[], 0.99, None).is_empty());
    }

    #[test]
    fn soft_returns_by_hand() {
        // gamma 0.5, alpha 0.2, rewards 1, 2, 4, log pi -1, -2, 3. The entropy term of step t+k
        // enters G_t for k >= 1 only:
        // G_2 = 4
        // G_1 = 2 + 0.5 * (4 - 0.2 * 3) = 2 + 1.7 = 3.7
        // G_0 = 1 + 0.5 * (2 - 0.2 * -2) + 0.25 * (4 - 0.2 * 3) = 1 + 1.2 + 0.85 = 3.05
        let g = monte_carlo_returns(&[1.0, 2.0, 4.0], 0.5, Some((&[-1.0, -2.0, 3.0], 0.2)));
        assert_all_close(&g, &[3.05, 3.7, 4.0]);
        // alpha 0 is the plain return.
        let plain = monte_carlo_returns(&[1.0, 2.0, 4.0], 0.5, Some((&[-1.0, -2.0, 3.0], 0.0)));
        assert_all_close(&plain, &[3.0, 4.0, 4.0]);
    }

    /// A made-up episode of `len` steps, reward t + 1 at step t, the first `keep` pairs kept.
    fn episode(len: usize, keep: usize, terminated: bool) -> BiasEpisode {
        BiasEpisode {
            obs: (0..len.min(keep)).map(|t| vec![t as f32]).collect(),
            actions: (0..len.min(keep)).map(|_| vec![0.0]).collect(),
            rewards: (0..len).map(|t| t as f64 + 1.0).collect(),
            log_probs: (0..len).map(|t| if t % 2 == 0 { 0.5 } else { -1.5 }).collect(),
            terminated,
        }
    }

    #[test]
    fn kept_pairs_see_the_whole_episode_and_the_cut_is_350() {
        // A terminated 4-step episode, 3 pairs kept, gamma 0.9: G_t runs to the end of the
        // episode, not to the cut: G_2 = 3 + 0.9 * 4 = 6.6; G_1 = 2 + 0.9 * 6.6 = 7.94;
        // G_0 = 1 + 0.9 * 7.94 = 8.146.
        let e = episode(4, 3, true);
        assert_all_close(&e.returns(0.9, None), &[8.146, 7.94, 6.6]);
        // Soft, alpha 0.1, log pi 0.5, -1.5, 0.5, -1.5:
        // G_3 = 4; G_2 = 3 + 0.9 (4 + 0.15) = 6.735; G_1 = 2 + 0.9 (6.735 - 0.05) = 8.0165;
        // G_0 = 1 + 0.9 (8.0165 + 0.15) = 8.34985.
        assert_all_close(&e.returns(0.9, Some(0.1)), &[8.34985, 8.0165, 6.735]);

        // The default cut: a 1000-step episode keeps 350 pairs, and the last kept return is
        // the full sum from step 349 to the end: sum_{k=0}^{650} 0.99^k (350 + k).
        let cfg = crate::config::default_config(crate::config::Algo::Sac, "Hopper-v4");
        assert_eq!(cfg.bias_pairs_per_episode, 350);
        let long = episode(1000, cfg.bias_pairs_per_episode, false);
        let g = long.returns(0.99, None);
        assert_eq!(g.len(), 350);
        let last: f64 = (0..=650).map(|k| 0.99f64.powi(k) * (350.0 + k as f64)).sum();
        assert!((g[349] - last).abs() < 1e-9 * last, "{} vs {last}", g[349]);
        // What the cut's bound promises: the lost tail weighs under gamma^650 relative.
        assert!(0.99f64.powi(650) < 0.0015);
        // A short episode keeps all its pairs.
        assert_eq!(episode(20, 350, true).returns(0.99, None).len(), 20);
    }

    #[test]
    fn statistics_by_hand() {
        // q - g = 2, -2, 30; |g| floored at 10: 2 / 10, -2 / 20, 30 / 10.
        let q = [2.0, 18.0, 25.0];
        let g = [0.0, 20.0, -5.0];
        let row = bias_row(7, 3, 2, None, &q, Some(&[1.0, 2.0, 3.0]), &g);
        assert_eq!((row.step, row.seed, row.episodes, row.pairs), (7, 3, 2, 3));
        assert!(close(row.mean_q, 15.0) && close(row.mean_return, 5.0));
        assert_eq!(row.mean_q_min, Some(2.0));
        assert!(close(row.mean_bias, 10.0));
        // population std of 2, -2, 30: deviations -8, -12, 20 -> sqrt((64 + 144 + 400) / 3)
        assert!(close(row.std_bias, (608.0f64 / 3.0).sqrt()));
        assert!(close(row.mean_abs_bias, 34.0 / 3.0));
        assert!(close(row.mean_normalised_bias, (0.2 - 0.1 + 3.0) / 3.0));
    }

    #[test]
    fn max_pairs_bounds_what_an_evaluation_keeps() {
        let mut cfg = crate::config::default_config(crate::config::Algo::Td3, "Hopper-v4");
        // 999 pairs before the last episode, which adds up to 350.
        assert_eq!(max_pairs(&cfg, 1000), 1349);
        // Pendulum's 200-step episodes add at most 200.
        assert_eq!(max_pairs(&cfg, 200), 1199);
        cfg.bias_min_pairs = 1;
        assert_eq!(max_pairs(&cfg, 1000), 350);
    }
}
