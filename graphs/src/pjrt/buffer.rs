//! Device buffers: [`DeviceBuffer`] owns one `PJRT_Buffer` and destroys it exactly once; the
//! sealed [`Element`] trait names the host types a buffer copies to and from; and the mapping
//! between [`DType`] and PJRT's buffer types. Uploads start at the client (`client.rs`).

use std::ffi::c_void;
use std::fmt;
use std::sync::atomic::Ordering;
use std::sync::Arc;

use anyhow::{bail, Result};

use super::call::{await_event, call};
use super::ffi::{self, Args};
use super::shared::SharedClient;
use crate::aval::{Aval, DType};

pub(super) fn buffer_type(dtype: DType) -> ffi::PJRT_Buffer_Type {
    match dtype {
        DType::F32 => ffi::BUFFER_TYPE_F32,
        DType::F64 => ffi::BUFFER_TYPE_F64,
        DType::I32 => ffi::BUFFER_TYPE_S32,
        DType::U32 => ffi::BUFFER_TYPE_U32,
        DType::U64 => ffi::BUFFER_TYPE_U64,
        DType::Bool => ffi::BUFFER_TYPE_PRED,
        DType::BF16 => ffi::BUFFER_TYPE_BF16,
    }
}

pub(super) fn dtype_of(t: ffi::PJRT_Buffer_Type) -> Option<DType> {
    Some(match t {
        ffi::BUFFER_TYPE_F32 => DType::F32,
        ffi::BUFFER_TYPE_F64 => DType::F64,
        ffi::BUFFER_TYPE_S32 => DType::I32,
        ffi::BUFFER_TYPE_U32 => DType::U32,
        ffi::BUFFER_TYPE_U64 => DType::U64,
        ffi::BUFFER_TYPE_PRED => DType::Bool,
        ffi::BUFFER_TYPE_BF16 => DType::BF16,
        _ => return None,
    })
}

mod sealed {
    /// Keeps [`super::Element`] closed: `to_host` copies raw bytes into `Vec<T>`, which is sound
    /// only for the six types below.
    pub trait Sealed {}
}

/// A host element type that maps one-to-one onto a [`DType`]: f32, f64, i32, u32, u64, bool.
pub trait Element: Copy + Send + 'static + sealed::Sealed {
    /// The dtype of a buffer of this element type.
    const DTYPE: DType;
}

macro_rules! element {
    ($($t:ty => $d:ident),*) => {$(
        impl sealed::Sealed for $t {}
        impl Element for $t { const DTYPE: DType = DType::$d; }
    )*};
}
element!(f32 => F32, f64 => F64, i32 => I32, u32 => U32, u64 => U64, bool => Bool);

/// One device buffer, owning one `PJRT_Buffer`, destroyed exactly once on drop. Keeps its client
/// (and so the plugin) alive.
pub struct DeviceBuffer {
    pub(super) inner: Arc<SharedClient>,
    pub(super) raw: *mut ffi::PJRT_Buffer,
    pub(super) aval: Aval,
}

// SAFETY: see `SharedClient`; a PJRT_Buffer may be read from several threads, and it is only
// destroyed through `&mut self` (Drop).
unsafe impl Send for DeviceBuffer {}
unsafe impl Sync for DeviceBuffer {}

impl fmt::Debug for DeviceBuffer {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "DeviceBuffer({})", self.aval)
    }
}

impl Drop for DeviceBuffer {
    fn drop(&mut self) {
        // Donated buffers come here too: the plugin marks them deleted but the handle must still
        // be destroyed (doc §2, §7.4).
        let mut d = ffi::PJRT_Buffer_Destroy_Args::new();
        d.buffer = self.raw;
        if let Err(e) = call!(self.inner.api, Buffer_Destroy, &mut d) {
            eprintln!("graphs::pjrt: {e:#}");
        }
        self.inner.live.fetch_sub(1, Ordering::Relaxed);
    }
}

impl DeviceBuffer {
    pub(super) fn wrap(inner: &Arc<SharedClient>, raw: *mut ffi::PJRT_Buffer, aval: Aval) -> DeviceBuffer {
        inner.live.fetch_add(1, Ordering::Relaxed);
        DeviceBuffer { inner: inner.clone(), raw, aval }
    }

    /// Dtype and shape of the buffer.
    pub fn aval(&self) -> &Aval {
        &self.aval
    }

    /// Copies the buffer to the host as `Vec<T>`; an error if `T` is not the buffer's dtype.
    pub fn to_host<T: Element>(&self) -> Result<Vec<T>> {
        if T::DTYPE != self.aval.dtype {
            bail!("to_host::<{}> called on a {} buffer", T::DTYPE, self.aval);
        }
        let n = self.aval.numel();
        let mut out: Vec<T> = Vec::with_capacity(n);
        // SAFETY: `out` has room for n elements = size_bytes bytes; `read_into` fills exactly that.
        unsafe {
            let dst = std::slice::from_raw_parts_mut(out.as_mut_ptr() as *mut u8, self.aval.size_bytes());
            self.read_into(dst)?;
            if T::DTYPE == DType::Bool {
                // PRED is one byte; anything but 0/1 would be an invalid Rust bool.
                for b in dst.iter_mut() {
                    *b = (*b != 0) as u8;
                }
            }
            out.set_len(n);
        }
        Ok(out)
    }

    /// Copies the buffer to the host as raw little-endian bytes (`aval().size_bytes()` of them).
    pub fn to_host_bytes(&self) -> Result<Vec<u8>> {
        let mut out = vec![0u8; self.aval.size_bytes()];
        self.read_into(&mut out)?;
        Ok(out)
    }

    /// Device-to-host copy into `dst`, which must be exactly the buffer's size.
    fn read_into(&self, dst: &mut [u8]) -> Result<()> {
        let api = self.inner.api;
        // First call with dst = NULL asks for the size the plugin will write (header).
        let mut q = ffi::PJRT_Buffer_ToHostBuffer_Args::new();
        q.src = self.raw;
        call!(api, Buffer_ToHostBuffer, &mut q)?;
        await_event(api, q.event)?;
        if q.dst_size != dst.len() {
            bail!("device buffer holds {} bytes, but {} needs {}", q.dst_size, self.aval, dst.len());
        }
        let mut t = ffi::PJRT_Buffer_ToHostBuffer_Args::new();
        t.src = self.raw;
        t.dst = dst.as_mut_ptr() as *mut c_void;
        t.dst_size = dst.len();
        call!(api, Buffer_ToHostBuffer, &mut t)?;
        // The copy is asynchronous; `dst` is only valid once the event fires.
        await_event(api, t.event)
    }
}
