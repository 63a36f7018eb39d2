//! TensorBoard event files: `RUN_DIR/tb/seed_<k>/events.out.tfevents.<unix secs>.<host>.<pid>.<n>`,
//! one directory per seed so that TensorBoard overlays the seeds of a run as separate runs. The
//! sink is fed by [`crate::metrics::RunLog`] with the rows it writes to the CSVs (the tags are
//! their column names), so the two can not disagree. Everything is against env steps.
//!
//! Format (TensorFlow's `TFRecord` of `Event` protobufs): each record is `u64 LE length`,
//! `u32 LE masked CRC32C of those 8 bytes`, the data, `u32 LE masked CRC32C of the data`, where
//! mask(crc) = ((crc >> 15) | (crc << 17)) + 0xa282ead8. The data is an `Event`, encoded by
//! `prost` from the subset of `event.proto` and `summary.proto` declared below. The first record
//! of every file is the `file_version` event ("brain.Event:2"); every later one is one logged row
//! (its measured scalars in one `Summary`, at its step), written with one `write` call as the CSV
//! rows are, so a crash leaves at most a partial last record.
//!
//! Resume: a session that starts at step T (the checkpoint's) keeps, in every existing event file
//! of its seeds, the records with step <= T, rewriting the file atomically, then writes a new
//! file, as `RunLog::resume` does for the CSVs; at step 0 it removes the old files of its seeds.
//! A partial or corrupt last record is dropped (a file left with no record removed); a corrupt
//! record before it is an error naming the file. A session that writes no event files
//! (`--tensorboard false`) still cuts an existing `tb/` back the same way ([`TensorBoard::prepare`]).

use anyhow::{anyhow, bail, Context, Result};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// The event files' directory inside the run directory.
pub const TB_DIR: &str = "tb";
pub const FILE_VERSION: &str = "brain.Event:2";
/// The file name prefix TensorBoard looks for.
pub const FILE_PREFIX: &str = "events.out.tfevents.";

pub fn seed_dir(tb_dir: &Path, seed: u64) -> PathBuf {
    tb_dir.join(format!("seed_{seed}"))
}

/// The masked CRC32C of TFRecord framing (the mask keeps a CRC of data that holds CRCs from
/// being degenerate).
pub fn masked_crc32c(bytes: &[u8]) -> u32 {
    crc32c::crc32c(bytes).rotate_right(15).wrapping_add(0xa282_ead8)
}

/// TensorFlow's `Event` (event.proto), the fields TensorBoard's scalars read. `file_version`
/// and `summary` are members of its `what` oneof, which encode as optional fields do.
#[derive(Clone, PartialEq, prost::Message)]
struct Event {
    #[prost(double, tag = "1")]
    wall_time: f64,
    #[prost(int64, tag = "2")]
    step: i64,
    #[prost(string, optional, tag = "3")]
    file_version: Option<String>,
    #[prost(message, optional, tag = "5")]
    summary: Option<Summary>,
}

/// TensorFlow's `Summary` (summary.proto): its values.
#[derive(Clone, PartialEq, prost::Message)]
struct Summary {
    #[prost(message, repeated, tag = "1")]
    value: Vec<SummaryValue>,
}

/// `Summary.Value` with a `simple_value`, a member of its `value` oneof: optional, so that a
/// scalar of 0 is still written.
#[derive(Clone, PartialEq, prost::Message)]
struct SummaryValue {
    #[prost(string, tag = "1")]
    tag: String,
    #[prost(float, optional, tag = "2")]
    simple_value: Option<f32>,
}

fn version_event(wall_time: f64) -> Vec<u8> {
    prost::Message::encode_to_vec(&Event { wall_time, step: 0, file_version: Some(FILE_VERSION.into()), summary: None })
}

/// The `Event` of one row: its scalars as `simple_value`s of one `Summary` at `step`.
fn scalars_event(wall_time: f64, step: u64, scalars: &[(String, f64)]) -> Vec<u8> {
    let value =
        scalars.iter().map(|(tag, v)| SummaryValue { tag: tag.clone(), simple_value: Some(*v as f32) }).collect();
    prost::Message::encode_to_vec(&Event {
        wall_time,
        step: step as i64,
        file_version: None,
        summary: Some(Summary { value }),
    })
}

