//! The worker process: started with the Python of [`python`], spoken to in frames over its
//! stdin and stdout; its stderr is kept (the last lines) to name what went wrong when it dies.

use super::{PROTOCOL, PYTHON_ENV};
use anyhow::{bail, Context, Result};
use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::sync::{Arc, Mutex};

pub(super) const MAKE: u8 = 1;
pub(super) const RESET: u8 = 2;
pub(super) const STEP: u8 = 3;
const HELLO: u8 = 4;
pub(super) const SET_STATE: u8 = 5;
pub(super) const RENDER: u8 = 6;

/// The worker's source, run with `python -c`, so a binary needs no file of the repository.
const SOURCE: &str = include_str!("worker.py");

/// How many of the worker's last stderr lines are kept.
const STDERR_LINES: usize = 40;

/// The environment variable with the seconds a reply may take before the worker counts as hung.
pub const TIMEOUT_ENV: &str = "MODERATE_GYM_TIMEOUT_S";
/// Its default: far above any step or reset, above a slow first `make` (imports, model files).
const DEFAULT_TIMEOUT_S: f64 = 120.0;

fn timeout() -> std::time::Duration {
    let s = std::env::var(TIMEOUT_ENV).ok().and_then(|v| v.parse::<f64>().ok()).filter(|s| *s > 0.0);
    std::time::Duration::from_secs_f64(s.unwrap_or(DEFAULT_TIMEOUT_S))
}

/// The Python to run the worker with where the run names none: `MODERATE_GYM_PYTHON`, else the
/// virtual environment `scripts/setup` makes in the deps directory.
pub(super) fn default_python() -> PathBuf {
    match std::env::var_os(PYTHON_ENV).filter(|v| !v.is_empty()) {
        Some(p) => PathBuf::from(p),
        None => crate::deps_dir().join("gym-python/bin/python"),
    }
}

pub(super) struct Worker {
    /// The Python it runs with, and what it reported at start (for the run's records).
    pub(super) python: PathBuf,
    pub(super) facts: serde_json::Value,
    child: Child,
    stdin: ChildStdin,
    stdout: ChildStdout,
    stderr: Arc<Mutex<VecDeque<String>>>,
    /// Set once a call failed on the pipes: the worker is gone for good.
    broken: bool,
}

