//! Cost model for benchmarks: the FLOPs of a program's matmuls, and a program made of exactly
//! those matmuls (same shapes, fresh operands) to measure the machine's roofline on them. It
//! reads the traced graph through `graphs`' public IR (`Graph::eqns`, `lower::live_eqn_indices`).

use super::{filled, time_per_call};
use crate::agents::{Agent, Noise};
use crate::train::Programs;
use anyhow::Result;
use graphs::lower::live_eqn_indices;
use graphs::pjrt::{Client, DeviceBuffer, Executable};
use graphs::primitive::Prim;
use graphs::pytree::{self, Pytree};
use graphs::{Graph, Tensor};

/// FLOPs (2 per multiply-add) of every dot_general the outputs depend on.
pub fn dot_flops(graph: &Graph, outputs: &[Tensor]) -> f64 {
    super::gemm::distinct_dots(graph, outputs).iter().map(|d| d.count as f64 * d.flops).sum()
}

/// A new graph holding only the dot_generals of `outputs`' program, each on its own inputs
/// (so XLA cannot merge them) and each returned, so none is dead code.
pub fn matmuls_only(graph: &Graph, outputs: &[Tensor]) -> (Graph, Vec<Tensor>) {
    let eqns = graph.eqns();
    let g = Graph::new();
    let dots = live_eqn_indices(graph, outputs).into_iter().map(|i| &eqns[i]);
    let outs = dots
        .filter(|e| matches!(e.prim, Prim::DotGeneral { .. }))
        .map(|e| {
            let (l, r) = (g.input_aval(&graph.aval(e.ins[0])), g.input_aval(&graph.aval(e.ins[1])));
            e.prim.clone().bind(&g, &[&l, &r])
        })
        .collect();
    (g, outs)
}

/// The FLOPs of one update of `agent` (averaged over the delay cycle for TD3 / MPG-SD) and its
/// dense matmuls compiled alone, each on resident inputs of its own: the roofline the update is
/// measured against. Traced again from the programs' avals; nothing of it runs in the loop.
pub struct Roofline {
    /// FLOPs of one update, averaged over the delay cycle.
    pub flops: f64,
    /// FLOPs of the matmuls-alone program (the full update's matmuls).
    pub matmul_flops: f64,
    pub matmuls: usize,
    /// The distinct dots of the update (its policy step), for the reference GEMM.
    pub dots: Vec<super::gemm::Dot>,
    exe: Executable,
    inputs: Vec<DeviceBuffer>,
}

impl Roofline {
    pub fn of(client: &Client, agent: &dyn Agent, programs: &Programs) -> Result<Roofline> {
        let g = Graph::new();
        let state = programs.state_avals.map_ref(&mut |a| g.input_aval(a));
        let batch = programs.batch_avals.map(|a| g.input_aval(a));
        let outputs = |policy_step: bool| -> Vec<Tensor> {
            let (next, metrics) = agent.update(&state, &batch, policy_step, Noise::FromKey);
            pytree::into_leaves(next).into_iter().chain(metrics.into_vec().into_iter().flatten()).collect()
        };
        let outs = outputs(true);
        let matmul_flops = dot_flops(&g, &outs);
        let mut flops = matmul_flops;
        if agent.policy_delay() > 1 {
            // The actor's matmuls run once per `policy_delay` updates.
            let d = agent.policy_delay() as f64;
            flops = (flops + (d - 1.0) * dot_flops(&g, &outputs(false))) / d;
        }
        let (mg, mouts) = matmuls_only(&g, &outs);
        let exe = graphs::jit::compile(client, &mg, &mouts, &[])?;
        let inputs = mg.inputs().iter().map(|v| filled(client, &mg.aval(*v), 0.01)).collect::<Result<_>>()?;
        let dots = super::gemm::distinct_dots(&g, &outs);
        Ok(Roofline { flops, matmul_flops, matmuls: mouts.len(), dots, exe, inputs })
    }

    /// Seconds per call of the matmuls alone.
    pub fn time(&self, iters: usize) -> Result<f64> {
        let refs: Vec<&DeviceBuffer> = self.inputs.iter().collect();
        time_per_call(3, iters, || self.exe.execute_borrowed(&refs).map(|_| ()))
    }
}
