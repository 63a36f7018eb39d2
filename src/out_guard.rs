//! The one check every file a command writes goes through (`export --out`, `eval --video`,
//! `env replay --out`), before any work: whatever the path names, through symlinks and `..`, a
//! run's data is never what gets replaced.
//!
//! Refused, naming the flag and the path: what [`write_target`](crate::atomic::write_target) refuses (a directory, fifo,
//! device, socket, dangling symlink); a file the command reads (its `--checkpoint`, say) under
//! any name (hard links too); a run's own files (its `config.toml`, lock, logs, `summary.json`,
//! anything in `tb/` or `checkpoints/`; a new file beside them is fine); any path in a
//! `checkpoints/` directory holding a `latest.safetensors`; a checkpoint of ours anywhere; and,
//! unless the command is given `--overwrite`, an existing non-empty file that is not of the
//! kind the command writes (an MP4 for a video, JSON lines for a replay), so that a mistyped
//! path does not cost someone's file.
//!
//! The file is then written whole into a temporary file beside it and renamed into place
//! ([`write_atomic`](crate::atomic::write_atomic)): a symlink at the path keeps pointing to the
//! same name, whose old content is replaced, never written into; a write that fails leaves the
//! old file as it was.

use crate::atomic::write_target;
use crate::checkpoint::is_checkpoint;
use crate::train::rundir::run_owning;
use anyhow::{bail, Context, Result};
use std::io::Read;
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

/// What a command writes, for telling its own earlier output from someone else's file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// An exported actor (safetensors).
    Safetensors,
    /// An ONNX model.
    Onnx,
    /// An MP4 video.
    Mp4,
    /// Lines of JSON objects (`env replay`).
    JsonLines,
}

impl Kind {
    fn name(self) -> &'static str {
        match self {
            Kind::Safetensors => "a safetensors file",
            Kind::Onnx => "an ONNX model",
            Kind::Mp4 => "an MP4 video",
            Kind::JsonLines => "a replay's JSON lines",
        }
    }

    /// Whether a file that starts with `bytes` (up to [`FIRST_LINE`] of them) is of this kind.
    fn starts(self, bytes: &[u8]) -> bool {
        let head = &bytes[..bytes.len().min(16)];
        let first_line = bytes.split(|&b| b == b'\n').next().unwrap_or_default();
        match self {
            // An 8-byte little-endian header length, then the header's JSON object.
            Kind::Safetensors => head.len() >= 9 && head[8] == b'{',
            // A ModelProto begins with one of its fields' tags: ir_version (field 1, varint:
            // 0x08), first as this exporter writes it, or the producer's name or version, or
            // the graph (fields 2, 3, 7: 0x12, 0x1a, 0x3a).
            Kind::Onnx => head.first().is_some_and(|&b| b == 0x08 || b == 0x12 || b == 0x1a || b == 0x3a),
            // ISO base media: a box size, then the `ftyp` box type.
            Kind::Mp4 => head.len() >= 8 && &head[4..8] == b"ftyp",
            // One step of `env replay`: an object with the step's fields (not any JSON file).
            Kind::JsonLines => serde_json::from_slice::<serde_json::Value>(first_line.trim_ascii())
                .is_ok_and(|v| v.get("obs").is_some() && v.get("reward").is_some()),
        }
    }
}

/// The most of a file read to tell its kind: one line of a replay, whatever the task.
const FIRST_LINE: u64 = 1 << 20;

/// One output of a command: the flag that named it, the path, and what goes there.
pub struct Output<'a> {
    /// The flag, as the user typed it (`--out`, `--video`).
    pub flag: &'a str,
    pub path: &'a Path,
    /// What the command writes there.
    pub kind: Kind,
    /// The files the command reads, with the flag that named each: never replaced by its
    /// output.
    pub inputs: &'a [(&'a str, &'a Path)],
    /// Replace an existing file of another kind (`--overwrite`).
    pub overwrite: bool,
}

