//! Checkpoint files: named host tensors plus string metadata, as safetensors; the project's one
//! reader and writer of them (checkpoints, best actors: `train/best.rs`, exported actors:
//! [`Checkpoint::plain`] by `export.rs`, read by `policy.rs` through [`Checkpoint::from_bytes_of`]).
//! Dotted tree paths (`actor.l0.w`, `opt.critic.m.q1.l2.b`, `replay.0.obs`) map to [`HostTensor`]s
//! of `graphs`' [`DType`]s (safetensors' `Dtype` only at the header), with provenance in
//! `__metadata__` (the [`meta`] keys).
//!
//! Writing ([`Checkpoint::save_atomic`]): a temporary file beside the target, fsynced and renamed
//! over it. We emit the bytes ourselves (checked against the `safetensors` reader in the tests):
//! the crate's serialiser takes `__metadata__` from a `HashMap`, so its bytes vary from run to run;
//! ours are a pure function of the content, so "resume equals uninterrupted" compares files byte
//! for byte. Data is written from borrowed slices (a replay buffer of GBs is not copied), ordered
//! by dtype size descending, then name, as the crate does, so each tensor is aligned to its element.
//!
//! Reading ([`Checkpoint::load`]) maps the file and validates the header with
//! `SafeTensors::read_metadata`. Tensors stay views of the map, copied only when converted
//! ([`HostTensor::to_vec`], [`HostTensor::copy_to`]; [`HostTensor::bytes`] borrows); a view
//! gives its pages back to the kernel once hashed and when dropped, so while resuming the replay
//! buffer holds the only resident copy. ([`Checkpoint::from_bytes`], for bytes in memory, copies.)
//!
//! The checksum is a 64-bit hash chained over every name, dtype, shape, metadata entry and one hash
//! per tensor's data, stored too (`tensor_checksums`), so the header is checked without the data
//! and each tensor on its own: [`Checkpoint::load`] checks all, [`Checkpoint::load_deferring`] the
//! ones a caller names (export: the replay) when first read. Older files (no `tensor_checksums`)
//! are checked in full. Without `format_version` and `checksum` a file is no checkpoint;
//! [`Checkpoint::load_any`] reads such plain safetensors with the header checks alone. Every
//! refusal names the file and the problem.
//!
//! Not here: a state's tensors (`agents/state.rs`), the replay layout (`replay.rs`). Next to read:
//! `checkpoint/tensor.rs` (the three kinds of storage), `checkpoint/format.rs` (dtypes, hash, header).

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{anyhow, bail, Context, Result};
use envs::rng::{splitmix64_mix as mix64, SPLITMIX64_GAMMA};
pub use graphs::pjrt::Element;
pub use graphs::DType;
use memmap2::Mmap;
use safetensors::tensor::SafeTensorError;
use safetensors::{Dtype, SafeTensors};

use crate::config::{Algo, TrainConfig};

mod format;
mod tensor;
use format::*;
pub use tensor::HostTensor;
use tensor::{Data, MappedFile, View};

/// Version of our layout (tensor naming, metadata keys): bump on any change an older reader would
/// misread (`tensor_checksums` needed none: an older reader hashes it as one more entry).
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
    /// JSON map from each tensor's name to the hex hash of its data (older files lack it).
    pub const TENSOR_CHECKSUMS: &str = "tensor_checksums";
    /// Hex of the content hash; required when `format_version` is.
    pub const CHECKSUM: &str = "checksum";
}

