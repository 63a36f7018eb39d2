use super::*;
use crate::config::default_config;

/// A fresh directory, removed when the first of the pair is dropped.
fn tmpdir() -> (tempfile::TempDir, PathBuf) {
    let d = tempfile::tempdir().unwrap();
    let path = d.path().to_path_buf();
    (d, path)
}

/// `bytes` as a file at `dir/name`.
fn file(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

/// Safetensors bytes with this JSON header and data.
fn raw_file(header: &str, data: &[u8]) -> Vec<u8> {
    let mut header = header.as_bytes().to_vec();
    header.resize(header.len().div_ceil(8) * 8, b' ');
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend(&header);
    bytes.extend(data);
    bytes
}

fn sample() -> Checkpoint<'static> {
    let mut c = Checkpoint::new(&default_config(Algo::Mac, "Hopper-v4"), 12_345);
    let w: Vec<f32> = (0..12).map(|i| i as f32 * 0.5 - 1.0).collect();
    c.insert("actor.l0.w", HostTensor::from_slice(vec![3, 4], &w));
    c.insert("actor.l0.b", HostTensor::from_slice(vec![4], &[0.1f32, -0.2, f32::MIN_POSITIVE, 1e30]));
    c.insert("key", HostTensor::from_slice(vec![2], &[7u32, u32::MAX]));
    c.insert("counters.update", HostTensor::scalar(99u64));
    c.insert("log_alpha", HostTensor::scalar(-0.25f64));
    c.insert("mask", HostTensor::from_slice(vec![3], &[true, false, true]));
    c.insert("idx", HostTensor::from_slice(vec![1, 2], &[-3i32, 4]));
    c.insert("empty", HostTensor::from_slice::<f32>(vec![0, 5], &[]));
    c
}

#[test]
fn round_trip_file_and_bytes_valid_safetensors_and_borrowed_tensors() {
    let (_tmp, dir) = tmpdir();
    let path = dir.join("ckpt.safetensors");
    let c = sample();
    c.save_atomic(&path).unwrap();
    let back = Checkpoint::load(&path).unwrap();
    assert_eq!(back.tensors, c.tensors);
    assert_eq!(back.step().unwrap(), 12_345);
    assert_eq!(back.algo().unwrap(), Algo::Mac);
    assert_eq!(back.config().unwrap(), default_config(Algo::Mac, "Hopper-v4"));
    assert_eq!(back.meta(meta::CRATE_VERSION).unwrap(), env!("CARGO_PKG_VERSION"));
    assert_eq!(back.get("counters.update").unwrap().to_scalar::<u64>().unwrap(), 99);
    assert_eq!(back.get("actor.l0.b").unwrap().to_vec::<f32>().unwrap()[3], 1e30);
    assert!(back.get("actor.l0.b").unwrap().to_vec::<f64>().is_err());
    // Deterministic bytes: same content, same file.
    assert_eq!(std::fs::read(&path).unwrap(), c.to_bytes().unwrap());
    assert_eq!(sample().to_bytes().unwrap(), c.to_bytes().unwrap());
    // No temporary file is left behind.
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);

    // Our bytes are valid safetensors, each tensor's data aligned to its element size.
    let bytes = c.to_bytes().unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    assert_eq!(n % 8, 0);
    for (name, view) in st.tensors() {
        let offset = view.data().as_ptr() as usize - bytes.as_ptr() as usize - 8 - n;
        assert_eq!(offset % view.dtype().size(), 0, "{name} misaligned");
    }
    assert_eq!(st.tensor("key").unwrap().dtype(), Dtype::U32);

    // Borrowed tensors are written without a copy.
    let data: Vec<f32> = (0..1000).map(|i| i as f32).collect();
    let t = HostTensor::borrowed(vec![10, 100], &data);
    assert!(matches!(t.data, Data::Host(Cow::Borrowed(_))));
    let mut c = Checkpoint::default();
    c.insert("replay.0.obs", t);
    let back = Checkpoint::from_bytes(&c.to_bytes().unwrap()).unwrap();
    assert_eq!(back.get("replay.0.obs").unwrap().to_vec::<f32>().unwrap(), data);
}

