//! `gym:ID`: any Gymnasium environment with Box spaces, run by a Python worker this process
//! starts and owns (`worker.py`, shipped inside the binary).
//!
//! One worker per process hosts every env the process makes (a run's training envs, one per
//! seed, and its evaluation envs); it exits when the process closes its stdin, so a run that
//! ends or is killed takes its worker with it. An env id is `gym:` followed by what
//! `gymnasium.make` takes (`gym:Hopper-v4`, `gym:my_pkg.envs:Reach-v0`), or by
//! `package.module:EnvClass` for a class nobody registered; the options are `make`'s keyword
//! arguments (`max_episode_steps` included). Observations and actions cross as f64; an action
//! is cast to the action space's dtype in the worker, as an agent's array would be.
//!
//! The protocol (version [`PROTOCOL`]): every message is a frame `u32 length (LE) | body`.
//! A request's body is `u8 op | fields`, a reply's `u8 status | payload` (status 1: the
//! payload is the Python exception's last line):
//! - HELLO: payload `u32 version | JSON {gymnasium, numpy, python}`;
//! - MAKE `JSON {id, options}`: payload JSON of the spaces, the TimeLimit and `dt`;
//! - RESET `u32 env | u8 seeded | u64 seed`: payload the observation, f64s;
//! - STEP `u32 env | f64 action...`: payload `f64 obs... | f64 reward | u8 terminated | u8 truncated`;
//! - SET_STATE `u32 env | u32 nq | f64 qpos... | f64 qvel...`: payload the observation;
//! - RENDER `u32 env`: payload `u32 width | u32 height | RGB bytes, rows top to bottom`.
//!
//! The Python is the one the run's config names ([`set_python`], its `gym_python`), else the
//! one `MODERATE_GYM_PYTHON` names (a user's own environment, with their own envs installed),
//! else `.deps/gym-python/bin/python`, made by `scripts/setup` from the pinned wheels of
//! `scripts/deps.lock`. Whole numbers among the options are passed as Python ints.

mod worker;

use crate::options::{OptValue, Options};
use crate::{Env, Space, Step};
use anyhow::{bail, Context, Result};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use worker::Worker;

/// The prefix of the ids of Gymnasium envs.
pub const PREFIX: &str = "gym:";
/// The worker protocol's version; a worker that answers another is refused at start.
pub const PROTOCOL: u32 = 1;
/// The environment variable naming the Python to run the worker with.
pub const PYTHON_ENV: &str = "MODERATE_GYM_PYTHON";

/// True for an id of a Gymnasium env (`gym:...`).
pub fn is_gym_id(id: &str) -> bool {
    id.starts_with(PREFIX)
}

/// The process's worker, started by the first `make` (and again after one that died, or
/// when the Python to use changed).
static WORKER: Mutex<Option<Arc<Mutex<Worker>>>> = Mutex::new(None);

/// The Python a run's config names (`gym_python`), which wins over `MODERATE_GYM_PYTHON`.
static PYTHON: Mutex<Option<PathBuf>> = Mutex::new(None);

/// Sets the Python later workers of this process run with (None: `MODERATE_GYM_PYTHON`, else
/// `.deps/gym-python`).
pub fn set_python(python: Option<PathBuf>) {
    *PYTHON.lock().unwrap_or_else(|e| e.into_inner()) = python;
}

/// The Python a worker started now would run with.
pub fn python() -> PathBuf {
    PYTHON.lock().unwrap_or_else(|e| e.into_inner()).clone().unwrap_or_else(worker::default_python)
}

/// What the process's worker runs, once one has started: its Python, the versions it reported
/// and the spaces of the envs it made (`{"python": path, "python_version", "gymnasium",
/// "numpy", "spaces": {id: {"observation", "action"}}}`), for the run's records.
pub fn worker_facts() -> Option<serde_json::Value> {
    let slot = WORKER.lock().unwrap_or_else(|e| e.into_inner());
    let w = slot.as_ref()?.lock().unwrap_or_else(|e| e.into_inner());
    Some(w.facts.clone())
}

fn worker() -> Result<Arc<Mutex<Worker>>> {
    let mut slot = WORKER.lock().unwrap_or_else(|e| e.into_inner());
    let python = python();
    if let Some(w) = slot.as_ref() {
        let mut running = w.lock().unwrap_or_else(|e| e.into_inner());
        if running.is_alive() && running.python == python {
            return Ok(w.clone());
        }
    }
    let w = Arc::new(Mutex::new(Worker::start(&python)?));
    *slot = Some(w.clone());
    Ok(w)
}

/// A Gymnasium env hosted by the process's worker.
pub struct GymEnv {
    id: String,
    index: u32,
    worker: Arc<Mutex<Worker>>,
    observation_space: Space,
    action_space: Space,
    max_episode_steps: usize,
    dt: f64,
    frame_skip: usize,
    /// Made for a video (`render_mode="rgb_array"`).
    renders: bool,
    options: Vec<(String, OptValue)>,
    /// Steps since the env was made, for the errors.
    steps: u64,
    /// Reset at least once (Gymnasium refuses a step before the first reset).
    started: bool,
}

