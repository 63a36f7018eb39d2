//! `envs`: Gymnasium's MuJoCo locomotion tasks (v4 and v5) bit for bit in Rust through mujoco-rs,
//! plus Pendulum-v1 in pure Rust. Knows nothing about the array library or the learners.
//!
//! # The API
//! * [`make`]`(id, &options)` builds a registered task — ids are Gymnasium's (`Hopper-v4`, see
//!   [`ids`]) — wrapped in a TimeLimit (1,000 steps; Pendulum-v1 200; option
//!   `max_episode_steps`). `options` are the Gymnasium constructor keywords (e.g.
//!   `use_contact_forces`, `ctrl_cost_weight`, `healthy_z_range`), defaults equal to Gymnasium's;
//!   an unknown keyword is an error listing the known ones.
//! * [`Env`] is object safe; [`make`] returns `Box<dyn Env + Send>`.
//!   - [`Env::reset`]`(seed)` seeds the env's generator and resets, like `env.reset(seed=seed)`;
//!     [`Env::reset_unseeded`] resets continuing the same stream, like `env.reset()`.
//!     Reset noise follows each task's documented distributions and draw order (qpos noise, then
//!     qvel noise) but comes from our own generator ([`rng::Rng`]), not numpy's PCG64.
//!   - [`Env::step`]`(&action)` returns a [`Step`] `{obs, reward, terminated, truncated, info}`;
//!     `info` holds Gymnasium's named terms as f64 (`x_velocity`, `reward_ctrl`, ...; arrays
//!     flattened as `tendon_length[0]`), plus `mujoco_warning_<kind>` counts whenever MuJoCo
//!     raised a warning in that step (e.g. `badqacc`: MuJoCo then resets the simulation itself).
//!     An action of the wrong length, or with NaN/inf, is an error naming the env and the index.
//!     The action is not clipped (Gymnasium does not clip either; MuJoCo clamps the control
//!     inside the physics, and `ctrl_cost` uses the action as passed).
//!   - [`Env::set_state`]`(qpos, qvel)` starts an episode from a given state (mj_resetData,
//!     write, mj_forward — what Gymnasium's reset does after drawing the noise). This is how the
//!     parity fixtures are replayed. For Pendulum `qpos = [θ]`, `qvel = [θ̇]`.
//! * [`VecEnv`] steps S envs (one seed each) on a thread pool, with autoreset in the style of
//!   Gymnasium's `AutoresetMode.SAME_STEP`: an env whose episode ended in this step is reset
//!   within the step; [`Step::obs`] stays the *true* final observation (the trainer's next_obs)
//!   and [`VecStep::next_obs`] is the reset observation to act on. Results do not depend on the
//!   thread count (each env owns its state and its generator).
//!
//! # Parity with Gymnasium
//! Same MuJoCo (3.17.0, the wheel's libmujoco) and same float64 operations in numpy's order
//! (`numpy.rs`): from the same state and the same f64 actions, observations and rewards are
//! *equal*, not close. Gymnasium's action space is float32 (Humanoid's ±0.4 is
//! ±0.4000000059604645 in [`Env::action_space`]); an agent that passes float32 actions to
//! Gymnasium gets float32-rounded control costs there, so compare with f64 actions.
//!
//! # Speed
//! `moderate env bench --gym-python PY` prints env steps/s next to Gymnasium's. A MuJoCo env
//! step here costs MuJoCo's own time plus about a microsecond (no Python), so the speed-up over
//! Gymnasium is bounded by how much of Gymnasium's step is Python: about 2x for Hopper, less for
//! Humanoid, whose physics dominates; Pendulum (no physics) is about 100x. For envs as cheap as
//! Pendulum, [`VecEnv`] with one thread beats a pool (a pool round trip costs more than a step).
//!
//! * [`render::Renderer`] draws a MuJoCo env's current state offscreen (EGL), with the task's
//!   Gymnasium camera, for episode videos.
//!
//! Files: `mujoco.rs` (MuJoCo FFI: loading, log handler, the MujocoEnv step), `render.rs`
//! (MuJoCo's renderer and EGL, the other FFI module),
//! `tasks/` (one file per task family, v4 and v5 side by side), `vector.rs`, `options.rs`,
//! `rng.rs`, `numpy.rs`. Model XMLs are read from `.deps/` (`scripts/setup`) at run time,
//! overridable with `MODERATE_DEPS_DIR`.
use anyhow::{bail, Result};
use std::collections::BTreeMap;

