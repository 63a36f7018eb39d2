//! What the MuJoCo tasks share, so each task file holds only what is its own (options and
//! defaults, observation, healthy check, reward sum and info names):
//! * [`MujocoTask`]: the per-task part of a MuJoCo env; the blanket `Task` impl below supplies
//!   the rest the same way for all (action space, dt, reset noise, set_state, state, warnings).
//! * Reset noise ([`Noise`]), observation pieces ([`qpos_qvel_obs`], [`rows`]).
//! * Step pieces: physics step with the root's velocity ([`step_x`], [`step_xy`]), the survive
//!   rule ([`Survive`]), Hopper's and Walker2d's common reward ([`PlanarReward`]), xy info.
//!
//! Each helper does the float operations its callers did inline, in the same order (parity with
//! Gymnasium is bit for bit).
use super::Version;
use crate::mujoco::Sim;
use crate::numpy::{norm2, sum_sq};
use crate::options::OptionReader;
use crate::rng::Rng;
use crate::{Info, Space, Task};
use anyhow::Result;

/// A MuJoCo task: the parts that differ per task. The `Task` impl comes from the blanket impl;
/// the accessors from [`sim_accessors`].
pub trait MujocoTask: Send {
    /// The qvel reset distribution; qpos noise is always uniform.
    const QVEL_NOISE: Noise;
    fn sim(&self) -> &Sim;
    fn sim_mut(&mut self) -> &mut Sim;
    fn reset_noise_scale(&self) -> f64;
    fn observation_space(&self) -> Space;
    fn obs(&self) -> Vec<f64>;
    /// Gymnasium's `step` without the MuJoCo warning counts (added by the `Task` impl).
    fn step(&mut self, action: &[f64]) -> (Vec<f64>, f64, bool, Info);
}

/// The [`MujocoTask`] accessors of a task struct with fields `sim: Sim` and
/// `reset_noise_scale: f64` (every MuJoCo task here), written once.
macro_rules! sim_accessors {
    () => {
        fn sim(&self) -> &Sim {
            &self.sim
        }
        fn sim_mut(&mut self) -> &mut Sim {
            &mut self.sim
        }
        fn reset_noise_scale(&self) -> f64 {
            self.reset_noise_scale
        }
    };
}
pub(super) use sim_accessors;

/// Reset noise of qvel: `U(-scale, scale)` or `scale · N(0, 1)`, added to init_qvel.
pub enum Noise {
    Uniform,
    Normal,
}

impl<T: MujocoTask> Task for T {
    fn observation_space(&self) -> Space {
        MujocoTask::observation_space(self)
    }
    /// Action space of a MuJoCo task: ctrlrange as float32 bounds.
    fn action_space(&self) -> Space {
        let (low, high) = self.sim().action_bounds();
        Space::new(low, high)
    }
    fn dt(&self) -> f64 {
        self.sim().dt()
    }
    fn frame_skip(&self) -> usize {
        self.sim().frame_skip
    }
    /// qpos noise first, then qvel noise, each in element order (numpy's `size=n` draws).
    fn reset_model(&mut self, rng: &mut Rng) -> Vec<f64> {
        let s = self.reset_noise_scale();
        let sim = self.sim();
        let qpos = uniform_noise(rng, &sim.init_qpos, s);
        let qvel = match T::QVEL_NOISE {
            Noise::Uniform => uniform_noise(rng, &sim.init_qvel, s),
            Noise::Normal => normal_noise(rng, &sim.init_qvel, s),
        };
        self.set_state(&qpos, &qvel).expect("noise has the model's sizes")
    }
    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<Vec<f64>> {
        self.sim_mut().reset_to(qpos, qvel)?;
        Ok(self.obs())
    }
    fn state(&self) -> (Vec<f64>, Vec<f64>) {
        let sim = self.sim();
        (sim.data.qpos().to_vec(), sim.data.qvel().to_vec())
    }
    fn step(&mut self, action: &[f64]) -> (Vec<f64>, f64, bool, Info) {
        let (obs, reward, terminated, mut info) = MujocoTask::step(self, action);
        self.sim_mut().report_warnings(&mut info);
        (obs, reward, terminated, info)
    }
    fn mujoco_sim(&self) -> Option<&Sim> {
        Some(self.sim())
    }
}

/// `init + U(-scale, scale)` per element, in element order (numpy's `uniform(size=n)`).
fn uniform_noise(rng: &mut Rng, init: &[f64], scale: f64) -> Vec<f64> {
    init.iter().map(|&x| x + rng.uniform(-scale, scale)).collect()
}

/// `init + scale * N(0, 1)` per element (numpy's `scale * standard_normal(n)`).
fn normal_noise(rng: &mut Rng, init: &[f64], scale: f64) -> Vec<f64> {
    init.iter().map(|&x| x + scale * rng.standard_normal()).collect()
}

