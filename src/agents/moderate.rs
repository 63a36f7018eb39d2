//! The paper's contribution, written once and shared by MPG, MPG-SD, MAC and MQC: the
//! protester V_psi(s), its expectile loss, and the moderate target.
//!
//! Choices the paper leaves open (ours, documented in docs/design.md §4):
//! - the protester is an MLP on the state alone with the critic's hidden sizes, ReLU, a linear
//!   scalar output, PyTorch-default init, its own Adam at `protester_lr`, no target network;
//! - it is updated on every gradient step (also in MPG-SD, whose actor is delayed);
//! - ORDER within a step: the protester's expectile loss reads Q(s, a) from the critic BEFORE
//!   this step's critic update (same batch), and V_psi(s') in this step's target is the online
//!   protester BEFORE its own update of this step, without gradient;
//! - the a of that Q(s, a) is the buffer's (the paper's loss), or with `protester_actions =
//!   "policy"` (MAC, MQC) the actor loss's own sample a ~ pi(.|s) (the paper's defining
//!   equation, an expectile over the policy's actions).

use super::common::{adam_step, min_q_value, q_value, seed_mean, squeeze_last};
use super::state::{AgentState, MlpNet};
use super::UpdateMetrics;
use crate::config::{ProtesterActions, TrainConfig};
use graphs::nn::Mlp;
use graphs::Tensor;

/// Settings of the moderate target.
#[derive(Clone, Copy, Debug)]
pub struct Moderate {
    /// Cautious weight omega in [0, 1].
    pub omega: f64,
    /// Expectile level in (0, 1) (the paper's tau; 0.01).
    pub expectile: f64,
    /// Protester learning rate.
    pub lr: f64,
    /// The protester's Q(s, a) is at a sample of the current policy, not the buffer's action.
    pub on_policy: bool,
}

impl Moderate {
    /// The moderate target's settings for a moderate variant; `None` for a baseline.
    pub fn of(cfg: &TrainConfig) -> Option<Moderate> {
        cfg.algo.is_moderate().then_some(Moderate {
            omega: cfg.omega,
            expectile: cfg.expectile,
            lr: cfg.protester_lr,
            on_policy: cfg.protester_actions == ProtesterActions::Policy,
        })
    }
}

/// V_psi(s): `[S, B, obs]` -> `[S, B]`.
pub fn protester_value(protester: &Mlp<Tensor>, obs: &Tensor) -> Tensor {
    squeeze_last(&protester.apply(obs))
}

/// The protester of a moderate variant's state: `init` puts one in exactly when the config
/// (and so `Moderate::of`) makes the algorithm moderate.
fn protester_of(state: &AgentState<Tensor>) -> &MlpNet<Tensor> {
    state.protester.as_ref().expect("a moderate variant's layout has a protester")
}

/// The expectile loss (paper, eq. expectile_loss) of a value x against samples y, per seed:
/// l(y, x) = expectile (y - x)^2 if y >= x, else (1 - expectile) (y - x)^2, averaged over the
/// batch. `y`, `x`: `[S, B]` -> `[S]`.
pub fn expectile_loss(y: &Tensor, x: &Tensor, expectile: f64) -> Tensor {
    let diff = y - x;
    seed_mean(&(y.ge(x).select(&diff.lit(expectile), &diff.lit(1.0 - expectile)) * diff.square()))
}

/// The moderate mix (paper, eq. moderate_target): (1 - omega) q_next + omega v_next. The caller
/// adds the reward, discount and any entropy term.
pub fn moderate_mix(q_next: &Tensor, v_next: &Tensor, omega: f64) -> Tensor {
    q_next * (1.0 - omega) + v_next * omega
}

/// The bootstrap value at (s', a') of the scalar-critic families (DDPG, TD3, SAC): the min over
/// the target critics, or for their moderate variants (one critic) the moderate mix of the
/// target critic and the online protester (paper, eq. moderate_target / mac_target). `[S, B]`.
pub fn next_q(state: &AgentState<Tensor>, moderate: Option<&Moderate>, next_obs: &Tensor, a_next: &Tensor) -> Tensor {
    match moderate {
        None => min_q_value(&state.critic_targets, next_obs, a_next),
        Some(m) => {
            let v_next = protester_value(&protester_of(state).params, next_obs);
            moderate_mix(&q_value(&state.critic_targets[0], next_obs, a_next), &v_next, m.omega)
        }
    }
}

/// V_psi(s') of the protester in `state`, for the distributional target (MQC).
pub fn next_protester_value(state: &AgentState<Tensor>, next_obs: &Tensor) -> Tensor {
    protester_value(&protester_of(state).params, next_obs)
}

/// One protester step: the expectile loss of V_psi(s) against Q(s, a) (given, `[S, B]`, taken
/// without gradient) and Adam on the protester of `state`, written into `next`; records the
/// per-seed loss and mean protester value (`[S]`).
pub fn update_protester(
    state: &AgentState<Tensor>,
    next: &mut AgentState<Tensor>,
    metrics: &mut UpdateMetrics<Tensor>,
    obs: &Tensor,
    q_sa: &Tensor,
    m: &Moderate,
) {
    let protester = protester_of(state);
    let v = protester_value(&protester.params, obs);
    let loss = expectile_loss(&q_sa.stop_gradient(), &v, m.expectile);
    next.protester = Some(adam_step(protester, &loss.sum_all(), m.lr));
    (metrics.protester_loss, metrics.mean_protester_v) = (Some(loss), Some(seed_mean(&v)));
}
