//! The Slurm harness of the integration tests: a real one-node Slurm cluster (slurmctld,
//! slurmd and munged from Debian's packages), started by a test and stopped when its guard
//! drops. A test file includes it with `mod slurm;` and starts a cluster with
//!
//! ```ignore
//! let Some(cluster) = slurm::Cluster::start_or_skip() else { return };
//! ```
//!
//! What lives here: installing the packages when they are missing, the private configuration
//! under a temp dir (`SLURM_CONF` points there; nothing is written to `/etc/slurm`), a private
//! munge key and socket, free ports, the daemons' start and their stop by PID, and thin
//! wrappers over the client commands (sbatch, squeue, scontrol, scancel) that the tests need
//! (`install.rs`: the packages and programs; `clients.rs`: the client commands).
//! What does not: slurmdbd and sacct (job states come from squeue, which keeps finished jobs
//! for `MinJobAge` = 600 s), cgroups, anything about `moderate sweep` itself. The smoke tests
//! of this harness are in `tests/integration/slurm_cluster.rs`.
//!
//! Deliberate departures from a production cluster, to keep tests short: `cred_expire` is
//! 10 s ([`CRED_EXPIRE_S`]; Slurm's default 120 s is also how long a requeued job waits before
//! it may start again) and the scheduler passes run every 2 s ([`SCHED_INTERVAL_S`]; default
//! 60 s). With Slurm's defaults a requeued job restarts 2 to 3 minutes after the requeue.
//! proctrack/linuxproc: a process that a job's script leaves running when the script exits is
//! no longer tracked; [`Cluster::job_processes`] finds such processes, and stop kills them.
//!
//! Requirements: root, and apt-get when the packages are missing. Where one is missing the
//! harness fails the test with a message naming it, unless `MODERATE_SKIP_SLURM=1` is set: then
//! every Slurm test prints that it is skipped and returns early.
//!
//! One cluster at a time per test binary: the guard holds a process-wide mutex, so tests that
//! run on parallel threads take turns. Separate test binaries (or cargo invocations) get
//! separate dirs, ports and munge keys, so their clusters can coexist on one machine.
//!
//! The binary's Slurm scenarios (`slurm_cluster.rs`, `sweep_slurm.rs`) run in turn inside one
//! test, [`in_turn`]: as tests of their own they took a test thread each while they waited on
//! the mutex, so that for the two minutes their cluster mostly sleeps (waiting on the daemons)
//! three of the four test threads did nothing and a core of the two idled.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::ffi::OsStr;
use std::fs;
use std::io::Write;
use std::net::TcpListener;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::{Mutex, MutexGuard};
use std::thread::sleep;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};

mod clients;
mod install;

pub use clients::is_terminal;
use install::{install_if_missing, prerequisites};

/// The Debian packages the cluster is made of.
const PACKAGES: &[&str] = &["slurmctld", "slurmd", "slurm-client", "munge"];
/// The programs those packages must provide.
const PROGRAMS: &[&str] =
    &["slurmctld", "slurmd", "sbatch", "squeue", "scontrol", "scancel", "sinfo", "munged", "mungekey"];
/// Directories searched besides `PATH` (root's daemons live in sbin).
const SYSTEM_DIRS: &[&str] = &["/usr/local/sbin", "/usr/local/bin", "/usr/sbin", "/usr/bin", "/sbin", "/bin"];
/// The policy file that keeps package postinst scripts from starting the system daemons.
const POLICY_RC_D: &str = "/usr/sbin/policy-rc.d";
/// Time limit of one client call (sbatch, squeue, scontrol, scancel, sinfo).
const CLIENT_TIMEOUT: Duration = Duration::from_secs(30);
/// How long a daemon gets between TERM and KILL.
const STOP_GRACE: Duration = Duration::from_secs(30);
/// Launch credential lifetime (Slurm's default: 120 s). A requeued job may not start again
/// before `cred_expire + 1` s have passed (it waits PENDING with Reason=BeginTime), so a short one
/// keeps requeue tests short. Slurm refuses values under 5.
pub const CRED_EXPIRE_S: u64 = 10;
/// Period of the main and backfill scheduler passes (Slurm's defaults: 60 s and 30 s). A
/// requeued job whose BeginTime has passed starts at the next pass.
pub const SCHED_INTERVAL_S: u64 = 2;
/// The name of the one partition.
pub const PARTITION: &str = "debug";

