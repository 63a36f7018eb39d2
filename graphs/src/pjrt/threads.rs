//! How many threads XLA's CPU client runs a program's matmuls on, and the CPUs this process may
//! run on.
//!
//! The CPU plugins size their intra-op thread pool when the client is created: from
//! `PJRT_NPROC`, else `NPROC`, when one holds an integer, else from the CPUs of the process's
//! affinity mask (both plugins carry the two names). The pool's size sets a run's speed, not its
//! bits: XLA's own `dot` of the (k, m) x (k, n) form gave other bits at other counts, and the
//! lowering writes no such dot (`prims::DotForms::thread_invariant`, docs/reproducing.md), so
//! SAC, TD3, TQC and MAC runs on Hopper-v4 have the same checkpoints at 1, 2 and 4 threads and
//! under any pinning. The count is checked here before a plugin is loaded (a pool of 0 threads
//! would not run) and recorded with each run.

use anyhow::{bail, Result};

/// The variables the plugins read their thread count from, first match wins.
const THREAD_VARS: [&str; 2] = ["PJRT_NPROC", "NPROC"];

/// Most threads a count may name: more than any machine has, less than would exhaust one.
const MAX_THREADS: i64 = 4096;

/// The CPUs this process may run on (its affinity mask), in increasing order; `[0]` if the
/// mask cannot be read.
pub fn affinity() -> Vec<usize> {
    // SAFETY: sched_getaffinity writes at most `size_of::<cpu_set_t>()` bytes into `set`.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    let ok = unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) } == 0;
    if !ok {
        return vec![0];
    }
    let cpus: Vec<usize> = (0..libc::CPU_SETSIZE as usize).filter(|&c| unsafe { libc::CPU_ISSET(c, &set) }).collect();
    if cpus.is_empty() {
        vec![0]
    } else {
        cpus
    }
}

/// An integer as absl's `SimpleAtoi` reads one (surrounding white space and a sign allowed).
fn as_plugin_reads(value: &str) -> Option<i64> {
    let v = value.trim();
    let digits = v.strip_prefix(['+', '-']).unwrap_or(v);
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    v.parse::<i64>().ok()
}

/// The intra-op thread count a CPU client created now gets, from `vars` (name, value) as the
/// plugin reads them. A `PJRT_NPROC` that is not a whole number, and a count under 1 or over
/// [`MAX_THREADS`] in either variable, are refused by name.
fn threads_from(vars: &[(&str, Option<String>)], cpus: usize) -> Result<usize> {
    for (name, value) in vars {
        let Some(value) = value else { continue };
        match as_plugin_reads(value) {
            Some(n) if (1..=MAX_THREADS).contains(&n) => return Ok(n as usize),
            Some(n) => bail!(
                "{name} (from the environment) is {n}: XLA's CPU client takes it as its number of threads, \
                 which must be 1 to {MAX_THREADS}; unset it for one thread per CPU this process may use"
            ),
            // The plugin skips a value it cannot read; `PJRT_NPROC` is XLA's own name, so a
            // value there that is not a number is a mistake worth naming.
            None if *name == THREAD_VARS[0] => bail!(
                "{name} (from the environment) is `{value}`, not a whole number: XLA's CPU client would \
                 ignore it and use one thread per CPU; set a count of 1 to {MAX_THREADS}, or unset it"
            ),
            None => {}
        }
    }
    Ok(cpus)
}

/// The intra-op thread count a CPU client created now gets ([`threads_from`] on this
/// process's environment and affinity mask).
pub fn xla_threads() -> Result<usize> {
    let vars: Vec<(&str, Option<String>)> =
        THREAD_VARS.iter().map(|&v| (v, std::env::var_os(v).map(|s| s.to_string_lossy().into_owned()))).collect();
    threads_from(&vars, affinity().len())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vars(pjrt: Option<&str>, nproc: Option<&str>) -> Vec<(&'static str, Option<String>)> {
        vec![("PJRT_NPROC", pjrt.map(String::from)), ("NPROC", nproc.map(String::from))]
    }

    #[test]
    fn the_count_comes_from_pjrt_nproc_then_nproc_then_the_cpus() {
        assert_eq!(threads_from(&vars(None, None), 3).unwrap(), 3);
        assert_eq!(threads_from(&vars(Some("1"), Some("8")), 3).unwrap(), 1);
        assert_eq!(threads_from(&vars(None, Some(" +2 ")), 3).unwrap(), 2);
        // NPROC is a common name the plugin reads only when it holds a number.
        assert_eq!(threads_from(&vars(None, Some("all")), 3).unwrap(), 3);
    }

    #[test]
    fn counts_the_plugin_cannot_run_are_refused_by_name() {
        for (pjrt, nproc, named) in [
            (Some("0"), None, "PJRT_NPROC"),
            (Some("-2"), None, "PJRT_NPROC"),
            (Some("two"), None, "PJRT_NPROC"),
            (Some("1.5"), None, "PJRT_NPROC"),
            (Some(""), None, "PJRT_NPROC"),
            (Some("99999"), None, "PJRT_NPROC"),
            (None, Some("0"), "NPROC"),
        ] {
            let e = threads_from(&vars(pjrt, nproc), 2).unwrap_err().to_string();
            assert!(e.starts_with(named), "{pjrt:?} {nproc:?}: {e}");
        }
    }

    #[test]
    fn the_affinity_mask_holds_the_cpu_this_thread_runs_on() {
        let cpus = affinity();
        assert!(cpus.windows(2).all(|w| w[0] < w[1]), "{cpus:?}");
        // SAFETY: sched_getcpu reads no memory of ours.
        let here = unsafe { libc::sched_getcpu() };
        assert!(here >= 0 && cpus.contains(&(here as usize)), "running on CPU {here}, mask {cpus:?}");
    }
}
