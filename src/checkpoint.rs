//! Checkpoint files: named host tensors plus string metadata, stored as safetensors.
//!
//! A [`Checkpoint`] maps dotted tree paths (`actor.l0.w`, `opt.critic.m.q1.l2.b`,
//! `replay.0.obs`, ...) to [`HostTensor`]s and carries provenance in the safetensors
//! `__metadata__` map: [`meta::ALGO`], [`meta::ENV`], [`meta::CONFIG`] (the full config as JSON),
//! [`meta::STEP`], [`meta::CRATE_VERSION`], [`meta::FORMAT_VERSION`] and [`meta::CHECKSUM`].
//!
//! Writing ([`Checkpoint::save_atomic`]) goes to a temporary file in the target's directory,
//! is fsynced and then renamed over the target, so a crash or error never leaves a half-written
//! checkpoint, and the previous one survives until the new one is complete. We emit the
//! safetensors bytes ourselves (a 20-line writer, checked against the `safetensors` crate's
//! reader in the tests) because the crate's serialiser stores `__metadata__` from a `HashMap`:
//! its header order, and so the file's bytes, would change from run to run. Ours are a pure
//! function of the content, so "resume equals uninterrupted" can compare checkpoint files
//! byte for byte. Tensor data is written from borrowed slices (a replay buffer of several GB is
//! not copied) and laid out as the crate does: by dtype size, descending, then name, so every
//! tensor starts aligned to its element size.
//!
//! Reading ([`Checkpoint::load`]) memory-maps the file and validates it with
//! `safetensors::SafeTensors::deserialize` (header JSON, offsets, sizes), then verifies the
//! checksum: a 64-bit hash over every name, dtype, shape, data byte and metadata entry, so a
//! flipped bit anywhere (not only in the header) is refused. Every refusal names the file and
//! the problem.
//!
//! Not here: which tensors a state has (the agents' parameter trees), the replay layout
//! (`replay.rs`), the run directory (`metrics.rs`). Next to read: `replay.rs`.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::fmt;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use safetensors::tensor::SafeTensorError;
use safetensors::{Dtype, SafeTensors};

use crate::config::{Algo, TrainConfig};

/// Version of our checkpoint layout (tensor naming and metadata keys); bump on any change
/// that an older reader would misinterpret.
pub const FORMAT_VERSION: &str = "1";

/// The metadata keys this crate writes.
pub mod meta {
    /// Algorithm name as `Algo`'s Display writes it (`mpg-sd`).
    pub const ALGO: &str = "algo";
    /// Environment id (`Hopper-v4`).
    pub const ENV: &str = "env";
    /// The effective `TrainConfig` as one-line JSON.
    pub const CONFIG: &str = "config";
    /// Env steps per seed completed when the checkpoint was taken (decimal).
    pub const STEP: &str = "step";
    /// `CARGO_PKG_VERSION` of the writer.
    pub const CRATE_VERSION: &str = "crate_version";
    /// `FORMAT_VERSION` of the writer.
    pub const FORMAT_VERSION: &str = "format_version";
    /// Hex of the content hash, filled in by `save_atomic`; required when `format_version` is.
    pub const CHECKSUM: &str = "checksum";
}

// ---------------------------------------------------------------------------------------------
// Dtypes and tensors
// ---------------------------------------------------------------------------------------------

/// Element type of a stored tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum DType {
    /// 32-bit float (parameters, replay data).
    F32,
    /// 64-bit float.
    F64,
    /// 32-bit signed integer.
    I32,
    /// 32-bit unsigned integer (PRNG keys).
    U32,
    /// 64-bit unsigned integer (counters, host RNG states).
    U64,
    /// Byte.
    U8,
    /// Boolean, one byte per element (0 or 1).
    Bool,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::F64 | DType::U64 => 8,
            DType::F32 | DType::I32 | DType::U32 => 4,
            DType::U8 | DType::Bool => 1,
        }
    }

    /// The safetensors header spelling (`F32`, `U64`, `BOOL`).
    pub fn safetensors_name(self) -> &'static str {
        match self {
            DType::F32 => "F32",
            DType::F64 => "F64",
            DType::I32 => "I32",
            DType::U32 => "U32",
            DType::U64 => "U64",
            DType::U8 => "U8",
            DType::Bool => "BOOL",
        }
    }

    fn from_safetensors(d: Dtype) -> Option<DType> {
        Some(match d {
            Dtype::F32 => DType::F32,
            Dtype::F64 => DType::F64,
            Dtype::I32 => DType::I32,
            Dtype::U32 => DType::U32,
            Dtype::U64 => DType::U64,
            Dtype::U8 => DType::U8,
            Dtype::BOOL => DType::Bool,
            _ => return None,
        })
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            DType::F32 => "f32",
            DType::F64 => "f64",
            DType::I32 => "i32",
            DType::U32 => "u32",
            DType::U64 => "u64",
            DType::U8 => "u8",
            DType::Bool => "bool",
        })
    }
}

