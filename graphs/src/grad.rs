//! Reverse-mode autodiff over a traced graph. `grad(loss, wrt)` walks the equations recorded so
//! far backwards from a scalar loss and appends the VJP equations to the same graph, so the
//! gradient is just more graph: it lowers and compiles with the forward pass as one program.
//! Cotangents are `Option<Tensor>` with `None` as the symbolic zero (never materialised).

use crate::graph::{Tensor, Var};
use crate::primitive::Prim;
use std::collections::{HashMap, HashSet};

/// Gradients of the scalar float `loss` with respect to each tensor of `wrt` (same avals).
/// A tensor the loss does not depend on gets zeros.
pub fn grad(loss: &Tensor, wrt: &[&Tensor]) -> Vec<Tensor> {
    let g = loss.graph().clone();
    if loss.rank() != 0 || !loss.dtype().is_float() {
        g.fail(format!("grad: the loss must be a float scalar, got {}", loss.aval()));
        return wrt.iter().map(|t| (*t).clone()).collect();
    }
    let eqns = g.eqns();
    // Forward pass: which variables depend (differentiably) on `wrt`.
    let mut active: HashSet<Var> = wrt.iter().map(|t| t.var()).collect();
    for e in &eqns {
        let blocks = matches!(e.prim, Prim::StopGradient | Prim::Compare(_));
        if !blocks && e.ins.iter().any(|v| active.contains(v)) && g.aval(e.out).dtype.is_float() {
            active.insert(e.out);
        }
    }
    let tensor = |v: Var| Tensor { graph: g.clone(), var: v, aval: g.aval(v) };
    let mut cts: HashMap<Var, Tensor> = HashMap::new();
    cts.insert(loss.var(), loss.lit(1.0));
    for e in eqns.iter().rev() {
        let out = e.out;
        if !active.contains(&out) {
            continue;
        }
        let Some(ct) = cts.get(&out).cloned() else { continue };
        let ins: Vec<Tensor> = e.ins.iter().map(|v| tensor(*v)).collect();
        let in_cts = e.prim.vjp(&ins, &tensor(out), &ct);
        for (v, c) in e.ins.iter().zip(in_cts) {
            if let Some(c) = c {
                if active.contains(v) {
                    let acc = match cts.remove(v) {
                        Some(prev) => &prev + &c,
                        None => c,
                    };
                    cts.insert(*v, acc);
                }
            }
        }
    }
    wrt.iter()
        .map(|t| match cts.get(&t.var()) {
            Some(c) => c.clone(),
            None => g.zeros(t.dtype(), t.shape()),
        })
        .collect()
}

/// The loss and its gradient with respect to every leaf of a parameter structure (the same
/// structure back).
pub fn value_and_grad<P: crate::pytree::Pytree<Tensor>>(loss: &Tensor, params: &P) -> (Tensor, P::With<Tensor>) {
    let leaves = crate::pytree::leaves(params);
    let grads = grad(loss, &leaves);
    (loss.clone(), crate::pytree::rebuild(params, grads).expect("one gradient per leaf"))
}
