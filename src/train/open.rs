//! Opening a run: a new one in a fresh directory, or a resumed one from its run directory and
//! latest checkpoint; writing checkpoints and restoring from them. The run directory's rules
//! (lock, atomic writes, temporary files) are in `rundir.rs`; the loop itself in `mod.rs`.

use super::best::{self, BestActors};
use super::progress::Progress;
use super::rundir::{self, RunDirLock};
use super::sessions::{SessionRecord, Sessions};
use super::{build_programs, to_f32, Trainer};
use crate::agents::{Batch, Dims};
use crate::checkpoint::{Checkpoint, HostTensor};
use crate::config::TrainConfig;
use crate::episodes::{episode_seed, unscale, EpisodeKind};
use crate::metrics::RunLog;
use crate::replay::MultiReplay;
use anyhow::{bail, ensure, Context, Result};
use envs::{Env, VecEnv};
use graphs::pjrt::Client;
use graphs::pytree;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Beside each `latest.safetensors`: the loop's wall time up to it (`{"step", "loop_wall_s"}`),
/// kept out of the checkpoint so that its bytes repeat run to run.
const LOOP_USAGE: &str = "loop_usage.json";

impl Trainer {
    /// A new run in `dir` (created if missing). Refused when `dir` holds a run already (a
    /// `config.toml`), holds files a run would overwrite, or is locked by another trainer.
    pub fn new(cfg: TrainConfig, dir: &Path) -> Result<Trainer> {
        super::preflight(&cfg)?;
        // Checked before creating anything, so a refused directory is left as it was, and again
        // under the lock, against a trainer that started at the same moment.
        let refuse = || -> Result<()> {
            let d = dir.display();
            if dir.join("config.toml").exists() {
                bail!("{d} already holds a run (config.toml exists): resume it with --resume {d}, or choose another --out");
            }
            if let Some(f) = rundir::existing_output(dir) {
                bail!("{d} holds {f} but no config.toml, so it is not a run directory, and a run would overwrite that file: choose another --out");
            }
            Ok(())
        };
        refuse()?;
        // Also before anything exists: a config that cannot be written is refused as cleanly.
        let toml = cfg.to_toml_string()?;
        let created = Created::before(dir);
        let started = (|| -> Result<RunDirLock> {
            std::fs::create_dir_all(dir.join("checkpoints"))
                .with_context(|| format!("cannot create run directory {}", dir.display()))?;
            let lock = rundir::lock(dir)?;
            refuse()?;
            remove_stale_temp_files(dir)?;
            crate::atomic::write_atomic(&dir.join("config.toml"), toml.as_bytes())?;
            Ok(lock)
        })();
        let lock = started.inspect_err(|e| {
            // Refused before the run existed (no config.toml): nothing of it is left. But a
            // directory another trainer holds is that trainer's.
            if !e.is::<rundir::InUse>() && !dir.join("config.toml").exists() {
                created.remove();
            }
        })?;
        warn_if_no_updates(&cfg);
        let log = RunLog::create(dir)?;
        Trainer::assemble(cfg, dir, lock, log, None)
    }