// ---- Checkpoint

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
    /// An empty checkpoint with the provenance metadata.
    pub fn new(config: &TrainConfig, step: u64) -> Self {
        let mut metadata = BTreeMap::new();
        metadata.insert(meta::ALGO.into(), config.algo.to_string());
        metadata.insert(meta::ENV.into(), config.env.clone());
        metadata.insert(meta::CONFIG.into(), config.to_json());
        metadata.insert(meta::STEP.into(), step.to_string());
        metadata.insert(meta::CRATE_VERSION.into(), env!("CARGO_PKG_VERSION").into());
        metadata.insert(meta::FORMAT_VERSION.into(), FORMAT_VERSION.into());
        Checkpoint::plain(metadata)
    }

    /// A file of tensors with `metadata` alone, without a checkpoint's provenance or checksum
    /// (an exported actor: `export.rs`).
    pub fn plain(metadata: BTreeMap<String, String>) -> Self {
        Checkpoint { tensors: BTreeMap::new(), metadata, source: None }
    }

    fn origin(&self) -> String {
        self.source.as_ref().map_or("checkpoint".into(), |p| format!("checkpoint {}", p.display()))
    }

    /// Adds (or replaces) a tensor, which from now on carries `name` in its errors.
    pub fn insert(&mut self, name: impl Into<String>, mut tensor: HostTensor<'a>) {
        let name = name.into();
        tensor.name = Some(name.as_str().into());
        self.tensors.insert(name, tensor);
    }

    /// The tensor `name`; the error names it and the file.
    pub fn get(&self, name: &str) -> Result<&HostTensor<'a>> {
        self.tensors.get(name).ok_or_else(|| anyhow!("{} has no tensor `{name}`", self.origin()))
    }

    /// Removes and returns the tensor `name` (so a loader can free each buffer after use).
    pub fn take(&mut self, name: &str) -> Result<HostTensor<'a>> {
        let origin = self.origin();
        self.tensors.remove(name).ok_or_else(|| anyhow!("{origin} has no tensor `{name}`"))
    }

    /// A metadata value; the error names the key and the file.
    pub fn meta(&self, key: &str) -> Result<&str> {
        self.metadata.get(key).map(String::as_str).ok_or_else(|| anyhow!("{} has no metadata `{key}`", self.origin()))
    }

    /// The algorithm recorded in the metadata.
    pub fn algo(&self) -> Result<Algo> {
        self.meta(meta::ALGO)?.parse().with_context(|| self.origin())
    }

    /// The env steps per seed recorded in the metadata.
    pub fn step(&self) -> Result<u64> {
        let s = self.meta(meta::STEP)?;
        s.parse().map_err(|_| anyhow!("{}: metadata step = `{s}` is not a number", self.origin()))
    }

    /// The training config recorded in the metadata.
    pub fn config(&self) -> Result<TrainConfig> {
        TrainConfig::from_json(self.meta(meta::CONFIG)?).with_context(|| self.origin())
    }

    /// The safetensors bytes in memory, checksum included (small files, tests).
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        self.write_to(&mut out)?;
        Ok(out)
    }

    /// Streams the safetensors encoding: u64 LE header length, the JSON header padded with
    /// spaces to a multiple of 8, then the tensors' data in (dtype size desc, name) order.
    fn write_to(&self, w: &mut impl Write) -> Result<()> {
        let mut order = Vec::with_capacity(self.tensors.len());
        for (name, t) in &self.tensors {
            let bytes = t.bytes()?;
            let want = t.numel() * t.dtype.size_bytes();
            if bytes.len() != want {
                bail!("tensor `{name}`: {} bytes for {} {:?} ({want} expected)", bytes.len(), t.dtype, t.shape);
            }
            order.push((name, t, bytes));
        }
        let mut metadata = self.metadata.clone();
        if metadata.contains_key(meta::FORMAT_VERSION) {
            let hashes: Vec<u64> = order.iter().map(|(_, _, b)| hash_bytes(b)).collect();
            let hex: BTreeMap<&str, String> =
                order.iter().zip(&hashes).map(|((n, _, _), h)| (n.as_str(), format!("{h:016x}"))).collect();
            metadata.insert(meta::TENSOR_CHECKSUMS.into(), serde_json::to_string(&hex)?);
            let tensors = order.iter().zip(&hashes).map(|((n, t, _), h)| (n.as_str(), t.dtype, &t.shape[..], *h));
            metadata.insert(meta::CHECKSUM.into(), content_hash(tensors, &metadata));
        }
        order.sort_by(|(na, a, _), (nb, b, _)| b.dtype.size_bytes().cmp(&a.dtype.size_bytes()).then(na.cmp(nb)));

        let mut header = serde_json::Map::new();
        if !metadata.is_empty() {
            header.insert("__metadata__".into(), serde_json::to_value(&metadata)?);
        }
        let mut offset = 0usize;
        for (name, t, bytes) in &order {
            let offsets = [offset, offset + bytes.len()];
            let entry =
                serde_json::json!({"dtype": to_safetensors(t.dtype), "shape": t.shape, "data_offsets": offsets});
            header.insert((*name).clone(), entry);
            offset += bytes.len();
        }
        let mut header = serde_json::to_vec(&header)?;
        header.resize(header.len().div_ceil(8) * 8, b' ');
        w.write_all(&(header.len() as u64).to_le_bytes())?;
        w.write_all(&header)?;
        for (_, _, bytes) in order {
            w.write_all(bytes)?;
        }
        Ok(())
    }

    /// Writes to `path` atomically ([`crate::atomic::write_atomic_with`]): on any error an existing
    /// `path` is untouched. A symlink is followed (its target replaced, the link kept); anything
    /// but a regular file is refused ([`crate::atomic::write_target`]): a rename would replace a
    /// device, fifo or socket.
    pub fn save_atomic(&self, path: &Path) -> Result<()> {
        crate::atomic::write_atomic_with(&crate::atomic::write_target(path)?, |w| {
            self.write_to(w)?;
            #[cfg(test)]
            if FAIL_BEFORE_RENAME.with(|f| f.get()) {
                bail!("injected failure before rename");
            }
            Ok(())
        })
    }

    /// Reads a checkpoint file and checks every tensor. Refuses, naming the file and the problem:
    /// not a regular file, truncated or over-long, a malformed header, a dtype this crate does not
    /// store, no `format_version` and `checksum` (ours have both: another writer or a damaged
    /// header, nothing to check against), a checksum mismatch, a newer format.
    pub fn load(path: &Path) -> Result<Checkpoint<'static>> {
        Checkpoint::open(path, true, |_| false)
    }

    /// [`Checkpoint::load`], except that the tensors `defer` selects are checked when read, so a
    /// caller reading a few tensors of a large file touches only their pages. A file without
    /// per-tensor hashes (from before them) is checked in full.
    pub fn load_deferring(path: &Path, defer: impl Fn(&str) -> bool) -> Result<Checkpoint<'static>> {
        Checkpoint::open(path, true, defer)
    }

    /// Any safetensors file (an exported actor has no checksum): checked in full when it has our
    /// `checksum` or `format_version`, otherwise only its header and sizes.
    pub fn load_any(path: &Path) -> Result<Checkpoint<'static>> {
        Checkpoint::open(path, false, |_| false)
    }

    fn open(path: &Path, strict: bool, defer: impl Fn(&str) -> bool) -> Result<Checkpoint<'static>> {
        let origin = format!("checkpoint {}", path.display());
        // Before `open`, which on a fifo would block until a writer comes, and because `mmap` of
        // a directory fails with an unhelpful "No such device".
        let stat = std::fs::metadata(path).with_context(|| format!("cannot open {origin}"))?;
        if stat.is_dir() {
            let inside = path.join("checkpoints").join("latest.safetensors");
            let hint = if inside.is_file() {
                format!("did you mean {}?", inside.display())
            } else {
                "give a checkpoint file, such as RUN_DIR/checkpoints/latest.safetensors".into()
            };
            bail!("{origin} is a directory, not a checkpoint file: {hint}");
        }
        if !stat.is_file() {
            bail!("{origin} is {}, not a regular file", crate::atomic::file_kind(&stat.file_type()));
        }
        let file = File::open(path).with_context(|| format!("cannot open {origin}"))?;
        let len = file.metadata().with_context(|| format!("cannot stat {origin}"))?.len();
        if len < 8 {
            bail!("{origin} is truncated: {len} bytes, a safetensors file has at least 8");
        }
        // SAFETY: the map is only read, and checkpoints are replaced by rename, never rewritten
        // in place, so the mapped inode does not change under us.
        let map = unsafe { Mmap::map(&file) }.with_context(|| format!("cannot map {origin}"))?;
        let file = Arc::new(MappedFile { map, origin });
        let hash = |e: &Entry| {
            let h = hash_bytes(&file.map[e.range.clone()]);
            file.release(e.range.clone());
            h
        };
        let (entries, metadata) =
            parse(&file.map, strict, &defer, &hash).map_err(|e| anyhow!("{} {e}", file.origin))?;
        let tensors =
            tensors_of(entries, |range, unchecked| Data::Mapped(View { file: file.clone(), range, unchecked }));
        Ok(Checkpoint { tensors, metadata, source: Some(path.to_path_buf()) })
    }

    /// [`Checkpoint::load_any`] of bytes in memory, copying the tensors (small files, tests).
    pub fn from_bytes(bytes: &[u8]) -> Result<Checkpoint<'static>> {
        Checkpoint::from_bytes_of(bytes, "checkpoint")
    }

    /// [`Checkpoint::from_bytes`] of the file that `origin` names in errors (`policy a.safetensors`).
    pub fn from_bytes_of(bytes: &[u8], origin: &str) -> Result<Checkpoint<'static>> {
        let hash = |e: &Entry| hash_bytes(&bytes[e.range.clone()]);
        let (entries, metadata) = parse(bytes, false, &|_| false, &hash).map_err(|e| anyhow!("{origin} {e}"))?;
        let tensors = tensors_of(entries, |range, _| Data::Host(Cow::Owned(bytes[range].to_vec())));
        Ok(Checkpoint { tensors, metadata, source: None })
    }

    /// Checks that this is a checkpoint of `algo` on `env` holding the tensors in `expected` (name
    /// -> dtype, shape); more tensors (replay, RNG states: their loaders check them) are allowed.
    /// The error lists every difference, with both values.
    pub fn check_compatible(
        &self,
        algo: Algo,
        env: &str,
        expected: &BTreeMap<String, (DType, Vec<usize>)>,
    ) -> Result<()> {
        let mut diffs = Vec::new();
        for (key, ours) in [(meta::ALGO, algo.name()), (meta::ENV, env)] {
            match self.metadata.get(key) {
                Some(v) if v == ours => {}
                Some(v) => diffs.push(format!("{key}: checkpoint has `{v}`, this run is `{ours}`")),
                None => diffs.push(format!("{key}: checkpoint records none, this run is `{ours}`")),
            }
        }
        for (name, (dtype, shape)) in expected {
            match self.tensors.get(name) {
                None => diffs.push(format!("tensor `{name}` ({dtype} {shape:?}) is missing")),
                Some(t) => {
                    if t.dtype != *dtype {
                        diffs.push(format!("tensor `{name}`: dtype {} in checkpoint, expected {dtype}", t.dtype));
                    }
                    if t.shape != *shape {
                        diffs.push(format!("tensor `{name}`: shape {:?} in checkpoint, expected {shape:?}", t.shape));
                    }
                }
            }
        }
        if diffs.is_empty() {
            return Ok(());
        }
        const SHOWN: usize = 20;
        let more = diffs.len().saturating_sub(SHOWN);
        if more > 0 {
            diffs.truncate(SHOWN);
            diffs.push(format!("... and {more} more"));
        }
        bail!("{} does not match this run:\n  {}", self.origin(), diffs.join("\n  "))
    }
}