pub mod gym;
pub mod mujoco;
pub mod numpy;
pub mod options;
pub mod render;
pub mod rng;
mod tasks;
pub mod vector;

pub use mujoco::{deps_dir, mujoco_messages, mujoco_version};
pub use options::{parse_options, OptValue, Options};
pub use vector::{VecEnv, VecStep};

/// Step info: Gymnasium's named f64 terms.
pub type Info = BTreeMap<String, f64>;

/// A Box space: element-wise bounds and a shape (always 1-D here).
#[derive(Clone, Debug, PartialEq)]
pub struct Space {
    pub low: Vec<f64>,
    pub high: Vec<f64>,
    pub shape: Vec<usize>,
}

impl Space {
    fn new(low: Vec<f64>, high: Vec<f64>) -> Space {
        let shape = vec![low.len()];
        Space { low, high, shape }
    }
    fn unbounded(n: usize) -> Space {
        Space::new(vec![f64::NEG_INFINITY; n], vec![f64::INFINITY; n])
    }
    /// Number of elements.
    pub fn size(&self) -> usize {
        self.low.len()
    }
}

/// The result of one env step (Gymnasium's 5-tuple).
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    pub obs: Vec<f64>,
    pub reward: f64,
    /// The task's own end (unhealthy); bootstrapping should stop here.
    pub terminated: bool,
    /// The TimeLimit ended the episode; the state is not terminal.
    pub truncated: bool,
    pub info: Info,
}

/// A Gymnasium-style environment. Object safe: [`make`] returns `Box<dyn Env + Send>`.
pub trait Env: Send {
    /// The registered id, e.g. `Hopper-v4`.
    fn id(&self) -> &str;
    fn observation_space(&self) -> &Space;
    fn action_space(&self) -> &Space;
    /// Seconds of simulated time per env step (`timestep * frame_skip`).
    fn dt(&self) -> f64;
    /// Physics steps per env step (1 for Pendulum).
    fn frame_skip(&self) -> usize;
    /// TimeLimit length: `truncated` is set on this step of an episode.
    fn max_episode_steps(&self) -> usize;
    /// The effective constructor options (defaults unless overridden), in Gymnasium's order.
    fn options(&self) -> &[(String, OptValue)];
    /// Seed the generator and start an episode: `env.reset(seed=seed)`. Fails only where the
    /// env lives in another process ([`gym`]) that failed.
    fn reset(&mut self, seed: u64) -> Result<Vec<f64>>;
    /// Start an episode continuing the generator's stream: `env.reset()`.
    fn reset_unseeded(&mut self) -> Result<Vec<f64>>;
    /// Start an episode from an exact state; returns its observation.
    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<Vec<f64>>;
    /// The current (qpos, qvel).
    fn state(&self) -> (Vec<f64>, Vec<f64>);
    /// Apply one action.
    fn step(&mut self, action: &[f64]) -> Result<Step>;
    /// The MuJoCo simulation behind the env, for reading its state ([`render::Renderer`]);
    /// `None` for an env without one (Pendulum-v1).
    fn mujoco_sim(&self) -> Option<&mujoco::Sim> {
        None
    }
    /// True for an env that draws its own frames ([`Env::rgb_frame`]): a Gymnasium env made
    /// for a video ([`gym::make_for_video`]); the built-in MuJoCo tasks are drawn by
    /// [`render::Renderer`].
    fn draws_frames(&self) -> bool {
        false
    }
    /// The current frame as (width, height, RGB bytes, rows top to bottom) of an env that
    /// [`Env::draws_frames`]; `None` for the others.
    fn rgb_frame(&self) -> Option<Result<(usize, usize, Vec<u8>)>> {
        None
    }
}

/// What a task implements: Gymnasium's unwrapped env (no TimeLimit, no seeding, no checks).
pub(crate) trait Task: Send {
    fn observation_space(&self) -> Space;
    fn action_space(&self) -> Space;
    fn dt(&self) -> f64;
    fn frame_skip(&self) -> usize;
    /// Gymnasium's `reset_model`: draw the noise (qpos first, then qvel), set the state.
    fn reset_model(&mut self, rng: &mut rng::Rng) -> Vec<f64>;
    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<Vec<f64>>;
    fn state(&self) -> (Vec<f64>, Vec<f64>);
    /// The unwrapped step; the action is already checked. Returns (obs, reward, terminated, info).
    fn step(&mut self, action: &[f64]) -> (Vec<f64>, f64, bool, Info);
    /// The MuJoCo simulation, if the task has one.
    fn mujoco_sim(&self) -> Option<&mujoco::Sim>;
}

