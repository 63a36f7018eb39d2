//! The nine algorithms. Each family file reads top to bottom with the same section headers
//! (CONFIG, NETWORKS, ACT, TARGET, CRITIC LOSS, ACTOR LOSS, TEMPERATURE, UPDATE):
//! `ddpg.rs` (DDPG, DDPG(min-Q), MPG), `td3.rs` (TD3, MPG-SD), `sac.rs` (SAC(min-Q), MAC) and
//! `tqc.rs` (TQC, MQC). `moderate.rs` holds the protester, the expectile loss and the moderate
//! target, shared by MPG, MPG-SD, MAC and MQC. `common.rs` has the networks and state helpers,
//! `state.rs` the state's schema.
//!
//! An agent supplies pure traced functions; it never owns a loop (that is `train.rs`):
//! - `init(key) -> state`: every network, target copy, Adam moment and count, log-alpha and
//!   the update PRNG key, as one [`AgentState`] with a leading seed axis S.
//! - `update(state, batch, policy_step) -> (state', metrics)`: one whole gradient step,
//!   compiled into ONE XLA computation whose state buffers are donated.
//! - `act(actor, obs, key, deterministic) -> action` in the normalised space [-1, 1].
//!
//! The conventions each family file lists were read from Stable-Baselines3 / sb3-contrib 2.9.2;
//! `tests/integration/sb3_parity.rs` holds them to it: one compiled update of DDPG, TD3, SAC and TQC from
//! SB3's own initial weights, batches and noise (`Noise::Given`) gives SB3's parameters, Adam
//! moments and losses after each of three steps. The moderate variants add to these updates
//! only the protester and the target mix (`moderate.rs`), which the paper defines.
//!
//! Delayed updates (TD3, MPG-SD) are two compiled variants of `update` (`policy_step` false /
//! true), chosen on the host from the update counter it mirrors: no wasted actor backward pass
//! on the steps that skip it, unlike a select inside one program.

pub mod common;
pub mod ddpg;
pub mod moderate;
pub mod sac;
pub mod state;
pub mod td3;
pub mod tqc;
mod update_metrics;

use crate::config::{Family, TrainConfig};
use graphs::{Aval, DType, Tensor};
pub use state::{Actor, AgentState};
pub use update_metrics::UpdateMetrics;

/// Sizes every graph of an agent is traced for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims {
    /// Independent agents (seeds) trained side by side: the leading axis of every tensor.
    pub seeds: usize,
    pub obs: usize,
    pub act: usize,
    /// Transitions per seed per update.
    pub batch: usize,
}

/// One batch of transitions per seed, actions in the normalised space, generic over the leaf:
/// host arrays (the replay fills `Batch<Vec<f32>>`), avals (the compile signature), device
/// buffers (uploaded), symbolic tensors (the traced update).
#[derive(Clone, Debug, PartialEq)]
pub struct Batch<T> {
    /// [S, B, obs]
    pub obs: T,
    /// [S, B, act], in [-1, 1]
    pub action: T,
    /// [S, B]
    pub reward: T,
    /// [S, B, obs]: the true next observation (also at an episode's end)
    pub next_obs: T,
    /// [S, B]: 1 where the episode terminated (a time-limit truncation is NOT terminal)
    pub terminated: T,
}

impl<T> Batch<T> {
    /// The same fields with `f` applied to each (which may borrow from them).
    pub fn map<'a, U>(&'a self, mut f: impl FnMut(&'a T) -> U) -> Batch<U> {
        Batch {
            obs: f(&self.obs),
            action: f(&self.action),
            reward: f(&self.reward),
            next_obs: f(&self.next_obs),
            terminated: f(&self.terminated),
        }
    }
}

graphs::pytree_struct!(Batch {
    leaf obs: "obs",
    leaf action: "action",
    leaf reward: "reward",
    leaf next_obs: "next_obs",
    leaf terminated: "terminated",
});

impl Batch<Aval> {
    /// The f32 shapes of a batch of these sizes.
    pub fn avals(d: Dims) -> Batch<Aval> {
        let (s, b) = (d.seeds, d.batch);
        let f32 = |shape: &[usize]| Aval::new(DType::F32, shape);
        Batch {
            obs: f32(&[s, b, d.obs]),
            action: f32(&[s, b, d.act]),
            reward: f32(&[s, b]),
            next_obs: f32(&[s, b, d.obs]),
            terminated: f32(&[s, b]),
        }
    }
}

impl Batch<Vec<f32>> {
    /// A zeroed host batch of these sizes.
    pub fn zeros(d: Dims) -> Batch<Vec<f32>> {
        Batch::avals(d).map(|a| vec![0.0; a.numel()])
    }
}

/// The standard-normal samples of one update. A training run draws them from the update key in
/// the state (`FromKey`), so nothing of them crosses the program boundary. A test that compares
/// one step with another library's passes that library's samples in instead (`Given`), which
/// keeps the update a pure function of its inputs, as in JAX, without changing what a normal run
/// compiles.
#[derive(Clone, Copy, Debug)]
pub enum Noise<'a> {
    /// Drawn from the state's update key.
    FromKey,
    /// Given as inputs of the traced update.
    Given(&'a UpdateNoise<Tensor>),
}

/// Standard-normal samples `[S, B, act]` given to an update (`Noise::Given`).
#[derive(Clone, Debug, PartialEq)]
pub struct UpdateNoise<T> {
    /// At s': TD3's target smoothing (before its scale and clip), SAC's and TQC's a' ~ pi(.|s').
    pub next_obs: T,
    /// At s: SAC's and TQC's a_pi ~ pi(.|s), shared by the actor and temperature losses.
    pub obs: T,
}

impl Noise<'_> {
    /// The samples at s': from `key` with per-seed shape `shape` unless given.
    pub fn at_next_obs(&self, key: &Tensor, shape: &[usize]) -> Tensor {
        match self {
            Noise::FromKey => graphs::random::normal(key, shape, DType::F32),
            Noise::Given(n) => n.next_obs.clone(),
        }
    }

    /// The samples at s: from `key` with per-seed shape `shape` unless given.
    pub fn at_obs(&self, key: &Tensor, shape: &[usize]) -> Tensor {
        match self {
            Noise::FromKey => graphs::random::normal(key, shape, DType::F32),
            Noise::Given(n) => n.obs.clone(),
        }
    }
}

/// The functions an algorithm supplies to the training loop.
pub trait Agent {
    /// The whole initial state from a key `[S, 2]`.
    fn init(&self, key: &Tensor) -> AgentState<Tensor>;
    /// One gradient step: the next state and the step's metrics (`[S]` each), its random
    /// samples drawn as `noise` says.
    fn update(
        &self,
        state: &AgentState<Tensor>,
        batch: &Batch<Tensor>,
        policy_step: bool,
        noise: Noise,
    ) -> (AgentState<Tensor>, UpdateMetrics<Tensor>);
    /// Actions `[S, act]` in [-1, 1] from the actor's parameters, observations `[S, obs]` and
    /// a key `[S, 2]`.
    fn act(&self, actor: &Actor<Tensor>, obs: &Tensor, key: &Tensor, deterministic: bool) -> Tensor;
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