    /// Continue the run in `dir` from its latest checkpoint; `steps` may extend the run (and is
    /// then recorded in `config.toml`). Without a checkpoint (the run stopped before its first
    /// one) the run starts from step 0 with its `config.toml`. A finished run with no larger
    /// `steps` gives a trainer whose [`Trainer::run`] changes nothing.
    pub fn resume(dir: &Path, steps: Option<u64>) -> Result<Trainer> {
        let (run_cfg_path, path) = (dir.join("config.toml"), dir.join("checkpoints").join("latest.safetensors"));
        let (d, cfg_path, ck_path) = (dir.display(), run_cfg_path.display(), path.display());
        ensure!(run_cfg_path.is_file(), "cannot resume {d}: it holds no run ({cfg_path} is missing)");
        let lock = rundir::lock(dir)?;
        remove_stale_temp_files(dir)?;
        let text = std::fs::read_to_string(&run_cfg_path)
            .with_context(|| format!("cannot resume {d}: cannot read {cfg_path}"))?;
        let run_cfg = TrainConfig::from_toml_str(&text).with_context(|| cfg_path.to_string())?;
        let write_run_cfg =
            |cfg: &TrainConfig| crate::atomic::write_atomic(&run_cfg_path, cfg.to_toml_string()?.as_bytes());
        if !path.exists() {
            let cfg = TrainConfig { steps: steps.unwrap_or(run_cfg.steps), ..run_cfg.clone() };
            super::preflight(&cfg).with_context(|| cfg_path.to_string())?;
            eprintln!("{d} has no checkpoint yet (it stopped before its first one): starting its run from step 0 with its config.toml");
            warn_if_no_updates(&cfg);
            if cfg != run_cfg {
                write_run_cfg(&cfg)?;
            }
            let log = RunLog::create(dir)?;
            remove_best_actors(dir)?;
            return Trainer::assemble(cfg, dir, lock, log, None);
        }
        let mut ck = Checkpoint::load(&path).with_context(|| format!("cannot resume {d}"))?;
        let mut cfg = ck.config()?;
        // `steps` is the one field a run changes: `--resume --steps N` records N in config.toml
        // before the next checkpoint carries it.
        let diffs = rundir::config_differences(&cfg, &run_cfg, &["steps"]);
        if !diffs.is_empty() {
            let diffs = diffs.join("\n  ");
            bail!("{ck_path} does not belong to the run in {d}: its config differs from {cfg_path}:\n  {diffs}");
        }
        let step = ck.step()?;
        // A stop signal inside an update phase checkpoints the step with part of its updates:
        // the resumed run owes the rest, also at the last step.
        let mid_phase = Progress::updates_in(&ck)? < super::updates_due_by(&cfg, step);
        let was_finished = step >= cfg.steps && !mid_phase;
        let target = steps.unwrap_or(run_cfg.steps);
        let finished = was_finished && target == step;
        if target < step || (target == step && !was_finished && !mid_phase) {
            let given = steps.map_or_else(|| format!("steps = {target} in {cfg_path}"), |s| format!("--steps {s}"));
            bail!("cannot resume {d}: {given} is not above the run's current step {step} (its checkpoint {ck_path})");
        }
        cfg.steps = target;
        super::preflight(&cfg)?;
        let log = if finished {
            RunLog::append(dir)?
        } else {
            warn_if_no_updates(&cfg);
            if target != run_cfg.steps {
                write_run_cfg(&cfg)?;
            }
            RunLog::resume(dir, step)?
        };
        let mut t = Trainer::assemble(cfg, dir, lock, log, Some(&mut ck))?;
        t.restore(&mut ck)?;
        t.best =
            BestActors::from_checkpoint(&ck, &t.cfg.seeds).with_context(|| format!("cannot resume {d}: {ck_path}"))?;
        if !finished {
            // The file may hold actors of evaluations after this checkpoint, which the resumed
            // run redoes: it is rewritten from the checkpoint's record.
            if t.best.records.iter().any(Option::is_some) {
                t.best.write(&t.cfg, dir)?;
            } else {
                remove_best_actors(dir)?;
            }
        }
        t.finished = finished;
        Ok(t)
    }

    fn assemble(
        cfg: TrainConfig,
        dir: &Path,
        lock: RunDirLock,
        log: RunLog,
        ck: Option<&mut Checkpoint<'_>>,
    ) -> Result<Trainer> {
        let options = envs::parse_options(&cfg.env_options)?;
        // The S envs step in parallel (each owns its state, so the results do not depend on the
        // schedule), on at most one thread per core; Gymnasium envs on one, since their one
        // worker steps them one after another anyway (a pool only adds its hand-offs:
        // docs/environments.md, the bridge's speed).
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        cfg.use_gym_python();
        let threads = if envs::gym::is_gym_id(&cfg.env) { 1 } else { cfg.seeds.len().min(cores) };
        let envs = VecEnv::new(&cfg.env, &options, &cfg.seeds, threads)?;
        let eval_envs: Vec<Box<dyn Env + Send>> =
            cfg.seeds.iter().map(|_| envs::make(&cfg.env, &options)).collect::<Result<_>>()?;
        let space = envs.action_space().clone();
        let dims = Dims {
            seeds: cfg.seeds.len(),
            obs: envs.observation_space().size(),
            act: space.size(),
            batch: cfg.batch_size,
        };
        let client = Client::cpu()?;
        let compiles_before = graphs::jit::compile_count();
        // Every program of the run traces and lowers its matmuls with the run's settings.
        let matmuls = super::Matmuls::resolve(&cfg, &client);
        let (programs, updater) = matmuls.apply(|| build_programs(&client, &cfg, dims, cfg.seed_group_count(), &[]))?;
        let replay = match ck {
            Some(ck) => MultiReplay::from_tensors(ck, dims.seeds, cfg.buffer_size, dims.obs, dims.act)?,
            None => MultiReplay::new(&cfg.seeds, cfg.buffer_size, dims.obs, dims.act),
        };
        let s = dims.seeds;
        let p = Progress::new(&cfg.seeds);
        let sessions = Sessions::new(SessionRecord::of_this_process(&client, &matmuls, cfg.matmul_precision));
        let mut t = Trainer {
            cfg,
            client,
            matmuls,
            dims,
            programs,
            updater,
            envs,
            eval_envs,
            bias_envs: vec![],
            bias: None,
            space,
            replay,
            batch: Batch::zeros(dims),
            obs: vec![],
            p,
            last_metrics: [None, None],
            log,
            dir: dir.to_path_buf(),
            compiles_at_start: 0,
            startup_compiles: 0,
            loop_wall_s: super::previous_usage(dir).0,
            loop_start: None,
            last_returns: vec![None; s],
            best: BestActors::new(s),
            sessions,
            _lock: lock,
            finished: false,
            progress_bar: true,
            progress_every_s: super::PROGRESS_EVERY_S,
            tensorboard: true,
        };
        // The bias programs compile with the others when the loop will run them (`bias.rs`).
        if t.cfg.bias_every > 0 && t.cfg.bias_every <= t.cfg.steps {
            t.prepare_bias()?;
        }
        t.startup_compiles = graphs::jit::compile_count() - compiles_before;
        t.compiles_at_start = graphs::jit::compile_count();
        t.obs = (0..s)
            .map(|k| t.envs.envs_mut()[k].reset(episode_seed(t.cfg.seeds[k], EpisodeKind::Train, 0)))
            .collect::<Result<_>>()?;
        Ok(t)
    }