/// The tensors of [`parse`]d `entries`, each holding `data(its byte range, its unchecked hash)`.
fn tensors_of<'a>(
    entries: BTreeMap<String, (Entry, Option<u64>)>,
    data: impl Fn(std::ops::Range<usize>, Option<u64>) -> Data<'a>,
) -> BTreeMap<String, HostTensor<'a>> {
    let tensor = |(name, (e, unchecked)): (String, (Entry, Option<u64>))| {
        let data = data(e.range, unchecked);
        let t = HostTensor { dtype: e.dtype, shape: e.shape, data, name: Some(name.as_str().into()) };
        (name, t)
    };
    entries.into_iter().map(tensor).collect()
}

/// Whether `path` is a regular file whose safetensors header marks it as one of our checkpoints
/// (`format_version` or `checksum` in its metadata); reads the header only.
pub fn is_checkpoint(path: &Path) -> bool {
    use std::io::Read;
    // Far above any header we write (a few KB per hundred tensors), so a stray file with a huge
    // length field is not read into memory.
    const MAX_HEADER: u64 = 64 << 20;
    let read = || {
        std::fs::metadata(path).ok().filter(|m| m.is_file())?;
        let mut file = File::open(path).ok()?;
        let mut n = [0u8; 8];
        file.read_exact(&mut n).ok()?;
        let n = Some(u64::from_le_bytes(n)).filter(|n| *n <= MAX_HEADER)?;
        let mut header = vec![0u8; n as usize];
        file.read_exact(&mut header).ok()?;
        let header: serde_json::Value = serde_json::from_slice(&header).ok()?;
        let meta = header.get("__metadata__")?;
        Some(meta.get(meta::FORMAT_VERSION).is_some() || meta.get(meta::CHECKSUM).is_some())
    };
    read().unwrap_or(false)
}

#[cfg(test)]
mod tests;
