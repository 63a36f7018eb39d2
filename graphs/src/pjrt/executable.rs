//! Compiled programs: [`Executable`] owns one `PJRT_LoadedExecutable`, checks at compile time
//! that the program returns the outputs it was compiled for, and checks every input's count,
//! dtype, shape and donation before the plugin is called, since the plugins check only byte
//! sizes (doc §7.2). [`Arg`] says whether an input is borrowed or donated; a donated input
//! stays a valid handle that must still be destroyed (doc §7.4). Compiling is `client.rs`.

use std::fmt;
use std::sync::Arc;

use anyhow::{bail, Result};

use super::buffer::{dtype_of, DeviceBuffer};
use super::call::{await_event, call, plugin_slice};
use super::ffi::{self, Args};
use super::shared::SharedClient;
use crate::aval::Aval;

/// One argument of [`Executable::execute`].
pub enum Arg<'a> {
    /// Read-only input; the buffer survives the call.
    Borrowed(&'a DeviceBuffer),
    /// Input consumed by the call: its memory becomes the aliased output. Moving the value in
    /// makes reuse impossible; the dead handle is destroyed after the call.
    Donated(DeviceBuffer),
}

impl Arg<'_> {
    fn buffer(&self) -> &DeviceBuffer {
        match self {
            Arg::Borrowed(b) => b,
            Arg::Donated(b) => b,
        }
    }
}

/// A compiled program on device 0, with the input and output avals it was compiled for.
pub struct Executable {
    inner: Arc<SharedClient>,
    raw: *mut ffi::PJRT_LoadedExecutable,
    inputs: Vec<Aval>,
    outputs: Vec<Aval>,
    donated: Vec<usize>,
    /// `is_donated[i]` iff `i` is in `donated`: a lookup table, since `execute` checks every
    /// input on every call and `contains` would be quadratic (150 inputs in the benchmark).
    is_donated: Vec<bool>,
    /// Every input not in `donated`, sent as `non_donatable_input_indices` so that a borrowed
    /// buffer survives even if the MLIR text aliases it by mistake (that option wins over the
    /// attributes, doc §2).
    non_donated: Vec<i64>,
}

// SAFETY: see `SharedClient`; PjRtLoadedExecutable::Execute may be called concurrently.
unsafe impl Send for Executable {}
unsafe impl Sync for Executable {}

impl fmt::Debug for Executable {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Executable")
            .field("inputs", &self.inputs)
            .field("outputs", &self.outputs)
            .field("donated", &self.donated)
            .finish()
    }
}

impl Drop for Executable {
    fn drop(&mut self) {
        let mut d = ffi::PJRT_LoadedExecutable_Destroy_Args::new();
        d.executable = self.raw;
        if let Err(e) = call!(self.inner.api, LoadedExecutable_Destroy, &mut d) {
            eprintln!("graphs::pjrt: {e:#}");
        }
    }
}

/// Owns the `PJRT_Executable` that `GetExecutable` hands out; the header says the caller
/// destroys it, independently of the loaded executable.
struct ExeGuard<'a>(&'a ffi::PJRT_Api, *mut ffi::PJRT_Executable);

impl Drop for ExeGuard<'_> {
    fn drop(&mut self) {
        let mut d = ffi::PJRT_Executable_Destroy_Args::new();
        d.executable = self.1;
        if let Err(e) = call!(self.0, Executable_Destroy, &mut d) {
            eprintln!("graphs::pjrt: {e:#}");
        }
    }
}

impl Executable {
    /// Takes ownership of a freshly compiled program and checks its outputs. `donated` holds
    /// valid, distinct input indices (`Client::compile_with` checked them).
    pub(super) fn adopt(
        inner: &Arc<SharedClient>,
        raw: *mut ffi::PJRT_LoadedExecutable,
        inputs: &[Aval],
        outputs: &[Aval],
        donated: &[usize],
    ) -> Result<Executable> {
        let is_donated: Vec<bool> = (0..inputs.len()).map(|i| donated.contains(&i)).collect();
        let non_donated = (0..inputs.len()).filter(|&i| !is_donated[i]).map(|i| i as i64).collect();
        let exe = Executable {
            inner: inner.clone(),
            raw,
            inputs: inputs.to_vec(),
            outputs: outputs.to_vec(),
            donated: donated.to_vec(),
            is_donated,
            non_donated,
        };
        exe.check_outputs()?;
        Ok(exe)
    }

