//! TQC and MQC (paper: TQC plus the protester, each kept target atom moderated).
//!
//! Conventions, matched to sb3-contrib 2.x `TQC.train` (one gradient step):
//! 1. temperature exactly as SAC (`sac.rs`): one sample (a_pi, log pi) at s, alpha_old, its loss;
//! 2. target: a' ~ pi(.|s') from the online actor; the N target critics' M atoms at (s', a')
//!    are pooled and the top `top_quantiles_to_drop_per_net * N` dropped (sb3-contrib sorts
//!    and slices; we mask the same set out, `truncation_mask`, since the loss ignores order)
//!    (k N kept); each kept atom y_i = r + gamma (1 - terminated) (z_(i) - alpha_old log pi(a'|s'))
//!    (MQC: z_(i) -> (1 - omega) z_(i) + omega V_psi(s'));
//! 3. critic loss: the quantile Huber loss (kappa 1) averaged over batch, critics, atoms and
//!    kept targets: delta = y_j - z_m, huber = |delta| - 0.5 if |delta| > 1 else 0.5 delta^2,
//!    weight |tau_m - 1{delta < 0}| with tau_m = (m + 0.5) / M on the current atoms; Adam;
//! 4. actor loss mean(alpha_old log pi - mean over all atoms of the UPDATED critics at a_pi);
//! 5. Polyak of the critic targets every step.
//!
//! MQC's protester reads Q(s, a) = min over all atoms of all current critics, before step 3.
//! Truncation sees only target atoms, which carry no gradient.

use super::common::*;
use super::moderate::{self, Moderate};
use super::state::{Actor, AgentState};
use super::{Agent, Batch, Dims, Noise, UpdateMetrics};
use crate::config::TrainConfig;
use graphs::nn::Mlp;
use graphs::{DType, Tensor};

// ---- CONFIG

/// TQC or MQC, fixed by the config.
pub struct Tqc {
    /// The hyperparameters, read where they are used.
    cfg: TrainConfig,
    dims: Dims,
    moderate: Option<Moderate>,
}

impl Tqc {
    /// From a validated config.
    pub fn new(cfg: &TrainConfig, dims: Dims) -> Tqc {
        Tqc { cfg: cfg.clone(), dims, moderate: Moderate::of(cfg) }
    }
}

/// Atoms of every critic: `[S, B, N, M]`.
fn atoms<'a>(critics: impl IntoIterator<Item = &'a Mlp<Tensor>>, obs: &Tensor, action: &Tensor) -> Tensor {
    let per: Vec<Tensor> = critics.into_iter().map(|c| critic(c, obs, action).expand_dims(2)).collect();
    obs.graph().concatenate(&per.iter().collect::<Vec<_>>(), 2)
}

/// A mask `[S, B, P]` over pooled atoms `[S, B, P]`: 1 for the kept, 0 for the `dropped`
/// largest of each row — the set that sb3-contrib's sort-and-slice keeps (its reference form is
/// in tests/integration/agents_math.rs), found without sorting. The update uses
/// this: XLA:CPU's comparator sort costs about 0.4 ms on [256, 50] (a tenth of an update), and
/// the loss is a mean over targets, so their order is irrelevant. Each round drops one atom, the
/// first index among equal maxima, so ties drop exactly as many atoms as the sort would.
pub fn truncation_mask(pooled: &Tensor, dropped: usize) -> Tensor {
    let g = pooled.graph();
    let (s, b, p) = (pooled.shape()[0], pooled.shape()[1], pooled.shape()[2]);
    let idx = g.iota(DType::F32, &[s, b, p], 2);
    let mut mask = g.full(1.0, DType::F32, &[s, b, p]);
    let pooled = pooled.stop_gradient();
    for _ in 0..dropped {
        let kept = mask.gt(&mask.lit(0.0));
        let live = kept.select(&pooled, &pooled.lit(f64::NEG_INFINITY));
        let at_top = live.eq(&live.max_over(&[2]).broadcast_in_dim(&[s, b, p], &[0, 1])).and(&kept);
        let first = at_top.select(&idx, &idx.lit(p as f64)).min_over(&[2]).broadcast_in_dim(&[s, b, p], &[0, 1]);
        mask = idx.eq(&first).select(&mask.lit(0.0), &mask);
    }
    mask
}