    /// Write `checkpoints/latest.safetensors` (device state, replay, host progress, best actors)
    /// atomically, then its `loop_usage.json`.
    pub fn save_checkpoint(&self) -> Result<()> {
        let mut ck = Checkpoint::new(&self.cfg, self.p.step);
        for (name, buf) in self.state()?.iter() {
            let a = buf.aval();
            ck.insert(format!("state.{name}"), HostTensor::new(a.dtype, a.shape.clone(), buf.to_host_bytes()?)?);
        }
        for (name, t) in self.replay.to_tensors().into_iter().chain(self.p.to_tensors(self.dims.act)) {
            ck.insert(name, t);
        }
        self.best.add_to_checkpoint(&mut ck)?;
        ck.save_atomic(&self.dir.join("checkpoints").join("latest.safetensors"))?;
        let usage = serde_json::json!({"step": self.p.step, "loop_wall_s": self.loop_wall(),
            "sessions": self.sessions.up_to(self.p.step)});
        crate::atomic::write_atomic(&self.dir.join("checkpoints").join(LOOP_USAGE), usage.to_string().as_bytes())
    }

    /// `checkpoints/loop_usage.json` if it was written with the checkpoint at `step`: `None` for
    /// a file of another step (a kill between the two writes) or none (older runs).
    fn loop_usage_at(&self, step: u64) -> Option<serde_json::Value> {
        let text = std::fs::read_to_string(self.dir.join("checkpoints").join(LOOP_USAGE)).ok()?;
        let usage: serde_json::Value = serde_json::from_str(&text).ok()?;
        (usage["step"].as_u64() == Some(step)).then_some(usage)
    }

    fn restore(&mut self, ck: &mut Checkpoint<'_>) -> Result<()> {
        let expected: BTreeMap<String, (crate::checkpoint::DType, Vec<usize>)> =
            self.programs.state_avals.iter().map(|(n, a)| (format!("state.{n}"), (a.dtype, a.shape.clone()))).collect();
        ck.check_compatible(self.cfg.algo, &self.cfg.env, &expected)?;
        let mut leaves = vec![];
        for (name, a) in self.programs.state_avals.iter() {
            let t = ck.take(&format!("state.{name}"))?;
            leaves.push(self.client.buffer_from_bytes(a, t.bytes()?)?);
        }
        let state = pytree::rebuild(&self.programs.state_avals, leaves)?;
        self.updater.load(&self.client, state)?;
        self.p = Progress::from_checkpoint(ck, self.dims.seeds, self.dims.act)?;
        // The loop's time up to this checkpoint, which a session killed after it never wrote
        // to summary.json; without the file (older runs), or with a figure no loop time can be,
        // summary.json's figure stands.
        let usage = self.loop_usage_at(self.p.step).unwrap_or_default();
        if let Some(wall) = usage["loop_wall_s"].as_f64().and_then(super::summary::plausible_wall_s) {
            self.loop_wall_s = wall;
        }
        let recorded = serde_json::from_value(usage["sessions"].clone())
            .unwrap_or_else(|_| super::summary::read(&self.dir).map(|s| s.sessions).unwrap_or_default());
        self.sessions.resume_at(&self.dir, self.p.step, recorded);
        let gym = envs::gym::is_gym_id(&self.cfg.env);
        for k in 0..self.dims.seeds {
            // Rebuild the env mid-episode: its seeded reset, then the episode's actions.
            let seed = self.cfg.seeds[k];
            let env = &mut self.envs.envs_mut()[k];
            let mut obs = env.reset(episode_seed(seed, EpisodeKind::Train, self.p.episode_index[k]))?;
            for a in self.p.episode_actions[k].chunks(self.dims.act) {
                obs = env.step(&unscale(a, &self.space))?.obs;
            }
            let reproduced = self.replay.buffer(k).last_next_obs() == Some(&to_f32(&obs)[..]);
            if !self.p.episode_actions[k].is_empty() && !reproduced {
                if !gym {
                    bail!("seed {seed}: replaying the current episode does not reproduce the stored observation (the env or its version differs from the run's)");
                }
                // A Gymnasium env's state is not in the checkpoint, and this one does not
                // replay its episode (it is not deterministic under its seed): a fresh episode.
                // Its transitions so far stay in the buffer, each one whole.
                eprintln!(
                    "note: seed {seed}: {} did not reproduce its interrupted episode {} from its seeded reset \
                     and {} actions (its state is not checkpointed); the resume starts a fresh episode",
                    self.cfg.env,
                    self.p.episode_index[k],
                    self.p.episode_actions[k].len() / self.dims.act
                );
                self.p.episode_index[k] += 1;
                (self.p.episode_return[k], self.p.episode_length[k]) = (0.0, 0);
                self.p.episode_actions[k].clear();
                obs = env.reset(episode_seed(seed, EpisodeKind::Train, self.p.episode_index[k]))?;
            }
            self.obs[k] = obs;
        }
        Ok(())
    }
}