/// One cluster at a time per test binary; held by the [`Cluster`] guard.
static CLUSTER_LOCK: Mutex<()> = Mutex::new(());

/// Runs the `scenarios` one after another on this thread, each to its end even when an earlier
/// one failed, printing each one's name, outcome and time; then fails naming every one that
/// failed. A scenario is what a test would be: it starts its own cluster and panics on a
/// failed check, its guard stopping the cluster.
pub fn in_turn(scenarios: &[(&str, fn())]) {
    let mut failed = vec![];
    for &(name, scenario) in scenarios {
        let t0 = Instant::now();
        let outcome = std::panic::catch_unwind(scenario);
        let took = t0.elapsed().as_secs_f64();
        let said = if outcome.is_ok() { "ok" } else { "FAILED" };
        eprintln!("Slurm scenario {name}: {said} ({took:.1} s)");
        if outcome.is_err() {
            failed.push(name);
        }
    }
    assert!(failed.is_empty(), "Slurm scenarios failed (their panics are above): {}", failed.join(", "));
}

// ---------------------------------------------------------------------------------------------
// The guard
// ---------------------------------------------------------------------------------------------

/// A running one-node cluster. Dropping it stops the cluster (also while a test panics).
pub struct Cluster {
    /// Paths of the daemons and clients, resolved once.
    bin: Bins,
    /// The node's name (the short hostname) and the two ports.
    node: String,
    ctld_port: u16,
    slurmd_port: u16,
    /// Root of everything this cluster writes; `None` once stopped.
    dir: Option<tempfile::TempDir>,
    path: PathBuf,
    conf: PathBuf,
    /// Set once `stop` has run, so `Drop` does not run it again.
    stopped: bool,
    /// Keep the dir after stopping (a failed start or test), for its logs.
    keep_dir: bool,
    /// Last field, so it is released after the dir is gone.
    _lock: MutexGuard<'static, ()>,
}

/// The programs, as absolute paths.
struct Bins {
    timeout: PathBuf,
    slurmctld: PathBuf,
    slurmd: PathBuf,
    munged: PathBuf,
    mungekey: PathBuf,
    /// `PATH` for clients and jobs: the test's own plus the system dirs it lacks.
    path_var: String,
}

impl Cluster {
    /// Starts a cluster, or returns `None` (after saying so loudly on stderr) when
    /// `MODERATE_SKIP_SLURM=1` is set. Panics, naming what is missing or what failed, when the
    /// machine cannot run one (not root, packages missing and no apt-get, install failed,
    /// ports busy, daemons not up in time).
    pub fn start_or_skip() -> Option<Cluster> {
        if std::env::var("MODERATE_SKIP_SLURM").as_deref() == Ok("1") {
            loud(&format!(
                "MODERATE_SKIP_SLURM=1: SKIPPING this Slurm test ({}); nothing was checked.",
                std::thread::current().name().unwrap_or("?")
            ));
            return None;
        }
        let lock = CLUSTER_LOCK.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        if let Err(missing) = prerequisites() {
            loud(&format!(
                "the Slurm tests cannot run here: {missing}.\n\
                 Run them as root on a Debian-like machine with apt-get, or set \
                 MODERATE_SKIP_SLURM=1 to skip them."
            ));
            panic!("Slurm test harness: {missing} (set MODERATE_SKIP_SLURM=1 to skip)");
        }
        match Cluster::start(lock) {
            Ok(cluster) => Some(cluster),
            Err(e) => {
                loud(&format!("the Slurm test cluster did not start: {e:#}"));
                panic!("Slurm test harness: the cluster did not start: {e:#}");
            }
        }
    }