/// Quantile Huber loss (kappa 1) of current atoms `[S, B, N, M]` against targets `[S, B, K]`
/// over the targets where `mask` (`[S, B, K]`, 0 or 1) is 1, `kept` of them per row: the mean
/// over B, N, M and the kept targets, per seed: `[S]`.
pub fn quantile_huber_loss_masked(current: &Tensor, target: &Tensor, mask: &Tensor, kept: usize) -> Tensor {
    let (s, b, n, m) = (current.shape()[0], current.shape()[1], current.shape()[2], current.shape()[3]);
    let full = [s, b, n, m, target.shape()[2]];
    let delta = target.broadcast_in_dim(&full, &[0, 1, 4]) - current.broadcast_in_dim(&full, &[0, 1, 2, 3]);
    let abs = delta.abs();
    let huber = abs.gt(&abs.lit(1.0)).select(&(&abs - 0.5), &(delta.square() * 0.5));
    let tau = (current.graph().iota(DType::F32, &[m], 0) + 0.5) / m as f64;
    let tau = tau.broadcast_in_dim(&full, &[3]);
    let below = delta.lt(&delta.lit(0.0)).select(&delta.lit(1.0), &delta.lit(0.0)).stop_gradient();
    let weight = mask.broadcast_in_dim(&full, &[0, 1, 4]);
    ((tau - below).abs() * huber * weight).sum(&[1, 2, 3, 4]) / (b * n * m * kept) as f64
}

impl Agent for Tqc {
    // ---- NETWORKS: the Gaussian actor of common.rs, N critics of M atoms, log-alpha, the
    // protester.

    fn init(&self, key: &Tensor) -> AgentState<Tensor> {
        init_stochastic(key, self.dims, &self.cfg, self.cfg.n_quantiles)
    }

    // ---- ACT: as SAC.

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
        let n_critics = self.cfg.n_critics;

        // ---- TARGET: pooled atoms [S, B, N M] and the mask of the kept k N.
        let (a_next, logp_next) = gaussian_policy_sample_from(
            state.actor.params.gaussian(),
            &b.next_obs,
            &noise.at_next_obs(&k[2], &sample_shape),
        );
        let kept = n_critics * (self.cfg.n_quantiles - self.cfg.top_quantiles_to_drop_per_net);
        let target_atoms = atoms(&state.critic_targets, &b.next_obs, &a_next).stop_gradient();
        let sh = target_atoms.shape().to_vec();
        let z = target_atoms.reshape(&[sh[0], sh[1], sh[2] * sh[3]]); // pooled, [S, B, N M]
        let keep = truncation_mask(&z, n_critics * self.cfg.top_quantiles_to_drop_per_net);
        let z = match &self.moderate {
            None => z,
            Some(m) => {
                moderate::moderate_mix(&z, &moderate::next_protester_value(state, &b.next_obs).expand_dims(2), m.omega)
            }
        };
        let soft = z - &(&alpha_b * &logp_next).expand_dims(2);
        let not_done = (1.0 - &b.terminated).expand_dims(2);
        let y = (b.reward.expand_dims(2) + not_done * soft * self.cfg.gamma).stop_gradient(); // [S, B, N M]

        // ---- CRITIC LOSS
        let current = atoms(state.critics.iter().map(|c| &c.params), &b.obs, &b.action); // [S, B, N, M]
        let critic_loss = quantile_huber_loss_masked(&current, &y, &keep, kept);
        next.critics = state.critics.iter().map(|c| adam_step(c, &critic_loss.sum_all(), self.cfg.critic_lr)).collect();

        // ---- ONE SAMPLE at s: the actor loss's, the temperature's, and the protester's where it
        // reads the policy's actions.
        let (a_pi, logp_pi) =
            gaussian_policy_sample_from(state.actor.params.gaussian(), &b.obs, &noise.at_obs(&k[1], &sample_shape));

        // ---- PROTESTER: Q(s, a) = the min over all atoms of the critics before this step's
        // update (paper, eq. m_tqc_protester_loss).
        if let Some(m) = &self.moderate {
            let at = if m.on_policy { atoms(state.critics.iter().map(|c| &c.params), &b.obs, &a_pi) } else { current };
            let q_min = at.min_over(&[2, 3]); // [S, B]
            moderate::update_protester(state, &mut next, &mut metrics, &b.obs, &q_min, m);
        }

        // ---- ACTOR LOSS: the mean over all atoms of the updated critics.
        let q_pi = atoms(next.critics.iter().map(|c| &c.params), &b.obs, &a_pi).mean(&[2, 3]);
        let actor_loss = seed_mean(&(&(&alpha_b * &logp_pi) - &q_pi));
        next.actor = adam_step(&state.actor, &actor_loss.sum_all(), self.cfg.actor_lr);

        // ---- TEMPERATURE: as SAC (common.rs).
        let target_entropy = self.cfg.target_entropy_for(self.dims.act);
        temperature_update(&mut next, &mut metrics, log_alpha, alpha, &logp_pi, target_entropy, self.cfg.alpha_lr);

        // ---- UPDATE: Polyak of the critic targets, every step.
        polyak_critic_targets(&mut next, self.cfg.tau);
        metrics.critic_loss = Some(critic_loss);
        metrics.actor_loss = Some(actor_loss);
        metrics.mean_target_q = Some((&y * &keep).sum(&[1, 2]) / (y.shape()[1] * kept) as f64);
        (next, metrics)
    }
}
