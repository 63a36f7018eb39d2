//! Cost model for benchmarks: the FLOPs of a program's matmuls, and a program made of exactly
//! those matmuls (same shapes, fresh operands) to measure the machine's roofline on them. It
//! reads the traced graph through `graphs`' public IR (`Graph::eqns`, `lower::live_eqn_indices`).

use graphs::lower::live_eqn_indices;
use graphs::primitive::Prim;
use graphs::{Graph, Tensor};

/// FLOPs (2 per multiply-add) of every dot_general the outputs depend on.
pub fn dot_flops(graph: &Graph, outputs: &[Tensor]) -> f64 {
    let live = live_eqn_indices(graph, outputs);
    let eqns = graph.eqns();
    live.iter()
        .filter_map(|&i| {
            let e = &eqns[i];
            match &e.prim {
                Prim::DotGeneral { lhs_contract, .. } => {
                    let out = graph.aval(e.out).numel() as f64;
                    let l = graph.aval(e.ins[0]);
                    let k: usize = lhs_contract.iter().map(|&a| l.shape[a]).product();
                    Some(2.0 * out * k as f64)
                }
                _ => None,
            }
        })
        .sum()
}

/// A new graph holding only the dot_generals of `outputs`' program, each on its own inputs
/// (so XLA cannot merge them) and each returned, so none is dead code.
pub fn matmuls_only(graph: &Graph, outputs: &[Tensor]) -> (Graph, Vec<Tensor>) {
    let live = live_eqn_indices(graph, outputs);
    let eqns = graph.eqns();
    let g = Graph::new();
    let mut outs = vec![];
    for &i in &live {
        let e = &eqns[i];
        if let Prim::DotGeneral { .. } = e.prim {
            let l = g.input_aval(&graph.aval(e.ins[0]));
            let r = g.input_aval(&graph.aval(e.ins[1]));
            outs.push(e.prim.clone().bind(&g, &[&l, &r]));
        }
    }
    (g, outs)
}