    /// Installs what is missing, writes the configuration and starts munged, slurmctld and
    /// slurmd, then waits until the node is idle. On error the cluster is stopped (by `Drop`)
    /// and the error carries the daemons' log tails.
    fn start(lock: MutexGuard<'static, ()>) -> Result<Cluster> {
        let t0 = Instant::now();
        install_if_missing()?;
        let bin = Bins::resolve()?;
        let dir =
            tempfile::Builder::new().prefix("moderate-slurm-").tempdir().context("creating the cluster's temp dir")?;
        let path = dir.path().to_path_buf();
        let (ctld_port, slurmd_port) = free_port_pair()?;
        let mut cluster = Cluster {
            bin,
            node: node_name(),
            ctld_port,
            slurmd_port,
            conf: path.join("etc/slurm.conf"),
            path,
            dir: Some(dir),
            stopped: false,
            keep_dir: false,
            _lock: lock,
        };
        if let Err(e) = cluster.boot() {
            cluster.keep_dir = true;
            let tail = cluster.log_tail();
            return Err(e.context(format!("cluster dir {}\n{tail}", cluster.path.display())));
        }
        eprintln!(
            "[slurm harness] cluster up in {:.1} s: node {} ports {}/{} dir {}",
            t0.elapsed().as_secs_f64(),
            cluster.node,
            ctld_port,
            slurmd_port,
            cluster.path.display()
        );
        Ok(cluster)
    }

    fn boot(&mut self) -> Result<()> {
        let b = self.path.clone();
        // munged checks that every dir above its socket is o+x; the key's dir stays private.
        for (sub, mode) in [
            ("", 0o755),
            ("munge", 0o755),
            ("munge/run", 0o755),
            ("munge/etc", 0o700),
            ("munge/log", 0o700),
            ("munge/lib", 0o700),
            ("etc", 0o755),
            ("state", 0o700),
            ("spool", 0o755),
            ("log", 0o755),
            ("run", 0o755),
            ("work", 0o755),
        ] {
            let d = b.join(sub);
            fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
            fs::set_permissions(&d, fs::Permissions::from_mode(mode))?;
        }
        let socket = b.join("munge/run/munge.socket");
        // sun_path holds 107 bytes plus the NUL.
        if socket.as_os_str().len() > 100 {
            bail!("munge socket path {} is too long for a Unix socket; set TMPDIR to a shorter dir", socket.display());
        }

        // munge, with a private key.
        let key = b.join("munge/etc/munge.key");
        run_checked(Command::new(&self.bin.mungekey).arg("--create").arg(arg_eq("--keyfile", &key)))?;
        fs::set_permissions(&key, fs::Permissions::from_mode(0o400))?;
        run_checked(
            Command::new(&self.bin.munged)
                .arg(arg_eq("--key-file", &key))
                .arg(arg_eq("--socket", &socket))
                .arg(arg_eq("--pid-file", &self.pid_file("munged")))
                .arg(arg_eq("--log-file", &b.join("munge/log/munged.log")))
                .arg(arg_eq("--seed-file", &b.join("munge/lib/munged.seed")))
                .arg("--origin=127.0.0.1"),
        )
        .context("starting munged")?;
        wait_for(Duration::from_secs(10), "munged's socket", || Ok(socket.exists()))?;

        // slurm.conf, with the hardware of this machine.
        let hw = self.hardware()?;
        let real_memory = real_memory_mb()?;
        let conf = self.conf_text(&socket, &hw, real_memory);
        fs::write(&self.conf, conf).with_context(|| format!("writing {}", self.conf.display()))?;

        // The daemons (each daemonizes; a config error makes the foreground process fail).
        for port in [self.ctld_port, self.slurmd_port] {
            if TcpListener::bind(("0.0.0.0", port)).is_err() {
                bail!("port {port} is busy; refusing to start (chosen free a moment ago, so retry)");
            }
        }
        run_checked(self.daemon(&self.bin.slurmctld).arg("-c")).context("starting slurmctld")?;
        run_checked(self.daemon(&self.bin.slurmd).arg("-N").arg(&self.node)).context("starting slurmd")?;
        let mut last = String::new();
        wait_for(Duration::from_secs(60), "the node to be idle (sinfo)", || {
            last = self.run("sinfo", ["-h", "-n", self.node.as_str(), "-o", "%T"]).unwrap_or_else(|e| e.to_string());
            Ok(last.trim() == "idle")
        })
        .with_context(|| format!("last sinfo answer: {}", last.trim()))?;
        Ok(())
    }