pub fn unbounded(n: usize) -> Space {
    Space::unbounded(n)
}

/// qpos without its first `skip` entries, then qvel, each velocity clipped to ±`clip` if given.
pub fn qpos_qvel_obs(sim: &Sim, skip: usize, clip: Option<f64>, obs: &mut Vec<f64>) {
    obs.extend_from_slice(&sim.data.qpos()[skip..]);
    match clip {
        Some(c) => obs.extend(sim.data.qvel().iter().map(|&v| crate::numpy::clip(v, -c, c))),
        None => obs.extend_from_slice(sim.data.qvel()),
    }
}

/// Rows `from..` of a per-body array, flattened row-major.
pub fn rows<const N: usize>(a: &[[f64; N]], from: usize, obs: &mut Vec<f64>) {
    for row in &a[from..] {
        obs.extend_from_slice(row);
    }
}

/// Step the physics; returns qpos[0] after and its velocity `(after − before) / dt`.
pub fn step_x(sim: &mut Sim, action: &[f64]) -> (f64, f64) {
    let x_before = sim.data.qpos()[0];
    sim.do_simulation(action);
    let x_after = sim.data.qpos()[0];
    (x_after, (x_after - x_before) / sim.dt())
}

/// Step the physics; returns the point `at(sim)` after and its (x, y) velocity.
pub fn step_xy(sim: &mut Sim, action: &[f64], at: impl Fn(&Sim) -> (f64, f64)) -> ((f64, f64), (f64, f64)) {
    let before = at(sim);
    sim.do_simulation(action);
    let after = at(sim);
    let dt = sim.dt();
    (after, ((after.0 - before.0) / dt, (after.1 - before.1) / dt))
}

/// `x_position`, `y_position` and `distance_from_origin` (`np.linalg.norm`) of a point.
pub fn insert_xy(info: &mut Info, (x, y): (f64, f64)) {
    info.insert("x_position".into(), x);
    info.insert("y_position".into(), y);
    info.insert("distance_from_origin".into(), norm2(x, y));
}

/// The healthy (survive) reward and termination rule.
pub struct Survive {
    pub v: Version,
    pub healthy_reward: f64,
    pub terminate_when_unhealthy: bool,
}

impl Survive {
    /// (survive reward, terminated). v4 pays `float(is_healthy or terminate_when_unhealthy) *
    /// reward`, so also on the terminating step; v5 pays `is_healthy * reward`.
    pub fn terms(&self, healthy: bool) -> (f64, bool) {
        let paid = match self.v {
            Version::V4 => healthy || self.terminate_when_unhealthy,
            Version::V5 => healthy,
        };
        let terminated = !healthy && self.terminate_when_unhealthy;
        ((paid as u8 as f64) * self.healthy_reward, terminated)
    }
}

/// Hopper's and Walker2d's reward, the same in Gymnasium for both (with the same defaults):
/// `(forward + survive) − ctrl` with forward from qpos[0]'s velocity.
pub struct PlanarReward {
    v: Version,
    forward_reward_weight: f64,
    ctrl_cost_weight: f64,
    survive: Survive,
}

impl PlanarReward {
    /// Reads forward_reward_weight, ctrl_cost_weight, healthy_reward, terminate_when_unhealthy.
    pub fn read(v: Version, o: &mut OptionReader) -> Result<PlanarReward> {
        Ok(PlanarReward {
            v,
            forward_reward_weight: o.num("forward_reward_weight", 1.0)?,
            ctrl_cost_weight: o.num("ctrl_cost_weight", 1e-3)?,
            survive: Survive {
                v,
                healthy_reward: o.num("healthy_reward", 1.0)?,
                terminate_when_unhealthy: o.flag("terminate_when_unhealthy", true)?,
            },
        })
    }

    /// After [`step_x`]: (reward, terminated, info).
    pub fn terms(
        &self,
        sim: &Sim,
        action: &[f64],
        (x_after, x_velocity): (f64, f64),
        healthy: bool,
    ) -> (f64, bool, Info) {
        let ctrl_cost = self.ctrl_cost_weight * sum_sq(action);
        let forward_reward = self.forward_reward_weight * x_velocity;
        let (survive, terminated) = self.survive.terms(healthy);
        let reward = (forward_reward + survive) - ctrl_cost;
        let mut info = Info::new();
        info.insert("x_position".into(), x_after);
        info.insert("x_velocity".into(), x_velocity);
        if self.v == Version::V5 {
            let z = sim.data.qpos()[1] - sim.init_qpos[1];
            info.insert("z_distance_from_origin".into(), z);
            info.insert("reward_forward".into(), forward_reward);
            info.insert("reward_ctrl".into(), -ctrl_cost);
            info.insert("reward_survive".into(), survive);
        }
        (reward, terminated, info)
    }
}