#[test]
fn golden_header_parse_and_golden_bytes_of_our_writer() {
    // A file as PyTorch's safetensors writes it: no format_version, so no checksum needed.
    let header = r#"{"__metadata__":{"format":"pt"},"w":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"n":{"dtype":"U64","shape":[],"data_offsets":[8,16]}}"#;
    let data = [&1.5f32.to_le_bytes()[..], &(-2.0f32).to_le_bytes(), &42u64.to_le_bytes()].concat();
    let c = Checkpoint::from_bytes(&raw_file(header, &data)).unwrap();
    assert_eq!(c.get("w").unwrap().to_vec::<f32>().unwrap(), vec![1.5, -2.0]);
    assert_eq!(c.get("n").unwrap().to_scalar::<u64>().unwrap(), 42);
    assert_eq!(c.metadata["format"], "pt");

    // Our writer's bytes.
    let mut c = Checkpoint::default();
    c.metadata.insert("a".into(), "b".into());
    c.insert("x", HostTensor::from_slice(vec![2], &[true, false]));
    c.insert("y", HostTensor::scalar(1.0f32));
    let golden_header = r#"{"__metadata__":{"a":"b"},"x":{"data_offsets":[4,6],"dtype":"BOOL","shape":[2]},"y":{"data_offsets":[0,4],"dtype":"F32","shape":[]}}"#;
    let want = raw_file(golden_header, &[&1.0f32.to_le_bytes()[..], &[1, 0]].concat());
    assert_eq!(String::from_utf8_lossy(&c.to_bytes().unwrap()), String::from_utf8_lossy(&want));
}

#[test]
fn truncated_files_are_refused() {
    let (_tmp, dir) = tmpdir();
    let path = dir.join("c.safetensors");
    let bytes = sample().to_bytes().unwrap();
    for cut in [0, 5, 8, 40, bytes.len() - 1] {
        std::fs::write(&path, &bytes[..cut]).unwrap();
        let err = format!("{:#}", Checkpoint::load(&path).unwrap_err());
        assert!(err.contains("c.safetensors") && err.contains("truncated"), "cut {cut}: {err}");
    }
    let mut longer = bytes.clone();
    longer.push(0);
    std::fs::write(&path, &longer).unwrap();
    crate::assert_contains(format!("{:#}", Checkpoint::load(&path).unwrap_err()), &["trailing"]);
    let err = format!("{:#}", Checkpoint::load(&dir.join("none.safetensors")).unwrap_err());
    assert!(err.contains("none.safetensors"), "{err}");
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
                panic!("flip of bit {bit:#x} at byte {pos} accepted: {:?}", c.metadata.keys());
            }
        }
    }
}

#[test]
fn mismatch_messages_name_what_differs() {
    let c = sample();
    let mut expected =
        BTreeMap::from([("actor.l0.w".into(), (DType::F32, vec![3, 4])), ("key".into(), (DType::U32, vec![2]))]);
    c.check_compatible(Algo::Mac, "Hopper-v4", &expected).unwrap();

    expected.insert("actor.l0.w".to_string(), (DType::F32, vec![3, 5]));
    expected.insert("key".to_string(), (DType::U64, vec![2]));
    expected.insert("protester.l0.w".to_string(), (DType::F32, vec![11, 256]));
    crate::assert_contains(
        c.check_compatible(Algo::Sac, "Walker2d-v4", &expected).unwrap_err(),
        &[
            "algo: checkpoint has `mac`, this run is `sac`",
            "env: checkpoint has `Hopper-v4`, this run is `Walker2d-v4`",
            "tensor `protester.l0.w` (f32 [11, 256]) is missing",
            "tensor `actor.l0.w`: shape [3, 4] in checkpoint, expected [3, 5]",
            "tensor `key`: dtype u32 in checkpoint, expected u64",
        ],
    );
}

#[test]
fn failed_write_leaves_old_file_intact() {
    let (_tmp, dir) = tmpdir();
    let path = dir.join("latest.safetensors");
    sample().save_atomic(&path).unwrap();
    let before = std::fs::read(&path).unwrap();

    let mut new = sample();
    new.insert("actor.l0.b", HostTensor::from_slice(vec![4], &[9.0f32; 4]));
    FAIL_BEFORE_RENAME.with(|f| f.set(true));
    let err = new.save_atomic(&path).unwrap_err();
    FAIL_BEFORE_RENAME.with(|f| f.set(false));
    assert!(format!("{err:#}").contains("latest.safetensors"), "{err:#}");
    assert_eq!(std::fs::read(&path).unwrap(), before);
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1, "temporary file left behind");

    // A tensor whose bytes do not match its shape fails before anything is renamed.
    let mut broken = sample();
    broken.tensors.get_mut("key").unwrap().shape = vec![3];
    assert!(broken.save_atomic(&path).is_err());
    assert_eq!(std::fs::read(&path).unwrap(), before);

    // A successful write replaces it.
    new.save_atomic(&path).unwrap();
    assert_eq!(Checkpoint::load(&path).unwrap().get("actor.l0.b").unwrap().to_vec::<f32>().unwrap(), vec![9.0; 4]);
}