    /// The slurm.conf of this cluster.
    fn conf_text(&self, socket: &Path, hw: &str, real_memory: u64) -> String {
        let b = self.path.display();
        let node = &self.node;
        format!(
            "# Written by moderate's Slurm test harness (tests/integration/slurm/mod.rs).\n\
             ClusterName=moderate-test\n\
             SlurmctldHost={node}(127.0.0.1)\n\
             SlurmctldPort={ctld_port}\n\
             SlurmdPort={slurmd_port}\n\
             SlurmUser=root\n\
             SlurmdUser=root\n\
             AuthType=auth/munge\n\
             CredType=cred/munge\n\
             AuthInfo=socket={socket},cred_expire={CRED_EXPIRE_S}\n\
             StateSaveLocation={b}/state\n\
             SlurmdSpoolDir={b}/spool\n\
             SlurmctldPidFile={b}/run/slurmctld.pid\n\
             SlurmdPidFile={b}/run/slurmd.pid\n\
             SlurmctldLogFile={b}/log/slurmctld.log\n\
             SlurmdLogFile={b}/log/slurmd.log\n\
             SlurmctldDebug=info\n\
             SlurmdDebug=info\n\
             ProctrackType=proctrack/linuxproc\n\
             TaskPlugin=task/none\n\
             JobAcctGatherType=jobacct_gather/none\n\
             AccountingStorageType=accounting_storage/none\n\
             SelectType=select/cons_tres\n\
             SelectTypeParameters=CR_Core\n\
             SchedulerType=sched/backfill\n\
             SchedulerParameters=sched_interval={SCHED_INTERVAL_S},bf_interval={SCHED_INTERVAL_S}\n\
             MpiDefault=none\n\
             MailProg=/bin/true\n\
             MinJobAge=600\n\
             ReturnToService=2\n\
             KillWait=10\n\
             JobRequeue=1\n\
             NodeName={node} NodeAddr=127.0.0.1 {hw} RealMemory={real_memory} State=UNKNOWN\n\
             PartitionName={PARTITION} Nodes={node} Default=YES MaxTime=INFINITE State=UP\n",
            ctld_port = self.ctld_port,
            slurmd_port = self.slurmd_port,
            socket = socket.display(),
        )
    }

    /// `CPUs=.. Boards=.. SocketsPerBoard=.. CoresPerSocket=.. ThreadsPerCore=..` from `slurmd -C`.
    fn hardware(&self) -> Result<String> {
        let out = run_checked(Command::new(&self.bin.slurmd).arg("-C"))?;
        let text = String::from_utf8_lossy(&out.stdout);
        let wanted = ["CPUs", "Boards", "SocketsPerBoard", "CoresPerSocket", "ThreadsPerCore"];
        let mut fields = Vec::new();
        for key in wanted {
            let value = text
                .split_whitespace()
                .find_map(|t| t.strip_prefix(key).and_then(|r| r.strip_prefix('=')))
                .ok_or_else(|| anyhow!("`slurmd -C` printed no {key}=: {text}"))?;
            fields.push(format!("{key}={value}"));
        }
        Ok(fields.join(" "))
    }

    /// A daemon command: our SLURM_CONF, cwd in our dir, no inherited SLURM_* variables.
    fn daemon(&self, program: &Path) -> Command {
        let mut cmd = Command::new(program);
        self.configure(&mut cmd);
        cmd
    }

    fn configure(&self, cmd: &mut Command) {
        for (k, _) in std::env::vars_os() {
            if k.to_string_lossy().starts_with("SLURM_") {
                cmd.env_remove(k);
            }
        }
        cmd.envs(self.env()).current_dir(self.path.join("work"));
    }

    fn pid_file(&self, daemon: &str) -> PathBuf {
        match daemon {
            "munged" => self.path.join("munge/run/munged.pid"),
            _ => self.path.join(format!("run/{daemon}.pid")),
        }
    }

    // -----------------------------------------------------------------------------------------
    // What tests use
    // -----------------------------------------------------------------------------------------

    /// The cluster's temp dir (config, state, logs; `work/` is the cwd of every command).
    pub fn dir(&self) -> &Path {
        &self.path
    }

    /// The path of this cluster's slurm.conf.
    pub fn conf(&self) -> &Path {
        &self.conf
    }

    /// The node's name.
    pub fn node(&self) -> &str {
        &self.node
    }

