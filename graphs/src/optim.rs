//! Optimisers as pure functions of trees: Adam with PyTorch's semantics, and Polyak averaging.

use crate::graph::Tensor;
use crate::tree::Tree;

/// What one Adam step returns: new parameters, first and second moments, and step count.
pub type AdamStep = (Tree<Tensor>, Tree<Tensor>, Tree<Tensor>, Tensor);

/// Adam's hyperparameters (PyTorch defaults but the learning rate).
#[derive(Clone, Copy, Debug)]
pub struct Adam {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Added to the bias-corrected sqrt of the second moment (after the sqrt, as PyTorch).
    pub eps: f64,
}

impl Adam {
    /// PyTorch's defaults with the given learning rate: betas (0.9, 0.999), eps 1e-8.
    pub fn new(lr: f64) -> Adam {
        Adam { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }

    /// One step. `t` is the scalar step count before this step (float); returns the new
    /// params, first and second moments and count. The arithmetic follows torch.optim.Adam
    /// (non-fused): m = b1 m + (1-b1) g; v = b2 v + (1-b2) g^2;
    /// p -= (lr / (1 - b1^t)) * m / (sqrt(v) / sqrt(1 - b2^t) + eps).
    pub fn step(
        &self,
        params: &Tree<Tensor>,
        grads: &Tree<Tensor>,
        m: &Tree<Tensor>,
        v: &Tree<Tensor>,
        t: &Tensor,
    ) -> anyhow::Result<AdamStep> {
        let t1 = t + 1.0;
        let bc1 = 1.0 - t1.lit(self.beta1).pow(&t1);
        let bc2 = 1.0 - t1.lit(self.beta2).pow(&t1);
        let step_size = bc1.lit(self.lr) / &bc1;
        let bc2_sqrt = bc2.sqrt();
        let m2 = m.zip(grads, |_, m, g| m * self.beta1 + g * (1.0 - self.beta1))?;
        let v2 = v.zip(grads, |_, v, g| v * self.beta2 + g.square() * (1.0 - self.beta2))?;
        let mv = m2.zip(&v2, |_, m, v| (m.clone(), v.clone()))?;
        let p2 = params.zip(&mv, |_, p, (m, v)| {
            let denom = v.sqrt() / &bc2_sqrt + self.eps;
            p - &(&step_size * &(m / &denom))
        })?;
        Ok((p2, m2, v2, t1))
    }
}

/// Polyak averaging: target <- (1 - tau) target + tau online (SB3's `polyak_update` order).
pub fn polyak(target: &Tree<Tensor>, online: &Tree<Tensor>, tau: f64) -> anyhow::Result<Tree<Tensor>> {
    target.zip(online, |_, t, o| t * (1.0 - tau) + o * tau)
}