impl From<graphs::DType> for DType {
    fn from(d: graphs::DType) -> DType {
        match d {
            graphs::DType::F32 => DType::F32,
            graphs::DType::F64 => DType::F64,
            graphs::DType::I32 => DType::I32,
            graphs::DType::U32 => DType::U32,
            graphs::DType::U64 => DType::U64,
            graphs::DType::Bool => DType::Bool,
        }
    }
}

/// A Rust element type that a [`HostTensor`] can hold.
pub trait Element: Copy + Default + 'static {
    /// The matching dtype.
    const DTYPE: DType;
    /// Reads one element from its little-endian bytes (`DTYPE.size()` of them).
    fn from_le(bytes: &[u8]) -> Self;
    /// Appends the little-endian bytes of `self`.
    fn push_le(self, out: &mut Vec<u8>);
}

macro_rules! element {
    ($($t:ty => $d:ident),*) => {$(
        impl Element for $t {
            const DTYPE: DType = DType::$d;
            fn from_le(bytes: &[u8]) -> Self {
                <$t>::from_le_bytes(bytes.try_into().expect("element width"))
            }
            fn push_le(self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_le_bytes());
            }
        }
    )*};
}
element!(f32 => F32, f64 => F64, i32 => I32, u32 => U32, u64 => U64, u8 => U8);

/// The bytes of a slice of plain numbers, without copying on little-endian hosts.
fn as_le_bytes<T: Element>(data: &[T]) -> Cow<'_, [u8]> {
    if cfg!(target_endian = "little") {
        // SAFETY: T is one of f32/f64/i32/u32/u64/u8 (the `Element` impls above): no padding,
        // every byte initialised, and u8 has alignment 1; on a little-endian host the in-memory
        // bytes are exactly the safetensors (little-endian) encoding.
        Cow::Borrowed(unsafe {
            std::slice::from_raw_parts(data.as_ptr().cast::<u8>(), std::mem::size_of_val(data))
        })
    } else {
        let mut out = Vec::with_capacity(std::mem::size_of_val(data));
        data.iter().for_each(|x| x.push_le(&mut out));
        Cow::Owned(out)
    }
}

/// A tensor in host memory: dtype, shape (outermost first, empty for a scalar) and
/// little-endian bytes, owned or borrowed (`'a`) so large buffers are written without a copy.
#[derive(Clone, Debug, PartialEq)]
pub struct HostTensor<'a> {
    /// Element type.
    pub dtype: DType,
    /// Dimensions, outermost first.
    pub shape: Vec<usize>,
    /// `shape.product() * dtype.size()` little-endian bytes, row-major.
    pub bytes: Cow<'a, [u8]>,
}

impl<'a> HostTensor<'a> {
    /// A tensor from raw bytes; errors when their length does not match dtype and shape.
    pub fn new(dtype: DType, shape: Vec<usize>, bytes: impl Into<Cow<'a, [u8]>>) -> Result<Self> {
        let bytes = bytes.into();
        let want = shape.iter().product::<usize>() * dtype.size();
        if bytes.len() != want {
            bail!(
                "{} bytes given for a {dtype} tensor of shape {shape:?} ({want} bytes)",
                bytes.len()
            );
        }
        Ok(HostTensor {
            dtype,
            shape,
            bytes,
        })
    }

    /// A tensor viewing `data` (no copy on little-endian hosts). Panics when `data.len()` is
    /// not the shape's element count: that is a bug in the caller.
    pub fn borrowed<T: Element>(shape: Vec<usize>, data: &'a [T]) -> Self {
        assert_eq!(
            shape.iter().product::<usize>(),
            data.len(),
            "shape {shape:?} vs {} elements",
            data.len()
        );
        HostTensor {
            dtype: T::DTYPE,
            shape,
            bytes: as_le_bytes(data),
        }
    }

