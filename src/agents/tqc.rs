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
use super::{Agent, Batch, Dims};
use crate::config::TrainConfig;
use graphs::{DType, Graph, Tensor, Tree};

// ---- CONFIG

/// TQC or MQC, fixed by the config.
pub struct Tqc {
    dims: Dims,
    gamma: f64,
    tau: f64,
    actor_lr: f64,
    critic_lr: f64,
    alpha_lr: f64,
    n_critics: usize,
    n_quantiles: usize,
    drop_per_net: usize,
    actor_hidden: Vec<usize>,
    critic_hidden: Vec<usize>,
    target_entropy: f64,
    initial_alpha: f64,
    moderate: Option<Moderate>,
}

impl Tqc {
    /// From a validated config.
    pub fn new(cfg: &TrainConfig, dims: Dims) -> Tqc {
        Tqc {
            dims,
            gamma: cfg.gamma,
            tau: cfg.tau,
            actor_lr: cfg.actor_lr,
            critic_lr: cfg.critic_lr,
            alpha_lr: cfg.alpha_lr,
            n_critics: cfg.n_critics,
            n_quantiles: cfg.n_quantiles,
            drop_per_net: cfg.top_quantiles_to_drop_per_net,
            actor_hidden: cfg.actor_hidden.clone(),
            critic_hidden: cfg.critic_hidden.clone(),
            target_entropy: cfg.target_entropy_for(dims.act),
            initial_alpha: cfg.initial_alpha,
            moderate: cfg.algo.is_moderate().then_some(Moderate { omega: cfg.omega, expectile: cfg.expectile, lr: cfg.protester_lr }),
        }
    }


    // ---- NETWORKS

    /// Atoms of every critic under `prefix_of(i)`: `[S, B, N, M]`.
    fn atoms(&self, state: &Tree<Tensor>, prefix_of: fn(usize) -> String, obs: &Tensor, action: &Tensor) -> Tensor {
        let g = obs.graph();
        let per: Vec<Tensor> = (0..self.n_critics).map(|i| critic(&state.subtree(&prefix_of(i)), obs, action).expand_dims(2)).collect();
        let refs: Vec<&Tensor> = per.iter().collect();
        g.concatenate(&refs, 2)
    }

}

/// Pool `[S, B, N, M]` atoms, sort ascending, keep the lowest `kept`: `[S, B, kept]`.
pub fn truncated_atoms(atoms: &Tensor, kept: usize) -> Tensor {
    let s = atoms.shape();
    let pooled = atoms.reshape(&[s[0], s[1], s[2] * s[3]]);
    pooled.sort(2).slice_axis(2, 0, kept)
}

/// A mask `[S, B, P]` over pooled atoms `[S, B, P]`: 1 for the kept, 0 for the `dropped`
/// largest of each row — the set `truncated_atoms` keeps, found without sorting. The update uses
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
        let top = live.max_over(&[2]).broadcast_in_dim(&[s, b, p], &[0, 1]);
        let at_top = live.eq(&top).and(&kept);
        let first = at_top.select(&idx, &idx.lit(p as f64)).min_over(&[2]).broadcast_in_dim(&[s, b, p], &[0, 1]);
        mask = idx.eq(&first).select(&mask.lit(0.0), &mask);
    }
    mask
}

/// Quantile Huber loss (kappa 1) of current atoms `[S, B, N, M]` against targets `[S, B, K]`,
/// the mean over B, N, M and K per seed: `[S]`.
pub fn quantile_huber_loss(current: &Tensor, target: &Tensor) -> Tensor {
    let mask = target.graph().full(1.0, DType::F32, target.shape());
    quantile_huber_loss_masked(current, target, &mask, target.shape()[2])
}

/// The same over the targets where `mask` (`[S, B, K]`, 0 or 1) is 1, `kept` of them per row.
pub fn quantile_huber_loss_masked(current: &Tensor, target: &Tensor, mask: &Tensor, kept: usize) -> Tensor {
    let (s, b, n, m) = (current.shape()[0], current.shape()[1], current.shape()[2], current.shape()[3]);
    let k = target.shape()[2];
    let full = [s, b, n, m, k];
    let delta = target.broadcast_in_dim(&full, &[0, 1, 4]) - current.broadcast_in_dim(&full, &[0, 1, 2, 3]);
    let abs = delta.abs();
    let huber = abs.gt(&abs.lit(1.0)).select(&(&abs - 0.5), &(delta.square() * 0.5));
    let g = current.graph();
    let tau = (g.iota(DType::F32, &[m], 0) + 0.5) / m as f64;
    let tau = tau.broadcast_in_dim(&full, &[3]);
    let below = delta.lt(&delta.lit(0.0)).select(&delta.lit(1.0), &delta.lit(0.0)).stop_gradient();
    let weight = mask.broadcast_in_dim(&full, &[0, 1, 4]);
    ((tau - below).abs() * huber * weight).sum(&[1, 2, 3, 4]) / (b * n * m * kept) as f64
}

