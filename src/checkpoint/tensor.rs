//! [`HostTensor`]: one tensor's dtype, shape and little-endian bytes: owned, borrowed (a replay
//! buffer is written without a copy) or a view of a mapped checkpoint, copied only when converted.
//! Conversions to [`Element`]s check the dtype, the length and a deferred view's hash.

use std::borrow::Cow;
use std::fmt;
use std::ops::Range;
use std::sync::Arc;

use anyhow::{bail, ensure, Result};
use graphs::pjrt::Element;
use graphs::DType;
use memmap2::Mmap;

use super::hash_bytes;

#[cfg(target_endian = "big")]
compile_error!("checkpoints store host memory as is, and safetensors data is little-endian");

/// The bytes of a slice of host elements, without a copy.
fn as_bytes<T: Element>(data: &[T]) -> &[u8] {
    // SAFETY: `Element` is sealed to f32/f64/i32/u32/u64/bool: no padding, every byte initialised,
    // u8 needs no alignment; on a little-endian host (compile_error above) these are the file's bytes.
    unsafe { std::slice::from_raw_parts(data.as_ptr().cast::<u8>(), std::mem::size_of_val(data)) }
}

/// A tensor in host memory: dtype, shape and little-endian bytes (owned, borrowed for `'a`, or a
/// view of a loaded file).
#[derive(Clone)]
pub struct HostTensor<'a> {
    /// Element type.
    pub dtype: DType,
    /// Dimensions, outermost first (empty for a scalar).
    pub shape: Vec<usize>,
    pub(super) data: Data<'a>,
    /// Its name in a checkpoint (set by loading and [`super::Checkpoint::insert`]), for errors.
    pub(super) name: Option<Arc<str>>,
}

#[derive(Clone)]
pub(super) enum Data<'a> {
    Host(Cow<'a, [u8]>),
    Mapped(View),
}

/// One tensor's bytes in a mapped file; `unchecked`: the stored hash of a deferred tensor.
#[derive(Clone)]
pub(super) struct View {
    pub file: Arc<MappedFile>,
    pub range: Range<usize>,
    pub unchecked: Option<u64>,
}

pub(super) struct MappedFile {
    pub map: Mmap,
    /// "checkpoint PATH", for errors.
    pub origin: String,
}

impl MappedFile {
    /// Drops `range` from this process's resident set (it stays in the page cache).
    pub fn release(&self, range: Range<usize>) {
        // SAFETY: the map is private and read-only and the file is replaced by rename, never
        // rewritten in place, so after MADV_DONTNEED a read sees the same bytes again (from the
        // file): no borrow of the map can observe a change.
        #[cfg(unix)]
        let _ =
            unsafe { self.map.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, range.start, range.len()) };
    }
}

impl View {
    fn raw(&self) -> &[u8] {
        &self.file.map[self.range.clone()]
    }
}

impl Drop for View {
    fn drop(&mut self) {
        self.file.release(self.range.clone());
    }
}

impl<'a> HostTensor<'a> {
    /// A tensor from raw bytes; errors when their length does not match dtype and shape.
    pub fn new(dtype: DType, shape: Vec<usize>, bytes: impl Into<Cow<'a, [u8]>>) -> Result<Self> {
        let bytes = bytes.into();
        let want = shape.iter().product::<usize>() * dtype.size_bytes();
        if bytes.len() != want {
            bail!("{} bytes given for a {dtype} tensor of shape {shape:?} ({want} bytes)", bytes.len());
        }
        Ok(HostTensor { dtype, shape, data: Data::Host(bytes), name: None })
    }

    /// A tensor viewing `data` (no copy); panics when `data.len()` is not the shape's (a caller's bug).
    pub fn borrowed<T: Element>(shape: Vec<usize>, data: &'a [T]) -> Self {
        assert_eq!(shape.iter().product::<usize>(), data.len(), "shape {shape:?} vs {} elements", data.len());
        HostTensor { dtype: T::DTYPE, shape, data: Data::Host(Cow::Borrowed(as_bytes(data))), name: None }
    }

