//! Stop requests from outside the process: SIGINT (Ctrl-C), SIGTERM (what schedulers,
//! `docker stop` and preemption send), SIGUSR1 (Slurm's `--signal=USR1@SECONDS` warning
//! before a time limit) and SIGHUP (the terminal or SSH session of the run went away). A
//! SIGHUP that the process started ignoring (`nohup`) stays ignored: the run was asked to
//! outlive its terminal. The handler only records the first signal; the host loop polls
//! [`pending`] before every step and between the updates of an update phase (however many
//! `gradient_steps` it has), so a signal that arrives during start-up (env creation,
//! compilation, loading a checkpoint) stops the run before its first step, and one during a
//! long phase after the update in progress. The run then checkpoints if it advanced (inside a
//! phase: with the updates done so far, and the resumed run does the rest of the phase first),
//! writes `summary.json` with `interrupted: true`, and the CLI exits with [`EXIT_INTERRUPTED`].
//!
//! A second SIGINT exits at once with [`EXIT_FORCED`], for a person who does not want to wait
//! for a compile or an evaluation to end; the last checkpoint stays valid (writes are atomic).
//! A repeated SIGTERM or SIGUSR1 does not: schedulers may deliver them more than once, and the
//! checkpoint is what they ask for.
//!
//! Not here: what stopping does (`train/mod.rs`, `run_until`). Next to read: `rundir.rs`.

use std::sync::atomic::{AtomicI32, Ordering};

/// Exit status of a run stopped by a signal after saving what it had: resumable with
/// `--resume`. 75 is `EX_TEMPFAIL` of sysexits.h ("try again later"), distinct from errors (1),
/// usage errors (2) and death by a signal (128 + n).
pub const EXIT_INTERRUPTED: u8 = 75;

/// Exit status after a second Ctrl-C: stopped at once, `summary.json` not updated. 128 + SIGINT,
/// the shell's convention for "killed by Ctrl-C".
pub const EXIT_FORCED: i32 = 130;

/// The first signal received, 0 while none.
static PENDING: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_signal(sig: libc::c_int) {
    // Only async-signal-safe work here: an atomic and _exit.
    if PENDING.compare_exchange(0, sig, Ordering::SeqCst, Ordering::SeqCst).is_err() && sig == libc::SIGINT {
        unsafe { libc::_exit(EXIT_FORCED) };
    }
}

/// Installs the handler for SIGINT, SIGTERM, SIGUSR1 and SIGHUP (replacing their default of
/// killing the process without a checkpoint), but not for SIGHUP where it is ignored already.
pub fn install() -> std::io::Result<()> {
    for sig in [libc::SIGINT, libc::SIGTERM, libc::SIGUSR1, libc::SIGHUP] {
        if sig == libc::SIGHUP && ignored(sig)? {
            continue;
        }
        // SAFETY: a zeroed sigaction is valid; the handler only touches an atomic and _exit.
        // SA_RESTART keeps blocking reads and writes elsewhere from failing with EINTR.
        let rc = unsafe {
            let mut sa: libc::sigaction = std::mem::zeroed();
            sa.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
            sa.sa_flags = libc::SA_RESTART;
            libc::sigemptyset(&mut sa.sa_mask);
            libc::sigaction(sig, &sa, std::ptr::null_mut())
        };
        if rc != 0 {
            return Err(std::io::Error::last_os_error());
        }
    }
    Ok(())
}

/// Whether the process ignores `sig` (its disposition is `SIG_IGN`, as `nohup` leaves SIGHUP).
fn ignored(sig: libc::c_int) -> std::io::Result<bool> {
    // SAFETY: a null new action only reads the current one into `old`.
    let mut old: libc::sigaction = unsafe { std::mem::zeroed() };
    if unsafe { libc::sigaction(sig, std::ptr::null(), &mut old) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(old.sa_sigaction == libc::SIG_IGN)
}

/// The name of the first stop signal received (`SIGTERM`), if any.
pub fn pending() -> Option<&'static str> {
    match PENDING.load(Ordering::SeqCst) {
        0 => None,
        libc::SIGINT => Some("SIGINT"),
        libc::SIGTERM => Some("SIGTERM"),
        libc::SIGUSR1 => Some("SIGUSR1"),
        libc::SIGHUP => Some("SIGHUP"),
        _ => Some("a signal"),
    }
}

/// The CLI's error for a run that stopped on a signal; `main` maps it to [`EXIT_INTERRUPTED`].
#[derive(Debug)]
pub struct Interrupted {
    /// The signal's name.
    pub signal: String,
    /// The step the run stopped at.
    pub step: u64,
    /// The run directory.
    pub dir: std::path::PathBuf,
    /// The command that continues it, when not `moderate train --resume DIR`.
    pub resume_with: Option<String>,
}

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let resume =
            self.resume_with.clone().unwrap_or_else(|| format!("moderate train --resume {}", self.dir.display()));
        write!(f, "interrupted by {} at step {}: continue with `{resume}`", self.signal, self.step)
    }
}

impl std::error::Error for Interrupted {}