    /// A tensor owning a copy of `data`. Panics like [`HostTensor::borrowed`].
    pub fn from_slice<T: Element>(shape: Vec<usize>, data: &[T]) -> HostTensor<'static> {
        HostTensor::borrowed(shape, data).into_owned()
    }

    /// A rank-0 tensor.
    pub fn scalar<T: Element>(value: T) -> HostTensor<'static> {
        HostTensor::from_slice(vec![], &[value])
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// Detaches from any borrowed buffer.
    pub fn into_owned(self) -> HostTensor<'static> {
        HostTensor {
            dtype: self.dtype,
            shape: self.shape,
            bytes: Cow::Owned(self.bytes.into_owned()),
        }
    }

    /// The elements as `T`; errors when the dtype is not `T`'s.
    pub fn to_vec<T: Element>(&self) -> Result<Vec<T>> {
        let mut out = vec![T::default(); self.numel()];
        self.copy_to(&mut out)?;
        Ok(out)
    }

    /// Copies the elements into `out`; errors on another dtype or element count.
    pub fn copy_to<T: Element>(&self, out: &mut [T]) -> Result<()> {
        if self.dtype != T::DTYPE {
            bail!("tensor is {}, not {}", self.dtype, T::DTYPE);
        }
        if out.len() != self.numel() {
            bail!(
                "tensor of shape {:?} has {} elements, destination {}",
                self.shape,
                self.numel(),
                out.len()
            );
        }
        let w = self.dtype.size();
        for (x, b) in out.iter_mut().zip(self.bytes.chunks_exact(w)) {
            *x = T::from_le(b);
        }
        Ok(())
    }

    /// The single element of a scalar (or one-element) tensor.
    pub fn to_scalar<T: Element>(&self) -> Result<T> {
        if self.numel() != 1 {
            bail!("expected one element, tensor has shape {:?}", self.shape);
        }
        Ok(self.to_vec::<T>()?[0])
    }
}

// ---------------------------------------------------------------------------------------------
// Checksum
// ---------------------------------------------------------------------------------------------

fn mix64(mut z: u64) -> u64 {
    // splitmix64's finaliser: a bijection with full avalanche.
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A 64-bit content hash, fast enough for multi-GB replay buffers (four independent lanes of
/// xor-multiply-rotate over 32-byte chunks). Each step is a bijection of its lane, so a change
/// confined to one chunk always changes the hash; this guards against corruption, not attack.
fn hash_bytes(data: &[u8]) -> u64 {
    const K: [u64; 4] = [
        0x9E37_79B9_7F4A_7C15,
        0xC2B2_AE3D_27D4_EB4F,
        0x1656_67B1_9E37_79F9,
        0xD6E8_FEB8_6659_FD93,
    ];
    let mut lanes = K;
    let chunks = data.chunks_exact(32);
    let tail = chunks.remainder();
    for c in chunks {
        for (i, lane) in lanes.iter_mut().enumerate() {
            let w = u64::from_le_bytes(c[8 * i..8 * i + 8].try_into().unwrap());
            *lane = (*lane ^ w).wrapping_mul(K[i] | 1).rotate_left(31);
        }
    }
    let mut h = mix64(data.len() as u64);
    for lane in lanes {
        h = mix64(h ^ lane);
    }
    for c in tail.chunks(8) {
        let mut w = [0u8; 8];
        w[..c.len()].copy_from_slice(c);
        h = mix64(h ^ u64::from_le_bytes(w));
    }
    h
}

fn content_hash<'a>(
    tensors: &BTreeMap<String, HostTensor<'a>>,
    metadata: &BTreeMap<String, String>,
) -> String {
    let mut h = mix64(0x6d6f_6465_7261_7465); // "moderate"
    let mut feed = |bytes: &[u8]| h = mix64(h ^ hash_bytes(bytes));
    for (name, t) in tensors {
        feed(name.as_bytes());
        feed(t.dtype.safetensors_name().as_bytes());
        let dims: Vec<u8> = t
            .shape
            .iter()
            .flat_map(|d| (*d as u64).to_le_bytes())
            .collect();
        feed(&dims);
        feed(&t.bytes);
    }
    for (k, v) in metadata
        .iter()
        .filter(|(k, _)| k.as_str() != meta::CHECKSUM)
    {
        feed(k.as_bytes());
        feed(v.as_bytes());
    }
    format!("{h:016x}")
}

// ---------------------------------------------------------------------------------------------
// Checkpoint
// ---------------------------------------------------------------------------------------------

/// Named tensors plus string metadata: one safetensors file.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Checkpoint<'a> {
    /// Tensors by dotted path.
    pub tensors: BTreeMap<String, HostTensor<'a>>,
    /// The `__metadata__` map (see [`meta`]).
    pub metadata: BTreeMap<String, String>,
    /// The file this checkpoint was loaded from, for error messages; `None` when built in memory.
    pub source: Option<PathBuf>,
}