    /// A tensor owning a copy of `data`. Panics like [`HostTensor::borrowed`].
    pub fn from_slice<T: Element>(shape: Vec<usize>, data: &[T]) -> HostTensor<'static> {
        let HostTensor { dtype, shape, .. } = HostTensor::borrowed(shape, data);
        HostTensor { dtype, shape, data: Data::Host(Cow::Owned(as_bytes(data).to_vec())), name: None }
    }

    /// A rank-0 tensor.
    pub fn scalar<T: Element>(value: T) -> HostTensor<'static> {
        HostTensor::from_slice(vec![], &[value])
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// "checkpoint FILE: tensor `NAME`", as much of it as is known, to begin an error.
    fn what(&self) -> String {
        match (&self.data, &self.name) {
            (Data::Mapped(v), Some(name)) => format!("{}: tensor `{name}`", v.file.origin),
            (_, Some(name)) => format!("tensor `{name}`"),
            (_, None) => "tensor".into(),
        }
    }

    /// The bytes as stored, whether or not a deferred tensor's hash has been checked yet.
    fn raw(&self) -> &[u8] {
        match &self.data {
            Data::Host(b) => b,
            Data::Mapped(v) => v.raw(),
        }
    }

    /// The little-endian bytes, row-major, without a copy; a deferred tensor
    /// ([`Checkpoint::load_deferring`]) is hashed first, at every call.
    pub fn bytes(&self) -> Result<&[u8]> {
        if matches!(&self.data, Data::Mapped(View { unchecked: Some(want), .. }) if hash_bytes(self.raw()) != *want) {
            bail!("{} is corrupt: its data does not match its checksum", self.what());
        }
        Ok(self.raw())
    }

    /// The bytes of `n` elements of `T`, checked: dtype, count, byte length (`shape` is public) and
    /// bools' bytes 0 or 1.
    fn bytes_as<T: Element>(&self, n: usize) -> Result<&[u8]> {
        if self.dtype != T::DTYPE {
            bail!("{} is {}, not {}", self.what(), self.dtype, T::DTYPE);
        }
        if n != self.numel() {
            bail!("{} of shape {:?} has {} elements, destination {n}", self.what(), self.shape, self.numel());
        }
        let bytes = self.bytes()?;
        ensure!(
            bytes.len() == n * std::mem::size_of::<T>(),
            "{} of shape {:?} holds {} bytes",
            self.what(),
            self.shape,
            bytes.len()
        );
        if T::DTYPE == DType::Bool && bytes.iter().any(|&b| b > 1) {
            bail!("{} (bool) holds a byte other than 0 and 1", self.what());
        }
        Ok(bytes)
    }

    /// The elements as `T`; errors when the dtype is not `T`'s.
    pub fn to_vec<T: Element>(&self) -> Result<Vec<T>> {
        let n = self.numel();
        let bytes = self.bytes_as::<T>(n)?;
        let mut out = Vec::<T>::with_capacity(n);
        // SAFETY: `bytes_as` returned n * size_of::<T>() bytes of valid `T`s, the whole capacity.
        unsafe {
            std::ptr::copy_nonoverlapping(bytes.as_ptr(), out.as_mut_ptr().cast::<u8>(), bytes.len());
            out.set_len(n);
        }
        Ok(out)
    }

    /// Copies the elements into `out`; errors on another dtype or element count.
    pub fn copy_to<T: Element>(&self, out: &mut [T]) -> Result<()> {
        let bytes = self.bytes_as::<T>(out.len())?;
        // SAFETY: as in `to_vec`: exactly `size_of_val(out)` bytes of valid `T`s.
        unsafe {
            std::ptr::copy_nonoverlapping(bytes.as_ptr(), out.as_mut_ptr().cast::<u8>(), bytes.len());
        }
        Ok(())
    }

    /// The single element of a scalar (or one-element) tensor.
    pub fn to_scalar<T: Element>(&self) -> Result<T> {
        if self.numel() != 1 {
            bail!("{} has shape {:?}, expected one element", self.what(), self.shape);
        }
        Ok(self.to_vec::<T>()?[0])
    }
}

impl PartialEq for HostTensor<'_> {
    fn eq(&self, other: &Self) -> bool {
        (self.dtype, &self.shape, self.raw()) == (other.dtype, &other.shape, other.raw())
    }
}

impl fmt::Debug for HostTensor<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let place = if matches!(self.data, Data::Host(_)) { "host" } else { "mapped" };
        let name = self.name.as_deref().unwrap_or("");
        write!(f, "HostTensor({name} {} {:?}, {place})", self.dtype, self.shape)
    }
}