    /// The last lines of slurmctld's, slurmd's and munged's logs, for failure messages.
    pub fn log_tail(&self) -> String {
        let mut s = String::new();
        for log in ["log/slurmctld.log", "log/slurmd.log", "munge/log/munged.log"] {
            let p = self.path.join(log);
            let text = fs::read_to_string(&p).unwrap_or_else(|e| format!("(unreadable: {e})\n"));
            let lines: Vec<&str> = text.lines().collect();
            let from = lines.len().saturating_sub(25);
            s += &format!("--- last {} lines of {} ---\n", lines.len() - from, p.display());
            for l in &lines[from..] {
                s += l;
                s.push('\n');
            }
        }
        s
    }

    // -----------------------------------------------------------------------------------------
    // Stop
    // -----------------------------------------------------------------------------------------

    /// Cancels all jobs, waits for the queue to drain, then stops slurmd, slurmctld and munged
    /// by the PIDs in their own pid files (TERM, KILL after 30 s), and last any slurmstepd (or
    /// job process) whose environment holds our `SLURM_CONF`. Runs once; `Drop` calls it.
    pub fn stop(&mut self) {
        if self.stopped {
            return;
        }
        self.stopped = true;
        let t0 = Instant::now();
        if self.conf.exists() {
            match self.run("squeue", ["-h", "-o", "%A"]) {
                Ok(ids) => {
                    let ids: Vec<&str> = ids.split_whitespace().collect();
                    if !ids.is_empty() {
                        if let Err(e) = self.run("scancel", &ids) {
                            eprintln!("[slurm harness] scancel failed: {e:#}");
                        }
                    }
                    let drained = wait_for(Duration::from_secs(45), "an empty queue", || {
                        Ok(self.run("squeue", ["-h", "-o", "%A"])?.trim().is_empty())
                    });
                    if let Err(e) = drained {
                        eprintln!("[slurm harness] {e:#}; stopping the daemons anyway");
                    }
                }
                Err(e) => eprintln!("[slurm harness] squeue failed while stopping: {e:#}"),
            }
        }
        for daemon in ["slurmd", "slurmctld", "munged"] {
            let pid_file = self.pid_file(daemon);
            let Some(pid) = read_pid(&pid_file) else { continue };
            if !stop_pid(pid, daemon) {
                eprintln!("[slurm harness] {daemon} (pid {pid}) did not stop");
            }
        }
        for pid in our_leftovers(&self.conf) {
            eprintln!("[slurm harness] killing leftover pid {pid} ({})", comm(pid));
            stop_pid(pid, "leftover");
        }
        eprintln!("[slurm harness] cluster stopped in {:.1} s", t0.elapsed().as_secs_f64());
        if let Some(dir) = self.dir.take() {
            if self.keep_dir || std::thread::panicking() {
                let kept = dir.keep();
                eprintln!("[slurm harness] test failed: keeping the cluster dir {}", kept.display());
            }
        }
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        self.stop();
    }
}

// ---------------------------------------------------------------------------------------------
// Small helpers
// ---------------------------------------------------------------------------------------------

/// A banner on stderr that stands out in `cargo test` output. Written to the stderr handle
/// rather than with `eprintln!`, so the test runner's output capture does not hide it.
fn loud(msg: &str) {
    let bar = "=".repeat(78);
    let _ = std::io::stderr().write_all(format!("\n{bar}\n[slurm harness] {msg}\n{bar}\n\n").as_bytes());
}

fn arg_eq(flag: &str, path: &Path) -> String {
    format!("{flag}={}", path.display())
}

