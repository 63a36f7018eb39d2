//! The IR and the tracer: a `Graph` records equations (`Eqn`: a primitive applied to variables,
//! giving one new variable) as user code calls ops on symbolic `Tensor`s. Shape and dtype rules run at record time; the
//! first violation is kept in the graph and returned by `Graph::finish`, so user code can chain
//! operators freely and still get an error (never a panic) that names the op and the shapes.
//!
//! The primitives are data here (`primitive.rs`); their rules are in `prims/`, above this file.
//! Next: `grad.rs` (reverse mode), `lower.rs` (StableHLO).

use crate::aval::{Aval, DType};
use crate::primitive::Prim;
use std::cell::RefCell;
use std::fmt;
use std::rc::Rc;

/// A variable of the graph: an index into its table of abstract values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Var(pub usize);

/// One equation: `out = prim(ins)`. Every primitive has exactly one output.
#[derive(Clone, Debug)]
pub struct Eqn {
    /// The primitive with its static parameters.
    pub prim: Prim,
    /// Input variables.
    pub ins: Vec<Var>,
    /// The output variable.
    pub out: Var,
}

#[derive(Default)]
pub(crate) struct GraphData {
    pub avals: Vec<Aval>,
    pub eqns: Vec<Eqn>,
    pub inputs: Vec<Var>,
    pub error: Option<String>,
}

/// A graph under construction. Cloning shares it (the tensors of one trace all point to it).
#[derive(Clone, Default)]
pub struct Graph {
    pub(crate) data: Rc<RefCell<GraphData>>,
}

/// A symbolic tensor: a variable of a graph plus its abstract value.
#[derive(Clone)]
pub struct Tensor {
    pub(crate) graph: Graph,
    pub(crate) var: Var,
    pub(crate) aval: Aval,
}

impl Graph {
    /// A new, empty graph.
    pub fn new() -> Graph {
        Graph::default()
    }

    /// Declare a new input of the graph (a function parameter).
    pub fn input(&self, dtype: DType, shape: &[usize]) -> Tensor {
        let aval = Aval::new(dtype, shape);
        let var = self.new_var(aval.clone());
        self.data.borrow_mut().inputs.push(var);
        Tensor { graph: self.clone(), var, aval }
    }

    /// Declare an input with the given abstract value.
    pub fn input_aval(&self, aval: &Aval) -> Tensor {
        self.input(aval.dtype, &aval.shape)
    }

    fn new_var(&self, aval: Aval) -> Var {
        let mut d = self.data.borrow_mut();
        d.avals.push(aval);
        Var(d.avals.len() - 1)
    }

    /// The abstract value of a variable.
    pub fn aval(&self, v: Var) -> Aval {
        self.data.borrow().avals[v.0].clone()
    }

    /// The input variables in declaration order.
    pub fn inputs(&self) -> Vec<Var> {
        self.data.borrow().inputs.clone()
    }

    /// A copy of the recorded equations.
    pub fn eqns(&self) -> Vec<Eqn> {
        self.data.borrow().eqns.clone()
    }

    /// Number of equations recorded so far.
    pub fn len(&self) -> usize {
        self.data.borrow().eqns.len()
    }

    /// True when no equation has been recorded.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Record an error (the first one wins: later ones are usually its consequences).
    pub fn fail(&self, msg: String) {
        let mut d = self.data.borrow_mut();
        if d.error.is_none() {
            d.error = Some(msg);
        }
    }

    /// The first error recorded while tracing, if any.
    pub fn error(&self) -> Option<String> {
        self.data.borrow().error.clone()
    }

    /// Ok when tracing recorded no error; otherwise the first error.
    pub fn finish(&self) -> anyhow::Result<()> {
        match self.error() {
            None => Ok(()),
            Some(e) => Err(anyhow::anyhow!("{e}")),
        }
    }

    /// Record `out = prim(ins)` with the output's abstract value as the primitive's shape rule
    /// gave it (`Prim::bind`, which callers use). A rule violation or an input of another graph is
    /// recorded as the graph's error, and the output is then a placeholder.
    pub(crate) fn record(&self, prim: Prim, ins: &[&Tensor], aval: Result<Aval, String>) -> Tensor {
        if ins.iter().any(|t| !Rc::ptr_eq(&t.graph.data, &self.data)) {
            self.fail(format!("{}: an input belongs to another graph (mixing traces)", prim.name()));
            return self.placeholder(ins);
        }
        let aval = match aval {
            Ok(a) => a,
            Err(msg) => {
                let shapes: Vec<String> = ins.iter().map(|t| t.aval.to_string()).collect();
                self.fail(format!("{}: {} (inputs: {})", prim.name(), msg, shapes.join(", ")));
                return self.placeholder(ins);
            }
        };
        let out = Tensor { graph: self.clone(), var: self.new_var(aval.clone()), aval };
        self.data.borrow_mut().eqns.push(Eqn { prim, ins: ins.iter().map(|t| t.var).collect(), out: out.var });
        out
    }

    fn placeholder(&self, ins: &[&Tensor]) -> Tensor {
        let aval = ins.first().map(|t| t.aval.clone()).unwrap_or(Aval::new(DType::F32, &[]));
        Tensor { graph: self.clone(), var: self.new_var(aval.clone()), aval }
    }

    /// Number of variables (inputs and equation outputs) so far.
    pub(crate) fn num_vars(&self) -> usize {
        self.data.borrow().avals.len()
    }
}

impl fmt::Display for Graph {
    /// Jaxpr-like text: `{ lambda %0:f32[2,3] . %1:f32[2,3] = exp %0 ... }`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let d = self.data.borrow();
        let ins: Vec<String> = d.inputs.iter().map(|v| format!("%{}:{}", v.0, d.avals[v.0])).collect();
        writeln!(f, "{{ lambda {} .", ins.join(", "))?;
        for e in &d.eqns {
            let o = e.out;
            let ins: Vec<String> = e.ins.iter().map(|v| format!("%{}", v.0)).collect();
            writeln!(f, "  %{}:{} = {:?} {}", o.0, d.avals[o.0], e.prim, ins.join(" "))?;
        }
        write!(f, "}}")
    }
}

impl Tensor {
    /// The abstract value (dtype and shape).
    pub fn aval(&self) -> &Aval {
        &self.aval
    }
    /// The shape.
    pub fn shape(&self) -> &[usize] {
        &self.aval.shape
    }
    /// The dtype.
    pub fn dtype(&self) -> DType {
        self.aval.dtype
    }
    /// Number of axes.
    pub fn rank(&self) -> usize {
        self.aval.shape.len()
    }
    /// The graph this tensor belongs to.
    pub fn graph(&self) -> &Graph {
        &self.graph
    }
    /// The variable this tensor names.
    pub fn var(&self) -> Var {
        self.var
    }
}

impl fmt::Debug for Tensor {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Tensor(%{}: {})", self.var.0, self.aval)
    }
}
