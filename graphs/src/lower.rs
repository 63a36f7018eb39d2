//! Lowering: a traced graph plus chosen outputs becomes one StableHLO module (MLIR text) with a
//! public `@main`. Only equations the outputs depend on are emitted. Donated inputs carry
//! `tf.aliasing_output = k`, so XLA writes output k into the input's buffer (no copy).

use crate::aval::Aval;
use crate::emit::Emitter;
use crate::graph::{Graph, Tensor, Var};
use std::collections::{HashMap, HashSet};
use std::fmt::Write;

/// The indices of the equations needed to compute `outputs`, in recording order.
pub fn live_eqn_indices(graph: &Graph, outputs: &[Tensor]) -> Vec<usize> {
    live_eqns(graph, &outputs.iter().map(|t| t.var()).collect::<Vec<_>>(), &HashSet::new())
}

/// The equations `outputs` depend on, in recording order, not looking past the variables in
/// `given` (a program's inputs).
pub(crate) fn live_eqns(graph: &Graph, outputs: &[Var], given: &HashSet<Var>) -> Vec<usize> {
    let d = graph.data.borrow();
    let producer: HashMap<Var, usize> = d.eqns.iter().enumerate().map(|(i, e)| (e.out, i)).collect();
    let mut needed: HashSet<usize> = HashSet::new();
    let mut stack: Vec<Var> = outputs.to_vec();
    while let Some(v) = stack.pop() {
        if given.contains(&v) {
            continue;
        }
        if let Some(&i) = producer.get(&v) {
            if needed.insert(i) {
                stack.extend(d.eqns[i].ins.iter().copied());
            }
        }
    }
    let mut order: Vec<usize> = needed.into_iter().collect();
    order.sort_unstable();
    order
}

/// Lower `graph` with the given outputs. `aliases` pairs (input index, output index): the
/// input is donated and its buffer becomes that output (their avals must be equal).
pub fn lower_module(graph: &Graph, outputs: &[Tensor], aliases: &[(usize, usize)]) -> anyhow::Result<String> {
    lower_module_at(graph, &graph.inputs(), outputs, aliases)
}

/// [`lower_module`] with the module's parameters being `inputs`: any variables of the graph,
/// its own inputs or values computed elsewhere (`fold.rs`), whose producers are then not
/// emitted.
pub fn lower_module_at(
    graph: &Graph,
    inputs: &[Var],
    outputs: &[Tensor],
    aliases: &[(usize, usize)],
) -> anyhow::Result<String> {
    graph.finish()?;
    #[cfg(debug_assertions)]
    crate::prims::check(graph).map_err(|e| anyhow::anyhow!("internal IR error: {e}"))?;
    let out_vars: Vec<Var> = outputs.iter().map(|t| t.var()).collect();
    for t in outputs {
        if !std::rc::Rc::ptr_eq(&t.graph().data, &graph.data) {
            anyhow::bail!("lower: an output belongs to another graph");
        }
    }
    for &(i, o) in aliases {
        let (ia, oa) = (inputs.get(i).map(|v| graph.aval(*v)), outputs.get(o).map(|t| t.aval().clone()));
        match (ia, oa) {
            (Some(a), Some(b)) if a == b => {}
            (a, b) => {
                anyhow::bail!("lower: cannot alias input {i} ({a:?}) to output {o} ({b:?}): avals must exist and match")
            }
        }
    }
    let mut names: HashMap<Var, String> = HashMap::new();
    let mut args = vec![];
    for (i, v) in inputs.iter().enumerate() {
        let name = format!("%a{i}");
        let aval = graph.aval(*v);
        match aliases.iter().find(|(ii, _)| *ii == i) {
            Some((_, o)) => args.push(format!("{name}: {} {{tf.aliasing_output = {o} : i32}}", aval.mlir())),
            None => args.push(format!("{name}: {}", aval.mlir())),
        }
        names.insert(*v, name);
    }
    let mut em = Emitter::new();
    let eqns = graph.eqns();
    let given: HashSet<Var> = inputs.iter().copied().collect();
    for i in live_eqns(graph, &out_vars, &given) {
        let e = &eqns[i];
        let Some(in_names) = e.ins.iter().map(|v| names.get(v).cloned()).collect::<Option<Vec<String>>>() else {
            anyhow::bail!("lower: {} reads a variable that is neither a parameter nor computed here", e.prim.name());
        };
        let in_avals: Vec<Aval> = e.ins.iter().map(|v| graph.aval(*v)).collect();
        let out = format!("%v{}", e.out.0);
        e.prim.lower(&mut em, &in_names, &in_avals, &out, &graph.aval(e.out));
        let name = em.take_alias().unwrap_or(out);
        names.insert(e.out, name);
    }
    let Some(ret_names) = out_vars.iter().map(|v| names.get(v).cloned()).collect::<Option<Vec<String>>>() else {
        anyhow::bail!("lower: an output is neither a parameter nor computed here");
    };
    let ret_types: Vec<String> = outputs.iter().map(|t| t.aval().mlir()).collect();
    let mut m = String::new();
    writeln!(m, "module @moderate {{").unwrap();
    writeln!(m, "  func.func public @main({}) -> ({}) {{", args.join(", "), ret_types.join(", ")).unwrap();
    m.push_str(em.body());
    writeln!(m, "    return {} : {}", ret_names.join(", "), ret_types.join(", ")).unwrap();
    writeln!(m, "  }}").unwrap();
    writeln!(m, "}}").unwrap();
    Ok(m)
}