impl Output<'_> {
    /// The file to write (a symlink's target), after the refusals of the module doc.
    pub fn check(&self) -> Result<PathBuf> {
        let target = write_target(self.path).with_context(|| format!("{} {}", self.flag, self.path.display()))?;
        let mut shown = format!("{} {}", self.flag, self.path.display());
        if target != self.path {
            shown += &format!(" (a symlink to {})", target.display());
        }
        let stat = std::fs::metadata(&target).ok();
        let id = stat.as_ref().map(|s| (s.dev(), s.ino()));
        for (input_flag, input) in self.inputs {
            if std::fs::metadata(input).is_ok_and(|b| id == Some((b.dev(), b.ino()))) {
                bail!(
                    "{shown} is the {input_flag} file {}, which this command reads: \
                     writing it would destroy its input; choose another path",
                    input.display()
                );
            }
        }
        let parent = crate::atomic::parent_dir(&target);
        let parent = std::fs::canonicalize(&parent)
            .with_context(|| format!("{shown}: cannot open its directory {}", parent.display()))?;
        if let Some(run) = run_owning(&target) {
            bail!("{shown} is a file of the run in {} (its config.toml, logs, summary.json, tb/ and checkpoints/ are written by training alone); choose another path", run.display());
        }
        if parent.file_name().is_some_and(|n| n == "checkpoints") {
            let run = parent.parent().unwrap_or(Path::new("/"));
            if run.join("config.toml").exists() || parent.join("latest.safetensors").exists() {
                bail!("{shown} is inside the checkpoints directory of the run {}, which only training writes; choose a path outside it", run.display());
            }
        }
        if is_checkpoint(&target) {
            bail!("{shown} is a moderate checkpoint: it is never replaced by another file (remove it first if it is no longer needed)");
        }
        if let Some(stat) = stat.filter(|s| s.len() > 0) {
            let mut head = Vec::new();
            std::fs::File::open(&target)
                .and_then(|f| f.take(FIRST_LINE).read_to_end(&mut head))
                .with_context(|| format!("{shown}: cannot read the file already there"))?;
            if !self.overwrite && !self.kind.starts(&head) {
                let (len, kind) = (stat.len(), self.kind.name());
                bail!("{shown} holds {len} bytes that are not {kind}, the kind of file this command writes: refusing to replace it (add --overwrite to replace it anyway)");
            }
        }
        Ok(target)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_kind_knows_its_own_files_and_no_other_kinds() {
        let safetensors = b"\x10\0\0\0\0\0\0\0{\"a\":1}";
        let mp4 = b"\0\0\0\x20ftypisom";
        let json = b"{\"info\": {}, \"obs\": [1], \"reward\": 0.5}\n{\"obs\": [2]}\n";
        let config = b"{\"qpos\": [0.0]}\n";
        let onnx = b"\x08\x07\x12\x08moderate";
        let text = b"step,seed\n1,0\n";
        for (kind, own) in [
            (Kind::Safetensors, &safetensors[..]),
            (Kind::Mp4, &mp4[..]),
            (Kind::JsonLines, &json[..]),
            (Kind::Onnx, &onnx[..]),
        ] {
            assert!(kind.starts(own), "{kind:?}");
            assert!(!kind.starts(text), "{kind:?} takes a CSV");
            assert!(!kind.starts(config), "{kind:?} takes a JSON file that is not a replay");
            for other in [&safetensors[..], &mp4[..], &json[..]] {
                if other != own {
                    assert!(!kind.starts(other), "{kind:?} takes {other:?}");
                }
            }
        }
    }

    #[test]
    fn another_kind_of_file_is_kept_unless_overwrite_and_an_input_always() {
        let dir = tempfile::tempdir().unwrap();
        let notes = dir.path().join("notes.mp4");
        std::fs::write(&notes, "my notes").unwrap();
        let check = |flag, path: &Path, overwrite, inputs: &[(&str, &Path)]| {
            Output { flag, path, kind: Kind::Mp4, inputs, overwrite }.check().map_err(|e| e.to_string())
        };
        let out = |overwrite, inputs: &[(&str, &Path)]| check("--video", &notes, overwrite, inputs);
        let e = out(false, &[]).unwrap_err();
        crate::assert_contains(e, &["--video", "notes.mp4", "not an MP4 video", "--overwrite"]);
        assert_eq!(out(true, &[]).unwrap(), notes);
        // Its own kind, or an empty file, is replaced without asking.
        std::fs::write(&notes, b"\0\0\0\x20ftypisom").unwrap();
        assert_eq!(out(false, &[]).unwrap(), notes);
        std::fs::write(&notes, b"").unwrap();
        assert_eq!(out(false, &[]).unwrap(), notes);
        // The command's input, even through a hard link, even with --overwrite.
        let input = dir.path().join("input.mp4");
        std::fs::hard_link(&notes, &input).unwrap();
        let e = out(true, &[("--policy", &input)]).unwrap_err();
        crate::assert_contains(e, &["the --policy file", "input.mp4", "which this command reads"]);
        // A new file is fine; a missing directory is named.
        assert!(check("--video", &dir.path().join("new.mp4"), false, &[]).is_ok());
        let e = check("--out", &dir.path().join("gone/new.mp4"), false, &[]).unwrap_err();
        assert!(e.contains("--out") && e.contains("gone"), "{e}");
    }
}
