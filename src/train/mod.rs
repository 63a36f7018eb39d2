//! The one host training loop, shared by all nine algorithms (SB3's off-policy loop):
//! act (uniform random before `learning_starts`, then the compiled actor plus noise), step the S
//! envs, store transitions, and once `step > learning_starts` run `gradient_steps` compiled
//! updates every `train_freq` steps; log, evaluate and checkpoint on schedule.
//!
//! Determinism: every random stream of seed k derives from seed k alone — network init, the
//! update key, replay sampling, exploration, and the reset seed of every episode (episode i of
//! seed k resets with `episode_seed(k, i)`: the same distributions as one seeded stream, and an
//! episode is replayable). So seed k of a multi-seed run follows the single-seed run of seed k
//! up to float reassociation, and a resumed run continues exactly: the checkpoint holds the
//! device state, the replay, the host RNG states and the current episode's actions, replayed
//! from the episode's seeded reset to rebuild each env (checked against the stored observation).
//!
//! One trainer at a time uses a run directory (`rundir.rs`), and a stop signal ends the loop
//! cleanly (`signals.rs`). A resume finds no checkpoint yet (the run starts from step 0 with its
//! `config.toml`), a checkpoint whose config differs from `config.toml` (refused, listing the
//! fields), a finished run with no larger `steps` (nothing to do), or the ordinary case, which may
//! start inside an update phase (a stop is honoured between updates): the resumed loop first runs
//! the updates that phase still owes (`updates_due_by`), then its step's schedule.
//!
//! Here: the [`Trainer`] and its loop. Elsewhere: opening a run and the checkpoint round trip
//! (`open.rs`), the state and its updates, batched or in seed groups (`updater.rs`, `groups.rs`),
//! the programs (`programs.rs`), host progress (`progress.rs`), the bar (`bar.rs`), bias
//! evaluations (`bias.rs`), the matmul settings (`matmuls.rs`); the algorithms (`agents/`), the
//! file formats (`checkpoint.rs`, `metrics.rs`, `tensorboard.rs`), the replay (`replay.rs`).
//! Next to read: `agents/mod.rs`.

use crate::agents::{Batch, Dims, UpdateMetrics};
use crate::config::TrainConfig;
use crate::episodes::{episode_seed, run_episodes, unscale, EpisodeKind};
use crate::metrics::{mean_std, EvalRow, MetricsRow, RunLog};
use crate::replay::MultiReplay;
use crate::tensorboard::{TensorBoard, TB_DIR};
use anyhow::{bail, Context, Result};
use envs::{Env, Space, VecEnv};
use graphs::pjrt::Client;
use std::path::{Path, PathBuf};
use std::time::Instant;

mod bar;
pub mod best;
pub mod bias;
mod groups;
mod matmuls;
pub mod memory;
mod open;
mod packed;
mod preflight;
mod programs;
mod progress;
pub mod rundir;
pub mod sessions;
pub mod signals;
mod summary;
mod updater;
pub use bar::{end_of_run, Session, PROGRESS_EVERY_S};
use best::BestActors;
use bias::BiasPrograms;
pub(crate) use groups::{check_seed_axis, group_rows, SINGLE_THREADED};
pub use matmuls::Matmuls;
use packed::PackedMetrics;
pub use preflight::{preflight, preflight_within};
use programs::keys;
pub use programs::{act, compile_act, Programs, UpdateProgram, UpdateVariants};
pub(crate) use programs::{init_programs, traced_update, Learner};
use progress::Progress;
use rundir::RunDirLock;
use summary::previous_usage;
pub use summary::{peak_rss_bytes, peak_rss_mib, Summary};
pub use updater::StateView;
pub(crate) use updater::{build_programs, Updater};

