//! SAC(min-Q) and MAC (paper: SAC with one critic plus the protester and the moderate target).
//!
//! Conventions, matched to stable-baselines3 2.x `SAC.train` (one gradient step):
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
//! step 4. The actor is SB3's: ReLU trunk, linear mu and log-std heads, log-std clamped to
//! [-20, 2], tanh squashing with the 1e-6 correction; evaluation acts with tanh(mu).

use super::common::*;
use super::moderate::{self, Moderate};
use super::{Agent, Batch, Dims};
use crate::config::TrainConfig;
use graphs::{Graph, Tensor, Tree};

// ---- CONFIG

/// SAC(min-Q) or MAC, fixed by the config.
pub struct Sac {
    dims: Dims,
    gamma: f64,
    tau: f64,
    actor_lr: f64,
    critic_lr: f64,
    alpha_lr: f64,
    n_critics: usize,
    actor_hidden: Vec<usize>,
    critic_hidden: Vec<usize>,
    target_entropy: f64,
    initial_alpha: f64,
    moderate: Option<Moderate>,
}

impl Sac {
    /// From a validated config.
    pub fn new(cfg: &TrainConfig, dims: Dims) -> Sac {
        Sac {
            dims,
            gamma: cfg.gamma,
            tau: cfg.tau,
            actor_lr: cfg.actor_lr,
            critic_lr: cfg.critic_lr,
            alpha_lr: cfg.alpha_lr,
            n_critics: cfg.n_critics,
            actor_hidden: cfg.actor_hidden.clone(),
            critic_hidden: cfg.critic_hidden.clone(),
            target_entropy: cfg.target_entropy_for(dims.act),
            initial_alpha: cfg.initial_alpha,
            moderate: cfg.algo.is_moderate().then_some(Moderate { omega: cfg.omega, expectile: cfg.expectile, lr: cfg.protester_lr }),
        }
    }
}

// ---- NETWORKS: critics and the Gaussian actor come from common.rs.

impl Agent for Sac {
    fn init(&self, g: &Graph, key: &Tensor) -> Tree<Tensor> {
        let d = self.dims;
        init_stochastic(g, key, d.obs, d.act, &self.actor_hidden, &self.critic_hidden, self.n_critics, 1, self.initial_alpha, self.moderate.is_some())
    }

    fn act(&self, actor: &Tree<Tensor>, obs: &Tensor, key: &Tensor, deterministic: bool) -> Tensor {
        // ---- ACT: obs [S, obs] as a batch of one per seed.
        gaussian_policy_act(actor, obs, key, deterministic)
    }

    fn update(&self, _g: &Graph, state: &Tree<Tensor>, b: &Batch, _policy_step: bool) -> (Tree<Tensor>, Tree<Tensor>) {
        let mut next = state.clone();
        let mut metrics = Tree::new();
        let k = split_keys(state.get("rng").expect("rng"), 3);
        next.insert("rng", k[0].clone());
        let actor = state.subtree("actor");

        // ---- TEMPERATURE: one sample at s, used by the temperature and the actor.
        let (a_pi, logp_pi) = gaussian_policy_sample(&actor, &b.obs, &k[1]);
        let (alpha, alpha_loss) = temperature_update(state, &mut next, &logp_pi, self.target_entropy, self.alpha_lr);
        let alpha_b = alpha.expand_dims(1); // [S, 1] against [S, B]

        // ---- TARGET
        let (a_next, logp_next) = gaussian_policy_sample(&actor, &b.next_obs, &k[2]);
        let q_next = match &self.moderate {
            None => min_q_value(state, critic_target_name, self.n_critics, &b.next_obs, &a_next),
            Some(m) => {
                let v_next = moderate::protester_value(state, &b.next_obs);
                moderate::moderate_mix(&q_value(state, &critic_target_name(0), &b.next_obs, &a_next), &v_next, m.omega)
            }
        };
        let soft_q_next = &q_next - &(&alpha_b * &logp_next);
        let not_done = 1.0 - &b.terminated;
        let y = (&b.reward + &(not_done * soft_q_next * self.gamma)).stop_gradient(); // [S, B]

        // ---- CRITIC LOSS: 0.5 * sum of per-critic MSEs (per seed), summed over seeds.
        let (q_data, mse_sum) = critic_mse_sum(state, self.n_critics, &b.obs, &b.action, &y);
        let critic_loss = mse_sum * 0.5;
        if let Some(m) = &self.moderate {
            moderate::update_protester(state, &mut next, &mut metrics, &b.obs, &q_data[0], m);
        }
        for i in 0..self.n_critics {
            adam_update(state, &mut next, &critic_name(i), &critic_loss.sum_all(), self.critic_lr);
        }

        // ---- ACTOR LOSS: with the updated critics and alpha_old.
        let q_pi = min_q_value(&next, critic_name, self.n_critics, &b.obs, &a_pi);
        let actor_loss = seed_mean(&(&(&alpha_b * &logp_pi) - &q_pi));
        adam_update(state, &mut next, "actor", &actor_loss.sum_all(), self.actor_lr);

        // ---- UPDATE: Polyak of the critic targets, every step.
        for i in 0..self.n_critics {
            polyak_update(&next.clone(), &mut next, &critic_target_name(i), &critic_name(i), self.tau);
        }
        metrics.insert("critic_loss", critic_loss);
        metrics.insert("actor_loss", actor_loss);
        metrics.insert("alpha_loss", alpha_loss);
        metrics.insert("alpha", alpha);
        metrics.insert("mean_target_q", seed_mean(&y));
        metrics.insert("entropy", seed_mean(&(-&logp_pi)).stop_gradient());
        (next, metrics)
    }
}

