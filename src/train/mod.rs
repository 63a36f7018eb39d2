//! The one host training loop, shared by all nine algorithms (SB3's off-policy loop):
//! act (uniform random before `learning_starts`, then the compiled actor plus noise), step the S
//! envs, store transitions, and once `step > learning_starts` run `gradient_steps` compiled
//! updates every `train_freq` steps; log, evaluate and checkpoint on schedule.
//!
//! Determinism: every random stream of seed k derives from seed k alone — network init, the
//! update key, replay sampling, exploration, and the reset seed of every episode (episode i of
//! seed k resets with `episode_seed(k, i)`, a fresh seeded reset per episode instead of one
//! seeded stream: the same distributions, and it makes an episode replayable). So seed k of a
//! multi-seed run follows the single-seed run of seed k up to float reassociation, and a
//! resumed run continues exactly: the checkpoint holds the device state, the replay, the host
//! RNG states and the current episode's actions, from which each env's state is rebuilt by
//! replaying them from the episode's seeded reset (and checked against the stored observation).
//!
//! A run directory is used by one trainer at a time (`rundir.rs`: the lock, stale temporary
//! files, atomic writes), and a stop signal ends the loop cleanly (`signals.rs`). Resuming
//! decides between four cases: no checkpoint yet (the run starts from step 0 with its
//! `config.toml`), a checkpoint whose config differs from `config.toml` (refused, listing the
//! fields), a finished run with no larger `steps` (nothing to do), and the ordinary case.
//!
//! Not here: the algorithms (`agents/`), the file formats (`checkpoint.rs`, `metrics.rs`),
//! the replay (`replay.rs`). Next to read: `agents/mod.rs`.

use crate::agents::{make_agent, Agent, AgentState, Batch, Dims, Layout, UpdateMetrics};
use crate::checkpoint::{Checkpoint, HostTensor};
use crate::config::TrainConfig;
use crate::eval::{episode_seed, run_episodes, unscale, EpisodeKind};
use crate::metrics::{mean_std, EvalRow, MetricsRow, RunLog};
use crate::replay::MultiReplay;
use anyhow::{anyhow, bail, Context, Result};
use envs::{Env, Space, VecEnv};
use graphs::jit::{run_tree, StepProgram};
use graphs::pjrt::{Client, DeviceBuffer, Executable};
use graphs::random::{key_words, threefry2x32_host};
use graphs::{Aval, DType, Graph, Tensor, Tree};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

mod progress;
pub mod rundir;
pub mod signals;
use progress::Progress;
use rundir::RunDirLock;

/// Key words `[S, 2]` for a device program, one row per seed, from (seed, purpose, counter).
fn keys(seeds: &[u64], purpose: u32, counter: u64) -> Vec<u32> {
    seeds
        .iter()
        .flat_map(|&s| threefry2x32_host(key_words(s), [counter as u32, (counter >> 32) as u32 ^ purpose]))
        .collect()
}