pub(super) fn to_f32(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// A training session: programs, state, envs, replay and logs of one run directory.
pub struct Trainer {
    cfg: TrainConfig,
    client: Client,
    matmuls: Matmuls,
    dims: Dims,
    /// The programs that read the state of all seeds: acting for evaluations, and its avals.
    programs: Programs,
    /// The agents' state and the programs that update it and explore with it.
    updater: Updater,
    envs: VecEnv,
    eval_envs: Vec<Box<dyn Env + Send>>,
    /// One env per seed for the bias evaluations (built when they are on, or on first use).
    bias_envs: Vec<Box<dyn Env + Send>>,
    /// The bias evaluations' programs (compiled at start-up when the loop runs them).
    bias: Option<BiasPrograms>,
    space: Space,
    replay: MultiReplay,
    batch: Batch<Vec<f32>>,
    obs: Vec<Vec<f64>>,
    p: Progress,
    /// The packed metrics of the last full update and of the last critic-only one.
    last_metrics: [Option<PackedMetrics>; 2],
    log: RunLog,
    dir: PathBuf,
    compiles_at_start: usize,
    startup_compiles: usize,
    /// Seconds in the training loop before the current [`Trainer::run_until`]: earlier
    /// sessions' (from the checkpoint resumed, else `summary.json`) and earlier calls'.
    loop_wall_s: f64,
    /// When the current [`Trainer::run_until`] started its loop.
    loop_start: Option<Instant>,
    last_returns: Vec<Option<f64>>,
    best: BestActors,
    /// What ran in each session of the run, this one's included.
    sessions: sessions::Sessions,
    _lock: RunDirLock,
    /// Resumed from the run's final checkpoint with no larger `steps`: running changes nothing.
    finished: bool,
    /// Show progress on stderr: a bar on a terminal, else plain lines (`bar.rs`).
    pub progress_bar: bool,
    /// The least time between two plain progress lines, seconds ([`PROGRESS_EVERY_S`]).
    pub progress_every_s: f64,
    /// Also write the logged rows as TensorBoard event files (`RUN_DIR/tb/seed_<k>/`), from the
    /// next [`Trainer::run_until`] on. A switch of the session, not of the run's config (whose
    /// hash names run directories).
    pub tensorboard: bool,
}

impl Trainer {
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// Env steps per seed done so far.
    pub fn step(&self) -> u64 {
        self.p.step
    }

    /// Gradient updates done so far.
    pub fn updates(&self) -> u64 {
        self.p.n_updates
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Resumed from the run's final checkpoint without a larger `steps`: [`Trainer::run`] only
    /// reports the run's summary.
    pub fn is_finished(&self) -> bool {
        self.finished
    }

    /// The device state of all seeds (evaluation, bias, checkpoints, tests, export); with seed
    /// groups a copy assembled from theirs on each call.
    pub fn state(&self) -> Result<StateView<'_>> {
        self.updater.state(&self.client)
    }

    /// The seed groups the updates run in (1: one batched program).
    pub fn seed_groups(&self) -> usize {
        self.updater.seed_groups()
    }

    /// Exploration actions `[S][act]` in [-1, 1] of the current actors for the observations
    /// `obs` (`[S][obs]`), with the key words `key` (`[S, 2]`).
    pub fn act(&self, obs: &[Vec<f64>], key: &[u32]) -> Result<Vec<Vec<f32>>> {
        self.updater.act(&self.client, obs, key)
    }

    pub fn matmuls(&self) -> &Matmuls {
        &self.matmuls
    }

    pub fn client(&self) -> &Client {
        &self.client
    }

    pub fn programs(&self) -> &Programs {
        &self.programs
    }

    /// Every seed's best evaluation so far (`None` before its first).
    pub fn best_records(&self) -> &[Option<best::BestRecord>] {
        &self.best.records
    }

    fn select_actions(&mut self) -> Result<Vec<Vec<f32>>> {
        let warmup = self.p.step < self.cfg.learning_starts;
        let mut actions: Vec<Vec<f32>> = if warmup {
            (0..self.dims.seeds)
                .map(|k| (0..self.dims.act).map(|_| self.p.action_rng[k].uniform(-1.0, 1.0) as f32).collect())
                .collect()
        } else {
            let key = keys(&self.cfg.seeds, 0x6163_7400, self.p.step);
            let actions = self.act(&self.obs, &key)?;
            // The parameters are checked after every update, so a non-finite action comes from
            // the observation: the simulation itself blew up.
            for (k, a) in actions.iter().enumerate() {
                if let Some(i) = a.iter().position(|x| !x.is_finite()) {
                    let obs = if self.obs[k].iter().all(|x| x.is_finite()) { "finite" } else { "non-finite" };
                    let (algo, seed, step, x) = (self.cfg.algo, self.cfg.seeds[k], self.p.step, a[i]);
                    bail!(
                        "training diverged: {algo} seed {seed} at step {step}: \
                         the actor's action[{i}] = {x} is not finite (its observation is {obs})"
                    );
                }
            }
            actions
        };
        // SB3 adds the deterministic actors' exploration noise also to warm-up actions, then clips.
        if self.cfg.algo.is_deterministic() && self.cfg.action_noise > 0.0 {
            for (k, a) in actions.iter_mut().enumerate() {
                for x in a.iter_mut() {
                    let n = self.p.action_rng[k].standard_normal() * self.cfg.action_noise;
                    *x = (*x as f64 + n).clamp(-1.0, 1.0) as f32;
                }
            }
        }
        Ok(actions)
    }

    fn env_step(&mut self) -> Result<()> {
        let actions = self.select_actions()?;
        let unscaled: Vec<Vec<f64>> = actions.iter().map(|a| unscale(a, &self.space)).collect();
        let steps =
            self.envs.step_each(&unscaled).with_context(|| format!("env step {} of the run", self.p.step + 1))?;
        // Everything that touches shared state runs in seed order.
        for (k, st) in steps.into_iter().enumerate() {
            let obs = to_f32(&self.obs[k]);
            self.replay.push(k, &obs, &actions[k], st.reward as f32, &to_f32(&st.obs), st.terminated);
            self.p.episode_return[k] += st.reward;
            self.p.episode_length[k] += 1;
            self.p.episode_actions[k].extend_from_slice(&actions[k]);
            if st.terminated || st.truncated {
                self.log.log(&MetricsRow {
                    step: self.p.step + 1,
                    seed: self.cfg.seeds[k],
                    episode_return: Some(self.p.episode_return[k]),
                    episode_length: Some(self.p.episode_length[k]),
                    ..Default::default()
                })?;
                self.last_returns[k] = Some(self.p.episode_return[k]);
                self.p.episode_index[k] += 1;
                (self.p.episode_return[k], self.p.episode_length[k]) = (0.0, 0);
                self.p.episode_actions[k].clear();
                let seed = episode_seed(self.cfg.seeds[k], EpisodeKind::Train, self.p.episode_index[k]);
                self.obs[k] = self.envs.envs_mut()[k].reset(seed)?;
            } else {
                self.obs[k] = st.obs;
            }
        }
        self.p.step += 1;
        Ok(())
    }

    /// One step of the loop without its schedule (logs, evaluations, checkpoints): an env step
    /// for every seed, then the gradient steps when they are due.
    pub fn train_step(&mut self) -> Result<()> {
        self.env_step()?;
        let t = self.p.step;
        if t > self.cfg.learning_starts && t.is_multiple_of(self.cfg.train_freq as u64) {
            for _ in 0..self.cfg.gradient_steps {
                self.update()?;
            }
        }
        Ok(())
    }

    /// Runs the updates the schedule still owes at the current step ([`updates_due_by`]): its
    /// whole update phase, or what a stop inside it left. A stop signal is honoured between
    /// two updates, so a long phase never outlasts it; the signal's name is returned then.
    fn run_owed_updates(&mut self) -> Result<Option<&'static str>> {
        while self.p.n_updates < updates_due_by(&self.cfg, self.p.step) {
            if let Some(signal) = signals::pending() {
                return Ok(Some(signal));
            }
            self.update()?;
        }
        Ok(None)
    }

    /// One compiled gradient step for all seeds.
    pub fn update(&mut self) -> Result<()> {
        self.replay.sample(&mut self.batch);
        self.p.n_updates += 1;
        // One small copy of the metrics per update: it waits for the update, which the next
        // step's act waits for anyway, so a divergence stops the run at the update that caused
        // it, before any checkpoint or action uses its state.
        let packed = self.updater.update(&self.client, &self.batch, self.p.n_updates)?;
        if let Some((k, what)) = packed.first_non_finite() {
            bail!(
                "training diverged: {} seed {} at step {} (update {}): {what}. Nothing was checkpointed after this update: \
                 checkpoints/latest.safetensors, if written, holds the last good state",
                self.cfg.algo, self.cfg.seeds[k], self.p.step, self.p.n_updates
            );
        }
        let variant = usize::from(packed.critic_only);
        self.last_metrics[variant] = Some(packed);
        Ok(())
    }

    /// Each seed's metrics of the last update, from the host copies `update` already made: for
    /// TD3 / MPG-SD the actor loss comes from the last full update, and the fields a later
    /// critic-only update computed override the older ones.
    fn last_update_metrics(&self) -> Vec<UpdateMetrics<f64>> {
        let mut fields: Vec<Vec<Option<f64>>> = vec![vec![None; UpdateMetrics::<f64>::COLUMNS.len()]; self.dims.seeds];
        let mut ran: Vec<&PackedMetrics> = self.last_metrics.iter().flatten().collect();
        ran.sort_by_key(|m| m.update);
        for m in ran {
            m.write_into(&mut fields);
        }
        fields.into_iter().map(UpdateMetrics::from_vec).collect()
    }

    fn log_training(&mut self, updates_per_s: f64, steps_per_s: f64) -> Result<()> {
        for (k, update) in self.last_update_metrics().into_iter().enumerate() {
            self.log.log(&MetricsRow {
                step: self.p.step,
                seed: self.cfg.seeds[k],
                update,
                updates_per_s: Some(updates_per_s),
                env_steps_per_s: Some(steps_per_s),
                ..Default::default()
            })?;
        }
        // Non-finite values never get here: `update` checks every update's metrics.
        Ok(())
    }

    /// Evaluate every seed's deterministic policy over `episodes` episodes on its own env, and
    /// keep the actors that beat their seed's best (`checkpoints/best_actors.safetensors`).
    pub fn evaluate(&mut self, episodes: usize) -> Result<Vec<(f64, f64)>> {
        // From the step, not from a count of evaluations: an evaluation's episodes do not depend
        // on what ran before it in this process, and there is at most one per step.
        let base = self.p.step * episodes as u64;
        let seeds = &self.cfg.seeds;
        let reset_seed = |k: usize, i: u64| episode_seed(seeds[k], EpisodeKind::Eval, base + i);
        let state = self.updater.state(&self.client)?;
        let actor = &state.actor.params;
        let zero_key = vec![0u32; 2 * self.dims.seeds];
        let (client, exe) = (&self.client, &self.programs.act_det);
        let returns = run_episodes(&mut self.eval_envs, &self.space, episodes, reset_seed, |obs| {
            act(client, exe, actor, obs, &zero_key)
        })?;
        let out: Vec<(f64, f64)> = returns.iter().map(|r| mean_std(r)).collect();
        for (&(mean_return, std_return), &seed) in out.iter().zip(seeds) {
            self.log.log_eval(&EvalRow { step: self.p.step, seed, mean_return, std_return, episodes })?;
        }
        if self.best.observe(seeds, self.p.step, &out, actor)? {
            self.best.write(&self.cfg, &self.dir)?;
        }
        Ok(out)
    }

    /// Train until `cfg.steps` (or a stop signal), evaluating and checkpointing on schedule,
    /// then evaluate a last time and checkpoint.
    pub fn run(&mut self) -> Result<Summary> {
        self.run_until(self.cfg.steps)
    }

    /// Train until env step `stop` per seed. Stopping before `cfg.steps` behaves as a signal:
    /// a checkpoint (unless no step was taken), no final evaluation, so a resumed run continues
    /// as if never stopped. On a finished run, returns its summary and writes nothing (but a
    /// missing `summary.json`, from a kill just after the final checkpoint).
    pub fn run_until(&mut self, stop: u64) -> Result<Summary> {
        if self.finished {
            return summary::of_finished_run(self);
        }
        self.open_tensorboard()?;
        let total = self.cfg.steps;
        let start = self.p.step;
        let rss_before = previous_usage(&self.dir).1;
        self.loop_start = Some(Instant::now());
        let stop = stop.min(total);
        if self.progress_bar {
            let g = self.seed_groups();
            let groups = if g == 1 { String::new() } else { format!(", updated in {g} seed groups") };
            eprintln!(
                "{} on {} ({} seed(s){groups}): {} programs compiled in {:.2} s",
                self.cfg.algo, self.cfg.env, self.dims.seeds, self.startup_compiles, self.programs.compile_s
            );
        }
        let mode = bar::Mode::detect(self.progress_bar, self.progress_every_s);
        let mut bar = bar::Bar::new(mode, bar::Schedule::of(&self.cfg), self.p.step, self.p.n_updates, self.dims.seeds);
        let updates_at_start = self.p.n_updates;
        let mut last = (Instant::now(), self.p.step, self.p.n_updates);
        let mut signal = None;
        let interrupted = loop {
            // A checkpoint written inside an update phase owes the rest of it: that comes
            // first, then the schedule of its step, as the uninterrupted run had them.
            let mid_phase = self.p.n_updates < updates_due_by(&self.cfg, self.p.step);
            if !mid_phase && self.p.step >= total {
                break false;
            }
            signal = signals::pending();
            if signal.is_some() || (!mid_phase && self.p.step >= stop) {
                break true;
            }
            if !mid_phase {
                self.env_step()?;
            }
            signal = self.run_owed_updates()?;
            if signal.is_some() {
                break true;
            }
            let t = self.p.step;
            if self.cfg.log_every > 0 && t.is_multiple_of(self.cfg.log_every) && self.p.n_updates > 0 {
                let dt = last.0.elapsed().as_secs_f64().max(1e-9);
                let (ups, sps) = ((self.p.n_updates - last.2) as f64 / dt, (t - last.1) as f64 / dt);
                self.log_training(ups, sps)?;
                last = (Instant::now(), t, self.p.n_updates);
            }
            if self.cfg.eval_every > 0 && t.is_multiple_of(self.cfg.eval_every) && t < total {
                let started = Instant::now();
                let r = self.evaluate(self.cfg.eval_episodes)?;
                bar.eval(t, &r, started.elapsed());
            }
            // Also at the last step (there is no final bias evaluation after the loop).
            if self.cfg.bias_every > 0 && t.is_multiple_of(self.cfg.bias_every) {
                let started = Instant::now();
                let r = self.evaluate_bias()?;
                let means = r.iter().map(|e| (e.row.mean_bias, e.row.mean_normalised_bias)).collect();
                bar.bias(t, means, started.elapsed());
            }
            if self.cfg.checkpoint_every > 0 && t.is_multiple_of(self.cfg.checkpoint_every) && t < total {
                self.save_checkpoint()?;
            }
            bar.tick(t, self.p.n_updates, &self.last_returns);
        };
        bar.finish();
        let r = if interrupted { vec![] } else { self.evaluate(self.cfg.eval_episodes)? };
        let final_eval = self.cfg.seeds.iter().zip(r).map(|(&s, (m, sd))| (s, m, sd)).collect();
        // Stopped before the first step or update of this session: the checkpoint (if any)
        // already holds this state, and a run without one resumes from step 0.
        if !interrupted || self.p.step > start || self.p.n_updates > updates_at_start {
            self.save_checkpoint()?;
        }
        let compiles = graphs::jit::compile_count() - self.compiles_at_start;
        let summary = Summary {
            steps: self.p.step,
            updates: self.p.n_updates,
            final_eval,
            interrupted,
            signal: signal.map(String::from),
            compiles,
            startup_compiles: self.startup_compiles,
            compile_s: self.programs.compile_s,
            wall_s: Some(self.loop_wall()),
            peak_rss_bytes: peak_rss_bytes().map(|b| b.max(rss_before)),
            seed_groups: Some(self.seed_groups()),
            matmuls: Some(self.matmuls.record()),
            sessions: self.sessions.up_to(self.p.step),
            gym: envs::gym::is_gym_id(&self.cfg.env).then(envs::gym::worker_facts).flatten(),
        };
        if compiles > 0 {
            eprintln!("warning: {compiles} XLA compilations happened inside the training loop");
        }
        (self.loop_wall_s, self.loop_start) = (self.loop_wall(), None);
        summary::write(&self.dir, &summary)?;
        Ok(summary)
    }

    /// Seconds in the training loop so far, over every session of the run.
    fn loop_wall(&self) -> f64 {
        self.loop_wall_s + self.loop_start.map_or(0.0, |t| t.elapsed().as_secs_f64())
    }

    /// Opens the event files of this session (once per trainer) when [`Trainer::tensorboard`]
    /// is on; when off, an existing `tb/` is still cut back to this session's start, so it
    /// never holds rows the CSVs no longer have.
    fn open_tensorboard(&mut self) -> Result<()> {
        if self.log.has_tensorboard() {
            return Ok(());
        }
        let dir = self.dir.join(TB_DIR);
        if self.tensorboard {
            self.log.set_tensorboard(TensorBoard::open(&dir, &self.cfg.seeds, self.p.step)?);
        } else {
            TensorBoard::prepare(&dir, &self.cfg.seeds, self.p.step)?;
        }
        Ok(())
    }
}

/// Gradient updates the schedule has run by the end of env step `step`: `gradient_steps` at
/// every step past `learning_starts` that is a multiple of `train_freq`. A checkpoint holding
/// fewer was written inside that step's update phase (a stop signal between two updates).
pub(crate) fn updates_due_by(cfg: &TrainConfig, step: u64) -> u64 {
    if step <= cfg.learning_starts {
        return 0;
    }
    let f = cfg.train_freq as u64;
    (step / f - cfg.learning_starts / f) * cfg.gradient_steps as u64
}
