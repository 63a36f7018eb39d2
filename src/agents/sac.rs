//! SAC(min-Q) and MAC (paper: SAC with one critic plus the protester and the moderate target).
//!
//! Conventions, matched to stable-baselines3 2.x `SAC.train` (one gradient step; the code's
//! sections follow the shared header order, which computes the same values):
//! 1. sample (a_pi, log pi) once from the current actor at s; alpha_old = exp(log_alpha);
//! 2. temperature: step log_alpha on -(log_alpha * (log pi + target_entropy).detach()).mean()
//!    with its own Adam (lr `alpha_lr`), alpha starting at `initial_alpha`;
//! 3. target with alpha_old and a FRESH sample a' ~ pi(.|s') from the online actor (SAC has no
//!    actor target): y = r + gamma (1 - terminated) (min_i Q_targ_i(s', a') - alpha_old log pi(a'|s'));
//!    MAC: min_i Q_targ_i is replaced by (1 - omega) Q_targ(s', a') + omega V_psi(s');
//! 4. critic loss 0.5 * sum over critics of the MSE to y (SB3's scaling), Adam;
//! 5. actor loss mean(alpha_old log pi(a_pi|s) - min_i Q_i(s, a_pi)) with the ALREADY-UPDATED
//!    critics (MAC: its single critic), Adam;
//! 6. Polyak update of the critic targets every step.
//!
//! MAC's protester (moderate.rs) is updated in the same step on Q(s, a) from the critic before
//! step 4: at the buffer's a, or (`protester_actions = "policy"`) at step 5's sample a ~ pi(.|s). The actor is SB3's: ReLU trunk, linear mu and log-std heads, log-std clamped to
//! [-20, 2], tanh squashing with the 1e-6 correction; evaluation acts with tanh(mu).

use super::common::*;
use super::moderate::{self, Moderate};
use super::state::{Actor, AgentState};
use super::{Agent, Batch, Dims, Noise, UpdateMetrics};
use crate::config::TrainConfig;
use graphs::Tensor;

// ---- CONFIG

/// SAC(min-Q) or MAC, fixed by the config.
pub struct Sac {
    /// The hyperparameters, read where they are used.
    cfg: TrainConfig,
    dims: Dims,
    moderate: Option<Moderate>,
}

impl Sac {
    /// From a validated config.
    pub fn new(cfg: &TrainConfig, dims: Dims) -> Sac {
        Sac { cfg: cfg.clone(), dims, moderate: Moderate::of(cfg) }
    }
}

impl Agent for Sac {
    // ---- NETWORKS: the Gaussian actor and the critics of common.rs, log-alpha, the protester.

    fn init(&self, key: &Tensor) -> AgentState<Tensor> {
        init_stochastic(key, self.dims, &self.cfg, 1)
    }

    // ---- ACT: obs [S, obs] as a batch of one per seed.

    fn act(&self, actor: &Actor<Tensor>, obs: &Tensor, key: &Tensor, deterministic: bool) -> Tensor {
        gaussian_policy_act(actor.gaussian(), obs, key, deterministic)
    }

    fn update(
        &self,
        state: &AgentState<Tensor>,
        b: &Batch<Tensor>,
        _policy_step: bool,
        noise: Noise,
    ) -> (AgentState<Tensor>, UpdateMetrics<Tensor>) {
        let sample_shape = [b.obs.shape()[1], self.dims.act];
        let (mut next, mut metrics, k) = begin_update(state, 3);
        let (log_alpha, alpha) = current_alpha(state); // alpha_old, [S]
        let alpha_b = alpha.expand_dims(1); // [S, 1] against [S, B]

        // ---- TARGET: a fresh sample a' ~ pi(.|s') from the online actor.
        let (a_next, logp_next) = gaussian_policy_sample_from(
            state.actor.params.gaussian(),
            &b.next_obs,
            &noise.at_next_obs(&k[2], &sample_shape),
        );
        let q_next = moderate::next_q(state, self.moderate.as_ref(), &b.next_obs, &a_next);
        let soft_q_next = &q_next - &(&alpha_b * &logp_next);
        let not_done = 1.0 - &b.terminated;
        let y = (&b.reward + &(not_done * soft_q_next * self.cfg.gamma)).stop_gradient(); // [S, B]

        // ---- CRITIC LOSS: 0.5 * sum of per-critic MSEs (per seed), summed over seeds.
        let (q_data, mse_sum) = critic_mse_sum(&state.critics, &b.obs, &b.action, &y);
        let critic_loss = mse_sum * 0.5;
        next.critics = state.critics.iter().map(|c| adam_step(c, &critic_loss.sum_all(), self.cfg.critic_lr)).collect();

        // ---- ONE SAMPLE at s: the actor loss's, the temperature's, and the protester's where it
        // reads the policy's actions.
        let (a_pi, logp_pi) =
            gaussian_policy_sample_from(state.actor.params.gaussian(), &b.obs, &noise.at_obs(&k[1], &sample_shape));

        // ---- PROTESTER: Q(s, a) of the critic before this step's update.
        if let Some(m) = &self.moderate {
            let q_sa = if m.on_policy { q_value(&state.critics[0].params, &b.obs, &a_pi) } else { q_data[0].clone() };
            moderate::update_protester(state, &mut next, &mut metrics, &b.obs, &q_sa, m);
        }

        // ---- ACTOR LOSS: the updated critics, alpha_old.
        let q_pi = min_q_value(next.critics.iter().map(|c| &c.params), &b.obs, &a_pi);
        let actor_loss = seed_mean(&(&(&alpha_b * &logp_pi) - &q_pi));
        next.actor = adam_step(&state.actor, &actor_loss.sum_all(), self.cfg.actor_lr);

        // ---- TEMPERATURE
        let target_entropy = self.cfg.target_entropy_for(self.dims.act);
        temperature_update(&mut next, &mut metrics, log_alpha, alpha, &logp_pi, target_entropy, self.cfg.alpha_lr);

        // ---- UPDATE: Polyak of the critic targets, every step.
        polyak_critic_targets(&mut next, self.cfg.tau);
        metrics.critic_loss = Some(critic_loss);
        metrics.actor_loss = Some(actor_loss);
        metrics.mean_target_q = Some(seed_mean(&y));
        (next, metrics)
    }
}
