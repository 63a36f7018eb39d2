//! TD3 and MPG-SD (paper: TD3's target smoothing and delayed updates with ONE critic plus the
//! protester and the moderate target). DDPG, DDPG(min-Q) and MPG are presets of this file
//! (`ddpg.rs`): delay 1, no smoothing.
//!
//! Conventions, matched to stable-baselines3 2.x `TD3.train` (one gradient step):
//! 1. the update counter is incremented first; the actor step runs when counter % delay == 0
//!    (first actor update on update 2 for delay 2): chosen on the host, whose counter is the
//!    checkpointed one, between two compiled variants;
//! 2. target action a' = clamp(pi_targ(s') + clip(N(0, noise^2), -c, c), -1, 1) in the
//!    NORMALISED action space; y = r + gamma (1 - terminated) min_i Q_targ_i(s', a')
//!    (MPG-SD / MPG: (1 - omega) Q_targ(s', a') + omega V_psi(s'));
//! 3. critic loss = sum over critics of their MSEs (no 0.5), Adam;
//! 4. on actor steps: actor loss -mean Q_1(s, pi(s)) with critic 1 AFTER this step's update,
//!    Adam; then Polyak of the critic targets AND the actor target.
//!
//! The protester (moderate.rs) is updated every step, delayed or not. The actor is SB3's:
//! ReLU MLP with a tanh output; exploration noise is added by the loop in the normalised space.

use super::common::*;
use super::moderate::{self, Moderate};
use super::state::{Actor, AgentState};
use super::{Agent, Batch, Dims, Noise, UpdateMetrics};
use crate::config::TrainConfig;
use graphs::nn::Mlp;
use graphs::{DType, Tensor};

// ---- CONFIG

/// TD3 / MPG-SD, or with delay 1 and no smoothing DDPG / DDPG(min-Q) / MPG.
pub struct Td3 {
    /// The hyperparameters, read where they are used.
    cfg: TrainConfig,
    dims: Dims,
    moderate: Option<Moderate>,
}

impl Td3 {
    /// From a validated config.
    pub fn new(cfg: &TrainConfig, dims: Dims) -> Td3 {
        Td3 { cfg: cfg.clone(), dims, moderate: Moderate::of(cfg) }
    }
}

impl Agent for Td3 {
    // ---- NETWORKS: the deterministic actor and the critics of common.rs, each with a target
    // copy; the protester.

    fn init(&self, key: &Tensor) -> AgentState<Tensor> {
        let d = self.dims;
        let n = self.cfg.n_critics;
        let k = split_keys(key, n + 3);
        let actor = Actor::Deterministic(Mlp::init(&k[0], &sizes(d.obs, &self.cfg.actor_hidden, d.act), DType::F32));
        let (critics, critic_targets) = init_critics(&k[1..1 + n], d.obs + d.act, &self.cfg.critic_hidden, 1);
        AgentState {
            actor_target: Some(actor.clone()),
            actor: new_net(actor),
            critics,
            critic_targets,
            protester: self.moderate.map(|_| init_protester(&k[n + 1], d.obs, &self.cfg.critic_hidden)),
            log_alpha: None,
            rng: k[n + 2].clone(),
        }
    }

    // ---- ACT: the deterministic action; the loop adds exploration noise on the host.

    fn act(&self, actor: &Actor<Tensor>, obs: &Tensor, _key: &Tensor, _deterministic: bool) -> Tensor {
        squeeze_axis1(&deterministic_actor(actor.deterministic(), &obs.expand_dims(1)))
    }

    fn policy_delay(&self) -> usize {
        self.cfg.policy_delay
    }

    fn update(
        &self,
        state: &AgentState<Tensor>,
        b: &Batch<Tensor>,
        policy_step: bool,
        noise: Noise,
    ) -> (AgentState<Tensor>, UpdateMetrics<Tensor>) {
        let (mut next, mut metrics, k) = begin_update(state, 2);
        let actor_target = state.actor_target.as_ref().expect("a deterministic actor's layout has a target copy");

        // ---- TARGET: smoothed target action in the normalised space.
        let mut a_next = deterministic_actor(actor_target.deterministic(), &b.next_obs);
        if self.cfg.target_policy_noise > 0.0 {
            let smoothing = noise.at_next_obs(&k[1], &a_next.shape()[1..]) * self.cfg.target_policy_noise;
            a_next =
                (a_next + smoothing.clamp(-self.cfg.target_noise_clip, self.cfg.target_noise_clip)).clamp(-1.0, 1.0);
        }
        let q_next = moderate::next_q(state, self.moderate.as_ref(), &b.next_obs, &a_next);
        let not_done = 1.0 - &b.terminated;
        let y = (&b.reward + &(not_done * q_next * self.cfg.gamma)).stop_gradient(); // [S, B]

        // ---- CRITIC LOSS: sum of per-critic MSEs (per seed), summed over seeds.
        let (q_data, critic_loss) = critic_mse_sum(&state.critics, &b.obs, &b.action, &y);
        if let Some(m) = &self.moderate {
            moderate::update_protester(state, &mut next, &mut metrics, &b.obs, &q_data[0], m);
        }
        next.critics = state.critics.iter().map(|c| adam_step(c, &critic_loss.sum_all(), self.cfg.critic_lr)).collect();

        // ---- ACTOR LOSS (delayed): critic 1 after this step's update.
        if policy_step {
            let a_pi = deterministic_actor(state.actor.params.deterministic(), &b.obs);
            let actor_loss = seed_mean(&(-q_value(&next.critics[0].params, &b.obs, &a_pi)));
            next.actor = adam_step(&state.actor, &actor_loss.sum_all(), self.cfg.actor_lr);
            metrics.actor_loss = Some(actor_loss);
        }

        // ---- TEMPERATURE: not used by this algorithm.

        // ---- UPDATE (delayed): Polyak of every target after an actor step.
        if policy_step {
            polyak_critic_targets(&mut next, self.cfg.tau);
            next.actor_target = Some(polyak_toward(actor_target, &next.actor.params, self.cfg.tau));
        }
        metrics.critic_loss = Some(critic_loss);
        metrics.mean_target_q = Some(seed_mean(&y));
        (next, metrics)
    }
}