#[test]
fn files_written_before_tensor_checksums_load_and_are_checked_in_full() {
    // Written by this crate before `tensor_checksums` existed (checksum and layout unchanged).
    let header = r#"{"__metadata__":{"checksum":"f646e92f0d13db76","format_version":"1","step":"7"},"n":{"data_offsets":[0,8],"dtype":"U64","shape":[]},"w":{"data_offsets":[8,16],"dtype":"F32","shape":[2]}}"#;
    let data = [&42u64.to_le_bytes()[..], &1.5f32.to_le_bytes(), &(-2.0f32).to_le_bytes()].concat();
    let bytes = raw_file(header, &data);
    let (_tmp, dir) = tmpdir();
    let c = Checkpoint::load(&file(&dir, "old.safetensors", &bytes)).unwrap();
    assert_eq!(c.get("w").unwrap().to_vec::<f32>().unwrap(), vec![1.5, -2.0]);
    assert_eq!(c.step().unwrap(), 7);
    let mut bad = bytes.clone();
    *bad.last_mut().unwrap() ^= 1;
    let path = file(&dir, "bad.safetensors", &bad);
    let err = format!("{:#}", Checkpoint::load_deferring(&path, |_| true).unwrap_err());
    assert!(err.contains("bad.safetensors") && err.contains("checksum"), "{err}");
    // Rewritten now, the same content gains per-tensor hashes and still loads.
    let again = Checkpoint::from_bytes(&c.to_bytes().unwrap()).unwrap();
    assert!(again.metadata.contains_key(meta::TENSOR_CHECKSUMS));
    assert_eq!(again.tensors, c.tensors);
}

#[test]
fn loaded_tensors_are_views_and_deferred_ones_are_checked_when_read() {
    let (_tmp, dir) = tmpdir();
    let mut c = sample();
    let big: Vec<f32> = (0..10_000).map(|i| i as f32).collect();
    c.insert("replay.0.obs", HostTensor::borrowed(vec![100, 100], &big));
    let bytes = c.to_bytes().unwrap();
    let back = Checkpoint::load(&file(&dir, "c.safetensors", &bytes)).unwrap();
    assert!(back.tensors.values().all(|t| matches!(t.data, Data::Mapped(_))));
    assert_eq!(back.tensors, c.tensors);

    // A flipped byte in the deferred tensor: refused by `load`, and by a deferring load only
    // when that tensor is read.
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut bad = bytes.clone();
    bad[8 + n + 4 * 5_000] ^= 0x10;
    let path = file(&dir, "bad.safetensors", &bad);
    let err = format!("{:#}", Checkpoint::load(&path).unwrap_err());
    assert!(err.contains("bad.safetensors") && err.contains("`replay.0.obs`"), "{err}");
    let lazy = Checkpoint::load_deferring(&path, |name| name.starts_with("replay.")).unwrap();
    assert_eq!(lazy.get("actor.l0.w").unwrap().to_vec::<f32>().unwrap().len(), 12);
    let obs = lazy.get("replay.0.obs").unwrap();
    for err in
        [obs.to_vec::<f32>().unwrap_err(), obs.copy_to(&mut vec![0f32; 10_000]).unwrap_err(), obs.bytes().unwrap_err()]
    {
        crate::assert_contains(format!("{err:#}"), &["bad.safetensors", "`replay.0.obs`"]);
    }
    // A flip in a tensor that is not deferred is refused at load.
    let err = Checkpoint::load_deferring(&path, |name| name == "actor.l0.w").unwrap_err();
    assert!(format!("{err:#}").contains("`replay.0.obs`"), "{err:#}");
}

