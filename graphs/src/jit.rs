//! Compile and run: trace a function once per input signature, lower it, compile it with the
//! PJRT client, and cache the executable by signature. Compiles are counted per thread so the
//! training loop can log (and tests can assert) that nothing compiles after start-up.

use crate::aval::Aval;
use crate::graph::{Graph, Tensor};
use crate::lower::lower_module;
use crate::pjrt::{Arg, Client, DeviceBuffer, Executable};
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
    let mlir = lower_module(graph, outputs, aliases)?;
    let inputs: Vec<Aval> = graph.inputs().iter().map(|v| graph.aval(*v)).collect();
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
/// device buffers in place and the state never crosses to the host. A trainer's update step
/// and an init program (no state in, state out: use `Executable` directly) are built on this.
pub struct StepProgram {
    exe: Executable,
    names: Vec<String>,
    extra_out: usize,
}

impl StepProgram {
    /// Trace `f` over a state of the given avals plus `extra` inputs, and compile it. The
    /// state tree `f` returns must have exactly the input state's names and avals.
    pub fn build(
        client: &Client,
        state: &crate::tree::Tree<Aval>,
        extra: &[Aval],
        f: impl FnOnce(&Graph, crate::tree::Tree<Tensor>, Vec<Tensor>) -> (crate::tree::Tree<Tensor>, Vec<Tensor>),
    ) -> anyhow::Result<StepProgram> {
        StepProgram::build_with(client, state, extra, &[], f)
    }

    /// [`StepProgram::build`] with per-executable boolean XLA options.
    pub fn build_with(
        client: &Client,
        state: &crate::tree::Tree<Aval>,
        extra: &[Aval],
        bool_options: &[(&str, bool)],
        f: impl FnOnce(&Graph, crate::tree::Tree<Tensor>, Vec<Tensor>) -> (crate::tree::Tree<Tensor>, Vec<Tensor>),
    ) -> anyhow::Result<StepProgram> {
        let g = Graph::new();
        let st = state.map(|_, a| g.input_aval(a));
        let ex: Vec<Tensor> = extra.iter().map(|a| g.input_aval(a)).collect();
        let (st2, ex_out) = f(&g, st, ex);
        g.finish()?;
        let mismatch =
            st2.len() != state.len() || st2.iter().zip(state.iter()).any(|((n2, t), (n, a))| n2 != n || t.aval() != a);
        if mismatch {
            let want: Vec<String> = state.iter().map(|(n, a)| format!("{n}:{a}")).collect();
            let got: Vec<String> = st2.iter().map(|(n, t)| format!("{n}:{}", t.aval())).collect();
            anyhow::bail!(
                "step program: the returned state differs from the input state\n  in:  {}\n  out: {}",
                want.join(", "),
                got.join(", ")
            );
        }
        let (names, mut outs) = st2.flatten();
        let n = outs.len();
        let extra_out = ex_out.len();
        outs.extend(ex_out);
        let aliases: Vec<(usize, usize)> = (0..n).map(|i| (i, i)).collect();
        let exe = compile_with(client, &g, &outs, &aliases, bool_options)?;
        Ok(StepProgram { exe, names, extra_out })
    }

    /// Run one step: the state is consumed (donated) and the updated state returned.
    pub fn run(
        &self,
        state: crate::tree::Tree<DeviceBuffer>,
        extra: &[&DeviceBuffer],
    ) -> anyhow::Result<(crate::tree::Tree<DeviceBuffer>, Vec<DeviceBuffer>)> {
        let (names, bufs) = state.flatten();
        anyhow::ensure!(names == self.names, "step program: state names differ from those it was compiled for");
        let mut args: Vec<Arg> = bufs.into_iter().map(Arg::Donated).collect();
        args.extend(extra.iter().map(|b| Arg::Borrowed(b)));
        let mut outs = self.exe.execute(args)?;
        let extra_outs = outs.split_off(outs.len() - self.extra_out);
        Ok((crate::tree::Tree::unflatten(self.names.clone(), outs)?, extra_outs))
    }
}

/// Trace, compile and run once a program that builds a tree (an init program): inputs are
/// borrowed, the tree's leaves come back as device buffers under their names.
pub fn run_tree(
    client: &Client,
    inputs: &[&DeviceBuffer],
    f: impl FnOnce(&Graph, Vec<Tensor>) -> crate::tree::Tree<Tensor>,
) -> anyhow::Result<crate::tree::Tree<DeviceBuffer>> {
    let g = Graph::new();
    let ins: Vec<Tensor> = inputs.iter().map(|b| g.input_aval(b.aval())).collect();
    let (names, outs) = f(&g, ins).flatten();
    let exe = compile(client, &g, &outs, &[])?;
    crate::tree::Tree::unflatten(names, exe.execute_borrowed(inputs)?)
}
