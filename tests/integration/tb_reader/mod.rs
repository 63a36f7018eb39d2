//! The reading side of TensorBoard event files, written from the format's description alone (a
//! bitwise CRC32C and a protobuf decoder of its own; nothing of `src/tensorboard.rs`), for
//! `tensorboard.rs` and `run_dir.rs`: TFRecord framing (u64 LE length, masked CRC32C of it, data,
//! masked CRC32C of the data; mask(c) = rotate_right(c, 15) + 0xa282ead8) of `Event` protobufs
//! (1 wall_time double, 2 step int64, 3 file_version string, 5 summary {repeated 1 value {1 tag,
//! 2 simple_value float}}), and the CSV cells they must equal.
#![allow(dead_code)]

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// CRC32C bit by bit (reflected Castagnoli polynomial 0x82F63B78).
pub fn crc32c(bytes: &[u8]) -> u32 {
    let mut crc = 0xffff_ffffu32;
    for &b in bytes {
        crc ^= b as u32;
        for _ in 0..8 {
            let lsb = crc & 1;
            crc >>= 1;
            if lsb == 1 {
                crc ^= 0x82f6_3b78;
            }
        }
    }
    crc ^ 0xffff_ffff
}

pub fn masked(bytes: &[u8]) -> u32 {
    let c = crc32c(bytes);
    c.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// One protobuf field's value.
pub enum Field<'a> {
    Varint(u64),
    Fixed64([u8; 8]),
    Bytes(&'a [u8]),
    Fixed32([u8; 4]),
}

/// The (field number, value) pairs of a message; panics on malformed input.
pub fn fields(mut b: &[u8]) -> Vec<(u64, Field<'_>)> {
    fn varint(b: &mut &[u8]) -> u64 {
        let (mut v, mut shift) = (0u64, 0);
        loop {
            let (byte, rest) = b.split_first().expect("a varint runs past the message");
            *b = rest;
            v |= ((byte & 0x7f) as u64) << shift;
            shift += 7;
            if byte & 0x80 == 0 {
                return v;
            }
            assert!(shift < 70, "a varint longer than 10 bytes");
        }
    }
    let mut out = vec![];
    while !b.is_empty() {
        let key = varint(&mut b);
        let value = match key & 7 {
            0 => Field::Varint(varint(&mut b)),
            1 => {
                let (v, rest) = b.split_at(8);
                b = rest;
                Field::Fixed64(v.try_into().unwrap())
            }
            2 => {
                let n = varint(&mut b) as usize;
                let (v, rest) = b.split_at(n);
                b = rest;
                Field::Bytes(v)
            }
            5 => {
                let (v, rest) = b.split_at(4);
                b = rest;
                Field::Fixed32(v.try_into().unwrap())
            }
            w => panic!("wire type {w}"),
        };
        out.push((key >> 3, value));
    }
    out
}

#[derive(Debug, Default)]
pub struct Event {
    pub wall_time: Option<f64>,
    pub step: Option<u64>,
    pub file_version: Option<String>,
    /// The summary's (tag, simple_value) pairs; None without a summary.
    pub values: Option<Vec<(String, f32)>>,
}

pub fn decode_event(data: &[u8]) -> Event {
    let mut e = Event::default();
    for (n, f) in fields(data) {
        match (n, f) {
            (1, Field::Fixed64(v)) => e.wall_time = Some(f64::from_le_bytes(v)),
            (2, Field::Varint(v)) => e.step = Some(v),
            (3, Field::Bytes(v)) => e.file_version = Some(String::from_utf8(v.to_vec()).unwrap()),
            (5, Field::Bytes(summary)) => {
                let values = e.values.get_or_insert_with(Vec::new);
                for (n, value) in fields(summary) {
                    let (1, Field::Bytes(value)) = (n, value) else { panic!("Summary field {n}") };
                    let (mut tag, mut simple) = (None, None);
                    for (n, f) in fields(value) {
                        match (n, f) {
                            (1, Field::Bytes(t)) => tag = Some(String::from_utf8(t.to_vec()).unwrap()),
                            (2, Field::Fixed32(v)) => simple = Some(f32::from_le_bytes(v)),
                            (n, _) => panic!("Summary.Value field {n}"),
                        }
                    }
                    values.push((tag.expect("a tag"), simple.expect("a simple_value")));
                }
            }
            (n, _) => panic!("Event field {n} (or a wrong wire type)"),
        }
    }
    e
}

/// Every record of an event file, checking each length, checksum and the end of the file.
pub fn read_events(path: &Path) -> Vec<Event> {
    let bytes = std::fs::read(path).unwrap();
    let mut rest = &bytes[..];
    let mut events = vec![];
    while !rest.is_empty() {
        let at = bytes.len() - rest.len();
        assert!(rest.len() >= 12, "{}: {} stray bytes at {at}", path.display(), rest.len());
        let len = u64::from_le_bytes(rest[..8].try_into().unwrap()) as usize;
        assert_eq!(
            masked(&rest[..8]),
            u32::from_le_bytes(rest[8..12].try_into().unwrap()),
            "{}: length CRC at {at}",
            path.display()
        );
        assert!(rest.len() >= 16 + len, "{}: the record at {at} runs past the end", path.display());
        let data = &rest[12..12 + len];
        assert_eq!(
            masked(data),
            u32::from_le_bytes(rest[12 + len..16 + len].try_into().unwrap()),
            "{}: data CRC at {at}",
            path.display()
        );
        events.push(decode_event(data));
        rest = &rest[16 + len..];
    }
    events
}

/// The event files of `dir`, by name.
pub fn event_files(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    files.sort();
    for f in &files {
        let name = f.file_name().unwrap().to_str().unwrap();
        assert!(name.starts_with("events.out.tfevents."), "{name} in {}", dir.display());
    }
    files
}

/// (seed, tag, step) -> the f32 bits of the value.
pub type Scalars = BTreeMap<(u64, String, u64), u32>;

/// The scalars of every seed's event files, checking that each file starts with the
/// `file_version` record, that every other record is one summary at a step, and that no
/// (seed, tag, step) comes twice.
pub fn read_tb(run: &Path, seeds: &[u64]) -> Scalars {
    let tb = run.join("tb");
    let dirs: BTreeSet<String> =
        std::fs::read_dir(&tb).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    assert_eq!(dirs, seeds.iter().map(|s| format!("seed_{s}")).collect(), "one directory per seed");
    let mut out = Scalars::new();
    for &seed in seeds {
        let files = event_files(&tb.join(format!("seed_{seed}")));
        assert!(!files.is_empty());
        for path in files {
            let events = read_events(&path);
            assert_eq!(events[0].file_version.as_deref(), Some("brain.Event:2"), "{}", path.display());
            assert!(events[0].values.is_none() && events[0].wall_time.is_some());
            for e in &events[1..] {
                assert!(e.file_version.is_none() && e.wall_time.is_some_and(|t| t > 1.6e9), "{e:?}");
                let step = e.step.expect("a step");
                for (tag, v) in e.values.as_ref().expect("a summary") {
                    let old = out.insert((seed, tag.clone(), step), v.to_bits());
                    assert!(old.is_none(), "{}: {tag} twice at step {step}", path.display());
                }
            }
        }
    }
    out
}

/// The cells of a CSV as (seed, prefix + column, step) -> f32 bits, leaving out empty cells.
pub fn read_csv(path: &Path, prefix: &str, into: &mut Scalars) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(header[..2], ["step", "seed"]);
    for line in lines {
        let cells: Vec<&str> = line.split(',').collect();
        let (step, seed) = (cells[0].parse().unwrap(), cells[1].parse().unwrap());
        for (column, cell) in header[2..].iter().zip(&cells[2..]).filter(|(_, c)| !c.is_empty()) {
            let v = cell.parse::<f64>().unwrap() as f32;
            let old = into.insert((seed, format!("{prefix}{column}"), step), v.to_bits());
            assert!(old.is_none(), "{}: {column} twice at step {step}", path.display());
        }
    }
}

pub fn read_csvs(run: &Path) -> Scalars {
    let mut s = Scalars::new();
    read_csv(&run.join("metrics.csv"), "", &mut s);
    read_csv(&run.join("evaluations.csv"), "eval/", &mut s);
    read_csv(&run.join("bias.csv"), "bias/", &mut s);
    s
}

/// The steps of one seed's tag.
pub fn steps(s: &Scalars, seed: u64, tag: &str) -> Vec<u64> {
    s.keys().filter(|(k, t, _)| *k == seed && t == tag).map(|(_, _, step)| *step).collect()
}

/// The scalars without the timing tags' values (their steps stay): those measure the machine.
pub fn deterministic(s: &Scalars) -> Scalars {
    s.iter().map(|(k, v)| (k.clone(), if k.1.starts_with("perf/") { 0 } else { *v })).collect()
}
