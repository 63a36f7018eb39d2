//! The run directory as a resource that one trainer owns: an exclusive lock for the whole of a
//! `train` or `--resume`, removal of the temporary files a killed writer left, atomic writes of
//! the small files (`config.toml`, `summary.json`, rewritten logs), and the check that a
//! checkpoint belongs to the run's `config.toml`.
//!
//! The lock is `flock(2)` on the run directory itself and on `RUN_DIR/.lock` (through
//! `File::try_lock`): the kernel releases both when the process dies, however it dies, so a
//! stale lock can not outlive its trainer. The directory's lock is the one a removed or replaced
//! `.lock` cannot sidestep; the file's is the documented contract for other tools, and the lock
//! where a filesystem has no locks on directories (NFS emulates flock with POSIX locks, which a
//! directory opened read-only cannot take). `eval`
//! and `export` read checkpoints without it (checkpoints are replaced by rename, never rewritten
//! in place). Every temporary file is named `.NAME.tmpPID` next to its target, so whoever holds
//! the lock knows that any such file is a leftover.
//!
//! Not here: the log formats (`metrics.rs`), the checkpoint format (`checkpoint.rs`). Next to
//! read: `signals.rs`.

use crate::config::{TrainConfig, FIELD_NAMES};
use crate::metrics::RunLog;
use crate::tensorboard::TB_DIR;
use anyhow::{Context, Result};
use std::fs::{File, OpenOptions, TryLockError};
use std::io::Write;
use std::path::{Path, PathBuf};

/// The lock file's name inside the run directory.
pub const LOCK_FILE: &str = ".lock";

/// The files a run writes besides `config.toml`; one of them in a directory without a
/// `config.toml` means the directory is not ours, and starting a run there would clobber it.
pub const OUTPUTS: [&str; 7] = [
    RunLog::METRICS_CSV,
    RunLog::METRICS_JSONL,
    RunLog::EVALUATIONS_CSV,
    RunLog::BIAS_CSV,
    "summary.json",
    "checkpoints/latest.safetensors",
    TB_DIR,
];

/// The error of a directory that another trainer holds (`sweep run` skips such a run rather
/// than calling it failed).
#[derive(Debug)]
pub struct InUse(pub String);

impl std::fmt::Display for InUse {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for InUse {}

/// Held for as long as a trainer uses the directory; dropping it (or dying) releases the lock.
#[derive(Debug)]
pub struct RunDirLock {
    _file: File,
    /// The directory, locked too where its filesystem can lock directories.
    _dir: Option<File>,
}

/// `try_lock` of `file`, tried again for half a second while another process holds it: `sweep
/// status` tests the lock with a shared lock held for an instant, and a trainer starting in that
/// instant must not call the directory in use.
fn try_lock_for_a_moment(file: &File) -> std::result::Result<(), TryLockError> {
    let mut attempt = file.try_lock();
    let deadline = std::time::Instant::now() + std::time::Duration::from_millis(500);
    while matches!(attempt, Err(TryLockError::WouldBlock)) && std::time::Instant::now() < deadline {
        std::thread::sleep(std::time::Duration::from_millis(20));
        attempt = file.try_lock();
    }
    attempt
}

/// Whether a trainer holds `dir`: its directory lock, or its `.lock` (a shared lock of each,
/// taken and dropped at once).
pub fn is_locked(dir: &Path) -> Result<bool> {
    let held = |file: &File, what: &Path| match file.try_lock_shared() {
        Ok(()) => Ok(false),
        Err(TryLockError::WouldBlock) => Ok(true),
        Err(TryLockError::Error(e)) => Err(e).with_context(|| format!("cannot test the lock {}", what.display())),
    };
    // A filesystem without locks on directories answers with an error: the file's lock decides.
    if File::open(dir).is_ok_and(|d| matches!(held(&d, dir), Ok(true))) {
        return Ok(true);
    }
    let path = dir.join(LOCK_FILE);
    match File::open(&path) {
        Ok(f) => held(&f, &path),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(false),
        Err(e) => Err(e).with_context(|| format!("cannot open {}", path.display())),
    }
}

/// Takes the exclusive lock of `dir` (which must exist), waiting half a second at most: a
/// directory another process trains is refused, naming that process.
pub fn lock(dir: &Path) -> Result<RunDirLock> {
    let path = dir.join(LOCK_FILE);
    let in_use = || {
        let holder = std::fs::read_to_string(&path)
            .ok()
            .and_then(|s| s.trim().parse::<u32>().ok())
            .map_or(String::new(), |pid| format!(" (process {pid})"));
        let (d, p) = (dir.display(), path.display());
        InUse(format!(
            "{d} is in use by another trainer{holder}: {p} is locked; \
         wait for it to finish or stop it (a directory is trained by one process at a time)"
        ))
    };
    let dir_file = File::open(dir).with_context(|| format!("cannot open the run directory {}", dir.display()))?;
    let dir_lock = match try_lock_for_a_moment(&dir_file) {
        Ok(()) => Some(dir_file),
        Err(TryLockError::WouldBlock) => return Err(in_use().into()),
        // No locks on directories here (see the module doc): the file's lock alone holds.
        Err(TryLockError::Error(_)) => None,
    };
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .with_context(|| format!("cannot open the lock file {}", path.display()))?;
    match try_lock_for_a_moment(&file) {
        Ok(()) => {}
        Err(TryLockError::WouldBlock) => return Err(in_use().into()),
        Err(TryLockError::Error(e)) => return Err(e).with_context(|| format!("cannot lock {}", path.display())),
    }
    // The holder's pid, only for the message above; the lock itself is the flock.
    file.set_len(0)
        .and_then(|_| writeln!(file, "{}", std::process::id()))
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(RunDirLock { _file: file, _dir: dir_lock })
}

/// A temporary file of ours: `.NAME.tmpPID` (checkpoints, `atomic_write`), or the
/// `NAME.resume.tmp` of builds before that naming.
fn is_temp_name(name: &str) -> bool {
    let ours = name.starts_with('.')
        && name.rsplit_once(".tmp").is_some_and(|(_, pid)| !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit()));
    ours || name.ends_with(".resume.tmp")
}