fn to_f32(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// One compiled variant of the update and which [`UpdateMetrics`] fields its packed metrics
/// output `[n + 1, S]` holds, in field order; the last row is 1 where every parameter of the
/// updated networks is finite, else 0.
pub struct UpdateProgram {
    /// `(state, batch) -> (state', metrics [n + 1, S])`.
    pub program: StepProgram,
    /// `present[j]`: field j of [`UpdateMetrics::into_vec`] is a row of the output.
    pub present: Vec<bool>,
}

/// `[S]` f32: 1 where every value of `t` (leading seed axis) is finite, else 0. The comparison
/// is false for NaN as well as for inf.
fn all_finite(t: &Tensor) -> Tensor {
    let ok = t.abs().le(&t.lit(f32::MAX as f64)).convert(DType::F32);
    let axes: Vec<usize> = (1..t.rank()).collect();
    if axes.is_empty() {
        ok
    } else {
        ok.min_over(&axes)
    }
}

/// The compiled programs of one agent.
pub struct Programs {
    /// The full update (critic, protester, actor, temperature, targets).
    pub update: UpdateProgram,
    /// The critic-only variant for delayed actor updates (TD3, MPG-SD).
    pub update_critic: Option<UpdateProgram>,
    /// Acting with exploration (stochastic policies sample; deterministic ones add host noise).
    pub act: Executable,
    /// Acting deterministically (evaluation): tanh(mu) or the deterministic actor.
    pub act_det: Executable,
    /// Which networks the state has.
    pub layout: Layout,
    /// The state's names and avals (the checkpoint's `state.*` tensors).
    pub state_avals: Tree<Aval>,
    /// The batch's avals, host arrays uploaded in this shape.
    pub batch_avals: Batch<Aval>,
    /// Seconds spent tracing and compiling.
    pub compile_s: f64,
}

/// Compile the update variant `policy_step` of `agent` with per-executable XLA `options`.
fn compile_update(client: &Client, agent: &dyn Agent, state_avals: &Tree<Aval>, batch_avals: &Batch<Aval>, policy_step: bool, options: &[(&str, bool)]) -> Result<UpdateProgram> {
    let layout = agent.layout();
    let mut present = vec![];
    let program = StepProgram::build_with(client, state_avals, &batch_avals.clone().into_vec(), options, |g, st, bt| {
        let state = AgentState::from_tree(st, &layout).expect("the state avals were checked against the layout");
        let batch = Batch::from_vec(bt).expect("five batch inputs");
        let (next, metrics) = agent.update(&state, &batch, policy_step);
        let fields = metrics.into_vec();
        present = fields.iter().map(Option::is_some).collect();
        let mut rows: Vec<Tensor> = fields.into_iter().flatten().map(|m| m.expand_dims(0)).collect();
        // Finite losses can still take a step to inf parameters, whose NaN shows only in the
        // next update's losses, after the actor has acted on them. The online networks suffice:
        // targets and Adam moments follow from them.
        let nets = [Some(&next.actor)].into_iter().chain(next.critics.iter().map(Some)).chain([next.protester.as_ref(), next.log_alpha.as_ref()]);
        let params_finite = nets.flatten().flat_map(|n| n.params.values()).map(all_finite).reduce(|a, b| a.minimum(&b)).expect("every agent has an actor");
        rows.push(params_finite.expand_dims(0));
        let refs: Vec<&Tensor> = rows.iter().collect();
        (next.into_tree(), vec![g.concatenate(&refs, 0)])
    })
    .with_context(|| format!("compiling the update program (policy_step = {policy_step})"))?;
    Ok(UpdateProgram { program, present })
}

/// Compile an act program of `agent` for `seeds` observations of width `obs`, reading the actor
/// parameters of these avals: `(actor, obs [S, obs], key [S, 2]) -> action [S, act]`.
pub fn compile_act(client: &Client, agent: &dyn Agent, actor_avals: &Tree<Aval>, seeds: usize, obs: usize, deterministic: bool) -> Result<Executable> {
    let g = Graph::new();
    let actor = actor_avals.map(|_, a| g.input_aval(a));
    let obs = g.input(DType::F32, &[seeds, obs]);
    let key = g.input(DType::U32, &[seeds, 2]);
    let a = agent.act(&actor, &obs, &key, deterministic);
    graphs::jit::compile(client, &g, &[a], &[]).context("compiling the act program")
}

/// Trace and compile the init, update and act programs; returns them and the initial state.
/// `options` are per-executable XLA options of the update programs.
pub fn build_programs(client: &Client, agent: &dyn Agent, dims: Dims, seeds: &[u64], options: &[(&str, bool)]) -> Result<(Programs, AgentState<DeviceBuffer>)> {
    let t0 = Instant::now();
    let layout = agent.layout();
    let init_key = client.buffer(&keys(seeds, 0x696e_6974, 0), &[dims.seeds, 2])?;
    let state = run_tree(client, &[&init_key], |_, k| agent.init(&k[0]).into_tree()).context("compiling the init program")?;
    let state_avals = state.map(|_, b| b.aval().clone());
    let state = AgentState::from_tree(state, &layout)?;
    let batch_avals = Batch::avals(dims);
    let update = compile_update(client, agent, &state_avals, &batch_avals, true, options)?;
    let update_critic = (agent.policy_delay() > 1).then(|| compile_update(client, agent, &state_avals, &batch_avals, false, options)).transpose()?;
    let actor_avals = state.actor.params.map(|_, b| b.aval().clone());
    let act = compile_act(client, agent, &actor_avals, dims.seeds, dims.obs, false)?;
    let act_det = compile_act(client, agent, &actor_avals, dims.seeds, dims.obs, true)?;
    let programs = Programs { update, update_critic, act, act_det, layout, state_avals, batch_avals, compile_s: t0.elapsed().as_secs_f64() };
    Ok((programs, state))
}

/// Run an act program on borrowed actor buffers: actions `[S][act]` in [-1, 1].
pub fn act(client: &Client, exe: &Executable, actor: &Tree<DeviceBuffer>, obs: &[Vec<f64>], key: &[u32]) -> Result<Vec<Vec<f32>>> {
    let s = obs.len();
    let flat: Vec<f32> = obs.iter().flat_map(|o| o.iter().map(|&x| x as f32)).collect();
    let obs_buf = client.buffer(&flat, &[s, obs[0].len()])?;
    let key_buf = client.buffer(key, &[s, 2])?;
    let mut args: Vec<&DeviceBuffer> = actor.values().collect();
    args.push(&obs_buf);
    args.push(&key_buf);
    let out = exe.execute_borrowed(&args)?.remove(0).to_host::<f32>()?;
    let n = out.len() / s;
    Ok(out.chunks(n).map(|c| c.to_vec()).collect())
}

/// The packed metrics of the last run of an update variant, still on the device.
struct LastMetrics {
    /// The update (1-based count) that produced them.
    update: u64,
    packed: DeviceBuffer,
}

/// A training session: programs, state, envs, replay and logs of one run directory.
pub struct Trainer {
    cfg: TrainConfig,
    client: Client,
    dims: Dims,
    programs: Programs,
    state: Option<AgentState<DeviceBuffer>>,
    envs: VecEnv,
    eval_envs: Vec<Box<dyn Env + Send>>,
    space: Space,
    replay: MultiReplay,
    batch: Batch<Vec<f32>>,
    obs: Vec<Vec<f64>>,
    p: Progress,
    /// The packed metrics of the last full update and of the last critic-only one.
    last_metrics: [Option<LastMetrics>; 2],
    log: RunLog,
    dir: PathBuf,
    compiles_at_start: usize,
    startup_compiles: usize,
    last_returns: Vec<Option<f64>>,
    /// Held while this trainer exists.
    _lock: RunDirLock,
    /// Resumed from the run's final checkpoint with no larger `steps`: running changes nothing.
    finished: bool,
    /// Show a progress bar (a TTY and not quiet).
    pub progress_bar: bool,
}

/// What a finished (or interrupted) run reports.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Summary {
    /// Env steps per seed done.
    pub steps: u64,
    /// Gradient updates done.
    pub updates: u64,
    /// The final evaluation per seed: (seed, mean return, std return).
    pub final_eval: Vec<(u64, f64, f64)>,
    /// True when stopped before `steps` (a signal, or [`Trainer::run_until`]).
    pub interrupted: bool,
    /// The signal that stopped the run (`SIGINT`, `SIGTERM`, `SIGUSR1`), if one did.
    #[serde(default)]
    pub signal: Option<String>,
    /// XLA compilations after start-up, inside the loop: 0 (every program compiles before the
    /// first step; a non-zero count is a bug).
    pub compiles: usize,
    /// Programs compiled at start-up (init, update variants, act variants).
    pub startup_compiles: usize,
    /// Seconds to trace and compile them.
    pub compile_s: f64,
}

