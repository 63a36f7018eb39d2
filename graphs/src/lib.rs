//! `graphs`: a JAX-style functional array library that compiles to XLA through PJRT.
#![deny(missing_docs)]

pub mod aval;
pub mod pjrt;

pub use aval::{Aval, DType};
