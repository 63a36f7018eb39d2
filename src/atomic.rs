//! Atomic file replacement, for every file the project writes whole (configs, summaries,
//! checkpoints, plans, reports, exports, cut-back logs): a reader or a crash sees the old file
//! or the new one, never a mix; and the file such a write replaces ([`write_target`]: a
//! symlink's target, never a directory or a device). A leaf module: it imports nothing of the
//! crate, so any writer can use it without tying itself to the module that happens to own a
//! format.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};

/// Writes `bytes` to `path` atomically ([`write_atomic_with`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, |w| Ok(w.write_all(bytes)?))
}

/// Writes what `write` produces to `path` atomically: a temporary file beside it, fsync, rename
/// over `path`, fsync of the directory (so the rename itself survives a power loss). On any
/// error the temporary file is removed and an existing `path` is untouched. The temporary name
/// (`.NAME.tmpPID`) carries the process id, so two processes writing the same file do not share
/// one; a crash can leave it behind, and a run directory's start removes such leftovers
/// (`train::rundir::remove_stale_temp_files`).
pub fn write_atomic_with(path: &Path, write: impl FnOnce(&mut BufWriter<File>) -> Result<()>) -> Result<()> {
    let dir = parent_dir(path);
    let name = path.file_name().ok_or_else(|| anyhow!("{} has no file name", path.display()))?;
    let tmp = dir.join(format!(".{}.tmp{}", name.to_string_lossy(), std::process::id()));
    let result = (|| -> Result<()> {
        let file = File::create(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
        let mut w = BufWriter::with_capacity(1 << 20, file);
        write(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)?;
        File::open(&dir)?.sync_all()?;
        Ok(())
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.with_context(|| format!("cannot write {}", path.display()))
}

/// The directory a file at `path` lives in (`.` for a bare file name).
pub(crate) fn parent_dir(path: &Path) -> PathBuf {
    path.parent().filter(|d| !d.as_os_str().is_empty()).map_or_else(|| PathBuf::from("."), Path::to_path_buf)
}

/// The file that a write meant for `path` replaces: `path` itself when nothing or a regular file
/// is there, the symlink's final target when `path` is one (so the link survives). Refused,
/// naming `path`: a directory, fifo, socket or device, directly or through a symlink, and a
/// symlink to nothing. (What is at `path` can still change between this check and the caller's
/// rename; the check is against mistakes, not against another process.)
pub fn write_target(path: &Path) -> Result<PathBuf> {
    let stat = match std::fs::symlink_metadata(path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(path.to_path_buf()),
        Err(e) => return Err(e).with_context(|| format!("cannot stat {}", path.display())),
        Ok(stat) => stat,
    };
    let (target, stat) = if stat.file_type().is_symlink() {
        let link = std::fs::read_link(path).map(|l| l.display().to_string()).unwrap_or_default();
        let target = std::fs::canonicalize(path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => anyhow!("{} is a symlink to {link}, which does not exist", path.display()),
            _ => anyhow!("{} is a symlink to {link}, which cannot be resolved: {e}", path.display()),
        })?;
        let stat = std::fs::metadata(&target).with_context(|| format!("cannot stat {}", target.display()))?;
        (target, stat)
    } else {
        (path.to_path_buf(), stat)
    };
    if !stat.is_file() {
        let what = file_kind(&stat.file_type());
        let what =
            if target != path { format!("a symlink to {}, which is {what}", target.display()) } else { what.into() };
        bail!("{} is {what}, not a regular file: refusing to replace it", path.display());
    }
    Ok(target)
}

/// What a file that is not a regular file is, in words ("a fifo").
pub(crate) fn file_kind(t: &std::fs::FileType) -> &'static str {
    use std::fs::FileType;
    use std::os::unix::fs::FileTypeExt;
    let kinds = [
        (FileType::is_dir as fn(&FileType) -> bool, "a directory"),
        (FileType::is_fifo, "a fifo"),
        (FileType::is_socket, "a socket"),
        (FileType::is_char_device, "a character device"),
        (FileType::is_block_device, "a block device"),
        (FileType::is_symlink, "a symlink"),
        (FileType::is_file, "a regular file"),
    ];
    kinds.into_iter().find(|(is, _)| is(t)).map_or("neither a file nor a directory", |(_, name)| name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failed_write_leaves_the_old_file_and_no_temporary() {
        let dir = std::env::temp_dir().join(format!("moderate-atomic-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("f.txt");
        write_atomic(&path, b"old").unwrap();
        let err = write_atomic_with(&path, |w| {
            w.write_all(b"half of the new")?;
            anyhow::bail!("the writer failed")
        })
        .unwrap_err();
        assert!(format!("{err:#}").contains("cannot write") && format!("{err:#}").contains("the writer failed"));
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        let names: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, vec![std::ffi::OsString::from("f.txt")], "the temporary file is removed");
        write_atomic(&path, b"new").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