/// One framed record holding `data`.
fn frame(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    [&len[..], &masked_crc32c(&len).to_le_bytes(), data, &masked_crc32c(data).to_le_bytes()].concat()
}

fn now() -> std::time::Duration {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default()
}

/// One record of a file: its framed bytes and its data.
struct Record<'a> {
    framed: &'a [u8],
    data: &'a [u8],
}

/// The complete records of an event file's `bytes`; a partial or corrupt last record is left
/// out. A corrupt record before the last is an error naming `path`.
fn records<'a>(path: &Path, bytes: &'a [u8]) -> Result<Vec<Record<'a>>> {
    let u32_at = |b: &[u8], i: usize| u32::from_le_bytes(b[i..i + 4].try_into().expect("4 bytes"));
    let mut out = vec![];
    let mut pos = 0;
    while bytes.len() - pos >= 12 {
        let rest = &bytes[pos..];
        if masked_crc32c(&rest[..8]) != u32_at(rest, 8) {
            bail!("{}: the record at byte {pos} has a bad length checksum (the file is corrupt)", path.display());
        }
        let len = u64::from_le_bytes(rest[..8].try_into().expect("8 bytes"));
        let Some(end) = usize::try_from(len).ok().and_then(|l| l.checked_add(16)).filter(|&e| e <= rest.len()) else {
            break; // cut short by a crash mid-write
        };
        let data = &rest[12..end - 4];
        if masked_crc32c(data) != u32_at(rest, end - 4) {
            if end == rest.len() {
                break;
            }
            bail!("{}: the record at byte {pos} has a bad data checksum (the file is corrupt)", path.display());
        }
        out.push(Record { framed: &rest[..end], data });
        pos += end;
    }
    Ok(out)
}

/// The `step` of an `Event` (0 when absent, as in the `file_version` record), or None if
/// `data` is not an `Event`.
fn event_step(data: &[u8]) -> Option<u64> {
    <Event as prost::Message>::decode(data).ok().and_then(|e| u64::try_from(e.step).ok())
}

/// The event files of one seed's directory, by name (none when it does not exist).
fn event_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(vec![]),
        Err(e) => return Err(e).with_context(|| format!("cannot list {}", dir.display())),
    };
    let mut files = vec![];
    for entry in entries {
        let entry = entry.with_context(|| format!("cannot list {}", dir.display()))?;
        let ours = entry.file_name().to_str().is_some_and(|n| n.starts_with(FILE_PREFIX));
        if ours && entry.file_type().is_ok_and(|t| t.is_file()) {
            files.push(entry.path());
        }
    }
    files.sort();
    Ok(files)
}

/// Rewrites `path` (atomically, only if it changes) keeping the records with step <= `step`;
/// removes it when no record is left (a kill before its `file_version` record was complete).
fn truncate_file(path: &Path, step: u64) -> Result<()> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut kept = Vec::with_capacity(bytes.len());
    for (n, r) in records(path, &bytes)?.iter().enumerate() {
        let s = event_step(r.data).ok_or_else(|| {
            anyhow!("{}: record {} is not an Event protobuf (the file is corrupt)", path.display(), n + 1)
        })?;
        if s <= step {
            kept.extend_from_slice(r.framed);
        }
    }
    if kept.is_empty() {
        std::fs::remove_file(path).with_context(|| format!("cannot remove {}", path.display()))?;
    } else if kept != bytes {
        crate::atomic::write_atomic(path, &kept)?;
    }
    Ok(())
}

struct EventFile {
    path: PathBuf,
    file: File,
}