#[cfg(test)]
thread_local! {
    /// Test hook: make `save_atomic` fail after writing the temporary file, before the rename.
    static FAIL_BEFORE_RENAME: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

impl<'a> Checkpoint<'a> {
    /// An empty checkpoint with the provenance metadata: algo, env, config JSON, step, crate
    /// and format version.
    pub fn new(config: &TrainConfig, step: u64) -> Self {
        let mut metadata = BTreeMap::new();
        metadata.insert(meta::ALGO.into(), config.algo.to_string());
        metadata.insert(meta::ENV.into(), config.env.clone());
        metadata.insert(meta::CONFIG.into(), config.to_json());
        metadata.insert(meta::STEP.into(), step.to_string());
        metadata.insert(meta::CRATE_VERSION.into(), env!("CARGO_PKG_VERSION").into());
        metadata.insert(meta::FORMAT_VERSION.into(), FORMAT_VERSION.into());
        Checkpoint {
            tensors: BTreeMap::new(),
            metadata,
            source: None,
        }
    }

    fn origin(&self) -> String {
        match &self.source {
            Some(p) => format!("checkpoint {}", p.display()),
            None => "checkpoint".into(),
        }
    }

    /// Adds (or replaces) a tensor.
    pub fn insert(&mut self, name: impl Into<String>, tensor: HostTensor<'a>) {
        self.tensors.insert(name.into(), tensor);
    }

    /// The tensor `name`; the error names it and the file.
    pub fn get(&self, name: &str) -> Result<&HostTensor<'a>> {
        self.tensors
            .get(name)
            .ok_or_else(|| anyhow!("{} has no tensor `{name}`", self.origin()))
    }

    /// Removes and returns the tensor `name` (so a loader can free each buffer after use).
    pub fn take(&mut self, name: &str) -> Result<HostTensor<'a>> {
        let origin = self.origin();
        self.tensors
            .remove(name)
            .ok_or_else(|| anyhow!("{origin} has no tensor `{name}`"))
    }

    /// A metadata value; the error names the key and the file.
    pub fn meta(&self, key: &str) -> Result<&str> {
        self.metadata
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| anyhow!("{} has no metadata `{key}`", self.origin()))
    }

    /// The algorithm recorded in the metadata.
    pub fn algo(&self) -> Result<Algo> {
        self.meta(meta::ALGO)?
            .parse()
            .with_context(|| self.origin())
    }

    /// The env steps per seed recorded in the metadata.
    pub fn step(&self) -> Result<u64> {
        let s = self.meta(meta::STEP)?;
        s.parse()
            .map_err(|_| anyhow!("{}: metadata step = `{s}` is not a number", self.origin()))
    }

    /// The training config recorded in the metadata.
    pub fn config(&self) -> Result<TrainConfig> {
        TrainConfig::from_json(self.meta(meta::CONFIG)?).with_context(|| self.origin())
    }

    /// Serialises to safetensors bytes in memory, checksum included (small files, tests).
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        self.write_to(&mut out)?;
        Ok(out)
    }

    /// Streams the safetensors encoding: u64 LE header length, the JSON header padded with
    /// spaces to a multiple of 8, then the tensors' data in (dtype size desc, name) order.
    fn write_to(&self, w: &mut impl Write) -> Result<()> {
        let mut metadata = self.metadata.clone();
        if metadata.contains_key(meta::FORMAT_VERSION) {
            metadata.insert(
                meta::CHECKSUM.into(),
                content_hash(&self.tensors, &metadata),
            );
        }
        let mut order: Vec<(&String, &HostTensor)> = self.tensors.iter().collect();
        order.sort_by(|(na, a), (nb, b)| b.dtype.size().cmp(&a.dtype.size()).then(na.cmp(nb)));

        let mut header = serde_json::Map::new();
        if !metadata.is_empty() {
            header.insert("__metadata__".into(), serde_json::to_value(&metadata)?);
        }
        let mut offset = 0usize;
        for (name, t) in &order {
            let want = t.numel() * t.dtype.size();
            if t.bytes.len() != want {
                bail!(
                    "tensor `{name}`: {} bytes for {} {:?} ({want} expected)",
                    t.bytes.len(),
                    t.dtype,
                    t.shape
                );
            }
            header.insert(
                (*name).clone(),
                serde_json::json!({
                    "dtype": t.dtype.safetensors_name(),
                    "shape": t.shape,
                    "data_offsets": [offset, offset + want],
                }),
            );
            offset += want;
        }
        let mut header = serde_json::to_vec(&header)?;
        header.resize(header.len().div_ceil(8) * 8, b' ');
        w.write_all(&(header.len() as u64).to_le_bytes())?;
        w.write_all(&header)?;
        for (_, t) in order {
            w.write_all(&t.bytes)?;
        }
        Ok(())
    }

    /// Writes the checkpoint to `path` atomically: a temporary file in the same directory,
    /// fsync, rename over `path`, fsync of the directory. On any error the temporary file is
    /// removed and an existing `path` is untouched.
    pub fn save_atomic(&self, path: &Path) -> Result<()> {
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let file_name = path
            .file_name()
            .ok_or_else(|| anyhow!("checkpoint path {} has no file name", path.display()))?;
        let tmp = dir.join(format!(
            ".{}.tmp{}",
            file_name.to_string_lossy(),
            std::process::id()
        ));
        let result = (|| -> Result<()> {
            let file =
                File::create(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
            let mut w = BufWriter::with_capacity(1 << 20, file);
            self.write_to(&mut w)?;
            let file = w.into_inner().map_err(|e| e.into_error())?;
            file.sync_all()?;
            #[cfg(test)]
            if FAIL_BEFORE_RENAME.with(|f| f.get()) {
                bail!("injected failure before rename");
            }
            std::fs::rename(&tmp, path)?;
            // Persist the rename itself (the directory entry).
            File::open(&dir)?.sync_all()?;
            Ok(())
        })();
        if result.is_err() {
            let _ = std::fs::remove_file(&tmp);
        }
        result.with_context(|| format!("cannot write checkpoint {}", path.display()))
    }

    /// Reads a safetensors file. Refuses, naming the file and the problem: a truncated or
    /// over-long file, a malformed header, a dtype this crate does not store, and (for files
    /// written by this crate, which carry `format_version`) a checksum mismatch or a newer
    /// format. Files from other writers (neither `format_version` nor `checksum`) load without a
    /// checksum.
    pub fn load(path: &Path) -> Result<Checkpoint<'static>> {
        let name = format!("checkpoint {}", path.display());
        let file = File::open(path).with_context(|| format!("cannot open {name}"))?;
        let len = file
            .metadata()
            .with_context(|| format!("cannot stat {name}"))?
            .len();
        if len < 8 {
            bail!("{name} is truncated: {len} bytes, a safetensors file has at least 8");
        }
        // SAFETY: the map is only read while `file` is open. Checkpoints are replaced by rename,
        // never rewritten in place, so the mapped inode does not change under us.
        let map =
            unsafe { memmap2::Mmap::map(&file) }.with_context(|| format!("cannot map {name}"))?;
        let mut ckpt = Checkpoint::parse(&map).map_err(|e| anyhow!("{name} {e}"))?;
        ckpt.source = Some(path.to_path_buf());
        Ok(ckpt)
    }

    /// Parses safetensors bytes (the in-memory form of [`Checkpoint::load`]).
    pub fn from_bytes(bytes: &[u8]) -> Result<Checkpoint<'static>> {
        Checkpoint::parse(bytes).map_err(|e| anyhow!("checkpoint {e}"))
    }

    /// Errors are phrased to follow "checkpoint FILE ".
    fn parse(bytes: &[u8]) -> Result<Checkpoint<'static>> {
        let st = SafeTensors::deserialize(bytes).map_err(|e| describe(e, bytes))?;
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| describe(e, bytes))?;
        let mut tensors = BTreeMap::new();
        for (tname, view) in st.tensors() {
            let dtype = DType::from_safetensors(view.dtype()).ok_or_else(|| {
                anyhow!(
                    "has tensor `{tname}` of dtype {:?}, which this crate does not store",
                    view.dtype()
                )
            })?;
            let t = HostTensor::new(dtype, view.shape().to_vec(), view.data().to_vec())?;
            tensors.insert(tname, t);
        }
        let metadata: BTreeMap<String, String> = header
            .metadata()
            .clone()
            .unwrap_or_default()
            .into_iter()
            .collect();
        if let Some(version) = metadata.get(meta::FORMAT_VERSION) {
            if version != FORMAT_VERSION {
                bail!("has format_version {version}; this build reads {FORMAT_VERSION}");
            }
        }
        // Either key marks a file of ours; requiring the checksum on both means a corrupted key
        // name cannot switch verification off.
        if metadata.contains_key(meta::FORMAT_VERSION) || metadata.contains_key(meta::CHECKSUM) {
            let stored = metadata
                .get(meta::CHECKSUM)
                .ok_or_else(|| anyhow!("is corrupt: its metadata lacks the checksum"))?;
            let computed = content_hash(&tensors, &metadata);
            if *stored != computed {
                bail!("is corrupt: checksum {computed} of its contents differs from the stored {stored}");
            }
        }
        Ok(Checkpoint {
            tensors,
            metadata,
            source: None,
        })
    }

    /// Checks that this checkpoint belongs to a run of `algo` on `env` whose state has exactly
    /// the tensors in `expected` (name -> dtype, shape). Tensors in the file beyond `expected`
    /// (replay, RNG states: checked by their own loaders) are allowed. The error lists every
    /// difference: other algo, other env, each missing tensor, each dtype or shape mismatch
    /// with both values.
    pub fn check_compatible(
        &self,
        algo: Algo,
        env: &str,
        expected: &BTreeMap<String, (DType, Vec<usize>)>,
    ) -> Result<()> {
        let mut diffs = Vec::new();
        match self.metadata.get(meta::ALGO) {
            Some(a) if a == algo.name() => {}
            Some(a) => diffs.push(format!("algo: checkpoint has `{a}`, this run is `{algo}`")),
            None => diffs.push(format!(
                "algo: checkpoint records none, this run is `{algo}`"
            )),
        }
        match self.metadata.get(meta::ENV) {
            Some(e) if e == env => {}
            Some(e) => diffs.push(format!("env: checkpoint has `{e}`, this run is `{env}`")),
            None => diffs.push(format!("env: checkpoint records none, this run is `{env}`")),
        }
        for (name, (dtype, shape)) in expected {
            match self.tensors.get(name) {
                None => diffs.push(format!("tensor `{name}` ({dtype} {shape:?}) is missing")),
                Some(t) => {
                    if t.dtype != *dtype {
                        diffs.push(format!(
                            "tensor `{name}`: dtype {} in checkpoint, expected {dtype}",
                            t.dtype
                        ));
                    }
                    if t.shape != *shape {
                        diffs.push(format!(
                            "tensor `{name}`: shape {:?} in checkpoint, expected {shape:?}",
                            t.shape
                        ));
                    }
                }
            }
        }
        if diffs.is_empty() {
            return Ok(());
        }
        const SHOWN: usize = 20;
        let more = diffs.len().saturating_sub(SHOWN);
        let mut msg = format!(
            "{} does not match this run:\n  {}",
            self.origin(),
            diffs[..diffs.len().min(SHOWN)].join("\n  ")
        );
        if more > 0 {
            msg.push_str(&format!("\n  ... and {more} more"));
        }
        Err(anyhow!(msg))
    }
}

