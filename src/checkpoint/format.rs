//! The byte-level side of a checkpoint (`checkpoint.rs`): dtypes at the safetensors boundary, the
//! content hash, and parsing a header into entries (safetensors' own errors put in words).

use super::*;

// ---- Dtypes at the safetensors boundary

/// Each of our dtypes with its safetensors counterpart.
const DTYPES: [(DType, Dtype); 7] = [
    (DType::F32, Dtype::F32),
    (DType::F64, Dtype::F64),
    (DType::I32, Dtype::I32),
    (DType::U32, Dtype::U32),
    (DType::U64, Dtype::U64),
    (DType::Bool, Dtype::BOOL),
    (DType::BF16, Dtype::BF16),
];

pub(super) fn to_safetensors(d: DType) -> Dtype {
    DTYPES.into_iter().find(|p| p.0 == d).expect("every DType has a safetensors dtype").1
}

pub(super) fn from_safetensors(d: Dtype) -> Option<DType> {
    DTYPES.into_iter().find(|p| p.1 == d).map(|p| p.0)
}

/// The header spelling (`F32`, `BOOL`), as safetensors serialises it; the checksum hashes it.
pub(super) fn header_name(d: DType) -> String {
    match serde_json::to_value(to_safetensors(d)) {
        Ok(serde_json::Value::String(s)) => s,
        other => unreachable!("safetensors serialises a dtype as a string, not {other:?}"),
    }
}

// ---- Checksum

/// A 64-bit hash of one byte string, fast enough for multi-GB replay buffers (four independent
/// lanes of xor-multiply-rotate over 32-byte chunks, finished with SplitMix64's mixer). Each step
/// is a bijection of its lane, so a change confined to one chunk always changes the hash; this
/// guards against corruption, not attack.
pub(super) fn hash_bytes(data: &[u8]) -> u64 {
    const K: [u64; 4] = [SPLITMIX64_GAMMA, 0xC2B2_AE3D_27D4_EB4F, 0x1656_67B1_9E37_79F9, 0xD6E8_FEB8_6659_FD93];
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

/// The file checksum from each tensor's (name, dtype, shape, data hash), in name order, and the
/// metadata other than the checksum itself. Needs no tensor data, only its hash.
pub(super) fn content_hash<'t>(
    tensors: impl Iterator<Item = (&'t str, DType, &'t [usize], u64)>,
    metadata: &BTreeMap<String, String>,
) -> String {
    let mut h = mix64(0x6d6f_6465_7261_7465); // "moderate"
    let mut feed = |hash: u64| h = mix64(h ^ hash);
    for (name, dtype, shape, data) in tensors {
        feed(hash_bytes(name.as_bytes()));
        feed(hash_bytes(header_name(dtype).as_bytes()));
        let dims: Vec<u8> = shape.iter().flat_map(|d| (*d as u64).to_le_bytes()).collect();
        feed(hash_bytes(&dims));
        feed(data);
    }
    for (k, v) in metadata.iter().filter(|(k, _)| k.as_str() != meta::CHECKSUM) {
        feed(hash_bytes(k.as_bytes()));
        feed(hash_bytes(v.as_bytes()));
    }
    format!("{h:016x}")
}

/// A tensor as the header describes it: dtype, shape, and where its data lies in the file.
pub(super) struct Entry {
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub range: std::ops::Range<usize>,
}

