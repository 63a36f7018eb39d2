//! Compile and run: trace a function once per input signature, lower it, compile it with the
//! PJRT client, and cache the executable by signature. Compiles are counted per thread so the
//! training loop can log (and tests can assert) that nothing compiles after start-up.

use crate::aval::{Aval, DType};
use crate::graph::{Graph, Tensor, Var};
use crate::lower::lower_module_at;
use crate::pjrt::{Arg, Client, DeviceBuffer, Executable};
use crate::pytree::{self, Pytree};
use std::cell::Cell;
use std::collections::HashMap;
use std::sync::Arc;

thread_local! {
    // Per thread, so that a trainer counts its own compiles while other threads (tests,
    // other trainers) compile theirs.
    static COMPILES: Cell<usize> = const { Cell::new(0) };
}

/// Number of XLA compilations the calling thread has done through `compile`.
pub fn compile_count() -> usize {
    COMPILES.with(|c| c.get())
}

/// Lower `outputs` of `graph` and compile them. `aliases` pairs (input, output) for donation.
pub fn compile(
    client: &Client,
    graph: &Graph,
    outputs: &[Tensor],
    aliases: &[(usize, usize)],
) -> anyhow::Result<Executable> {
    compile_with(client, graph, outputs, aliases, &[])
}

/// [`compile`] with per-executable boolean XLA options (see `Client::compile_with`).
pub fn compile_with(
    client: &Client,
    graph: &Graph,
    outputs: &[Tensor],
    aliases: &[(usize, usize)],
    bool_options: &[(&str, bool)],
) -> anyhow::Result<Executable> {
    compile_at(client, graph, &graph.inputs(), outputs, aliases, bool_options)
}

/// [`compile_with`] of the program from the variables `inputs` (see `lower::lower_module_at`).
fn compile_at(
    client: &Client,
    graph: &Graph,
    inputs: &[Var],
    outputs: &[Tensor],
    aliases: &[(usize, usize)],
    bool_options: &[(&str, bool)],
) -> anyhow::Result<Executable> {
    let mlir = lower_module_at(graph, inputs, outputs, aliases)?;
    let inputs: Vec<Aval> = inputs.iter().map(|v| graph.aval(*v)).collect();
    let outs: Vec<Aval> = outputs.iter().map(|t| t.aval().clone()).collect();
    let donated: Vec<usize> = aliases.iter().map(|(i, _)| *i).collect();
    let exe = client.compile_with(&mlir, &inputs, &outs, &donated, bool_options)?;
    COMPILES.with(|c| c.set(c.get() + 1));
    Ok(exe)
}

/// A traced function: `(graph, inputs) -> outputs`.
pub type TraceFn = dyn Fn(&Graph, &[Tensor]) -> Vec<Tensor>;

/// A function compiled once per input signature.
pub struct Jit {
    name: String,
    f: Box<TraceFn>,
    aliases: Vec<(usize, usize)>,
    cache: HashMap<Vec<Aval>, Arc<Executable>>,
}

impl Jit {
    /// Wrap `f`; `aliases` pairs (input, output) donated on every call.
    pub fn new(
        name: &str,
        aliases: Vec<(usize, usize)>,
        f: impl Fn(&Graph, &[Tensor]) -> Vec<Tensor> + 'static,
    ) -> Jit {
        Jit { name: name.to_string(), f: Box::new(f), aliases, cache: HashMap::new() }
    }

    /// The executable for this signature, tracing and compiling it on first use.
    pub fn executable(&mut self, client: &Client, sig: &[Aval]) -> anyhow::Result<Arc<Executable>> {
        if let Some(e) = self.cache.get(sig) {
            return Ok(e.clone());
        }
        let g = Graph::new();
        let ins: Vec<Tensor> = sig.iter().map(|a| g.input_aval(a)).collect();
        let outs = (self.f)(&g, &ins);
        let exe =
            compile(client, &g, &outs, &self.aliases).map_err(|e| e.context(format!("compiling `{}`", self.name)))?;
        let exe = Arc::new(exe);
        self.cache.insert(sig.to_vec(), exe.clone());
        Ok(exe)
    }

    /// Call with the given arguments (donated ones as `Arg::Donated`).
    pub fn call(&mut self, client: &Client, args: Vec<Arg<'_>>) -> anyhow::Result<Vec<DeviceBuffer>> {
        let sig: Vec<Aval> = args
            .iter()
            .map(|a| match a {
                Arg::Borrowed(b) => b.aval().clone(),
                Arg::Donated(b) => b.aval().clone(),
            })
            .collect();
        let exe = self.executable(client, &sig)?;
        exe.execute(args)
    }
}

/// A compiled state-transition program: `(state, extra inputs) -> (state', extra outputs)`.
/// Every state leaf is donated and aliased to its updated self, so a step updates the state's
/// device buffers in place and the state never crosses to the host. The state `S` and the extra
/// inputs `X` (a trainer's batch) are any [`Pytree`]s: their leaves are the program's inputs in
/// field order, state first, and the state comes back in the structure it went in (no names on
/// the way). A trainer's update step is built on this; an init program (no state in, state out)
/// is [`run_init`].
pub struct StepProgram<S, X> {
    exe: Executable,
    /// The state's avals, whose structure rebuilds the state from the program's outputs.
    state: S,
    extra: std::marker::PhantomData<X>,
    extra_out: usize,
}

