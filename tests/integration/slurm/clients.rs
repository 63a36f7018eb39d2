//! The client commands the tests need (sbatch, squeue, scontrol, scancel), as methods of the
//! [`Cluster`] guard, and the job records and states they read.

use super::*;

/// Job states after which a job (or array task) does not run again by itself.
pub const TERMINAL_STATES: &[&str] = &[
    "COMPLETED",
    "FAILED",
    "CANCELLED",
    "TIMEOUT",
    "NODE_FAIL",
    "PREEMPTED",
    "OUT_OF_MEMORY",
    "BOOT_FAIL",
    "DEADLINE",
    "REVOKED",
];

/// Whether a state (as squeue's `%T` prints it) is in [`TERMINAL_STATES`].
pub fn is_terminal(state: &str) -> bool {
    TERMINAL_STATES.contains(&state)
}

/// One job or array task, as `scontrol show job` prints it.
#[derive(Clone, Debug)]
pub struct JobRecord {
    /// `12_0` for an array task (ArrayJobId_ArrayTaskId), else the JobId `12`.
    pub id: String,
    pub fields: BTreeMap<String, String>,
}

impl JobRecord {
    /// A field's value, or "" when scontrol printed none.
    pub fn get(&self, key: &str) -> &str {
        self.fields.get(key).map(String::as_str).unwrap_or("")
    }
}

impl Cluster {
    /// The environment that points a process at this cluster: `SLURM_CONF`, and `PATH` with the
    /// system dirs where the Slurm programs live. Inherited `SLURM_*` variables (a test run
    /// inside a real Slurm job) are not removed by this list; [`Cluster::command`] does that.
    pub fn env(&self) -> Vec<(String, String)> {
        vec![
            ("SLURM_CONF".to_string(), self.conf.display().to_string()),
            ("PATH".to_string(), self.bin.path_var.clone()),
        ]
    }

    /// A command for `program` (sbatch, the moderate binary, ...) with [`Cluster::env`], no
    /// inherited `SLURM_*` variables, and its cwd in `dir()/work` (so stray `slurm-%j.out`
    /// files land there). No time limit: the caller owns it.
    pub fn command(&self, program: impl AsRef<OsStr>) -> Command {
        let mut cmd = Command::new(program);
        self.configure(&mut cmd);
        cmd
    }

    /// Runs a Slurm client under `timeout` with this cluster's env; its stdout, or an error
    /// that holds its status, stderr and the daemons' log tails.
    pub fn run<I, S>(&self, program: &str, args: I) -> Result<String>
    where
        I: IntoIterator<Item = S>,
        S: AsRef<OsStr>,
    {
        let mut cmd = Command::new(&self.bin.timeout);
        cmd.arg("--kill-after=5").arg(format!("{}", CLIENT_TIMEOUT.as_secs())).arg(program).args(args);
        self.configure(&mut cmd);
        let shown = format!("{cmd:?}");
        let out = cmd.stdin(Stdio::null()).output().with_context(|| format!("running {shown}"))?;
        if !out.status.success() {
            let why = if out.status.code() == Some(124) { " (timed out)" } else { "" };
            bail!(
                "{shown} failed with {}{why}\nstdout: {}\nstderr: {}\n{}",
                out.status,
                String::from_utf8_lossy(&out.stdout).trim(),
                String::from_utf8_lossy(&out.stderr).trim(),
                self.log_tail()
            );
        }
        Ok(String::from_utf8_lossy(&out.stdout).into_owned())
    }

    /// Submits a batch script (`sbatch --parsable EXTRA... SCRIPT`); the job id (for an array,
    /// the array's id).
    pub fn sbatch(&self, script: &Path, extra_args: &[&str]) -> Result<u64> {
        let mut args: Vec<&OsStr> = vec![OsStr::new("--parsable")];
        args.extend(extra_args.iter().map(OsStr::new));
        args.push(script.as_os_str());
        parse_job_id(&self.run("sbatch", args)?)
    }

    /// Submits a one-line command (`sbatch --parsable EXTRA... --wrap CMD`); the job id.
    pub fn sbatch_wrap(&self, wrap: &str, extra_args: &[&str]) -> Result<u64> {
        let mut args = vec!["--parsable"];
        args.extend_from_slice(extra_args);
        args.extend_from_slice(&["--wrap", wrap]);
        parse_job_id(&self.run("sbatch", args)?)
    }