/// Validates the header of safetensors `bytes` (offsets, sizes, dtypes, format version) without
/// reading data, then the checksum of a file of ours (`format_version` or `checksum`; `strict`
/// requires both), hashing data with `hash`. Returns each tensor with the hash still to check when
/// it is read: `None` unless `defer` selects it and the file stores per-tensor hashes. Errors
/// follow "checkpoint FILE ".
#[allow(clippy::type_complexity)]
pub(super) fn parse(
    bytes: &[u8],
    strict: bool,
    defer: &dyn Fn(&str) -> bool,
    hash: &dyn Fn(&Entry) -> u64,
) -> Result<(BTreeMap<String, (Entry, Option<u64>)>, BTreeMap<String, String>)> {
    let (n, header) = SafeTensors::read_metadata(bytes).map_err(|e| describe(e, bytes))?;
    let mut entries = BTreeMap::new();
    for (name, info) in header.tensors().into_iter().collect::<BTreeMap<_, _>>() {
        let dtype = from_safetensors(info.dtype)
            .ok_or_else(|| anyhow!("has tensor `{name}` of dtype {:?}, which this crate does not store", info.dtype))?;
        let (s, e) = info.data_offsets;
        entries.insert(name, Entry { dtype, shape: info.shape.clone(), range: 8 + n + s..8 + n + e });
    }
    let metadata: BTreeMap<String, String> = header.metadata().clone().unwrap_or_default().into_iter().collect();
    if strict {
        let missing: Vec<&str> =
            [meta::FORMAT_VERSION, meta::CHECKSUM].into_iter().filter(|k| !metadata.contains_key(*k)).collect();
        if !missing.is_empty() {
            bail!(
                "is not a checkpoint written by moderate: its metadata lacks `{}` (a plain safetensors file, \
                 such as an exported actor, is not a checkpoint)",
                missing.join("` and `")
            );
        }
    }
    if let Some(version) = metadata.get(meta::FORMAT_VERSION).filter(|v| *v != FORMAT_VERSION) {
        bail!("has format_version {version}; this build reads {FORMAT_VERSION}");
    }
    // Either key marks a file of ours; requiring the checksum on both means a corrupted key
    // name cannot switch verification off.
    if !(metadata.contains_key(meta::FORMAT_VERSION) || metadata.contains_key(meta::CHECKSUM)) {
        return Ok((entries.into_iter().map(|(k, e)| (k, (e, None))).collect(), metadata));
    }
    let stored = metadata.get(meta::CHECKSUM).ok_or_else(|| anyhow!("is corrupt: its metadata lacks the checksum"))?;
    let per_tensor = metadata.get(meta::TENSOR_CHECKSUMS);
    let hashes: Vec<u64> = match per_tensor {
        Some(json) => parse_tensor_checksums(json, &entries)?,
        None => entries.values().map(hash).collect(),
    };
    let tensors = entries.iter().zip(&hashes).map(|((k, e), h)| (k.as_str(), e.dtype, &e.shape[..], *h));
    let computed = content_hash(tensors, &metadata);
    if *stored != computed {
        bail!("is corrupt: checksum {computed} of its contents differs from the stored {stored}");
    }
    let mut out = BTreeMap::new();
    for ((name, e), want) in entries.into_iter().zip(hashes) {
        let unchecked = match per_tensor {
            None => None,
            Some(_) if defer(&name) => Some(want),
            Some(_) if hash(&e) == want => None,
            Some(_) => bail!("is corrupt: the data of tensor `{name}` does not match its checksum"),
        };
        out.insert(name, (e, unchecked));
    }
    Ok((out, metadata))
}

/// The `tensor_checksums` map, which must name exactly the header's tensors, as hashes in
/// their (name) order.
pub(super) fn parse_tensor_checksums(json: &str, entries: &BTreeMap<String, Entry>) -> Result<Vec<u64>> {
    let corrupt =
        || anyhow!("is corrupt: its `{}` metadata does not list each tensor's hex hash", meta::TENSOR_CHECKSUMS);
    let map: BTreeMap<String, String> = serde_json::from_str(json).map_err(|_| corrupt())?;
    if !map.keys().eq(entries.keys()) {
        return Err(corrupt());
    }
    map.values().map(|v| u64::from_str_radix(v, 16).map_err(|_| corrupt())).collect()
}

/// A safetensors error in words (after "checkpoint FILE ").
pub(super) fn describe(e: SafeTensorError, bytes: &[u8]) -> anyhow::Error {
    let len = bytes.len();
    match e {
        SafeTensorError::HeaderTooSmall => anyhow!("is truncated: {len} bytes"),
        SafeTensorError::InvalidHeaderLength | SafeTensorError::HeaderTooLarge => anyhow!(
            "is truncated or not a safetensors file: its header length field says {} bytes, the file has {len}",
            bytes.get(..8).map(|b| u64::from_le_bytes(b.try_into().unwrap())).unwrap_or(0)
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
