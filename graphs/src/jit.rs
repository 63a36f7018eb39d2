//! Compile and run: trace a function once per input signature, lower it, compile it with the
//! PJRT client, and cache the executable by signature. Compiles are counted process-wide so the
//! training loop can log (and tests can assert) that nothing compiles after start-up.

use crate::aval::Aval;
use crate::graph::{Graph, Tensor};
use crate::lower::lower_module;
use crate::pjrt::{Arg, Client, DeviceBuffer, Executable};
use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

static COMPILES: AtomicUsize = AtomicUsize::new(0);

/// Number of XLA compilations this process has done through `compile`.
pub fn compile_count() -> usize {
    COMPILES.load(Ordering::Relaxed)
}

/// Lower `outputs` of `graph` and compile them. `aliases` pairs (input, output) for donation.
pub fn compile(client: &Client, graph: &Graph, outputs: &[Tensor], aliases: &[(usize, usize)]) -> anyhow::Result<Executable> {
    let mlir = lower_module(graph, outputs, aliases)?;
    let inputs: Vec<Aval> = graph.inputs().iter().map(|v| graph.aval(*v)).collect();
    let outs: Vec<Aval> = outputs.iter().map(|t| t.aval().clone()).collect();
    let donated: Vec<usize> = aliases.iter().map(|(i, _)| *i).collect();
    let exe = client.compile(&mlir, &inputs, &outs, &donated)?;
    COMPILES.fetch_add(1, Ordering::Relaxed);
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
    pub fn new(name: &str, aliases: Vec<(usize, usize)>, f: impl Fn(&Graph, &[Tensor]) -> Vec<Tensor> + 'static) -> Jit {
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
        let exe = compile(client, &g, &outs, &self.aliases).map_err(|e| e.context(format!("compiling `{}`", self.name)))?;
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

    /// Number of signatures compiled so far.
    pub fn cached(&self) -> usize {
        self.cache.len()
    }
}