impl Trainer {
    /// A new run in `dir` (created if missing). Refused when `dir` holds a run already (a
    /// `config.toml`), holds files a run would overwrite, or is locked by another trainer.
    pub fn new(cfg: TrainConfig, dir: &Path) -> Result<Trainer> {
        cfg.validate()?;
        envs::make(&cfg.env, &envs::parse_options(&cfg.env_options)?)?;
        // Checked before creating anything, so a refused directory is left as it was, and again
        // under the lock, against a trainer that started at the same moment.
        let refuse = || -> Result<()> {
            if dir.join("config.toml").exists() {
                bail!("{} already holds a run (config.toml exists): resume it with --resume {}, or choose another --out", dir.display(), dir.display());
            }
            if let Some(f) = rundir::existing_output(dir) {
                bail!("{} holds {f} but no config.toml, so it is not a run directory, and a run would overwrite that file: choose another --out", dir.display());
            }
            Ok(())
        };
        refuse()?;
        std::fs::create_dir_all(dir.join("checkpoints")).with_context(|| format!("cannot create run directory {}", dir.display()))?;
        let lock = rundir::lock(dir)?;
        refuse()?;
        remove_stale_temp_files(dir)?;
        warn_if_no_updates(&cfg);
        rundir::write_atomic(&dir.join("config.toml"), cfg.to_toml_string()?.as_bytes())?;
        let log = RunLog::create(dir)?;
        Trainer::assemble(cfg, dir, lock, log, None)
    }