impl EventFile {
    /// A new event file in `dir` (created if needed), its `file_version` record written.
    fn create(dir: &Path) -> Result<EventFile> {
        // Distinct within one process (a run resumed in the same second); `create_new` keeps any
        // other process's file of the same name.
        static CREATED: AtomicU64 = AtomicU64::new(0);
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let secs = now().as_secs();
        let host = hostname();
        loop {
            let n = CREATED.fetch_add(1, Ordering::Relaxed);
            let path = dir.join(format!("{FILE_PREFIX}{secs}.{host}.{}.{n}", std::process::id()));
            match File::options().write(true).create_new(true).open(&path) {
                Ok(file) => {
                    let mut f = EventFile { path, file };
                    f.append(&version_event(now().as_secs_f64()))?;
                    return Ok(f);
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
                Err(e) => return Err(e).with_context(|| format!("cannot create {}", path.display())),
            }
        }
    }

    /// Appends one record in a single write.
    fn append(&mut self, data: &[u8]) -> Result<()> {
        self.file
            .write_all(&frame(data))
            .and_then(|_| self.file.flush())
            .with_context(|| format!("cannot append to {}", self.path.display()))
    }
}

/// The host name for file names (`gethostname`), with anything but `[A-Za-z0-9_-]` as `_`
/// (a dot would blur the name's fields).
fn hostname() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: gethostname writes at most `buf.len()` bytes into `buf`.
    let ok = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) } == 0;
    let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    let name: String = String::from_utf8_lossy(&buf[..end])
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' })
        .collect();
    if !ok || name.is_empty() {
        return "localhost".into();
    }
    name
}

/// The event files of one session of a run: one new file per seed.
pub struct TensorBoard {
    files: BTreeMap<u64, EventFile>,
}

impl TensorBoard {
    /// Prepares `tb_dir` for a session of `seeds` that starts at `step` ([`TensorBoard::prepare`])
    /// and opens a new event file per seed.
    pub fn open(tb_dir: &Path, seeds: &[u64], step: u64) -> Result<TensorBoard> {
        TensorBoard::prepare(tb_dir, seeds, step)?;
        let files = seeds.iter().map(|&s| Ok((s, EventFile::create(&seed_dir(tb_dir, s))?))).collect::<Result<_>>()?;
        Ok(TensorBoard { files })
    }

    /// Makes the existing event files of `seeds` end at `step`: removed for step 0, else
    /// rewritten to their records with step <= `step`. Creates nothing, so it also keeps an
    /// existing `tb/` consistent with the CSVs in a session that writes no event files.
    pub fn prepare(tb_dir: &Path, seeds: &[u64], step: u64) -> Result<()> {
        for &seed in seeds {
            for path in event_files(&seed_dir(tb_dir, seed))? {
                if step == 0 {
                    std::fs::remove_file(&path).with_context(|| format!("cannot remove {}", path.display()))?;
                } else {
                    truncate_file(&path, step)?;
                }
            }
        }
        Ok(())
    }

    /// Appends one row of `seed` at `step`: its scalars as one event (none: nothing written).
    pub fn write(&mut self, seed: u64, step: u64, scalars: &[(String, f64)]) -> Result<()> {
        if scalars.is_empty() {
            return Ok(());
        }
        let file =
            self.files.get_mut(&seed).ok_or_else(|| anyhow!("no TensorBoard event file is open for seed {seed}"))?;
        file.append(&scalars_event(now().as_secs_f64(), step, scalars))
    }

