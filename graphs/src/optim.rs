//! Optimisers as pure functions of pytrees (a network, its gradient, its moments and its target
//! copy share one structure): Adam with PyTorch's semantics, and Polyak averaging.

use crate::graph::Tensor;
use crate::pytree::{leaves, names, zip_map, Pytree};

/// Refuses two structures whose leaves differ in names (a gradient of another network).
fn same_structure<P: Pytree<Tensor>>(a: &P, b: &P) -> anyhow::Result<()> {
    let (na, nb) = (names(a), names(b));
    anyhow::ensure!(na == nb, "structures differ: [{}] vs [{}]", na.join(", "), nb.join(", "));
    Ok(())
}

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
    pub fn step<P: Pytree<Tensor, With<Tensor> = P>>(
        &self,
        params: &P,
        grads: &P,
        m: &P,
        v: &P,
        t: &Tensor,
    ) -> anyhow::Result<(P, P, P, Tensor)> {
        for other in [grads, m, v] {
            same_structure(params, other)?;
        }
        let t1 = t + 1.0;
        let bc1 = 1.0 - t1.lit(self.beta1).pow(&t1);
        let bc2 = 1.0 - t1.lit(self.beta2).pow(&t1);
        let step_size = bc1.lit(self.lr) / &bc1;
        let bc2_sqrt = bc2.sqrt();
        let m2 = zip_map(m, grads, |m, g| m * self.beta1 + g * (1.0 - self.beta1));
        let v2 = zip_map(v, grads, |v, g| v * self.beta2 + g.square() * (1.0 - self.beta2));
        let mut mv = leaves(&m2).into_iter().zip(leaves(&v2));
        let p2 = params.map_ref(&mut |p| {
            let (m, v) = mv.next().expect("the same structure");
            let denom = v.sqrt() / &bc2_sqrt + self.eps;
            p - &(&step_size * &(m / &denom))
        });
        Ok((p2, m2, v2, t1))
    }
}

/// Polyak averaging: target <- (1 - tau) target + tau online (SB3's `polyak_update` order).
pub fn polyak<P: Pytree<Tensor, With<Tensor> = P>>(target: &P, online: &P, tau: f64) -> anyhow::Result<P> {
    same_structure(target, online)?;
    Ok(zip_map(target, online, |t, o| t * (1.0 - tau) + o * tau))
}