/// Makes `gym:ID` with `options` in the process's worker, refusing (before any step) what the
/// agents cannot train on: spaces other than Box, an action Box with an infinite bound, an
/// observation that is not numbers, an env without a time limit.
pub fn make(id: &str, options: &Options) -> Result<Box<dyn Env + Send>> {
    make_with(id, options, None)
}

/// [`make`] for a video: the env made with `render_mode="rgb_array"` (and `width`, `height`
/// of `size` where it takes them), so that [`Env::rgb_frame`] gives its frames.
pub fn make_for_video(id: &str, options: &Options, size: (usize, usize)) -> Result<Box<dyn Env + Send>> {
    make_with(id, options, Some(size))
}

fn make_with(id: &str, options: &Options, render: Option<(usize, usize)>) -> Result<Box<dyn Env + Send>> {
    let name = id.strip_prefix(PREFIX).unwrap_or(id);
    if name.is_empty() {
        bail!("env {id:?}: no Gymnasium id after `{PREFIX}` (e.g. gym:Pendulum-v1)");
    }
    let kwargs: serde_json::Map<String, serde_json::Value> = options
        .iter()
        .map(|(k, v)| {
            let v = match *v {
                OptValue::Num(x) if x.fract() == 0.0 && x.abs() < 1e15 => serde_json::json!(x as i64),
                OptValue::Num(x) => serde_json::json!(x),
                OptValue::Bool(b) => serde_json::json!(b),
                OptValue::Range(a, b) => serde_json::json!([a, b]),
                OptValue::Str(ref t) => serde_json::json!(t),
            };
            (k.clone(), v)
        })
        .collect();
    let worker = worker()?;
    let facts = {
        let mut running = worker.lock().unwrap_or_else(|e| e.into_inner());
        let mut request = serde_json::json!({"id": name, "options": kwargs});
        if let Some((width, height)) = render {
            request["render"] = serde_json::json!([width, height]);
        }
        let request = request.to_string();
        let reply = running.call(worker::MAKE, request.as_bytes()).with_context(|| format!("{id}: gymnasium.make"))?;
        let facts = serde_json::from_slice::<serde_json::Value>(&reply).context("the worker's reply to make")?;
        let spaces =
            serde_json::json!({"observation": facts["observation"]["text"], "action": facts["action"]["text"]});
        running.facts["spaces"][id] = spaces;
        facts
    };
    let observation_space = box_space(id, "observation", &facts["observation"], false)?;
    let action_space = box_space(id, "action", &facts["action"], true)?;
    let Some(limit) = facts["max_episode_steps"].as_u64().filter(|&n| n > 0) else {
        bail!(
            "{id}: the env has no time limit (its spec names no max_episode_steps and no TimeLimit wraps it): \
             give it one with --env-options max_episode_steps=N"
        );
    };
    Ok(Box::new(GymEnv {
        id: id.to_string(),
        index: facts["index"].as_u64().context("the worker's reply to make has no index")? as u32,
        worker,
        observation_space,
        action_space,
        max_episode_steps: limit as usize,
        dt: facts["dt"].as_f64().unwrap_or(f64::NAN),
        frame_skip: facts["frame_skip"].as_u64().unwrap_or(1).max(1) as usize,
        renders: render.is_some(),
        options: options.iter().map(|(k, v)| (k.clone(), v.clone())).collect(),
        steps: 0,
        started: false,
    }))
}

/// The Box space of `facts` (the worker's description of one space), or the refusal.
fn box_space(id: &str, which: &str, facts: &serde_json::Value, bounded: bool) -> Result<Space> {
    let text = facts["text"].as_str().unwrap_or("?");
    if facts["kind"] != "Box" {
        bail!("{id}: its {which} space is {text}; only Box spaces can be trained on (continuous actor-critic)");
    }
    let dtype = facts["dtype"].as_str().unwrap_or("?");
    if !(dtype.starts_with("float") || dtype.starts_with("int") || dtype.starts_with("uint")) {
        bail!("{id}: its {which} space {text} holds {dtype}, not numbers that flatten to f64");
    }
    let floats = |k: &str| -> Vec<f64> {
        let bound = |v: &serde_json::Value| v.as_f64().or_else(|| v.as_str()?.parse().ok()).unwrap_or(f64::NAN);
        facts[k].as_array().map(|a| a.iter().map(bound).collect()).unwrap_or_default()
    };
    let (low, high) = (floats("low"), floats("high"));
    if low.is_empty() || low.len() != high.len() {
        bail!("{id}: its {which} space {text} has no elements");
    }
    if bounded {
        if let Some(i) = low.iter().zip(&high).position(|(l, h)| !l.is_finite() || !h.is_finite()) {
            bail!(
                "{id}: its action space {text} is unbounded at index {i} ([{}, {}]): actions are scaled from \
                 the actor's [-1, 1] to the bounds, which must be finite",
                low[i],
                high[i]
            );
        }
    }
    let shape = vec![low.len()];
    Ok(Space { low, high, shape })
}