/// What creating a new run directory adds, recorded before it is created, so that a start
/// refused before its `config.toml` exists removes exactly that: the directories made (the run
/// directory and missing parents), `checkpoints/`, and a `.lock` that was not there.
struct Created {
    dir: PathBuf,
    /// The missing directories, deepest first.
    dirs: Vec<PathBuf>,
    checkpoints: bool,
    lock: bool,
}

impl Created {
    fn before(dir: &Path) -> Created {
        let dirs =
            dir.ancestors().take_while(|d| !d.as_os_str().is_empty() && !d.exists()).map(Path::to_path_buf).collect();
        Created {
            dir: dir.to_path_buf(),
            dirs,
            checkpoints: !dir.join("checkpoints").exists(),
            lock: !dir.join(rundir::LOCK_FILE).exists(),
        }
    }

    /// Best effort: `remove_dir` leaves any directory that holds something else.
    fn remove(&self) {
        if self.lock {
            let _ = std::fs::remove_file(self.dir.join(rundir::LOCK_FILE));
        }
        if self.checkpoints {
            let _ = std::fs::remove_dir(self.dir.join("checkpoints"));
        }
        for d in &self.dirs {
            let _ = std::fs::remove_dir(d);
        }
    }
}

/// Removes what a killed writer left in `dir` (under its lock), saying so.
fn remove_stale_temp_files(dir: &Path) -> Result<()> {
    for path in rundir::remove_stale_temp_files(dir)? {
        eprintln!("removed {}, a temporary file left by a process that was killed while writing", path.display());
    }
    Ok(())
}

/// Removes `checkpoints/best_actors.safetensors` of a run that restarts before any evaluation
/// it keeps.
fn remove_best_actors(dir: &Path) -> Result<()> {
    let path = best::best_actors_path(dir);
    match std::fs::remove_file(&path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            Err(e).with_context(|| format!("cannot remove {}", path.display()))
        }
        _ => Ok(()),
    }
}

/// Updates start once `step > learning_starts`: a run no longer than that only collects.
fn warn_if_no_updates(cfg: &TrainConfig) {
    if cfg.learning_starts >= cfg.steps {
        let (learning_starts, steps) = (cfg.learning_starts, cfg.steps);
        eprintln!("warning: learning_starts = {learning_starts} is not below steps = {steps}: this run makes no gradient updates (its actor stays at its initialisation)");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn what_a_refused_start_created_is_removed_and_nothing_else() {
        let root = tempfile::tempdir().unwrap();
        let dir = root.path().join("a/b/run");
        let created = Created::before(&dir);
        std::fs::create_dir_all(dir.join("checkpoints")).unwrap();
        drop(rundir::lock(&dir).unwrap());
        created.remove();
        assert!(!root.path().join("a").exists());
        // A directory that was there stays, with what it held.
        let mine = root.path().join("mine");
        std::fs::create_dir_all(&mine).unwrap();
        std::fs::write(mine.join("notes.txt"), "").unwrap();
        let created = Created::before(&mine);
        std::fs::create_dir_all(mine.join("checkpoints")).unwrap();
        drop(rundir::lock(&mine).unwrap());
        created.remove();
        let left: Vec<_> = std::fs::read_dir(&mine).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(left, ["notes.txt"]);
    }
}