/// Removes the temporary files in `dir`, `dir/checkpoints` and the seed directories of
/// `dir/tb` (call it under the lock: then no writer is alive to own them). Returns what it
/// removed.
pub fn remove_stale_temp_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut removed = vec![];
    let tb = read_dir_if_any(&dir.join(TB_DIR))?.into_iter().flatten().filter_map(|e| e.ok());
    let seed_dirs: Vec<PathBuf> = tb.filter(|e| e.file_type().is_ok_and(|t| t.is_dir())).map(|e| e.path()).collect();
    for d in [dir.to_path_buf(), dir.join("checkpoints")].into_iter().chain(seed_dirs) {
        let Some(entries) = read_dir_if_any(&d)? else { continue };
        for entry in entries {
            let entry = entry.with_context(|| format!("cannot list {}", d.display()))?;
            let is_file = entry.file_type().is_ok_and(|t| t.is_file());
            if is_file && entry.file_name().to_str().is_some_and(is_temp_name) {
                let path = entry.path();
                std::fs::remove_file(&path)
                    .with_context(|| format!("cannot remove the stale temporary file {}", path.display()))?;
                removed.push(path);
            }
        }
    }
    Ok(removed)
}

/// The entries of the directory `d`, `None` where it does not exist.
fn read_dir_if_any(d: &Path) -> Result<Option<std::fs::ReadDir>> {
    match std::fs::read_dir(d) {
        Ok(entries) => Ok(Some(entries)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("cannot list {}", d.display())),
    }
}

/// Whether `dir` is a run directory: it holds `config.toml` and the lock file or an output
/// (builds before the lock wrote no `.lock`). A `config.toml` alone is some other project's.
pub fn is_run_dir(dir: &Path) -> bool {
    dir.join("config.toml").is_file() && (dir.join(LOCK_FILE).exists() || existing_output(dir).is_some())
}

/// `path` with the part of it that exists resolved (symlinks, `..`), the rest as given.
fn resolved(path: &Path) -> Option<PathBuf> {
    let absolute = std::path::absolute(path).ok()?;
    let existing = absolute.ancestors().find(|a| a.exists())?;
    let rest = absolute.strip_prefix(existing).ok()?.to_path_buf();
    Some(std::fs::canonicalize(existing).ok()?.join(rest))
}

/// The run directory that `path` is, or lies inside, for `report --out`: a report is never
/// written into a run, where only training writes. `path` need not exist.
pub fn run_dir_containing(path: &Path) -> Option<PathBuf> {
    resolved(path)?.ancestors().find(|a| is_run_dir(a)).map(Path::to_path_buf)
}

/// The run directory whose own file `path` is (`config.toml`, the lock, a log, `summary.json`,
/// a temporary file, anything under `checkpoints/` or `tb/`), for `export --out`: an export may
/// go beside a run's files but never in place of one, nor among those training manages.
pub fn run_owning(path: &Path) -> Option<PathBuf> {
    let path = resolved(path)?;
    let run = path.ancestors().find(|a| is_run_dir(a))?;
    let inside = path.strip_prefix(run).ok()?;
    let first = inside.components().next().map(|c| c.as_os_str().to_string_lossy().into_owned());
    let owned = match first.as_deref() {
        None | Some("checkpoints") | Some(TB_DIR) => true,
        Some(name) => {
            inside.components().count() == 1
                && (name == "config.toml" || name == LOCK_FILE || OUTPUTS.contains(&name) || is_temp_name(name))
        }
    };
    owned.then(|| run.to_path_buf())
}

/// The first file of [`OUTPUTS`] that exists in `dir`.
pub fn existing_output(dir: &Path) -> Option<&'static str> {
    OUTPUTS.into_iter().find(|f| dir.join(f).exists())
}

/// Every field (in declaration order) whose value differs between the checkpoint's config and
/// the run's `config.toml`, except those in `skip`, as `field: checkpoint X, config.toml Y`.
pub fn config_differences(checkpoint: &TrainConfig, run: &TrainConfig, skip: &[&str]) -> Vec<String> {
    named_config_differences(("checkpoint", checkpoint), ("config.toml", run), skip)
}