impl Worker {
    /// Starts the worker and checks its protocol version and that it imports Gymnasium.
    pub(super) fn start(python: &std::path::Path) -> Result<Worker> {
        if !python.exists() {
            bail!(
                "the Python for gym: envs, {}, does not exist: run scripts/setup (it makes .deps/gym-python), \
                 or set {PYTHON_ENV} to a Python that has gymnasium",
                python.display()
            );
        }
        let mut child = Command::new(python)
            .args(["-u", "-W", "ignore", "-c", SOURCE])
            // Frames for videos come from MuJoCo's headless EGL context, as the built-in
            // tasks' do (a user's own setting wins).
            .env("MUJOCO_GL", std::env::var_os("MUJOCO_GL").unwrap_or_else(|| "egl".into()))
            // pygame (classic-control frames) without a display, and without its greeting.
            .env("SDL_VIDEODRIVER", std::env::var_os("SDL_VIDEODRIVER").unwrap_or_else(|| "dummy".into()))
            .env("PYGAME_HIDE_SUPPORT_PROMPT", "1")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("could not start the Gymnasium worker with {}", python.display()))?;
        let stderr = Arc::new(Mutex::new(VecDeque::new()));
        let lines = child.stderr.take().expect("piped stderr");
        let keep = stderr.clone();
        std::thread::Builder::new()
            .name("gym-worker-stderr".into())
            .spawn(move || {
                for line in BufReader::new(lines).lines() {
                    let Ok(line) = line else { break };
                    let mut k = keep.lock().unwrap_or_else(|e| e.into_inner());
                    if k.len() == STDERR_LINES {
                        k.pop_front();
                    }
                    k.push_back(line);
                }
            })
            .context("could not start the thread reading the Gymnasium worker's stderr")?;
        let stdin = child.stdin.take().expect("piped stdin");
        let stdout = child.stdout.take().expect("piped stdout");
        let facts = serde_json::json!({"python": python.display().to_string()});
        let mut w = Worker { python: python.to_path_buf(), facts, child, stdin, stdout, stderr, broken: false };
        let hello = w.call(HELLO, &[]).with_context(|| format!("the Gymnasium worker of {}", python.display()))?;
        let version = u32::from_le_bytes(hello.get(..4).context("a short hello")?.try_into().expect("4 bytes"));
        if version != PROTOCOL {
            bail!("the Gymnasium worker of {} speaks protocol {version}, this binary {PROTOCOL}", python.display());
        }
        if let Ok(serde_json::Value::Object(versions)) = serde_json::from_slice(&hello[4..]) {
            for (k, v) in versions {
                w.facts[if k == "python" { "python_version".to_string() } else { k }] = v;
            }
        }
        Ok(w)
    }

    pub(super) fn is_alive(&mut self) -> bool {
        !self.broken && matches!(self.child.try_wait(), Ok(None))
    }

    /// One request and its reply; a Python exception is an error with its last line, a dead
    /// worker one with how it ended and the last line it wrote.
    pub(super) fn call(&mut self, op: u8, fields: &[u8]) -> Result<Vec<u8>> {
        if self.broken {
            bail!("the Gymnasium worker is gone ({})", self.ended());
        }
        match self.exchange(op, fields) {
            Ok((0, payload)) => Ok(payload),
            Ok((_, payload)) => bail!("Python raised {}", String::from_utf8_lossy(&payload)),
            Err(e) => {
                self.broken = true;
                bail!("the Gymnasium worker died: {} (the pipe said: {e})", self.ended())
            }
        }
    }

    fn exchange(&mut self, op: u8, fields: &[u8]) -> std::io::Result<(u8, Vec<u8>)> {
        let mut frame = Vec::with_capacity(5 + fields.len());
        frame.extend_from_slice(&(1 + fields.len() as u32).to_le_bytes());
        frame.push(op);
        frame.extend_from_slice(fields);
        self.stdin.write_all(&frame)?;
        self.stdin.flush()?;
        let deadline = std::time::Instant::now() + timeout();
        let mut head = [0u8; 4];
        self.read_until(&mut head, deadline)?;
        let len = u32::from_le_bytes(head) as usize;
        if len == 0 {
            return Err(std::io::Error::other("an empty frame"));
        }
        let mut body = vec![0u8; len];
        self.read_until(&mut body, deadline)?;
        Ok((body[0], body.split_off(1)))
    }

    /// Fills `buf` from the worker's stdout, waiting for each piece at most until `deadline`:
    /// a worker stuck in its env (an endless loop, a deadlock) is killed instead of hanging
    /// the run.
    fn read_until(&mut self, buf: &mut [u8], deadline: std::time::Instant) -> std::io::Result<()> {
        use std::os::fd::AsRawFd;
        let mut filled = 0;
        while filled < buf.len() {
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            let mut fd = libc::pollfd { fd: self.stdout.as_raw_fd(), events: libc::POLLIN, revents: 0 };
            // SAFETY: one valid pollfd, for the duration of the call.
            let ready = unsafe { libc::poll(&mut fd, 1, left.as_millis().min(i32::MAX as u128) as i32) };
            if ready < 0 {
                let e = std::io::Error::last_os_error();
                if e.kind() == std::io::ErrorKind::Interrupted {
                    continue;
                }
                return Err(e);
            }
            if ready == 0 {
                let _ = self.child.kill();
                return Err(std::io::Error::new(
                    std::io::ErrorKind::TimedOut,
                    format!("no reply within {:.0} s ({TIMEOUT_ENV}); the worker was killed", timeout().as_secs_f64()),
                ));
            }
            match self.stdout.read(&mut buf[filled..])? {
                0 => {
                    return Err(std::io::Error::new(std::io::ErrorKind::UnexpectedEof, "the worker closed its stdout"))
                }
                n => filled += n,
            }
        }
        Ok(())
    }

    /// How the worker ended and the last line it wrote to stderr.
    fn ended(&mut self) -> String {
        // The process may still be closing its pipes: give it a moment to be reaped.
        let mut status = None;
        for _ in 0..50 {
            if let Ok(Some(s)) = self.child.try_wait() {
                status = Some(s);
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        let how = match status {
            Some(s) => match (s.code(), std::os::unix::process::ExitStatusExt::signal(&s)) {
                (_, Some(sig)) => format!("killed by signal {sig}"),
                (Some(c), _) => format!("exited with status {c}"),
                _ => s.to_string(),
            },
            None => "still running, its pipes closed".to_string(),
        };
        // The stderr thread may not have read the last lines yet.
        std::thread::sleep(std::time::Duration::from_millis(50));
        let k = self.stderr.lock().unwrap_or_else(|e| e.into_inner());
        match k.iter().rev().find(|l| !l.trim().is_empty()) {
            Some(last) => format!("{how}; its last line: {}", last.trim()),
            None => how,
        }
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        // Closing stdin ends the worker's loop; reap it so no zombie stays.
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