/// A registered task as `gym.make` returns it: the task inside a TimeLimit, plus action checks.
struct Registered {
    id: &'static str,
    task: Box<dyn Task>,
    observation_space: Space,
    action_space: Space,
    options: Vec<(String, OptValue)>,
    max_episode_steps: usize,
    rng: rng::Rng,
    /// Steps since the episode started; None before the first reset.
    elapsed: Option<usize>,
}

impl Env for Registered {
    fn id(&self) -> &str {
        self.id
    }
    fn observation_space(&self) -> &Space {
        &self.observation_space
    }
    fn action_space(&self) -> &Space {
        &self.action_space
    }
    fn dt(&self) -> f64 {
        self.task.dt()
    }
    fn frame_skip(&self) -> usize {
        self.task.frame_skip()
    }
    fn max_episode_steps(&self) -> usize {
        self.max_episode_steps
    }
    fn options(&self) -> &[(String, OptValue)] {
        &self.options
    }
    fn reset(&mut self, seed: u64) -> Result<Vec<f64>> {
        self.rng = rng::Rng::new(seed);
        self.reset_unseeded()
    }
    fn reset_unseeded(&mut self) -> Result<Vec<f64>> {
        self.elapsed = Some(0);
        Ok(self.task.reset_model(&mut self.rng))
    }
    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<Vec<f64>> {
        let obs = self.task.set_state(qpos, qvel).map_err(|e| e.context(self.id))?;
        self.elapsed = Some(0);
        Ok(obs)
    }
    fn state(&self) -> (Vec<f64>, Vec<f64>) {
        self.task.state()
    }
    fn step(&mut self, action: &[f64]) -> Result<Step> {
        let Some(elapsed) = self.elapsed else {
            bail!("{}: step before reset (call reset or set_state first)", self.id);
        };
        check_action(self.id, &self.action_space, action)?;
        let (obs, reward, terminated, info) = self.task.step(action);
        let elapsed = elapsed + 1;
        self.elapsed = Some(elapsed);
        let truncated = elapsed >= self.max_episode_steps;
        Ok(Step { obs, reward, terminated, truncated, info })
    }
    fn mujoco_sim(&self) -> Option<&mujoco::Sim> {
        self.task.mujoco_sim()
    }
}

/// An action of `space`'s length with every value finite, or the error naming the env and
/// the index: what every env checks before it steps.
pub(crate) fn check_action(id: &str, space: &Space, action: &[f64]) -> Result<()> {
    let n = space.size();
    if action.len() != n {
        bail!("{id}: action has {} values, expected {n}", action.len());
    }
    if let Some(i) = action.iter().position(|a| !a.is_finite()) {
        bail!("{id}: action[{i}] = {} is not finite", action[i]);
    }
    Ok(())
}

/// Every registered id, in the order `moderate env list` prints them.
pub fn ids() -> &'static [&'static str] {
    tasks::IDS
}

/// Build the task `id` with Gymnasium constructor `options` (plus `max_episode_steps`); an id
/// `gym:ID` is Gymnasium's own env `ID`, run by the process's Python worker ([`gym`]).
pub fn make(id: &str, options: &Options) -> Result<Box<dyn Env + Send>> {
    if gym::is_gym_id(id) {
        return gym::make(id, options);
    }
    let Some(&id) = tasks::IDS.iter().find(|&&known| known == id) else {
        bail!(
            "unknown env id {id:?}; known ids: {} (or any Gymnasium env as {}ID)",
            tasks::IDS.join(", "),
            gym::PREFIX
        );
    };
    let mut reader = options::OptionReader::new(id, options);
    let default_limit = if id == "Pendulum-v1" { 200.0 } else { 1000.0 };
    let limit = reader.num("max_episode_steps", default_limit)?;
    if !(limit >= 1.0 && limit.fract() == 0.0) {
        bail!("{id}: max_episode_steps must be a positive integer, got {limit}");
    }
    let task = tasks::build(id, &mut reader)?;
    let options = reader.finish()?;
    Ok(Box::new(Registered {
        id,
        observation_space: task.observation_space(),
        action_space: task.action_space(),
        task,
        options,
        max_episode_steps: limit as usize,
        rng: rng::Rng::new(0),
        elapsed: None,
    }))
}