/// Runs a command to completion; its output, or an error with its status and stderr.
fn run_checked(cmd: &mut Command) -> Result<Output> {
    let shown = format!("{cmd:?}");
    let out = cmd.stdin(Stdio::null()).output().with_context(|| format!("running {shown}"))?;
    if !out.status.success() {
        bail!(
            "{shown} failed with {}\nstdout: {}\nstderr: {}",
            out.status,
            String::from_utf8_lossy(&out.stdout).trim(),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(out)
}

/// Polls `ready` every 100 ms until it holds or `timeout` passes.
fn wait_for(timeout: Duration, what: &str, mut ready: impl FnMut() -> Result<bool>) -> Result<()> {
    let t0 = Instant::now();
    loop {
        if ready()? {
            return Ok(());
        }
        if t0.elapsed() > timeout {
            bail!("timed out after {:.0} s waiting for {what}", timeout.as_secs_f64());
        }
        sleep(Duration::from_millis(100));
    }
}

/// Two distinct free TCP ports (both bound at once, then released).
fn free_port_pair() -> Result<(u16, u16)> {
    let a = TcpListener::bind(("0.0.0.0", 0)).context("binding a free port")?;
    let b = TcpListener::bind(("0.0.0.0", 0)).context("binding a free port")?;
    Ok((a.local_addr()?.port(), b.local_addr()?.port()))
}

/// The short hostname, as the node's name (the config maps it to 127.0.0.1, so it needs no DNS).
fn node_name() -> String {
    let host = fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
    let short = host.trim().split('.').next().unwrap_or("").to_string();
    if !short.is_empty() && short.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
        short
    } else {
        "localnode".to_string()
    }
}

/// About 90% of MemAvailable, in MB (what the node offers to `--mem` requests).
fn real_memory_mb() -> Result<u64> {
    let meminfo = fs::read_to_string("/proc/meminfo").context("reading /proc/meminfo")?;
    let kb: u64 = meminfo
        .lines()
        .find_map(|l| l.strip_prefix("MemAvailable:"))
        .and_then(|r| r.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .ok_or_else(|| anyhow!("no MemAvailable in /proc/meminfo"))?;
    Ok((kb / 1024 * 9 / 10).max(1))
}

fn parse_job_id(out: &str) -> Result<u64> {
    let first = out.trim().split(';').next().unwrap_or("");
    first.parse().map_err(|_| anyhow!("sbatch --parsable printed {out:?}, not a job id"))
}

/// Sort key for `12`, `12_3`, `12_[4-7]`: job, then task as a number.
fn task_order(id: &str) -> (u64, u64, String) {
    let (job, task) = id.split_once('_').unwrap_or((id, ""));
    (job.parse().unwrap_or(u64::MAX), task.parse().unwrap_or(u64::MAX), id.to_string())
}

fn read_pid(path: &Path) -> Option<i32> {
    fs::read_to_string(path).ok()?.trim().parse().ok().filter(|&p| p > 1)
}

/// Whether `pid` is a live process. A zombie counts as gone: a daemon's parent is PID 1 here,
/// which may reap it only later, so `/proc/PID` can outlive the process.
pub fn process_alive(pid: i32) -> bool {
    match fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => !stat.rsplit(')').next().unwrap_or("").trim_start().starts_with('Z'),
        Err(_) => false,
    }
}

/// TERM, then KILL after [`STOP_GRACE`]; whether it is gone.
fn stop_pid(pid: i32, what: &str) -> bool {
    if !process_alive(pid) {
        return true;
    }
    // SAFETY: kill with a PID we read from our own pid file or matched by environment.
    unsafe { libc::kill(pid, libc::SIGTERM) };
    if wait_for(STOP_GRACE, what, || Ok(!process_alive(pid))).is_ok() {
        return true;
    }
    eprintln!("[slurm harness] {what} (pid {pid}) still alive {} s after TERM: KILL", STOP_GRACE.as_secs());
    // SAFETY: as above.
    unsafe { libc::kill(pid, libc::SIGKILL) };
    wait_for(Duration::from_secs(5), what, || Ok(!process_alive(pid))).is_ok()
}

fn comm(pid: i32) -> String {
    fs::read_to_string(format!("/proc/{pid}/comm")).unwrap_or_default().trim().to_string()
}

/// Processes that belong to this cluster after its daemons are gone: any slurmstepd, and any
/// job process (one with `SLURM_JOB_ID`), whose environment holds our `SLURM_CONF`.
fn our_leftovers(conf: &Path) -> Vec<i32> {
    let ours = format!("SLURM_CONF={}", conf.display());
    let me = std::process::id() as i32;
    let Ok(entries) = fs::read_dir("/proc") else { return Vec::new() };
    let mut pids = Vec::new();
    for e in entries.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<i32>().ok()) else { continue };
        if pid == me {
            continue;
        }
        let Ok(environ) = fs::read(format!("/proc/{pid}/environ")) else { continue };
        let vars: Vec<&[u8]> = environ.split(|&b| b == 0).collect();
        if !vars.contains(&ours.as_bytes()) {
            continue;
        }
        let is_job = vars.iter().any(|v| v.starts_with(b"SLURM_JOB_ID="));
        if comm(pid) == "slurmstepd" || is_job {
            pids.push(pid);
        }
    }
    pids
}
