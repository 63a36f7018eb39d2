//! Host evaluation of a graph's integer part, for programs that run once. An init program draws
//! every parameter from Threefry bits of keys the host already holds: thousands of u32 ops per
//! parameter leaf, which XLA:CPU compiled for seconds to run them once (docs/benchmarks.md: 60
//! of a cold test run's 279 compiles, 547 s of its 2,051 s of compile time). [`fold`] evaluates here, in
//! recording order, every equation whose inputs are all known u32 values and whose primitive it
//! evaluates exactly (wrapping integer arithmetic, bitwise ops, layout), and returns the values
//! where the rest of the graph reads them: the program XLA compiles then starts at the random
//! bits and keys. Only integer ops move, and they are exact on both sides; every float op stays
//! in the compiled program, so the numbers are the ones the whole program gave.

use crate::aval::DType;
use crate::graph::{Graph, Var};
use crate::primitive::{Prim, Scalar};
use std::collections::{HashMap, HashSet};

/// The values computed on the host that the compiled rest of the graph (or its outputs) read,
/// in variable order: they become that program's inputs.
pub struct Cut {
    /// Each variable with its row-major values.
    pub values: Vec<(Var, Vec<u32>)>,
}

/// Folds the u32 part of `graph` that `outputs` depend on, given the values of some of its
/// u32 inputs. A folded value that depends on no known input (a constant, an iota) is not cut
/// out: XLA folds those itself, and making them inputs would only copy them.
pub fn fold(graph: &Graph, known: Vec<(Var, Vec<u32>)>, outputs: &[Var]) -> anyhow::Result<Cut> {
    let eqns = graph.eqns();
    let live = crate::lower::live_eqns(graph, outputs, &HashSet::new());
    // Which variables fold, and which of them depend on a known input, from the structure alone.
    let mut folds: HashSet<Var> = known.iter().map(|(v, _)| *v).collect();
    let mut from_input: HashSet<Var> = folds.clone();
    let mut folded = vec![];
    for &i in &live {
        let e = &eqns[i];
        if graph.aval(e.out).dtype == DType::U32 && evaluates(&e.prim) && e.ins.iter().all(|v| folds.contains(v)) {
            folds.insert(e.out);
            if e.ins.iter().any(|v| from_input.contains(v)) {
                from_input.insert(e.out);
            }
            folded.push(i);
        }
    }
    let folded_set: HashSet<usize> = folded.iter().copied().collect();
    let mut cut: HashSet<Var> = outputs.iter().filter(|v| from_input.contains(v)).copied().collect();
    for &i in live.iter().filter(|i| !folded_set.contains(i)) {
        cut.extend(eqns[i].ins.iter().filter(|v| from_input.contains(v)));
    }
    // Evaluate, dropping each value after its last folded reader unless it is cut out.
    let mut readers: HashMap<Var, usize> = HashMap::new();
    for &i in &folded {
        for v in &eqns[i].ins {
            *readers.entry(*v).or_default() += 1;
        }
    }
    let mut values: HashMap<Var, Vec<u32>> = known.into_iter().collect();
    for &i in &folded {
        let e = &eqns[i];
        let result = {
            let ins: Vec<(&[u32], Vec<usize>)> =
                e.ins.iter().map(|v| (values[v].as_slice(), graph.aval(*v).shape)).collect();
            evaluate(&e.prim, &ins, &graph.aval(e.out).shape)?
        };
        for v in &e.ins {
            let left = readers.get_mut(v).expect("every folded reader was counted");
            *left -= 1;
            if *left == 0 && !cut.contains(v) {
                values.remove(v);
            }
        }
        if readers.contains_key(&e.out) || cut.contains(&e.out) {
            values.insert(e.out, result);
        }
    }
    let mut cut: Vec<Var> = cut.into_iter().collect();
    cut.sort_unstable();
    Ok(Cut { values: cut.into_iter().map(|v| (v, values.remove(&v).expect("a cut value is kept"))).collect() })
}