    /// Continue the run in `dir` from its latest checkpoint; `steps` may extend the run (and is
    /// then recorded in `config.toml`). Without a checkpoint (the run stopped before its first
    /// one) the run starts from step 0 with its `config.toml`. A finished run with no larger
    /// `steps` gives a trainer whose [`Trainer::run`] changes nothing.
    pub fn resume(dir: &Path, steps: Option<u64>) -> Result<Trainer> {
        let run_cfg_path = dir.join("config.toml");
        if !run_cfg_path.is_file() {
            bail!("cannot resume {}: it holds no run ({} is missing)", dir.display(), run_cfg_path.display());
        }
        let lock = rundir::lock(dir)?;
        remove_stale_temp_files(dir)?;
        let text = std::fs::read_to_string(&run_cfg_path).with_context(|| format!("cannot resume {}: cannot read {}", dir.display(), run_cfg_path.display()))?;
        let run_cfg = TrainConfig::from_toml_str(&text).with_context(|| format!("{}", run_cfg_path.display()))?;
        let write_run_cfg = |cfg: &TrainConfig| rundir::write_atomic(&run_cfg_path, cfg.to_toml_string()?.as_bytes());
        let path = dir.join("checkpoints").join("latest.safetensors");
        if !path.exists() {
            let mut cfg = run_cfg.clone();
            if let Some(s) = steps {
                cfg.steps = s;
            }
            cfg.validate().with_context(|| format!("{}", run_cfg_path.display()))?;
            eprintln!("{} has no checkpoint yet (it stopped before its first one): starting its run from step 0 with its config.toml", dir.display());
            warn_if_no_updates(&cfg);
            if cfg != run_cfg {
                write_run_cfg(&cfg)?;
            }
            let log = RunLog::create(dir)?;
            return Trainer::assemble(cfg, dir, lock, log, None);
        }
        let mut ck = Checkpoint::load(&path).with_context(|| format!("cannot resume {}", dir.display()))?;
        let mut cfg = ck.config()?;
        // `steps` is the one field a run changes: `--resume --steps N` records N in config.toml
        // before the next checkpoint carries it.
        let diffs = rundir::config_differences(&cfg, &run_cfg, &["steps"]);
        if !diffs.is_empty() {
            bail!("{} does not belong to the run in {}: its config differs from {}:\n  {}", path.display(), dir.display(), run_cfg_path.display(), diffs.join("\n  "));
        }
        let step = ck.step()?;
        let was_finished = step >= cfg.steps;
        let target = steps.unwrap_or(run_cfg.steps);
        let finished = was_finished && target == step;
        if target < step || (target == step && !was_finished) {
            let given = match steps {
                Some(s) => format!("--steps {s}"),
                None => format!("steps = {target} in {}", run_cfg_path.display()),
            };
            bail!("cannot resume {}: {given} is not above the run's current step {step} (its checkpoint {})", dir.display(), path.display());
        }
        cfg.steps = target;
        cfg.validate()?;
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
        t.finished = finished;
        Ok(t)
    }

    fn assemble(cfg: TrainConfig, dir: &Path, lock: RunDirLock, log: RunLog, ck: Option<&mut Checkpoint<'_>>) -> Result<Trainer> {
        let options = envs::parse_options(&cfg.env_options)?;
        // The S envs step in parallel (each owns its state, so the results do not depend on the
        // schedule), on at most one thread per core.
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let envs = VecEnv::new(&cfg.env, &options, &cfg.seeds, cfg.seeds.len().min(cores))?;
        let eval_envs: Vec<Box<dyn Env + Send>> = cfg.seeds.iter().map(|_| envs::make(&cfg.env, &options)).collect::<Result<_>>()?;
        let space = envs.action_space().clone();
        let dims = Dims { seeds: cfg.seeds.len(), obs: envs.observation_space().size(), act: space.size(), batch: cfg.batch_size };
        let client = Client::cpu()?;
        let agent = make_agent(&cfg, dims);
        let compiles_before = graphs::jit::compile_count();
        let (programs, state) = build_programs(&client, agent.as_ref(), dims, &cfg.seeds, &[])?;
        let startup_compiles = graphs::jit::compile_count() - compiles_before;
        let replay = match ck {
            Some(ck) => MultiReplay::from_tensors(ck, dims.seeds, cfg.buffer_size, dims.obs, dims.act)?,
            None => MultiReplay::new(&cfg.seeds, cfg.buffer_size, dims.obs, dims.act),
        };
        let batch = Batch::zeros(dims);
        let s = dims.seeds;
        let p = Progress::new(&cfg.seeds);
        let mut t = Trainer {
            cfg,
            client,
            dims,
            programs,
            state: Some(state),
            envs,
            eval_envs,
            space,
            replay,
            batch,
            obs: vec![],
            p,
            last_metrics: [None, None],
            log,
            dir: dir.to_path_buf(),
            compiles_at_start: graphs::jit::compile_count(),
            startup_compiles,
            last_returns: vec![None; s],
            _lock: lock,
            finished: false,
            progress_bar: true,
        };
        t.obs = (0..s).map(|k| t.envs.envs_mut()[k].reset(episode_seed(t.cfg.seeds[k], EpisodeKind::Train, 0))).collect();
        Ok(t)
    }