#[test]
fn dtypes_outside_graphs_and_bad_bools_are_refused() {
    let bytes = raw_file(r#"{"x":{"data_offsets":[0,2],"dtype":"U8","shape":[2]}}"#, &[1, 2]);
    crate::assert_contains(Checkpoint::from_bytes(&bytes).unwrap_err(), &["`x`", "U8"]);
    let bytes = raw_file(r#"{"x":{"data_offsets":[0,2],"dtype":"BOOL","shape":[2]}}"#, &[1, 2]);
    let c = Checkpoint::from_bytes(&bytes).unwrap();
    crate::assert_contains(c.get("x").unwrap().to_vec::<bool>().unwrap_err(), &["0 and 1"]);
    assert_eq!(sample().get("mask").unwrap().to_vec::<bool>().unwrap(), vec![true, false, true]);
}

#[test]
fn a_file_without_checksum_and_format_version_is_no_checkpoint() {
    let (_tmp, dir) = tmpdir();
    let mut c = sample();
    c.metadata.remove(meta::FORMAT_VERSION);
    let path = file(&dir, "plain.safetensors", &c.to_bytes().unwrap());
    for err in [Checkpoint::load(&path).unwrap_err(), Checkpoint::load_deferring(&path, |_| true).unwrap_err()] {
        crate::assert_contains(format!("{err:#}"), &["plain.safetensors", "`format_version` and `checksum`"]);
    }
    assert_eq!(Checkpoint::load_any(&path).unwrap().tensors, c.tensors);
    // The checksum alone is not enough either: the version it was written under is unknown.
    let mut bytes = sample().to_bytes().unwrap();
    let at = bytes.windows(16).position(|w| w == b"\"format_version\"").unwrap();
    bytes[at + 1] = b'F';
    let path = file(&dir, "renamed.safetensors", &bytes);
    let err = format!("{:#}", Checkpoint::load(&path).unwrap_err());
    assert!(err.contains("lacks `format_version`") && !err.contains("`checksum`"), "{err}");
    // A newer format version is refused.
    c.metadata.insert(meta::FORMAT_VERSION.into(), "2".into());
    crate::assert_contains(Checkpoint::from_bytes(&c.to_bytes().unwrap()).unwrap_err(), &["format_version 2"]);
}

#[test]
fn conversion_errors_name_the_tensor_and_the_file() {
    let (_tmp, dir) = tmpdir();
    let mut c = sample();
    c.insert("trainer.step", HostTensor::scalar(3.0f64));
    let back = Checkpoint::load(&file(&dir, "c.safetensors", &c.to_bytes().unwrap())).unwrap();
    let err = back.get("trainer.step").unwrap().to_scalar::<u64>().unwrap_err().to_string();
    assert!(err.contains("c.safetensors") && err.contains("`trainer.step` is f64, not u64"), "{err}");
    crate::assert_contains(c.get("actor.l0.w").unwrap().to_scalar::<f32>().unwrap_err(), &["`actor.l0.w`"]);
    let err = Checkpoint::from_bytes(&c.to_bytes().unwrap()).unwrap().take("mask").unwrap().to_vec::<u32>();
    assert!(err.unwrap_err().to_string().contains("`mask`"));
}

#[test]
fn save_atomic_follows_symlinks_and_never_replaces_other_files() {
    use std::os::unix::fs::FileTypeExt;
    let (_tmp, dir) = tmpdir();
    let c = sample();
    let real = dir.join("real.safetensors");
    let link = dir.join("link.safetensors");
    std::fs::write(&real, b"old").unwrap();
    std::os::unix::fs::symlink("real.safetensors", &link).unwrap();
    c.save_atomic(&link).unwrap();
    assert!(std::fs::symlink_metadata(&link).unwrap().file_type().is_symlink());
    assert_eq!(Checkpoint::load(&real).unwrap().tensors, c.tensors);
    let fifo = dir.join("fifo");
    assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    let to_fifo = dir.join("to_fifo");
    std::os::unix::fs::symlink(&fifo, &to_fifo).unwrap();
    for (path, what) in [(&fifo, "is a fifo"), (&to_fifo, "which is a fifo"), (&dir, "is a directory")] {
        crate::assert_contains(format!("{:#}", c.save_atomic(path).unwrap_err()), &[&*path.to_string_lossy(), what]);
    }
    assert!(std::fs::symlink_metadata(&fifo).unwrap().file_type().is_fifo());
    let dangling = dir.join("dangling");
    std::os::unix::fs::symlink("gone/x.safetensors", &dangling).unwrap();
    let err = format!("{:#}", c.save_atomic(&dangling).unwrap_err());
    assert!(err.contains("gone/x.safetensors") && err.contains("does not exist"), "{err}");
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 5, "a temporary file was left");
}