    pub fn paths(&self) -> Vec<(u64, &Path)> {
        self.files.iter().map(|(&s, f)| (s, f.path.as_path())).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masked_crc_rotates_and_offsets() {
        // The check value of CRC32C is crc32c("123456789") = 0xE3069283.
        assert_eq!(masked_crc32c(b"123456789"), 0xC78A_B0E5);
        assert_eq!(masked_crc32c(b""), 0xa282_ead8);
    }

    #[test]
    fn events_have_fixed_bytes() {
        // tag "a", 1.0f32 at step 5 with wall time 0.5; a scalar of 0 is still written.
        let e = scalars_event(0.5, 5, &[("a".into(), 1.0), ("z".into(), 0.0)]);
        let expected = [
            &[0x09][..],
            &0.5f64.to_le_bytes(),
            &[0x10, 0x05],                                                 // wall_time, step
            &[0x2a, 0x14],                                                 // summary {
            &[0x0a, 0x08, 0x0a, 0x01, b'a', 0x15, 0x00, 0x00, 0x80, 0x3f], // value { "a", 1.0 }
            &[0x0a, 0x08, 0x0a, 0x01, b'z', 0x15, 0x00, 0x00, 0x00, 0x00], // value { "z", 0.0 } }
        ]
        .concat();
        assert_eq!(e, expected);
        assert_eq!(event_step(&e), Some(5));
        let v = version_event(1.5);
        assert_eq!(v, [&[0x09][..], &1.5f64.to_le_bytes(), &[0x1a, 0x0d], FILE_VERSION.as_bytes()].concat());
        assert_eq!(event_step(&v), Some(0));
        let r = frame(&e);
        assert_eq!(&r[..8], &(e.len() as u64).to_le_bytes());
        assert_eq!(r.len(), e.len() + 16);
    }

    fn steps_in(path: &Path) -> Vec<u64> {
        records(path, &std::fs::read(path).unwrap()).unwrap().iter().map(|r| event_step(r.data).unwrap()).collect()
    }

    #[test]
    fn resume_keeps_steps_up_to_the_checkpoint_and_drops_a_partial_last_record() {
        let tmp = tempfile::tempdir().unwrap();
        let tb = tmp.path().join(TB_DIR);
        let mut sink = TensorBoard::open(&tb, &[3, 4], 0).unwrap();
        for step in [10, 20, 30] {
            sink.write(3, step, &[("x".into(), step as f64)]).unwrap();
        }
        sink.write(4, 10, &[]).unwrap();
        let old = sink.paths()[0].1.to_path_buf();
        drop(sink);
        assert_eq!(steps_in(&old), [0, 10, 20, 30]);
        let mut partial = frame(&scalars_event(0.0, 40, &[("x".into(), 1.0)]));
        partial.truncate(partial.len() - 3);
        std::fs::OpenOptions::new().append(true).open(&old).unwrap().write_all(&partial).unwrap();
        let empty = seed_dir(&tb, 3).join(format!("{FILE_PREFIX}0.killed.1.0"));
        std::fs::write(&empty, &frame(&version_event(0.0))[..10]).unwrap();

        let mut sink = TensorBoard::open(&tb, &[3, 4], 20).unwrap();
        assert_eq!(steps_in(&old), [0, 10, 20]);
        assert!(!empty.exists(), "a file without a complete record is removed");
        assert_eq!(event_files(&seed_dir(&tb, 3)).unwrap().len(), 2);
        assert_eq!(steps_in(sink.paths()[0].1), [0]);
        assert!(sink.write(5, 10, &[("x".into(), 1.0)]).unwrap_err().to_string().contains("seed 5"));
        drop(sink);

        TensorBoard::open(&tb, &[3], 0).unwrap();
        assert_eq!(event_files(&seed_dir(&tb, 3)).unwrap().len(), 1, "step 0 removes the old files");
        assert_eq!(event_files(&seed_dir(&tb, 4)).unwrap().len(), 2, "other seeds' files stay");
    }

    #[test]
    fn a_corrupt_record_before_the_last_names_the_file() {
        let tmp = tempfile::tempdir().unwrap();
        let tb = tmp.path().join(TB_DIR);
        let mut sink = TensorBoard::open(&tb, &[0], 0).unwrap();
        sink.write(0, 10, &[("x".into(), 1.0)]).unwrap();
        sink.write(0, 20, &[("x".into(), 2.0)]).unwrap();
        let path = sink.paths()[0].1.to_path_buf();
        drop(sink);
        let mut bytes = std::fs::read(&path).unwrap();
        let last = frame(&scalars_event(0.0, 20, &[("x".into(), 2.0)])).len();
        // Flip a data byte of the middle record, then of the last.
        let middle = bytes.len() - last - 6;
        bytes[middle] ^= 1;
        std::fs::write(&path, &bytes).unwrap();
        let err = TensorBoard::prepare(&tb, &[0], 15).unwrap_err().to_string();
        assert!(err.contains(&path.display().to_string()) && err.contains("corrupt"), "{err}");
        bytes[middle] ^= 1;
        let end = bytes.len() - 6;
        bytes[end] ^= 1;
        std::fs::write(&path, &bytes).unwrap();
        TensorBoard::prepare(&tb, &[0], 100).unwrap();
        assert_eq!(steps_in(&path), [0, 10]);
    }
}
