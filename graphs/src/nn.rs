//! Composites and networks, built from primitives only (they have no rules of their own, so
//! their gradients come for free): square, mean, relu, softplus, logsumexp, huber; dense layers
//! and MLPs with PyTorch's default `nn.Linear` initialisation. Every layer works with or without
//! a leading seed axis: weights `[S, in, out]` with inputs `[S, B, in]` use a batched
//! dot_general, so S independent networks run as one program.

use crate::aval::DType;
use crate::graph::Tensor;
use crate::random;
use crate::tree::Tree;

impl Tensor {
    /// self * self
    pub fn square(&self) -> Tensor {
        self * self
    }
    /// Mean over axes (removed).
    pub fn mean(&self, axes: &[usize]) -> Tensor {
        let n: usize = axes.iter().map(|&a| self.shape().get(a).copied().unwrap_or(1)).product();
        self.sum(axes) / n.max(1) as f64
    }
    /// Mean of all elements.
    pub fn mean_all(&self) -> Tensor {
        self.mean(&(0..self.rank()).collect::<Vec<_>>())
    }
    /// max(x, 0) with derivative 0 at 0, as PyTorch's ReLU (a `max` would split it in halves).
    pub fn relu(&self) -> Tensor {
        let zero = self.lit(0.0);
        self.gt(&zero).select(self, &zero)
    }
    /// log(1 + e^x), stable for large |x|: max(x, 0) + log1p(e^-|x|).
    pub fn softplus(&self) -> Tensor {
        self.maximum(&self.lit(0.0)) + self.abs().neg().exp().log1p()
    }
    /// Append an axis of size 1 at `axis`.
    pub fn expand_dims(&self, axis: usize) -> Tensor {
        let mut s = self.shape().to_vec();
        s.insert(axis.min(s.len()), 1);
        self.reshape(&s)
    }
}

/// log sum exp over one axis (removed), shifted by the max for stability.
pub fn logsumexp(x: &Tensor, axis: usize) -> Tensor {
    let m = x.max_over(&[axis]).stop_gradient();
    let kept: Vec<usize> = (0..x.rank()).filter(|&a| a != axis).collect();
    let mb = m.broadcast_in_dim(x.shape(), &kept);
    (x - &mb).exp().sum(&[axis]).log() + m
}

/// Huber: 0.5 x^2 where |x| <= delta, else delta (|x| - 0.5 delta).
pub fn huber(x: &Tensor, delta: f64) -> Tensor {
    let a = x.abs();
    a.le(&x.lit(delta)).select(&(x.square() * 0.5), &((&a - 0.5 * delta) * delta))
}

/// `x w + b`. Unbatched: x [B, in], w [in, out], b [out]. Seed-batched: x [S, B, in],
/// w [S, in, out], b [S, out].
pub fn dense(x: &Tensor, w: &Tensor, b: &Tensor) -> Tensor {
    let y = x.matmul(w);
    let dims: Vec<usize> = if w.rank() == 3 { vec![0, 2] } else { vec![1] };
    &y + &b.broadcast_in_dim(y.shape(), &dims)
}

/// Parameters of one `nn.Linear(fan_in, fan_out)` with PyTorch's default init: weight and bias
/// both U(-1/sqrt(fan_in), 1/sqrt(fan_in)). `key` is `[2]` or `[S, 2]` (one network per seed).
/// Names: `w` [.., in, out] (stored input-major, so the forward pass is x w) and `b` [.., out].
pub fn linear_init(key: &Tensor, fan_in: usize, fan_out: usize, dtype: DType) -> Tree<Tensor> {
    let bound = 1.0 / (fan_in as f64).sqrt();
    let mut t = Tree::new();
    t.insert("w", random::uniform_range(&random::split_at(key, 2, 0), &[fan_in, fan_out], dtype, -bound, bound));
    t.insert("b", random::uniform_range(&random::split_at(key, 2, 1), &[fan_out], dtype, -bound, bound));
    t
}

/// An MLP's parameters for layer sizes `[in, h1, ..., out]`: leaves `l{i}.w`, `l{i}.b`.
pub fn mlp_init(key: &Tensor, sizes: &[usize], dtype: DType) -> Tree<Tensor> {
    let mut t = Tree::new();
    let n = sizes.len().saturating_sub(1);
    for i in 0..n {
        let k = random::split_at(key, n, i);
        let layer = linear_init(&k, sizes[i], sizes[i + 1], dtype).prefixed(&format!("l{i}"));
        t.merge(layer).expect("layer names are distinct");
    }
    t
}

/// Number of dense layers of an MLP parameter tree.
fn mlp_depth(params: &Tree<Tensor>) -> usize {
    (0..).take_while(|i| params.get(&format!("l{i}.w")).is_some()).count()
}

/// Forward pass: ReLU after every layer but the last (linear output).
pub fn mlp(params: &Tree<Tensor>, x: &Tensor) -> Tensor {
    let depth = mlp_depth(params);
    let mut h = x.clone();
    for i in 0..depth {
        let w = params.get(&format!("l{i}.w")).expect("depth counts existing layers");
        let b = params.req(&format!("l{i}.b"));
        let b = match b {
            Ok(b) => b.clone(),
            Err(e) => {
                x.graph().fail(format!("mlp: {e}"));
                return h;
            }
        };
        h = dense(&h, w, &b);
        if i + 1 < depth {
            h = h.relu();
        }
    }
    h
}