impl Agent for Tqc {
    fn init(&self, g: &Graph, key: &Tensor) -> Tree<Tensor> {
        let d = self.dims;
        init_stochastic(g, key, d.obs, d.act, &self.actor_hidden, &self.critic_hidden, self.n_critics, self.n_quantiles, self.initial_alpha, self.moderate.is_some())
    }

    fn act(&self, actor: &Tree<Tensor>, obs: &Tensor, key: &Tensor, deterministic: bool) -> Tensor {
        // ---- ACT: as SAC.
        gaussian_policy_act(actor, obs, key, deterministic)
    }

    fn update(&self, _g: &Graph, state: &Tree<Tensor>, b: &Batch, _policy_step: bool) -> (Tree<Tensor>, Tree<Tensor>) {
        let mut next = state.clone();
        let mut metrics = Tree::new();
        let k = split_keys(state.get("rng").expect("rng"), 3);
        next.insert("rng", k[0].clone());
        let actor = state.subtree("actor");

        // ---- TEMPERATURE: as SAC (common.rs).
        let (a_pi, logp_pi) = gaussian_policy_sample(&actor, &b.obs, &k[1]);
        let (alpha, alpha_loss) = temperature_update(state, &mut next, &logp_pi, self.target_entropy, self.alpha_lr);
        let alpha_b = alpha.expand_dims(1); // [S, 1] against [S, B]

        // ---- TARGET: pooled atoms [S, B, N M] and the mask of the kept k N.
        let (a_next, logp_next) = gaussian_policy_sample(&actor, &b.next_obs, &k[2]);
        let kept = self.n_critics * (self.n_quantiles - self.drop_per_net);
        let atoms = self.atoms(state, critic_target_name, &b.next_obs, &a_next).stop_gradient();
        let sh = atoms.shape().to_vec();
        let z = atoms.reshape(&[sh[0], sh[1], sh[2] * sh[3]]); // pooled, [S, B, N M]
        let keep = truncation_mask(&z, self.n_critics * self.drop_per_net);
        let z = match &self.moderate {
            None => z,
            Some(m) => {
                let v_next = moderate::protester_value(state, &b.next_obs).expand_dims(2);
                moderate::moderate_mix(&z, &v_next, m.omega)
            }
        };
        let soft = z - &(&alpha_b * &logp_next).expand_dims(2);
        let not_done = (1.0 - &b.terminated).expand_dims(2);
        let y = (b.reward.expand_dims(2) + not_done * soft * self.gamma).stop_gradient(); // [S, B, N M]

        // ---- CRITIC LOSS
        let current = self.atoms(state, critic_name, &b.obs, &b.action); // [S, B, N, M]
        let critic_loss = quantile_huber_loss_masked(&current, &y, &keep, kept);
        if let Some(m) = &self.moderate {
            let q_min = current.min_over(&[2, 3]); // [S, B]
            moderate::update_protester(state, &mut next, &mut metrics, &b.obs, &q_min, m);
        }
        for i in 0..self.n_critics {
            adam_update(state, &mut next, &critic_name(i), &critic_loss.sum_all(), self.critic_lr);
        }

        // ---- ACTOR LOSS: mean over all atoms of the updated critics.
        let q_pi = self.atoms(&next, critic_name, &b.obs, &a_pi).mean(&[2, 3]);
        let actor_loss = seed_mean(&(&(&alpha_b * &logp_pi) - &q_pi));
        adam_update(state, &mut next, "actor", &actor_loss.sum_all(), self.actor_lr);

        // ---- UPDATE
        for i in 0..self.n_critics {
            polyak_update(&next.clone(), &mut next, &critic_target_name(i), &critic_name(i), self.tau);
        }
        metrics.insert("critic_loss", critic_loss);
        metrics.insert("actor_loss", actor_loss);
        metrics.insert("alpha_loss", alpha_loss);
        metrics.insert("alpha", alpha);
        metrics.insert("mean_target_q", (&y * &keep).sum(&[1, 2]) / (y.shape()[1] * kept) as f64);
        metrics.insert("entropy", seed_mean(&(-&logp_pi)).stop_gradient());
        (next, metrics)
    }
}
