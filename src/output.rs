//! The commands' standard output. A leaf module, so that every command (train, sweep, report,
//! env, ...) prints the same way without importing the CLI that dispatches to it.

use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};

/// Set when a write to stdout found its reader gone; `main` then exits quietly.
static STDOUT_CLOSED: AtomicBool = AtomicBool::new(false);

/// The process's stdout for the commands' output (`writeln!(Stdout, ..)?`). `println!` panics
/// when the reader has closed the pipe (Rust ignores SIGPIPE); this returns the error instead
/// and notes it, so `main` can tell a closed stdout from a failure. The standard stdout's line
/// buffering is kept, so the error comes at the line that could not be written.
pub struct Stdout;

impl Stdout {
    fn note<T>(r: std::io::Result<T>) -> std::io::Result<T> {
        if r.as_ref().is_err_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe) {
            STDOUT_CLOSED.store(true, Ordering::Relaxed);
        }
        r
    }
}

impl Write for Stdout {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        Stdout::note(std::io::stdout().write(buf))
    }
    fn write_all(&mut self, buf: &[u8]) -> std::io::Result<()> {
        Stdout::note(std::io::stdout().write_all(buf))
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Stdout::note(std::io::stdout().flush())
    }
}

/// Whether a write through [`Stdout`] found its reader gone (a command whose output was piped
/// into `head`, say): the error that followed is not a failure of the command.
pub fn stdout_closed() -> bool {
    STDOUT_CLOSED.load(Ordering::Relaxed)
}
