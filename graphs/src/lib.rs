//! `graphs`: a JAX-style functional array library that compiles to XLA through PJRT.
//!
//! The pipeline is a chain of verbs, one module each:
//! trace (`graph`, `ops`) -> differentiate (`grad`) -> lower (`lower`) -> compile and run
//! (`jit`, `pjrt`). Parameters and states are typed pytrees (`pytree`: leaves in field order),
//! named only for files (`tree`); networks and composites are in `nn`, Adam and Polyak averaging
//! in `optim`, the functional PRNG in `random`.
//!
//! Glossary (JAX's vocabulary): an *aval* is a tensor's dtype and shape; an *eqn* is one
//! primitive applied to variables; a *var* names a value of the graph; the *primal* is a value
//! of the forward pass and its *cotangent* (`ct`) the gradient of the loss with respect to it;
//! to *lower* is to translate the graph into StableHLO text; a *pytree* is a structure of leaves
//! that a program takes and returns flat, in a fixed order.
#![deny(missing_docs)]

pub mod aval;
pub mod cpu;
pub mod deps;
pub mod emit;
pub mod fold;
pub mod grad;
pub mod graph;
pub mod jit;
pub mod lower;
pub mod nn;
pub mod onednn;
pub mod ops;
pub mod optim;
pub mod pjrt;
pub mod primitive;
pub mod prims;
pub mod pytree;
pub mod random;
mod scoped;
pub mod tree;

pub use aval::{Aval, DType};
pub use grad::{grad, value_and_grad};
pub use graph::{Graph, Tensor};
pub use pytree::Pytree;
pub use tree::Tree;