impl GymEnv {
    fn call(&mut self, op: u8, body: &[u8], what: &str) -> Result<Vec<u8>> {
        let mut w = self.worker.lock().unwrap_or_else(|e| e.into_inner());
        w.call(op, body).with_context(|| format!("{}: {what} failed after {} steps of this env", self.id, self.steps))
    }

    fn f64s(bytes: &[u8]) -> Vec<f64> {
        bytes.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))).collect()
    }

    fn observation(&self, bytes: &[u8]) -> Result<Vec<f64>> {
        let n = self.observation_space.size();
        if bytes.len() != 8 * n {
            bail!("{}: the worker sent an observation of {} bytes, expected {n} f64s", self.id, bytes.len());
        }
        Ok(Self::f64s(bytes))
    }

    fn reset_with(&mut self, seed: Option<u64>) -> Result<Vec<f64>> {
        let mut body = self.index.to_le_bytes().to_vec();
        body.push(seed.is_some() as u8);
        body.extend_from_slice(&seed.unwrap_or(0).to_le_bytes());
        let reply = self.call(worker::RESET, &body, "reset")?;
        self.started = true;
        self.observation(&reply)
    }
}

impl Env for GymEnv {
    fn id(&self) -> &str {
        &self.id
    }
    fn observation_space(&self) -> &Space {
        &self.observation_space
    }
    fn action_space(&self) -> &Space {
        &self.action_space
    }
    fn dt(&self) -> f64 {
        self.dt
    }
    fn frame_skip(&self) -> usize {
        self.frame_skip
    }
    fn max_episode_steps(&self) -> usize {
        self.max_episode_steps
    }
    fn options(&self) -> &[(String, OptValue)] {
        &self.options
    }
    fn reset(&mut self, seed: u64) -> Result<Vec<f64>> {
        self.reset_with(Some(seed))
    }
    fn reset_unseeded(&mut self) -> Result<Vec<f64>> {
        self.reset_with(None)
    }
    /// Through the env's own `set_state(qpos, qvel)` (MuJoCo envs) or its `state` attribute
    /// (classic control: `[θ, θ̇]` for Pendulum), then its observation, after a reset where
    /// there was none yet; the episode's step count is the TimeLimit's, not reset here.
    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<Vec<f64>> {
        if !self.started {
            // An episode starts from the given state, as the built-in tasks' set_state does.
            self.reset_with(None)?;
        }
        let mut body = self.index.to_le_bytes().to_vec();
        body.extend_from_slice(&(qpos.len() as u32).to_le_bytes());
        for v in qpos.iter().chain(qvel) {
            body.extend_from_slice(&v.to_le_bytes());
        }
        let reply = self.call(worker::SET_STATE, &body, "set_state")?;
        self.observation(&reply)
    }
    /// Empty: a Gymnasium env's state is not read back (its `set_state` is written to only).
    fn state(&self) -> (Vec<f64>, Vec<f64>) {
        (vec![], vec![])
    }
    fn draws_frames(&self) -> bool {
        self.renders
    }
    fn rgb_frame(&self) -> Option<Result<(usize, usize, Vec<u8>)>> {
        if !self.renders {
            return None;
        }
        let frame = || -> Result<(usize, usize, Vec<u8>)> {
            let mut w = self.worker.lock().unwrap_or_else(|e| e.into_inner());
            let reply =
                w.call(worker::RENDER, &self.index.to_le_bytes()).with_context(|| format!("{}: render", self.id))?;
            let size = |i: usize| u32::from_le_bytes(reply[i..i + 4].try_into().expect("4 bytes")) as usize;
            if reply.len() < 8 || reply.len() != 8 + 3 * size(0) * size(4) {
                bail!(
                    "{}: the worker's frame has {} bytes, not a width, a height and their RGB pixels",
                    self.id,
                    reply.len()
                );
            }
            Ok((size(0), size(4), reply[8..].to_vec()))
        };
        Some(frame())
    }
    fn step(&mut self, action: &[f64]) -> Result<Step> {
        crate::check_action(&self.id, &self.action_space, action)?;
        let mut body = self.index.to_le_bytes().to_vec();
        for a in action {
            body.extend_from_slice(&a.to_le_bytes());
        }
        let reply = self.call(worker::STEP, &body, "step")?;
        self.steps += 1;
        let n_obs = self.observation_space.size();
        if reply.len() != 8 * n_obs + 10 {
            bail!("{}: the worker's step reply has {} bytes, expected {}", self.id, reply.len(), 8 * n_obs + 10);
        }
        let obs = self.observation(&reply[..8 * n_obs])?;
        let tail = &reply[8 * n_obs..];
        let reward = f64::from_le_bytes(tail[..8].try_into().expect("8 bytes"));
        Ok(Step { obs, reward, terminated: tail[8] != 0, truncated: tail[9] != 0, info: Default::default() })
    }
}