/// [`config_differences`] of two configs named as given: `field: NAME_A X, NAME_B Y`.
pub fn named_config_differences(
    (name_a, a): (&str, &TrainConfig),
    (name_b, b): (&str, &TrainConfig),
    skip: &[&str],
) -> Vec<String> {
    let (a, b) = (serde_json::to_value(a), serde_json::to_value(b));
    let (Ok(serde_json::Value::Object(a)), Ok(serde_json::Value::Object(b))) = (a, b) else {
        unreachable!("a TrainConfig serialises to a JSON object")
    };
    let shown = |v: Option<&serde_json::Value>| v.map_or("(unset)".to_string(), |v| v.to_string());
    FIELD_NAMES
        .iter()
        .filter(|f| !skip.contains(f) && a.get(**f) != b.get(**f))
        .map(|f| format!("{f}: {name_a} {}, {name_b} {}", shown(a.get(*f)), shown(b.get(*f))))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temp_names() {
        for n in [".latest.safetensors.tmp123", ".config.toml.tmp9", "metrics.resume.tmp"] {
            assert!(is_temp_name(n), "{n}");
        }
        for n in ["latest.safetensors", ".lock", "notes.tmp", ".x.tmp", ".x.tmpabc", "metrics.csv"] {
            assert!(!is_temp_name(n), "{n}");
        }
    }

    #[test]
    fn stale_temp_files_of_the_event_files_are_removed_and_tb_is_an_output() {
        let dir = tempfile::tempdir().unwrap();
        let seed = dir.path().join(TB_DIR).join("seed_3");
        std::fs::create_dir_all(&seed).unwrap();
        assert_eq!(existing_output(dir.path()), Some(TB_DIR));
        let (stale, kept) = (seed.join(".events.out.tfevents.1.h.2.0.tmp77"), seed.join("events.out.tfevents.1.h.2.0"));
        std::fs::write(&stale, b"").unwrap();
        std::fs::write(&kept, b"").unwrap();
        assert_eq!(remove_stale_temp_files(dir.path()).unwrap(), vec![stale.clone()]);
        assert!(!stale.exists() && kept.exists());
    }

    #[test]
    fn a_path_inside_a_run_directory_is_found_through_symlinks_and_missing_parts() {
        let root = tempfile::tempdir().unwrap();
        let run = std::fs::canonicalize(root.path()).unwrap().join("run");
        std::fs::create_dir_all(run.join("checkpoints")).unwrap();
        std::fs::write(run.join("config.toml"), "").unwrap();
        // A config.toml alone is not a run.
        assert_eq!(run_dir_containing(&run.join("report")), None);
        std::fs::write(run.join(LOCK_FILE), "").unwrap();
        for inside in [
            run.clone(),
            run.join("report/a/b"),
            run.join("checkpoints"),
            run.join("config.toml"),
            run.join("checkpoints/../metrics.csv"),
        ] {
            assert_eq!(run_dir_containing(&inside), Some(run.clone()), "{}", inside.display());
        }
        let link = root.path().join("link");
        std::os::unix::fs::symlink(&run, &link).unwrap();
        assert_eq!(run_dir_containing(&link.join("rep")), Some(run.clone()));
        assert_eq!(run_dir_containing(&root.path().join("elsewhere/rep")), None);
        assert_eq!(run_dir_containing(&run.join("../beside")), None);
        // The run's own files, against a new file beside them.
        for own in [
            "config.toml",
            ".lock",
            "metrics.csv",
            "summary.json",
            ".summary.json.tmp12",
            "checkpoints/x",
            "tb/seed_0/y",
            "bias.csv",
        ] {
            assert_eq!(run_owning(&link.join(own)), Some(run.clone()), "{own}");
        }
        for beside in ["actor.safetensors", "exports/actor.onnx", "../elsewhere.safetensors"] {
            assert_eq!(run_owning(&run.join(beside)), None, "{beside}");
        }
    }

    #[test]
    fn the_lock_is_exclusive_and_released_on_drop() {
        let dir = tempfile::tempdir().unwrap();
        let held = lock(dir.path()).unwrap();
        let err = lock(dir.path()).unwrap_err().to_string();
        assert!(err.contains("in use") && err.contains(&format!("process {}", std::process::id())), "{err}");
        drop(held);
        lock(dir.path()).unwrap();
    }

    #[test]
    fn differences_name_each_field_and_skip_steps() {
        let a = crate::config::default_config(crate::config::Algo::Sac, "Hopper-v4");
        let mut b = a.clone();
        b.steps += 1;
        assert!(config_differences(&a, &b, &["steps"]).is_empty());
        b.actor_hidden = vec![64, 64];
        b.gamma = 0.9;
        let d = config_differences(&a, &b, &["steps"]);
        assert_eq!(d.len(), 2, "{d:?}");
        assert!(d.iter().any(|l| l.starts_with("actor_hidden:") && l.contains("[64,64]")), "{d:?}");
        assert!(d.iter().any(|l| l.starts_with("gamma:") && l.contains("0.9")), "{d:?}");
    }
}