/// Whether [`evaluate`] computes `prim` on u32 values exactly as XLA does.
fn evaluates(prim: &Prim) -> bool {
    use Prim::*;
    match prim {
        Constant { dtype, value } => *dtype == DType::U32 && matches!(value, Scalar::I(_)),
        Iota { dtype, .. } => *dtype == DType::U32,
        Add | Sub | Mul | Xor | Or | And | Not | ShiftLeft | ShiftRightLogical | Max | Min => true,
        BroadcastInDim { .. } | Reshape { .. } | Transpose { .. } | Slice { .. } | Concatenate { .. } => true,
        _ => false,
    }
}

/// Row-major strides of `shape`.
fn strides(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        s[i] = s[i + 1] * shape[i + 1];
    }
    s
}

/// `out[i] = x[source(index of i)]` over every index of `shape`, for the layout ops.
fn gather(x: &[u32], shape: &[usize], source: impl Fn(&[usize]) -> usize) -> Vec<u32> {
    let n: usize = shape.iter().product();
    let mut index = vec![0usize; shape.len()];
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        out.push(x[source(&index)]);
        for a in (0..shape.len()).rev() {
            index[a] += 1;
            if index[a] < shape[a] {
                break;
            }
            index[a] = 0;
        }
    }
    out
}

/// One primitive on u32 values (`(values, shape)` per input) with StableHLO's semantics: wrapping
/// arithmetic, shifts by 32 or more giving 0.
fn evaluate(prim: &Prim, ins: &[(&[u32], Vec<usize>)], shape: &[usize]) -> anyhow::Result<Vec<u32>> {
    use Prim::*;
    let zip = |f: fn(u32, u32) -> u32| ins[0].0.iter().zip(ins[1].0).map(|(&a, &b)| f(a, b)).collect();
    Ok(match prim {
        Constant { value: Scalar::I(v), .. } => vec![*v as u32],
        Iota { shape, axis, .. } => {
            let (step, len) = (strides(shape)[*axis], shape[*axis]);
            (0..shape.iter().product::<usize>()).map(|i| (i / step % len) as u32).collect()
        }
        Add => zip(u32::wrapping_add),
        Sub => zip(u32::wrapping_sub),
        Mul => zip(u32::wrapping_mul),
        Xor => zip(|a, b| a ^ b),
        Or => zip(|a, b| a | b),
        And => zip(|a, b| a & b),
        Max => zip(u32::max),
        Min => zip(u32::min),
        ShiftLeft => zip(|a, b| a.checked_shl(b).unwrap_or(0)),
        ShiftRightLogical => zip(|a, b| a.checked_shr(b).unwrap_or(0)),
        Not => ins[0].0.iter().map(|a| !a).collect(),
        Reshape { .. } => ins[0].0.to_vec(),
        BroadcastInDim { dims, .. } => {
            let (x, xs) = (&ins[0].0, &ins[0].1);
            let st = strides(xs);
            gather(x, shape, |i| dims.iter().enumerate().map(|(a, &d)| if xs[a] == 1 { 0 } else { i[d] * st[a] }).sum())
        }
        Transpose { perm } => {
            let st = strides(&ins[0].1);
            gather(ins[0].0, shape, |i| perm.iter().enumerate().map(|(o, &a)| i[o] * st[a]).sum())
        }
        Slice { start, stride, .. } => {
            let st = strides(&ins[0].1);
            gather(ins[0].0, shape, |i| (0..i.len()).map(|a| (start[a] + i[a] * stride[a]) * st[a]).sum())
        }
        Concatenate { axis } => {
            let outer: usize = shape[..*axis].iter().product();
            let mut out = Vec::with_capacity(shape.iter().product());
            for o in 0..outer {
                for (x, xs) in ins {
                    let block: usize = xs[*axis..].iter().product();
                    out.extend_from_slice(&x[o * block..(o + 1) * block]);
                }
            }
            out
        }
        other => anyhow::bail!("fold: {} is not evaluated on the host", other.name()),
    })
}
