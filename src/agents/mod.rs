//! The nine algorithms. Each family file reads top to bottom with the same section headers
//! (CONFIG, NETWORKS, ACT, TARGET, CRITIC LOSS, ACTOR LOSS, TEMPERATURE, UPDATE):
//! `ddpg.rs` (DDPG, DDPG(min-Q), MPG), `td3.rs` (TD3, MPG-SD), `sac.rs` (SAC(min-Q), MAC) and
//! `tqc.rs` (TQC, MQC). `moderate.rs` holds the protester, the expectile loss and the moderate
//! target, shared by MPG, MPG-SD, MAC and MQC. `common.rs` has the networks and state helpers.
//!
//! An agent supplies pure traced functions; it never owns a loop (that is `train.rs`):
//! - `init(key) -> state`: every network, target copy, Adam moment and count, log-alpha, the
//!   update PRNG key and the update counter, as one tree with a leading seed axis S.
//! - `update(state, batch, policy_step) -> (state', metrics)`: one whole gradient step,
//!   compiled into ONE XLA computation whose state buffers are donated.
//! - `act(actor, obs, key, deterministic) -> action` in the normalised space [-1, 1].
//!
//! Delayed updates (TD3, MPG-SD) are two compiled variants of `update` (`policy_step` false /
//! true), chosen on the host from the update counter it mirrors: no wasted actor backward pass
//! on the steps that skip it, unlike a select inside one program.

pub mod common;
pub mod ddpg;
pub mod moderate;
pub mod sac;
pub mod td3;
pub mod tqc;

use crate::config::{Family, TrainConfig};
use graphs::{Graph, Tensor, Tree};

/// Sizes every graph of an agent is traced for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims {
    /// Independent agents (seeds) trained side by side: the leading axis of every tensor.
    pub seeds: usize,
    /// Observation size.
    pub obs: usize,
    /// Action size.
    pub act: usize,
    /// Transitions per seed per update.
    pub batch: usize,
}

/// One batch of transitions per seed, actions in the normalised space.
pub struct Batch {
    /// [S, B, obs]
    pub obs: Tensor,
    /// [S, B, act], in [-1, 1]
    pub action: Tensor,
    /// [S, B]
    pub reward: Tensor,
    /// [S, B, obs]: the true next observation (also at an episode's end)
    pub next_obs: Tensor,
    /// [S, B]: 1 where the episode terminated (a time-limit truncation is NOT terminal)
    pub terminated: Tensor,
}

/// The functions an algorithm supplies to the training loop.
pub trait Agent {
    /// The whole initial state from a key `[S, 2]`.
    fn init(&self, g: &Graph, key: &Tensor) -> Tree<Tensor>;
    /// One gradient step. Metrics are `[S]` vectors named like `critic_loss`.
    fn update(&self, g: &Graph, state: &Tree<Tensor>, batch: &Batch, policy_step: bool) -> (Tree<Tensor>, Tree<Tensor>);
    /// Actions `[S, act]` in [-1, 1] from the actor's parameters (the `actor.` subtree with the
    /// prefix stripped), observations `[S, obs]` and a key `[S, 2]`.
    fn act(&self, actor: &Tree<Tensor>, obs: &Tensor, key: &Tensor, deterministic: bool) -> Tensor;
    /// Critic updates per actor update (1 but for TD3 and MPG-SD).
    fn policy_delay(&self) -> usize {
        1
    }
}

/// The agent of `cfg.algo` for these sizes.
pub fn make_agent(cfg: &TrainConfig, dims: Dims) -> Box<dyn Agent> {
    match cfg.algo.family() {
        Family::Ddpg => Box::new(ddpg::Ddpg::new(cfg, dims)),
        Family::Td3 => Box::new(td3::Td3::new(cfg, dims)),
        Family::Sac => Box::new(sac::Sac::new(cfg, dims)),
        Family::Tqc => Box::new(tqc::Tqc::new(cfg, dims)),
    }
}

