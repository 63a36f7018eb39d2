//! The paper's contribution, written once and shared by MPG, MPG-SD, MAC and MQC: the
//! protester V_psi(s), its expectile loss, and the moderate target.
//!
//! Choices the paper leaves open (ours, documented in DESIGN.md §4):
//! - the protester is an MLP on the state alone with the critic's hidden sizes, ReLU, a linear
//!   scalar output, PyTorch-default init, its own Adam at `protester_lr`, no target network;
//! - it is updated on every gradient step (also in MPG-SD, whose actor is delayed);
//! - ORDER within a step: the protester's expectile loss reads Q(s, a) from the critic BEFORE
//!   this step's critic update (same batch), and V_psi(s') in this step's target is the online
//!   protester BEFORE its own update of this step, without gradient.

use super::common::{adam_update, add_net, seed_mean, sizes, squeeze_last};
use graphs::nn::{mlp, mlp_init};
use graphs::{DType, Graph, Tensor, Tree};

/// Name of the protester's subtree in an agent's state.
pub const PROTESTER: &str = "protester";

/// Settings of the moderate target.
#[derive(Clone, Copy, Debug)]
pub struct Moderate {
    /// Cautious weight omega in [0, 1].
    pub omega: f64,
    /// Expectile level in (0, 1) (the paper's tau; 0.01).
    pub expectile: f64,
    /// Protester learning rate.
    pub lr: f64,
}

/// Add a fresh protester (and its Adam state) to an agent's initial state.
pub fn init_protester(state: &mut Tree<Tensor>, g: &Graph, key: &Tensor, obs: usize, hidden: &[usize]) {
    add_net(state, g, PROTESTER, mlp_init(key, &sizes(obs, hidden, 1), DType::F32));
}

/// V_psi(s): `[S, B, obs]` -> `[S, B]`.
pub fn protester_value(state: &Tree<Tensor>, obs: &Tensor) -> Tensor {
    squeeze_last(&mlp(&state.subtree(PROTESTER), obs))
}

/// The expectile loss (paper, eq. expectile_loss) of a value x against samples y, per seed:
/// l(y, x) = expectile (y - x)^2 if y >= x, else (1 - expectile) (y - x)^2, averaged over the
/// batch. `y`, `x`: `[S, B]` -> `[S]`.
pub fn expectile_loss(y: &Tensor, x: &Tensor, expectile: f64) -> Tensor {
    let diff = y - x;
    let weight = y.ge(x).select(&diff.lit(expectile), &diff.lit(1.0 - expectile));
    seed_mean(&(weight * diff.square()))
}

/// The moderate mix (paper, eq. moderate_target): (1 - omega) q_next + omega v_next. The caller
/// adds the reward, discount and any entropy term.
pub fn moderate_mix(q_next: &Tensor, v_next: &Tensor, omega: f64) -> Tensor {
    q_next * (1.0 - omega) + v_next * omega
}

/// One protester step: the expectile loss of V_psi(s) against Q(s, a) (given, `[S, B]`, taken
/// without gradient), Adam on the protester, written into `next`; the per-seed loss and mean
/// protester value (`[S]`) go into `metrics` as `protester_loss` and `mean_protester_v`.
pub fn update_protester(state: &Tree<Tensor>, next: &mut Tree<Tensor>, metrics: &mut Tree<Tensor>, obs: &Tensor, q_sa: &Tensor, m: &Moderate) {
    let v = protester_value(state, obs);
    let loss = expectile_loss(&q_sa.stop_gradient(), &v, m.expectile);
    adam_update(state, next, PROTESTER, &loss.sum_all(), m.lr);
    metrics.insert("protester_loss", loss);
    metrics.insert("mean_protester_v", seed_mean(&v));
}