    /// The job's tasks and their states, one row per array task (`12_0`, `12_1`; a plain job
    /// is `12`), from `squeue -t all -r -h -j ID -o '%i %T'`. A finished job stays listed for
    /// MinJobAge (600 s). Empty when squeue no longer knows the job.
    pub fn job_states(&self, job_id: u64) -> Result<Vec<(String, String)>> {
        let out = self.run("squeue", ["-t", "all", "-r", "-h", "-j", &job_id.to_string(), "-o", "%i %T"])?;
        let mut rows = Vec::new();
        for line in out.lines().filter(|l| !l.trim().is_empty()) {
            let mut it = line.split_whitespace();
            match (it.next(), it.next(), it.next()) {
                (Some(id), Some(state), None) => rows.push((id.to_string(), state.to_string())),
                _ => bail!("unexpected squeue line {line:?} for job {job_id}"),
            }
        }
        rows.sort_by_key(|r| task_order(&r.0));
        Ok(rows)
    }

    /// `scontrol show job ID`, one record per job or array task, sorted like
    /// [`Cluster::job_states`]. Its fields (`JobState`, `Reason`, `Restarts`, `ExitCode`,
    /// `EligibleTime`, `StdOut`, ...) are what `scontrol` prints, values up to the next space.
    pub fn job_info(&self, job_or_task_id: &str) -> Result<Vec<JobRecord>> {
        let out = self.run("scontrol", ["show", "job", job_or_task_id])?;
        let mut records: Vec<JobRecord> = Vec::new();
        for block in out.split("\n\n").filter(|b| !b.trim().is_empty()) {
            let fields: BTreeMap<String, String> = block
                .split_whitespace()
                .filter_map(|t| t.split_once('='))
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect();
            let id = match (fields.get("ArrayJobId"), fields.get("ArrayTaskId")) {
                (Some(job), Some(task)) => format!("{job}_{task}"),
                _ => fields.get("JobId").cloned().ok_or_else(|| anyhow!("no JobId in {block:?}"))?,
            };
            records.push(JobRecord { id, fields });
        }
        records.sort_by_key(|r| task_order(&r.id));
        Ok(records)
    }

    /// Polls [`Cluster::job_states`] (every 200 ms) until `done(states)` holds; the states then.
    /// Errors after `timeout` with the last states and the log tails.
    pub fn wait_until(
        &self,
        job_id: u64,
        timeout: Duration,
        mut done: impl FnMut(&[(String, String)]) -> bool,
    ) -> Result<Vec<(String, String)>> {
        let t0 = Instant::now();
        loop {
            let states = self.job_states(job_id)?;
            if done(&states) {
                return Ok(states);
            }
            if t0.elapsed() > timeout {
                bail!(
                    "job {job_id}: condition not met after {:.0} s; last states {states:?}\n{}",
                    timeout.as_secs_f64(),
                    self.log_tail()
                );
            }
            sleep(Duration::from_millis(200));
        }
    }

    /// Waits until the job is known and every task is in a terminal state
    /// ([`TERMINAL_STATES`]); the final states.
    pub fn wait_done(&self, job_id: u64, timeout: Duration) -> Result<Vec<(String, String)>> {
        self.wait_until(job_id, timeout, |s| !s.is_empty() && s.iter().all(|(_, st)| is_terminal(st)))
    }

    /// `scontrol requeue ID` (a job, an array, or one task such as `12_0`).
    pub fn requeue(&self, job_or_task_id: &str) -> Result<()> {
        self.run("scontrol", ["requeue", job_or_task_id]).map(drop)
    }

    /// `scancel --signal=SIG [--batch] ID`. With `batch_only`, only the batch shell gets it
    /// (not its children). Without, scancel signals the job's steps (srun) but NOT the batch
    /// shell: a plain batch script with no srun gets nothing (seen on 22.05).
    pub fn signal(&self, job_or_task_id: &str, signal: &str, batch_only: bool) -> Result<()> {
        let sig = format!("--signal={signal}");
        let mut args = vec![sig.as_str()];
        if batch_only {
            args.push("--batch");
        }
        args.push(job_or_task_id);
        self.run("scancel", args).map(drop)
    }

    /// PIDs of processes left by this cluster's jobs: any process whose environment holds our
    /// `SLURM_CONF` and a `SLURM_JOB_ID`, and any slurmstepd of ours. With
    /// proctrack/linuxproc, a child that a batch script left behind when it exited (say after a
    /// trap) is no longer tracked by Slurm and lives on; this finds it.
    pub fn job_processes(&self) -> Vec<i32> {
        our_leftovers(&self.conf)
    }

    /// `scancel ID`.
    pub fn cancel(&self, job_or_task_id: &str) -> Result<()> {
        self.run("scancel", [job_or_task_id]).map(drop)
    }
}
