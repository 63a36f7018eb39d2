//! PJRT layer: load a PJRT C-API plugin with `dlopen`, create a client on device 0, compile
//! StableHLO text, move buffers between host and device, and execute with buffer donation.
//!
//! What lives here: the safe owners of every plugin object, one module each ([`Client`] in
//! `client.rs`, [`DeviceBuffer`] in `buffer.rs`, [`Executable`] in `executable.rs`), plugin
//! loading (`plugin.rs`), the error conversion (`call.rs`), and the input checks that the plugin
//! does not do. What does not: the raw C declarations (`ffi.rs`, read it next), benchmarks (the
//! `moderate bench` command's `src/bench/`). Lowering to StableHLO text is the tracer's job.
//!
//! Facts these files rely on come from `shared/docs/pjrt-stablehlo.md` (the "doc") and the 0.81
//! `pjrt_c_api.h` (the "header"):
//! * every `PJRT_Error*` must be read and then destroyed exactly once (header, `PJRT_Error_Destroy`);
//! * an empty CompileOptions blob aborts the process, so the 6-byte blob is always sent (doc §6);
//! * both plugins check only byte sizes at execute, so dtype and shape are checked here (doc §7.2);
//! * a donated input stays a valid handle that must still be destroyed (doc §7.4);
//! * unknown `XLA_FLAGS` abort the process, so this layer never sets or forwards them (doc §7.1),
//!   and refuses an `XLA_FLAGS` in the environment that names a flag the plugin lacks
//!   (`xla_flags.rs`) before loading the plugin;
//! * the CPU plugins size their thread pool from `PJRT_NPROC`, so the count is checked and
//!   readable here (`threads.rs`).

mod buffer;
mod cache;
mod call;
mod client;
mod custom_call;
mod executable;
mod ffi;
mod plugin;
mod shared;
pub mod threads;
mod xla_flags;

pub use buffer::{DeviceBuffer, Element};
pub use cache::CACHE_ENV;
pub use client::{Client, OptionValue};
pub use executable::{Arg, Executable};
