//! A persistent cache of compiled programs, on when `GRAPHS_COMPILE_CACHE` names a directory:
//! a compile whose program text, compile options, plugin, `XLA_FLAGS` and CPU are those of an
//! earlier one loads that one's executable (`PJRT_Executable_DeserializeAndLoad`) instead of
//! compiling again. XLA:CPU spends seconds compiling an update step and microseconds loading
//! it, and a process that trains, resumes and evaluates the same run compiles the same programs
//! each time (as JAX's persistent compilation cache does for it).
//!
//! An entry holds everything its key was made of, compared byte for byte on load, so a hash
//! collision is a miss, never a wrong program. The CPU is part of the key because XLA:CPU
//! compiles for the host's instruction set: a directory shared by different machines must not
//! hand one machine's code to another. Entries are written atomically (a temporary file and a
//! rename), so processes may share a directory, and a program is compiled by one of them at a
//! time (a lock file beside its entry), so that the others load it; anything unreadable or
//! refused by the plugin is a miss and is compiled (and written) again. Nothing is ever
//! evicted: delete the directory to empty it.

use std::collections::hash_map::DefaultHasher;
use std::hash::Hasher;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;

/// The environment variable naming the cache directory.
pub const CACHE_ENV: &str = "GRAPHS_COMPILE_CACHE";

/// First line of every entry; a change of layout changes it, and older entries then miss.
const MAGIC: &[u8] = b"graphs compiled program v1\n";

/// The cache directory, when on.
pub(super) fn cache_dir() -> Option<PathBuf> {
    std::env::var_os(CACHE_ENV).filter(|v| !v.is_empty()).map(PathBuf::from)
}

/// What a compiled program depends on besides its text and options: the plugin (its path,
/// size and modification time, so that `scripts/setup` installing another build misses),
/// `XLA_FLAGS`, and the CPU (model and feature flags).
fn environment(plugin: &Path) -> Vec<u8> {
    static PROCESS: OnceLock<String> = OnceLock::new();
    let process = PROCESS.get_or_init(|| {
        let mut e = format!("XLA_FLAGS {:?}\n", std::env::var("XLA_FLAGS").ok());
        let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        for field in ["model name", "flags"] {
            if let Some(line) = cpuinfo.lines().find(|l| l.starts_with(field)) {
                e.push_str(line);
                e.push('\n');
            }
        }
        e
    });
    let mut e = format!("plugin {}\n", plugin.display());
    if let Ok(m) = std::fs::metadata(plugin) {
        let modified = m.modified().ok().and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok());
        e.push_str(&format!("plugin size {} modified {:?}\n", m.len(), modified));
    }
    e.push_str(process);
    e.into_bytes()
}

/// One program's key material and the name of its entry in the cache directory.
pub(super) struct Entry {
    path: PathBuf,
    /// Everything the key is made of, as stored at the head of the entry.
    head: Vec<u8>,
}

impl Entry {
    pub(super) fn new(dir: &Path, plugin: &Path, options: &[u8], program: &str) -> Entry {
        let mut head = MAGIC.to_vec();
        for part in [&environment(plugin)[..], options, program.as_bytes()] {
            head.extend_from_slice(&(part.len() as u64).to_le_bytes());
            head.extend_from_slice(part);
        }
        // Two independent 64-bit hashes name the file; the head decides a hit.
        Entry { path: dir.join(format!("{}.xla", digest(&head))), head }
    }

    /// The serialized executable of this program, if the cache holds it.
    pub(super) fn load(&self) -> Option<Vec<u8>> {
        let bytes = std::fs::read(&self.path).ok()?;
        let rest = bytes.strip_prefix(self.head.as_slice())?;
        // A damaged executable might still load and then run wrong code: its digest decides.
        let (sum, exe) = rest.split_at_checked(32)?;
        (sum == digest(exe).as_bytes() && !exe.is_empty()).then(|| exe.to_vec())
    }

    /// Waits until no other compile of this program runs, in this process or in another one
    /// sharing the directory, and holds the others off until the returned lock drops: the
    /// first compiles and stores, the others then load its entry instead of compiling the same
    /// program at the same time (test threads, side-by-side runs of one plan). `None` where no
    /// lock can be had (a read-only directory): then a program may be compiled twice, no worse.
    pub(super) fn compiling(&self) -> Option<std::fs::File> {
        let dir = self.path.parent()?;
        let name = self.path.file_name()?.to_string_lossy().into_owned();
        std::fs::create_dir_all(dir).ok()?;
        let lock = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(dir.join(format!(".{name}.lock")))
            .ok()?;
        lock.lock().ok()?;
        Some(lock)
    }

    /// Stores `executable` (serialized); a cache that cannot be written is only a slower one.
    pub(super) fn store(&self, executable: &[u8]) {
        // Unique per process and per store: threads of one process (seed groups) may compile the
        // same program at once.
        static STORES: AtomicU64 = AtomicU64::new(0);
        let Some(dir) = self.path.parent() else { return };
        let tmp = dir.join(format!(
            ".{}.tmp{}.{}",
            self.path.file_name().map_or_else(String::new, |n| n.to_string_lossy().into_owned()),
            std::process::id(),
            STORES.fetch_add(1, Ordering::Relaxed)
        ));
        let written = std::fs::create_dir_all(dir)
            .and_then(|_| std::fs::File::create(&tmp))
            .and_then(|mut f| {
                f.write_all(&self.head)?;
                f.write_all(digest(executable).as_bytes())?;
                f.write_all(executable)
            })
            .and_then(|_| std::fs::rename(&tmp, &self.path));
        if written.is_err() {
            let _ = std::fs::remove_file(&tmp);
        }
    }
}

/// Two independent 64-bit hashes (SipHash, FNV-1a) of `bytes`, as 32 hex digits.
fn digest(bytes: &[u8]) -> String {
    let mut sip = DefaultHasher::new();
    sip.write(bytes);
    let fnv = bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3));
    format!("{:016x}{fnv:016x}", sip.finish())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_entry_is_found_only_for_the_same_program_and_options() {
        let dir = std::env::temp_dir().join(format!("graphs-cache-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let plugin = Path::new("/nonexistent/plugin.so");
        let a = Entry::new(&dir, plugin, b"opts", "module @a {}");
        assert!(a.load().is_none(), "an empty cache misses");
        a.store(b"compiled a");
        assert_eq!(a.load().as_deref(), Some(&b"compiled a"[..]));
        assert!(Entry::new(&dir, plugin, b"opts", "module @b {}").load().is_none(), "another program misses");
        assert!(Entry::new(&dir, plugin, b"other", "module @a {}").load().is_none(), "other options miss");
        // An entry whose head differs (a collision, or a damaged file) is a miss, not a hit, and
        // so is one whose executable no longer matches its digest.
        let good = std::fs::read(&a.path).unwrap();
        std::fs::write(&a.path, b"graphs compiled program v1\nsomething else").unwrap();
        assert!(a.load().is_none());
        let mut flipped = good.clone();
        *flipped.last_mut().unwrap() ^= 1;
        std::fs::write(&a.path, &flipped).unwrap();
        assert!(a.load().is_none());
        std::fs::write(&a.path, &good).unwrap();
        assert_eq!(a.load().as_deref(), Some(&b"compiled a"[..]));
        let names: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names.len(), 1, "no temporary file is left: {names:?}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
