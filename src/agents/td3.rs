//! TD3 and MPG-SD (paper: TD3's target smoothing and delayed updates with ONE critic plus the
//! protester and the moderate target). DDPG, DDPG(min-Q) and MPG are presets of this file
//! (`ddpg.rs`): delay 1, no smoothing.
//!
//! Conventions, matched to stable-baselines3 2.x `TD3.train` (one gradient step):
//! 1. the update counter is incremented first; the actor step runs when counter % delay == 0
//!    (first actor update on update 2 for delay 2): chosen on the host, two compiled variants;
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
use super::{Agent, Batch, Dims};
use crate::config::TrainConfig;
use graphs::nn::mlp_init;
use graphs::random;
use graphs::{DType, Graph, Tensor, Tree};

// ---- CONFIG

/// TD3 / MPG-SD, or with delay 1 and no smoothing DDPG / DDPG(min-Q) / MPG.
pub struct Td3 {
    dims: Dims,
    gamma: f64,
    tau: f64,
    actor_lr: f64,
    critic_lr: f64,
    n_critics: usize,
    policy_delay: usize,
    target_policy_noise: f64,
    target_noise_clip: f64,
    actor_hidden: Vec<usize>,
    critic_hidden: Vec<usize>,
    moderate: Option<Moderate>,
}

impl Td3 {
    /// From a validated config.
    pub fn new(cfg: &TrainConfig, dims: Dims) -> Td3 {
        Td3 {
            dims,
            gamma: cfg.gamma,
            tau: cfg.tau,
            actor_lr: cfg.actor_lr,
            critic_lr: cfg.critic_lr,
            n_critics: cfg.n_critics,
            policy_delay: cfg.policy_delay,
            target_policy_noise: cfg.target_policy_noise,
            target_noise_clip: cfg.target_noise_clip,
            actor_hidden: cfg.actor_hidden.clone(),
            critic_hidden: cfg.critic_hidden.clone(),
            moderate: cfg.algo.is_moderate().then_some(Moderate { omega: cfg.omega, expectile: cfg.expectile, lr: cfg.protester_lr }),
        }
    }
}

// ---- NETWORKS: the deterministic actor and the critics come from common.rs.

impl Agent for Td3 {
    fn init(&self, g: &Graph, key: &Tensor) -> Tree<Tensor> {
        let d = self.dims;
        let k = split_keys(key, self.n_critics + 3);
        let mut state = Tree::new();
        let actor = mlp_init(&k[0], &sizes(d.obs, &self.actor_hidden, d.act), DType::F32);
        state.merge(actor.clone().prefixed("actor_target")).expect("distinct");
        add_net(&mut state, g, "actor", actor);
        add_critics(&mut state, g, &k[1..1 + self.n_critics], d.obs + d.act, &self.critic_hidden, 1);
        if self.moderate.is_some() {
            moderate::init_protester(&mut state, g, &k[self.n_critics + 1], d.obs, &self.critic_hidden);
        }
        state.insert("rng", k[self.n_critics + 2].clone());
        state.insert("n_updates", g.scalar(0.0, DType::F32));
        state
    }

    fn act(&self, actor: &Tree<Tensor>, obs: &Tensor, _key: &Tensor, _deterministic: bool) -> Tensor {
        // ---- ACT: the deterministic action; the loop adds exploration noise on the host.
        squeeze_axis1(&deterministic_actor(actor, &obs.expand_dims(1)))
    }

    fn policy_delay(&self) -> usize {
        self.policy_delay
    }

    fn update(&self, _g: &Graph, state: &Tree<Tensor>, b: &Batch, policy_step: bool) -> (Tree<Tensor>, Tree<Tensor>) {
        let mut next = state.clone();
        let mut metrics = Tree::new();
        let k = split_keys(state.get("rng").expect("rng"), 2);
        next.insert("rng", k[0].clone());
        next.insert("n_updates", state.get("n_updates").expect("counter") + 1.0);

        // ---- TARGET: smoothed target action in the normalised space.
        let mut a_next = deterministic_actor(&state.subtree("actor_target"), &b.next_obs);
        if self.target_policy_noise > 0.0 {
            let noise = random::normal(&k[1], &a_next.shape()[1..], DType::F32) * self.target_policy_noise;
            a_next = (a_next + noise.clamp(-self.target_noise_clip, self.target_noise_clip)).clamp(-1.0, 1.0);
        }
        let q_next = match &self.moderate {
            None => min_q_value(state, critic_target_name, self.n_critics, &b.next_obs, &a_next),
            Some(m) => {
                let v_next = moderate::protester_value(state, &b.next_obs);
                moderate::moderate_mix(&q_value(state, &critic_target_name(0), &b.next_obs, &a_next), &v_next, m.omega)
            }
        };
        let not_done = 1.0 - &b.terminated;
        let y = (&b.reward + &(not_done * q_next * self.gamma)).stop_gradient(); // [S, B]

        // ---- CRITIC LOSS: sum of per-critic MSEs (per seed), summed over seeds.
        let (q_data, critic_loss) = critic_mse_sum(state, self.n_critics, &b.obs, &b.action, &y);
        if let Some(m) = &self.moderate {
            moderate::update_protester(state, &mut next, &mut metrics, &b.obs, &q_data[0], m);
        }
        for i in 0..self.n_critics {
            adam_update(state, &mut next, &critic_name(i), &critic_loss.sum_all(), self.critic_lr);
        }

        // ---- ACTOR LOSS (delayed): critic 1 after this step's update, then all targets.
        if policy_step {
            let a_pi = deterministic_actor(&state.subtree("actor"), &b.obs);
            let actor_loss = seed_mean(&(-q_value(&next, &critic_name(0), &b.obs, &a_pi)));
            adam_update(state, &mut next, "actor", &actor_loss.sum_all(), self.actor_lr);
            for i in 0..self.n_critics {
                polyak_update(&next.clone(), &mut next, &critic_target_name(i), &critic_name(i), self.tau);
            }
            polyak_update(&next.clone(), &mut next, "actor_target", "actor", self.tau);
            metrics.insert("actor_loss", actor_loss);
        }
        // ---- TEMPERATURE: not used by this algorithm.
        metrics.insert("critic_loss", critic_loss);
        metrics.insert("mean_target_q", seed_mean(&y));
        (next, metrics)
    }
}