/// A safetensors error in words (after "checkpoint FILE ").
fn describe(e: SafeTensorError, bytes: &[u8]) -> anyhow::Error {
    let len = bytes.len();
    let declared = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().unwrap()));
    match e {
        SafeTensorError::HeaderTooSmall => anyhow!("is truncated: {len} bytes"),
        SafeTensorError::InvalidHeaderLength | SafeTensorError::HeaderTooLarge => anyhow!(
            "is truncated or not a safetensors file: its header length field says {} bytes, the file has {len}",
            declared.unwrap_or(0)
        ),
        SafeTensorError::InvalidHeader => anyhow!("is corrupt: its header is not UTF-8"),
        SafeTensorError::InvalidHeaderStart | SafeTensorError::InvalidHeaderDeserialization => {
            anyhow!("is corrupt: its header is not valid safetensors JSON")
        }
        SafeTensorError::MetadataIncompleteBuffer => anyhow!(
            "is truncated or has trailing bytes: the header's tensors do not end at the file's end ({len} bytes)"
        ),
        SafeTensorError::InvalidOffset(t) => anyhow!("is corrupt: tensor `{t}` has invalid data offsets"),
        SafeTensorError::TensorInvalidInfo => {
            anyhow!("is corrupt: a tensor's shape and dtype do not match its data size")
        }
        other => anyhow!("is not a valid safetensors file: {other:?}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::default_config;

    fn tmpdir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("moderate-ckpt-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn sample() -> Checkpoint<'static> {
        let cfg = default_config(Algo::Mac, "Hopper-v4");
        let mut c = Checkpoint::new(&cfg, 12_345);
        let w: Vec<f32> = (0..12).map(|i| i as f32 * 0.5 - 1.0).collect();
        c.insert("actor.l0.w", HostTensor::from_slice(vec![3, 4], &w));
        c.insert(
            "actor.l0.b",
            HostTensor::from_slice(vec![4], &[0.1f32, -0.2, f32::MIN_POSITIVE, 1e30]),
        );
        c.insert("key", HostTensor::from_slice(vec![2], &[7u32, u32::MAX]));
        c.insert("counters.update", HostTensor::scalar(99u64));
        c.insert("log_alpha", HostTensor::scalar(-0.25f64));
        c.insert("mask", HostTensor::from_slice(vec![3], &[1u8, 0, 255]));
        c.insert("idx", HostTensor::from_slice(vec![1, 2], &[-3i32, 4]));
        c.insert("empty", HostTensor::from_slice::<f32>(vec![0, 5], &[]));
        c
    }

    #[test]
    fn round_trip_file_and_bytes() {
        let dir = tmpdir("rt");
        let path = dir.join("ckpt.safetensors");
        let c = sample();
        c.save_atomic(&path).unwrap();
        let back = Checkpoint::load(&path).unwrap();
        assert_eq!(back.tensors, c.tensors);
        assert_eq!(back.step().unwrap(), 12_345);
        assert_eq!(back.algo().unwrap(), Algo::Mac);
        assert_eq!(
            back.config().unwrap(),
            default_config(Algo::Mac, "Hopper-v4")
        );
        assert_eq!(
            back.meta(meta::CRATE_VERSION).unwrap(),
            env!("CARGO_PKG_VERSION")
        );
        assert_eq!(
            back.get("counters.update")
                .unwrap()
                .to_scalar::<u64>()
                .unwrap(),
            99
        );
        assert_eq!(
            back.get("actor.l0.b").unwrap().to_vec::<f32>().unwrap()[3],
            1e30
        );
        assert!(back.get("actor.l0.b").unwrap().to_vec::<f64>().is_err());
        // Deterministic bytes: same content, same file.
        assert_eq!(std::fs::read(&path).unwrap(), c.to_bytes().unwrap());
        assert_eq!(sample().to_bytes().unwrap(), c.to_bytes().unwrap());
        // No temporary file is left behind.
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn our_bytes_are_valid_safetensors_with_aligned_data() {
        let bytes = sample().to_bytes().unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        assert_eq!(n % 8, 0);
        for (name, view) in st.tensors() {
            let offset = view.data().as_ptr() as usize - bytes.as_ptr() as usize - 8 - n;
            assert_eq!(offset % view.dtype().size(), 0, "{name} misaligned");
        }
        assert_eq!(st.tensor("key").unwrap().dtype(), Dtype::U32);
    }

    #[test]
    fn borrowed_tensors_write_without_copy() {
        let data: Vec<f32> = (0..1000).map(|i| i as f32).collect();
        let t = HostTensor::borrowed(vec![10, 100], &data);
        assert!(matches!(t.bytes, Cow::Borrowed(_)) || cfg!(target_endian = "big"));
        let mut c = Checkpoint::default();
        c.insert("replay.0.obs", t);
        let back = Checkpoint::from_bytes(&c.to_bytes().unwrap()).unwrap();
        assert_eq!(
            back.get("replay.0.obs").unwrap().to_vec::<f32>().unwrap(),
            data
        );
    }

    #[test]
    fn golden_header_parse() {
        // A file as PyTorch's safetensors writes it: no format_version, so no checksum needed.
        let header = br#"{"__metadata__":{"format":"pt"},"w":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"n":{"dtype":"U64","shape":[],"data_offsets":[8,16]}}"#;
        let mut header = header.to_vec();
        header.resize(header.len().div_ceil(8) * 8, b' ');
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend(&header);
        bytes.extend(1.5f32.to_le_bytes());
        bytes.extend((-2.0f32).to_le_bytes());
        bytes.extend(42u64.to_le_bytes());
        let c = Checkpoint::from_bytes(&bytes).unwrap();
        assert_eq!(
            c.get("w").unwrap().to_vec::<f32>().unwrap(),
            vec![1.5, -2.0]
        );
        assert_eq!(c.get("n").unwrap().to_scalar::<u64>().unwrap(), 42);
        assert_eq!(c.metadata["format"], "pt");
    }

    #[test]
    fn golden_bytes_of_our_writer() {
        let mut c = Checkpoint::default();
        c.metadata.insert("a".into(), "b".into());
        c.insert("x", HostTensor::from_slice(vec![2], &[1u8, 2]));
        c.insert("y", HostTensor::scalar(1.0f32));
        let bytes = c.to_bytes().unwrap();
        let golden_header = r#"{"__metadata__":{"a":"b"},"x":{"data_offsets":[4,6],"dtype":"U8","shape":[2]},"y":{"data_offsets":[0,4],"dtype":"F32","shape":[]}}"#;
        let mut want = Vec::new();
        let padded = golden_header.len().div_ceil(8) * 8;
        want.extend((padded as u64).to_le_bytes());
        want.extend(golden_header.as_bytes());
        want.resize(8 + padded, b' ');
        want.extend(1.0f32.to_le_bytes());
        want.extend([1u8, 2]);
        assert_eq!(
            String::from_utf8_lossy(&bytes),
            String::from_utf8_lossy(&want)
        );
    }

    #[test]
    fn truncated_files_are_refused() {
        let dir = tmpdir("trunc");
        let path = dir.join("c.safetensors");
        let bytes = sample().to_bytes().unwrap();
        for cut in [0, 5, 8, 40, bytes.len() - 1] {
            std::fs::write(&path, &bytes[..cut]).unwrap();
            let err = format!("{:#}", Checkpoint::load(&path).unwrap_err());
            assert!(
                err.contains("c.safetensors") && err.contains("truncated"),
                "cut {cut}: {err}"
            );
        }
        let mut longer = bytes.clone();
        longer.push(0);
        std::fs::write(&path, &longer).unwrap();
        let err = format!("{:#}", Checkpoint::load(&path).unwrap_err());
        assert!(err.contains("trailing"), "{err}");
        let err = format!(
            "{:#}",
            Checkpoint::load(&dir.join("none.safetensors")).unwrap_err()
        );
        assert!(err.contains("none.safetensors"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn flipped_bytes_are_refused() {
        let bytes = sample().to_bytes().unwrap();
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        // Every byte of the header except its padding, and a few data bytes.
        let header_end = 8 + bytes[8..8 + n].iter().rposition(|b| *b != b' ').unwrap() + 1;
        let mut positions: Vec<usize> = (0..header_end).collect();
        positions.extend([8 + n, 8 + n + 17, bytes.len() - 1]);
        for pos in positions {
            for bit in [0x01u8, 0x20] {
                let mut bad = bytes.clone();
                bad[pos] ^= bit;
                if let Ok(c) = Checkpoint::from_bytes(&bad) {
                    panic!(
                        "flip of bit {bit:#x} at byte {pos} accepted: {:?}",
                        c.metadata.keys()
                    );
                }
            }
        }
    }

    #[test]
    fn mismatch_messages_name_what_differs() {
        let c = sample();
        let mut expected = BTreeMap::new();
        expected.insert("actor.l0.w".to_string(), (DType::F32, vec![3, 4]));
        expected.insert("key".to_string(), (DType::U32, vec![2]));
        c.check_compatible(Algo::Mac, "Hopper-v4", &expected)
            .unwrap();

        expected.insert("actor.l0.w".to_string(), (DType::F32, vec![3, 5]));
        expected.insert("key".to_string(), (DType::U64, vec![2]));
        expected.insert("protester.l0.w".to_string(), (DType::F32, vec![11, 256]));
        let err = c
            .check_compatible(Algo::Sac, "Walker2d-v4", &expected)
            .unwrap_err()
            .to_string();
        for needle in [
            "algo: checkpoint has `mac`, this run is `sac`",
            "env: checkpoint has `Hopper-v4`, this run is `Walker2d-v4`",
            "tensor `protester.l0.w` (f32 [11, 256]) is missing",
            "tensor `actor.l0.w`: shape [3, 4] in checkpoint, expected [3, 5]",
            "tensor `key`: dtype u32 in checkpoint, expected u64",
        ] {
            assert!(err.contains(needle), "`{needle}` not in:\n{err}");
        }
    }

    #[test]
    fn failed_write_leaves_old_file_intact() {
        let dir = tmpdir("atomic");
        let path = dir.join("latest.safetensors");
        let old = sample();
        old.save_atomic(&path).unwrap();
        let before = std::fs::read(&path).unwrap();

        let mut new = sample();
        new.insert("actor.l0.b", HostTensor::from_slice(vec![4], &[9.0f32; 4]));
        FAIL_BEFORE_RENAME.with(|f| f.set(true));
        let err = new.save_atomic(&path).unwrap_err();
        FAIL_BEFORE_RENAME.with(|f| f.set(false));
        assert!(format!("{err:#}").contains("latest.safetensors"), "{err:#}");
        assert_eq!(std::fs::read(&path).unwrap(), before);
        assert_eq!(
            std::fs::read_dir(&dir).unwrap().count(),
            1,
            "temporary file left behind"
        );

        // A tensor whose bytes do not match its shape fails before anything is renamed.
        let mut broken = sample();
        broken.tensors.get_mut("key").unwrap().shape = vec![3];
        assert!(broken.save_atomic(&path).is_err());
        assert_eq!(std::fs::read(&path).unwrap(), before);

        // A successful write replaces it.
        new.save_atomic(&path).unwrap();
        assert_eq!(
            Checkpoint::load(&path)
                .unwrap()
                .get("actor.l0.b")
                .unwrap()
                .to_vec::<f32>()
                .unwrap(),
            vec![9.0; 4]
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn new_format_version_is_refused() {
        let mut c = sample();
        c.metadata.insert(meta::FORMAT_VERSION.into(), "2".into());
        let err = Checkpoint::from_bytes(&c.to_bytes().unwrap())
            .unwrap_err()
            .to_string();
        assert!(err.contains("format_version 2"), "{err}");
    }
}