    /// The `PJRT_Executable` behind this loaded one, destroyed when the guard goes.
    fn executable(&self) -> Result<ExeGuard<'_>> {
        let mut ge = ffi::PJRT_LoadedExecutable_GetExecutable_Args::new();
        ge.loaded_executable = self.raw;
        call!(self.inner.api, LoadedExecutable_GetExecutable, &mut ge)?;
        Ok(ExeGuard(self.inner.api, ge.executable))
    }

    /// The plugin's serialization of this program, which [`Client`](super::Client)'s compile
    /// cache loads back (`PJRT_Executable_DeserializeAndLoad`) on the same plugin and machine.
    pub(super) fn serialize(&self) -> Result<Vec<u8>> {
        let api = self.inner.api;
        let guard = self.executable()?;
        let mut se = ffi::PJRT_Executable_Serialize_Args::new();
        se.executable = guard.1;
        call!(api, Executable_Serialize, &mut se)?;
        // SAFETY: the bytes live until the deleter runs on their owner, right after the copy.
        let bytes =
            unsafe { std::slice::from_raw_parts(se.serialized_bytes as *const u8, se.serialized_bytes_size) }.to_vec();
        if let Some(delete) = se.serialized_executable_deleter {
            // SAFETY: called once, on the object the plugin handed out with it.
            unsafe { delete(se.serialized_executable) };
        }
        Ok(bytes)
    }

    /// Checks `outputs` against what the compiled program returns.
    fn check_outputs(&self) -> Result<()> {
        let api = self.inner.api;
        let guard = self.executable()?;
        let mut no = ffi::PJRT_Executable_NumOutputs_Args::new();
        no.executable = guard.1;
        call!(api, Executable_NumOutputs, &mut no)?;
        if no.num_outputs != self.outputs.len() {
            bail!("the program returns {} results, but `outputs` lists {}", no.num_outputs, self.outputs.len());
        }
        // OutputElementTypes / OutputDimensions are newer than 0.54; `call!` refuses them on a
        // plugin whose table is too short, and then only the count is checked.
        let mut et = ffi::PJRT_Executable_OutputElementTypes_Args::new();
        et.executable = guard.1;
        if call!(api, Executable_OutputElementTypes, &mut et).is_ok() && et.num_output_types == no.num_outputs {
            // SAFETY: `num_output_types` entries owned by the executable, alive while `guard` is.
            let types = unsafe { plugin_slice(et.output_types, et.num_output_types) };
            for (i, (&t, want)) in types.iter().zip(&self.outputs).enumerate() {
                if dtype_of(t) != Some(want.dtype) {
                    bail!("output {i}: `outputs` says {want}, but the program returns PJRT element type {t}");
                }
            }
        }
        let mut od = ffi::PJRT_Executable_OutputDimensions_Args::new();
        od.executable = guard.1;
        if call!(api, Executable_OutputDimensions, &mut od).is_ok() && od.num_outputs == no.num_outputs {
            // SAFETY: `dim_sizes` has num_outputs entries and `dims` their sum, owned by the executable.
            let sizes = unsafe { plugin_slice(od.dim_sizes, od.num_outputs) };
            let total: usize = sizes.iter().sum();
            let dims = unsafe { plugin_slice(od.dims, total) };
            let mut at = 0;
            for (i, (&n, want)) in sizes.iter().zip(&self.outputs).enumerate() {
                let got: Vec<usize> = dims[at..at + n].iter().map(|&d| d as usize).collect();
                at += n;
                if got != want.shape {
                    bail!("output {i}: `outputs` says {want}, but the program returns shape {got:?}");
                }
            }
        }
        Ok(())
    }

    /// Runs the program. Every input donated at compile time must get [`Arg::Donated`], every
    /// other one [`Arg::Borrowed`]; count, dtype and shape of every input are checked against
    /// the avals it was compiled for before the plugin is called (it checks only byte sizes).
    pub fn execute(&self, args: Vec<Arg<'_>>) -> Result<Vec<DeviceBuffer>> {
        if args.len() != self.inputs.len() {
            bail!("executable takes {} inputs, but {} were given", self.inputs.len(), args.len());
        }
        for (i, (arg, want)) in args.iter().zip(&self.inputs).enumerate() {
            let donated = self.is_donated[i];
            match arg {
                Arg::Borrowed(_) if donated => {
                    bail!("input {i} is donated (tf.aliasing_output) and must be passed as Arg::Donated, not Arg::Borrowed")
                }
                Arg::Donated(_) if !donated => {
                    bail!("input {i} is not a donated input and must be passed as Arg::Borrowed, not Arg::Donated")
                }
                _ => {}
            }
            let b = arg.buffer();
            if !Arc::ptr_eq(&b.inner, &self.inner) {
                bail!("input {i} belongs to a different client ({})", b.inner.path.display());
            }
            if b.aval != *want {
                bail!("input {i}: expected {want}, got {}", b.aval);
            }
        }
        let raws: Vec<*mut ffi::PJRT_Buffer> = args.iter().map(|a| a.buffer().raw).collect();
        let r = self.run(&raws);
        // Donated inputs are dropped (destroyed) here, after the call, whether or not it worked.
        drop(args);
        r
    }

    /// [`Executable::execute`] for a program without donated inputs.
    pub fn execute_borrowed(&self, args: &[&DeviceBuffer]) -> Result<Vec<DeviceBuffer>> {
        if !self.donated.is_empty() {
            bail!("execute_borrowed: inputs {:?} are donated; use execute with Arg::Donated", self.donated);
        }
        self.execute(args.iter().map(|&b| Arg::Borrowed(b)).collect())
    }

    fn run(&self, raws: &[*mut ffi::PJRT_Buffer]) -> Result<Vec<DeviceBuffer>> {
        let api = self.inner.api;
        let mut opts = ffi::PJRT_ExecuteOptions::new();
        opts.non_donatable_input_indices = self.non_donated.as_ptr();
        opts.num_non_donatable_input_indices = self.non_donated.len();
        // One device: argument_lists[1][n], output_lists[1][m], device_complete_events[1],
        // all caller-allocated (doc §6).
        let arg_list: [*const *mut ffi::PJRT_Buffer; 1] = [raws.as_ptr()];
        let mut outs: Vec<*mut ffi::PJRT_Buffer> = vec![std::ptr::null_mut(); self.outputs.len()];
        let out_list: [*mut *mut ffi::PJRT_Buffer; 1] = [outs.as_mut_ptr()];
        let mut events: [*mut ffi::PJRT_Event; 1] = [std::ptr::null_mut()];
        let mut ex = ffi::PJRT_LoadedExecutable_Execute_Args::new();
        ex.executable = self.raw;
        ex.options = &mut opts;
        ex.argument_lists = arg_list.as_ptr();
        ex.num_devices = 1;
        ex.num_args = raws.len();
        ex.output_lists = out_list.as_ptr();
        ex.device_complete_events = events.as_mut_ptr();
        let r = call!(api, LoadedExecutable_Execute, &mut ex);
        // Own whatever outputs the plugin produced before looking at the result, so that none
        // leaks on an error path.
        let bufs: Vec<DeviceBuffer> = outs
            .iter()
            .zip(&self.outputs)
            .filter(|(p, _)| !p.is_null())
            .map(|(&p, a)| DeviceBuffer::wrap(&self.inner, p, a.clone()))
            .collect();
        // The completion event is awaited (and destroyed) even after an error, so that it is
        // destroyed exactly once whatever happened.
        let done = await_event(api, events[0]);
        r?;
        done?;
        if bufs.len() != self.outputs.len() {
            bail!("execute returned {} of {} outputs", bufs.len(), self.outputs.len());
        }
        Ok(bufs)
    }
}