impl<S: Pytree<Aval> + Clone, X: Pytree<Aval>> StepProgram<S, X> {
    /// Trace `f` over a state and extra inputs of the given avals, and compile it. The state
    /// `f` returns must have exactly the input state's leaves and avals.
    pub fn build(
        client: &Client,
        state: &S,
        extra: &X,
        f: impl FnOnce(&Graph, S::With<Tensor>, X::With<Tensor>) -> (S::With<Tensor>, Vec<Tensor>),
    ) -> anyhow::Result<StepProgram<S, X>> {
        StepProgram::build_with(client, state, extra, &[], f)
    }

    /// [`StepProgram::build`] with per-executable boolean XLA options.
    pub fn build_with(
        client: &Client,
        state: &S,
        extra: &X,
        bool_options: &[(&str, bool)],
        f: impl FnOnce(&Graph, S::With<Tensor>, X::With<Tensor>) -> (S::With<Tensor>, Vec<Tensor>),
    ) -> anyhow::Result<StepProgram<S, X>> {
        let g = Graph::new();
        let st = state.map_ref(&mut |a| g.input_aval(a));
        let ex = extra.map_ref(&mut |a| g.input_aval(a));
        let (st2, ex_out) = f(&g, st, ex);
        g.finish()?;
        let want = pytree::leaves(state);
        let mut outs = pytree::into_leaves(st2);
        if outs.len() != want.len() || outs.iter().zip(&want).any(|(t, a)| t.aval() != *a) {
            let names = pytree::names(state);
            let shown = |avals: Vec<&Aval>| -> String {
                let named = avals.iter().enumerate().map(|(i, a)| format!("{}:{a}", names.get(i).map_or("?", |n| n)));
                named.collect::<Vec<_>>().join(", ")
            };
            anyhow::bail!(
                "step program: the returned state differs from the input state\n  in:  {}\n  out: {}",
                shown(want),
                shown(outs.iter().map(Tensor::aval).collect())
            );
        }
        let n = outs.len();
        let extra_out = ex_out.len();
        outs.extend(ex_out);
        let aliases: Vec<(usize, usize)> = (0..n).map(|i| (i, i)).collect();
        let exe = compile_with(client, &g, &outs, &aliases, bool_options)?;
        Ok(StepProgram { exe, state: state.clone(), extra: std::marker::PhantomData, extra_out })
    }

    /// Run one step: the state is consumed (donated) and the updated state returned in the
    /// same structure; the extra inputs are borrowed. The executable checks every leaf's aval
    /// against what it was compiled for.
    pub fn run(
        &self,
        state: S::With<DeviceBuffer>,
        extra: &X::With<DeviceBuffer>,
    ) -> anyhow::Result<(S::With<DeviceBuffer>, Vec<DeviceBuffer>)> {
        let mut args: Vec<Arg> = pytree::into_leaves(state).into_iter().map(Arg::Donated).collect();
        args.extend(pytree::leaves(extra).into_iter().map(Arg::Borrowed));
        let mut outs = self.exe.execute(args)?;
        let extra_outs = outs.split_off(outs.len() - self.extra_out);
        Ok((pytree::rebuild(&self.state, outs)?, extra_outs))
    }
}

/// Trace, compile and run once a program that builds a state (an init program): inputs are
/// borrowed, the state's leaves come back as device buffers in its structure. Its integer part
/// reachable from u32 inputs (the key derivations and random bits) is evaluated on the host
/// (`fold.rs`) and only the rest is compiled: the same numbers, for a fraction of the compile.
pub fn run_init<P: Pytree<Tensor>>(
    client: &Client,
    inputs: &[&DeviceBuffer],
    f: impl FnOnce(&Graph, Vec<Tensor>) -> P,
) -> anyhow::Result<P::With<DeviceBuffer>> {
    let g = Graph::new();
    let ins: Vec<Tensor> = inputs.iter().map(|b| g.input_aval(b.aval())).collect();
    let state = f(&g, ins.clone());
    g.finish()?;
    let outs: Vec<Tensor> = pytree::leaves(&state).into_iter().cloned().collect();
    let mut known = vec![];
    for (t, b) in ins.iter().zip(inputs) {
        if t.dtype() == DType::U32 {
            known.push((t.var(), b.to_host::<u32>()?));
        }
    }
    let out_vars: Vec<Var> = outs.iter().map(Tensor::var).collect();
    let cut = crate::fold::fold(&g, known, &out_vars)?;
    // The program's parameters: the inputs not read on the host, then the host's values.
    let (mut params, mut args) = (vec![], vec![]);
    for (t, b) in ins.iter().zip(inputs).filter(|(t, _)| t.dtype() != DType::U32) {
        params.push(t.var());
        args.push(Arg::Borrowed(b));
    }
    let uploaded: Vec<DeviceBuffer> =
        cut.values.iter().map(|(v, x)| client.buffer(x, &g.aval(*v).shape)).collect::<anyhow::Result<_>>()?;
    params.extend(cut.values.iter().map(|(v, _)| *v));
    args.extend(uploaded.iter().map(Arg::Borrowed));
    let exe = compile_at(client, &g, &params, &outs, &[], &[])?;
    pytree::rebuild(&state, exe.execute(args)?)
}
