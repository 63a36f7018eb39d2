//! What a machine needs before a cluster starts: root, the Debian packages (installed with
//! apt-get when missing, with the system daemons kept from starting) and the programs' paths.

use super::*;

/// Root always; apt-get only when a program is missing. The error names what is missing.
pub(super) fn prerequisites() -> std::result::Result<(), String> {
    // SAFETY: geteuid has no preconditions.
    let euid = unsafe { libc::geteuid() };
    let mut missing = Vec::new();
    if euid != 0 {
        missing.push(format!("root (running as uid {euid}; slurmd must run jobs as root)"));
    }
    let absent: Vec<&str> = PROGRAMS.iter().copied().filter(|p| which(p).is_none()).collect();
    if !absent.is_empty() && which("apt-get").is_none() {
        missing.push(format!(
            "apt-get (needed to install {} for the missing {})",
            PACKAGES.join(" "),
            absent.join(", ")
        ));
    }
    if which("timeout").is_none() {
        missing.push("timeout (coreutils)".to_string());
    }
    if missing.is_empty() {
        Ok(())
    } else {
        Err(format!("missing {}", missing.join(" and ")))
    }
}

/// `apt-get update` + `apt-get install -y --no-install-recommends` the packages when a program
/// is missing, with a temporary policy-rc.d (`exit 101`) unless one exists already.
pub(super) fn install_if_missing() -> Result<()> {
    let absent: Vec<&str> = PROGRAMS.iter().copied().filter(|p| which(p).is_none()).collect();
    if absent.is_empty() {
        return Ok(());
    }
    loud(&format!("installing {} (missing: {})", PACKAGES.join(" "), absent.join(", ")));
    let t0 = Instant::now();
    let policy = PolicyRcD::install()?;
    let lock_wait = "DPkg::Lock::Timeout=300";
    let update =
        run_checked(Command::new("apt-get").args(["-o", lock_wait, "update"]).env("DEBIAN_FRONTEND", "noninteractive"));
    let install = update.and_then(|_| {
        run_checked(
            Command::new("apt-get")
                .args(["-o", lock_wait, "install", "-y", "--no-install-recommends"])
                .args(PACKAGES)
                .env("DEBIAN_FRONTEND", "noninteractive"),
        )
    });
    drop(policy);
    install.context("installing the Slurm packages")?;
    let still: Vec<&str> = PROGRAMS.iter().copied().filter(|p| which(p).is_none()).collect();
    if !still.is_empty() {
        bail!("after installing {}, still missing: {}", PACKAGES.join(" "), still.join(", "));
    }
    eprintln!("[slurm harness] installed in {:.1} s", t0.elapsed().as_secs_f64());
    Ok(())
}

/// A policy-rc.d created by us, removed on drop; nothing when one existed before.
struct PolicyRcD(Option<PathBuf>);

impl PolicyRcD {
    fn install() -> Result<PolicyRcD> {
        let path = PathBuf::from(POLICY_RC_D);
        match fs::OpenOptions::new().write(true).create_new(true).open(&path) {
            Ok(mut f) => {
                f.write_all(
                    b"#!/bin/sh\n# Temporary, from moderate's Slurm test harness: start no daemons.\nexit 101\n",
                )?;
                fs::set_permissions(&path, fs::Permissions::from_mode(0o755))?;
                Ok(PolicyRcD(Some(path)))
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(PolicyRcD(None)),
            Err(e) => Err(anyhow!("creating {}: {e}", path.display())),
        }
    }
}

impl Drop for PolicyRcD {
    fn drop(&mut self) {
        if let Some(p) = &self.0 {
            if let Err(e) = fs::remove_file(p) {
                eprintln!("[slurm harness] could not remove the temporary {}: {e}", p.display());
            }
        }
    }
}

impl Bins {
    pub(super) fn resolve() -> Result<Bins> {
        let find = |p: &str| which(p).ok_or_else(|| anyhow!("{p} not found in PATH or the system dirs"));
        let mut dirs: Vec<String> =
            std::env::var("PATH").unwrap_or_default().split(':').filter(|d| !d.is_empty()).map(String::from).collect();
        for d in SYSTEM_DIRS {
            if !dirs.iter().any(|x| x == d) {
                dirs.push(d.to_string());
            }
        }
        Ok(Bins {
            timeout: find("timeout")?,
            slurmctld: find("slurmctld")?,
            slurmd: find("slurmd")?,
            munged: find("munged")?,
            mungekey: find("mungekey")?,
            path_var: dirs.join(":"),
        })
    }
}

/// The first executable `name` in `PATH` or the system dirs.
fn which(name: &str) -> Option<PathBuf> {
    let path = std::env::var("PATH").unwrap_or_default();
    path.split(':')
        .filter(|d| !d.is_empty())
        .chain(SYSTEM_DIRS.iter().copied())
        .map(|d| Path::new(d).join(name))
        .find(|p| fs::metadata(p).map(|m| m.is_file() && m.permissions().mode() & 0o111 != 0).unwrap_or(false))
}