    /// The resolved configuration.
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// Env steps per seed done so far.
    pub fn step(&self) -> u64 {
        self.p.step
    }

    /// The run directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Resumed from the run's final checkpoint without a larger `steps`: [`Trainer::run`] only
    /// reports the run's summary.
    pub fn is_finished(&self) -> bool {
        self.finished
    }

    /// The device state (for tests and export).
    pub fn state(&self) -> &AgentState<DeviceBuffer> {
        self.state.as_ref().expect("state is present between steps")
    }

    /// The PJRT client.
    pub fn client(&self) -> &Client {
        &self.client
    }

    /// The compiled programs.
    pub fn programs(&self) -> &Programs {
        &self.programs
    }

    // ---- one env step for every seed

    fn select_actions(&mut self) -> Result<Vec<Vec<f32>>> {
        let s = self.dims.seeds;
        let warmup = self.p.step < self.cfg.learning_starts;
        let deterministic_actor = self.cfg.algo.is_deterministic();
        let mut actions: Vec<Vec<f32>> = if warmup {
            (0..s).map(|k| (0..self.dims.act).map(|_| self.p.action_rng[k].uniform(-1.0, 1.0) as f32).collect()).collect()
        } else {
            let key = keys(&self.cfg.seeds, 0x6163_7400, self.p.step);
            let actions = act(&self.client, &self.programs.act, &self.state().actor.params, &self.obs, &key)?;
            // The parameters are checked after every update, so a non-finite action comes from
            // the observation: the simulation itself blew up.
            for (k, a) in actions.iter().enumerate() {
                if let Some(i) = a.iter().position(|x| !x.is_finite()) {
                    let obs = if self.obs[k].iter().all(|x| x.is_finite()) { "finite" } else { "non-finite" };
                    bail!(
                        "training diverged: {} seed {} at step {}: the actor's action[{i}] = {} is not finite (its observation is {obs})",
                        self.cfg.algo, self.cfg.seeds[k], self.p.step, a[i]
                    );
                }
            }
            actions
        };
        // SB3 adds the deterministic actors' exploration noise also to warm-up actions, then clips.
        if deterministic_actor && self.cfg.action_noise > 0.0 {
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
        let steps = self.envs.step_each(&unscaled)?;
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
                self.p.episode_return[k] = 0.0;
                self.p.episode_length[k] = 0;
                self.p.episode_actions[k].clear();
                self.obs[k] = self.envs.envs_mut()[k].reset(episode_seed(self.cfg.seeds[k], EpisodeKind::Train, self.p.episode_index[k]));
            } else {
                self.obs[k] = st.obs;
            }
        }
        self.p.step += 1;
        Ok(())
    }

    /// One compiled gradient step for all seeds.
    pub fn update(&mut self) -> Result<()> {
        self.replay.sample(&mut self.batch);
        let uploads = self.batch.zip(&self.programs.batch_avals).map(|(host, aval)| self.client.buffer(host, &aval.shape));
        let bufs: Vec<DeviceBuffer> = uploads.into_vec().into_iter().collect::<Result<_>>()?;
        let refs: Vec<&DeviceBuffer> = bufs.iter().collect();
        self.p.n_updates += 1;
        let (variant, prog) = match &self.programs.update_critic {
            Some(p) if !self.p.n_updates.is_multiple_of(self.cfg.policy_delay as u64) => (1, p),
            _ => (0, &self.programs.update),
        };
        let state = self.state.take().expect("state present").into_tree();
        let (state, mut outs) = prog.program.run(state, &refs)?;
        self.state = Some(AgentState::from_tree(state, &self.programs.layout)?);
        let packed = outs.pop().expect("the update returns its metrics");
        // One small copy per update: it waits for the update, which the next step's act waits
        // for anyway, so a divergence stops the run at the update that caused it, before any
        // checkpoint or action uses its state.
        let host = packed.to_host::<f32>()?;
        self.last_metrics[variant] = Some(LastMetrics { update: self.p.n_updates, packed });
        self.check_finite(&prog.present, &host)
    }

    /// An error naming the algorithm, the first seed, the step and the metric when an update's
    /// packed metrics `host` (`[n + 1, S]`, see [`UpdateProgram`]) hold a non-finite value.
    fn check_finite(&self, present: &[bool], host: &[f32]) -> Result<()> {
        let s = self.dims.seeds;
        let columns = present.iter().enumerate().filter(|(_, p)| **p).map(|(j, _)| j);
        let names = columns.map(|j| UpdateMetrics::<f64>::COLUMNS[j].rsplit('/').next().expect("a column name"));
        let mut rows: Vec<(String, &[f32])> = names.map(String::from).zip(host.chunks(s)).collect();
        let params = host.chunks(s).next_back().expect("the parameters' row");
        rows.push(("parameters".into(), params));
        for k in 0..s {
            let bad = rows.iter().find_map(|(name, row)| {
                let v = row[k];
                let non_finite = if name == "parameters" { v != 1.0 } else { !v.is_finite() };
                non_finite.then(|| if name == "parameters" { "some updated network parameters are non-finite (the losses were finite)".to_string() } else { format!("{name} = {v}") })
            });
            if let Some(what) = bad {
                bail!(
                    "training diverged: {} seed {} at step {} (update {}): {what}. Nothing was checkpointed after this update: \
                     checkpoints/latest.safetensors, if written, holds the last good state",
                    self.cfg.algo, self.cfg.seeds[k], self.p.step, self.p.n_updates
                );
            }
        }
        Ok(())
    }

    /// Each seed's metrics of the last update, read with one device-to-host copy per update
    /// variant: for TD3 / MPG-SD the actor loss comes from the last full update, and the
    /// fields a later critic-only update computed override the older ones.
    fn last_update_metrics(&self) -> Result<Vec<UpdateMetrics<f64>>> {
        let s = self.dims.seeds;
        let mut fields: Vec<Vec<Option<f64>>> = vec![vec![None; UpdateMetrics::<f64>::COLUMNS.len()]; s];
        let variants = [Some(&self.programs.update), self.programs.update_critic.as_ref()];
        let mut ran: Vec<(&LastMetrics, &UpdateProgram)> = self.last_metrics.iter().zip(variants).filter_map(|(m, p)| Some((m.as_ref()?, p?))).collect();
        ran.sort_by_key(|(m, _)| m.update);
        for (m, prog) in ran {
            let host = m.packed.to_host::<f32>()?; // [rows, S]
            let columns = prog.present.iter().enumerate().filter(|(_, p)| **p).map(|(j, _)| j);
            for (row, j) in columns.enumerate() {
                for (k, seed_fields) in fields.iter_mut().enumerate() {
                    seed_fields[j] = Some(host[row * s + k] as f64);
                }
            }
        }
        Ok(fields.into_iter().map(UpdateMetrics::from_vec).collect())
    }

    fn log_training(&mut self, updates_per_s: f64, steps_per_s: f64) -> Result<()> {
        let per_seed = self.last_update_metrics()?;
        for (k, update) in per_seed.iter().enumerate() {
            self.log.log(&MetricsRow {
                step: self.p.step,
                seed: self.cfg.seeds[k],
                update: update.clone(),
                updates_per_s: Some(updates_per_s),
                env_steps_per_s: Some(steps_per_s),
                ..Default::default()
            })?;
        }
        // Non-finite values never get here: `update` checks every update's metrics.
        Ok(())
    }

    /// Evaluate every seed's deterministic policy over `episodes` episodes on its own env.
    pub fn evaluate(&mut self, episodes: usize) -> Result<Vec<(f64, f64)>> {
        // From the step, not from a count of evaluations: an evaluation's episodes do not depend
        // on what ran before it in this process, and there is at most one per step.
        let base = self.p.step * episodes as u64;
        let seeds = &self.cfg.seeds;
        let reset_seed = |k: usize, i: u64| episode_seed(seeds[k], EpisodeKind::Eval, base + i);
        let actor = &self.state.as_ref().expect("state is present between steps").actor.params;
        let zero_key = vec![0u32; 2 * self.dims.seeds];
        let (client, exe) = (&self.client, &self.programs.act_det);
        let returns = run_episodes(&mut self.eval_envs, &self.space, episodes, reset_seed, |obs| act(client, exe, actor, obs, &zero_key))?;
        let mut out = vec![];
        for (r, &seed) in returns.iter().zip(&self.cfg.seeds) {
            let (m, sd) = mean_std(r);
            self.log.log_eval(&EvalRow { step: self.p.step, seed, mean_return: m, std_return: sd, episodes })?;
            out.push((m, sd));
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
            return self.finished_summary();
        }
        let total = self.cfg.steps;
        let start = self.p.step;
        let stop = stop.min(total);
        if self.progress_bar {
            eprintln!(
                "{} on {} ({} seed(s)): {} programs compiled in {:.2} s",
                self.cfg.algo, self.cfg.env, self.dims.seeds, self.startup_compiles, self.programs.compile_s
            );
        }
        let bar = if self.progress_bar { indicatif::ProgressBar::new(total) } else { indicatif::ProgressBar::hidden() };
        bar.set_style(indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps {msg}").expect("valid template"));
        bar.set_position(self.p.step);
        let mut last = (Instant::now(), self.p.step, self.p.n_updates);
        let mut interrupted = false;
        let mut signal = None;
        while self.p.step < total {
            signal = signals::pending();
            if signal.is_some() || self.p.step >= stop {
                interrupted = true;
                break;
            }
            self.env_step()?;
            let t = self.p.step;
            if t > self.cfg.learning_starts && t.is_multiple_of(self.cfg.train_freq as u64) {
                for _ in 0..self.cfg.gradient_steps {
                    self.update()?;
                }
            }
            if self.cfg.log_every > 0 && t.is_multiple_of(self.cfg.log_every) && self.p.n_updates > 0 {
                let dt = last.0.elapsed().as_secs_f64().max(1e-9);
                let (ups, sps) = ((self.p.n_updates - last.2) as f64 / dt, (t - last.1) as f64 / dt);
                self.log_training(ups, sps)?;
                let last_returns: Vec<String> = self.last_returns.iter().map(|r| r.map_or("-".into(), |r| format!("{r:.0}"))).collect();
                bar.set_message(format!("| {sps:.0} steps/s {ups:.0} updates/s | last returns {}", last_returns.join(" ")));
                last = (Instant::now(), t, self.p.n_updates);
            }
            if self.cfg.eval_every > 0 && t.is_multiple_of(self.cfg.eval_every) && t < total {
                let r = self.evaluate(self.cfg.eval_episodes)?;
                let shown: Vec<String> = r.iter().map(|(m, _)| format!("{m:.1}")).collect();
                bar.set_message(format!("| eval {}", shown.join(" ")));
            }
            if self.cfg.checkpoint_every > 0 && t.is_multiple_of(self.cfg.checkpoint_every) && t < total {
                self.save_checkpoint()?;
            }
            bar.set_position(t);
        }
        bar.finish_and_clear();
        let final_eval = if interrupted {
            vec![]
        } else {
            let r = self.evaluate(self.cfg.eval_episodes)?;
            self.cfg.seeds.iter().zip(r).map(|(&s, (m, sd))| (s, m, sd)).collect()
        };
        // Stopped before the first step of this session: the checkpoint (if any) already holds
        // this state, and a run without one resumes from step 0.
        if !interrupted || self.p.step > start {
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
        };
        if compiles > 0 {
            eprintln!("warning: {compiles} XLA compilations happened inside the training loop");
        }
        self.write_summary(&summary)?;
        Ok(summary)
    }

    fn write_summary(&self, summary: &Summary) -> Result<()> {
        rundir::write_atomic(&self.dir.join("summary.json"), serde_json::to_string_pretty(summary)?.as_bytes())
    }

    /// The summary of a finished run: its `summary.json`, or, when a kill came between the
    /// final checkpoint and that file, one rebuilt from the checkpoint and `evaluations.csv`.
    fn finished_summary(&self) -> Result<Summary> {
        let path = self.dir.join("summary.json");
        if let Some(s) = std::fs::read_to_string(&path).ok().and_then(|t| serde_json::from_str::<Summary>(&t).ok()) {
            if s.steps == self.p.step && !s.interrupted {
                return Ok(s);
            }
        }
        let rows = RunLog::read_evaluations(&self.dir)?;
        let final_eval = self
            .cfg
            .seeds
            .iter()
            .map(|&seed| {
                let r = rows.iter().rev().find(|r| r.step == self.p.step && r.seed == seed);
                r.map(|r| (seed, r.mean_return, r.std_return)).ok_or_else(|| anyhow!("{}: no final evaluation of seed {seed} at step {}", self.dir.join(RunLog::EVALUATIONS_CSV).display(), self.p.step))
            })
            .collect::<Result<_>>()?;
        let summary = Summary { steps: self.p.step, updates: self.p.n_updates, final_eval, interrupted: false, signal: None, compiles: 0, startup_compiles: self.startup_compiles, compile_s: self.programs.compile_s };
        self.write_summary(&summary)?;
        Ok(summary)
    }

    // ---- checkpoints

    /// The checkpoint of the current state (device state, replay, host progress).
    pub fn checkpoint(&self) -> Result<Checkpoint<'_>> {
        let mut ck = Checkpoint::new(&self.cfg, self.p.step);
        for (name, buf) in self.state().iter() {
            let a = buf.aval();
            ck.insert(format!("state.{name}"), HostTensor::new(a.dtype, a.shape.clone(), buf.to_host_bytes()?)?);
        }
        for (name, t) in self.replay.to_tensors() {
            ck.insert(name, t);
        }
        for (name, t) in self.p.to_tensors(self.dims.act) {
            ck.insert(name, t);
        }
        Ok(ck)
    }

    /// Write `checkpoints/latest.safetensors` atomically.
    pub fn save_checkpoint(&self) -> Result<PathBuf> {
        let path = self.dir.join("checkpoints").join("latest.safetensors");
        self.checkpoint()?.save_atomic(&path)?;
        Ok(path)
    }

    fn restore(&mut self, ck: &mut Checkpoint<'_>) -> Result<()> {
        let expected: BTreeMap<String, (crate::checkpoint::DType, Vec<usize>)> =
            self.programs.state_avals.iter().map(|(n, a)| (format!("state.{n}"), (a.dtype, a.shape.clone()))).collect();
        ck.check_compatible(self.cfg.algo, &self.cfg.env, &expected)?;
        let mut state = Tree::new();
        for (name, a) in self.programs.state_avals.iter() {
            let t = ck.take(&format!("state.{name}"))?;
            state.insert(name, self.client.buffer_from_bytes(a, t.bytes()?)?);
        }
        self.state = Some(AgentState::from_tree(state, &self.programs.layout)?);
        self.p = Progress::from_checkpoint(ck, self.dims.seeds, self.dims.act)?;
        for k in 0..self.dims.seeds {
            // Rebuild the env mid-episode: its seeded reset, then the episode's actions.
            let seed = self.cfg.seeds[k];
            let env = &mut self.envs.envs_mut()[k];
            let mut obs = env.reset(episode_seed(seed, EpisodeKind::Train, self.p.episode_index[k]));
            for a in self.p.episode_actions[k].chunks(self.dims.act) {
                obs = env.step(&unscale(a, &self.space))?.obs;
            }
            if !self.p.episode_actions[k].is_empty() {
                if self.replay.buffer(k).last_next_obs() != Some(&to_f32(&obs)[..]) {
                    bail!("seed {seed}: replaying the current episode does not reproduce the stored observation (the env or its version differs from the run's)");
                }
            }
            self.obs[k] = obs;
        }
        Ok(())
    }
}

/// Removes what a killed writer left in `dir` (under its lock), saying so.
fn remove_stale_temp_files(dir: &Path) -> Result<()> {
    for path in rundir::remove_stale_temp_files(dir)? {
        eprintln!("removed {}, a temporary file left by a process that was killed while writing", path.display());
    }
    Ok(())
}

/// Updates start once `step > learning_starts`: a run no longer than that only collects.
fn warn_if_no_updates(cfg: &TrainConfig) {
    if cfg.learning_starts >= cfg.steps {
        eprintln!(
            "warning: learning_starts = {} is not below steps = {}: this run makes no gradient updates (its actor stays at its initialisation)",
            cfg.learning_starts, cfg.steps
        );
    }
}
