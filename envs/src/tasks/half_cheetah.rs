//! HalfCheetah-v4 and HalfCheetah-v5 (half_cheetah.xml, frame_skip 5): Gymnasium's
//! `half_cheetah_v4.py`/`half_cheetah_v5.py`. Obs: qpos[1:] then qvel, unclipped.
//! Reward: forward − ctrl cost; never terminates (only the TimeLimit ends an episode).
//! Reset noise: qpos uniform, qvel *normal* (scale · N(0, 1)).
use super::common::{qpos_qvel_obs, sim_accessors, step_x, unbounded, MujocoTask, Noise};
use super::Version;
use crate::mujoco::Sim;
use crate::numpy::sum_sq;
use crate::options::OptionReader;
use crate::{Info, Space};
use anyhow::Result;

pub struct HalfCheetah {
    v: Version,
    sim: Sim,
    forward_reward_weight: f64,
    ctrl_cost_weight: f64,
    reset_noise_scale: f64,
    exclude_current_positions: bool,
}

impl HalfCheetah {
    pub fn new(v: Version, o: &mut OptionReader) -> Result<HalfCheetah> {
        let frame_skip = super::frame_skip(v, o, 5)?;
        Ok(HalfCheetah {
            v,
            forward_reward_weight: o.num("forward_reward_weight", 1.0)?,
            ctrl_cost_weight: o.num("ctrl_cost_weight", 0.1)?,
            reset_noise_scale: o.num_in("reset_noise_scale", 0.1, 0.0, crate::options::MAX_RESET_NOISE)?,
            exclude_current_positions: o.flag("exclude_current_positions_from_observation", true)?,
            sim: Sim::new("half_cheetah.xml", frame_skip)?,
        })
    }
}

impl MujocoTask for HalfCheetah {
    const QVEL_NOISE: Noise = Noise::Normal;
    sim_accessors!();
    fn observation_space(&self) -> Space {
        unbounded(self.sim.nq() + self.sim.nv() - self.exclude_current_positions as usize)
    }
    fn obs(&self) -> Vec<f64> {
        let mut obs = Vec::with_capacity(18);
        let skip = self.exclude_current_positions as usize;
        qpos_qvel_obs(&self.sim, skip, None, &mut obs);
        obs
    }
    fn step(&mut self, action: &[f64]) -> (Vec<f64>, f64, bool, Info) {
        let (x_after, x_velocity) = step_x(&mut self.sim, action);
        let ctrl_cost = self.ctrl_cost_weight * sum_sq(action);
        let forward_reward = self.forward_reward_weight * x_velocity;
        let reward = forward_reward - ctrl_cost;
        let mut info = Info::new();
        info.insert("x_position".into(), x_after);
        info.insert("x_velocity".into(), x_velocity);
        let forward_name = if self.v == Version::V4 { "reward_run" } else { "reward_forward" };
        info.insert(forward_name.into(), forward_reward);
        info.insert("reward_ctrl".into(), -ctrl_cost);
        (self.obs(), reward, false, info)
    }
}
