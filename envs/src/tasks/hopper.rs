//! Hopper-v4 and Hopper-v5 (hopper.xml, frame_skip 4): Gymnasium's `hopper_v4.py`/`hopper_v5.py`.
//! Obs: qpos[1:] then qvel clipped to ±10. Reward: forward + survive − ctrl cost (shared with
//! Walker2d: `common::PlanarReward`). Reset noise: qpos and qvel uniform.
//! Healthy: qpos[2:] and qvel strictly inside the state range, z and angle strictly in range.
use super::common::{qpos_qvel_obs, sim_accessors, step_x, unbounded, MujocoTask, Noise, PlanarReward};
use super::Version;
use crate::mujoco::Sim;
use crate::options::OptionReader;
use crate::{Info, Space};
use anyhow::Result;

pub struct Hopper {
    sim: Sim,
    reward: PlanarReward,
    healthy_state_range: (f64, f64),
    healthy_z_range: (f64, f64),
    healthy_angle_range: (f64, f64),
    reset_noise_scale: f64,
    exclude_current_positions: bool,
}

impl Hopper {
    pub fn new(v: Version, o: &mut OptionReader) -> Result<Hopper> {
        let frame_skip = super::frame_skip(v, o, 4)?;
        Ok(Hopper {
            reward: PlanarReward::read(v, o)?,
            healthy_state_range: o.range("healthy_state_range", -100.0, 100.0)?,
            healthy_z_range: o.range("healthy_z_range", 0.7, f64::INFINITY)?,
            healthy_angle_range: o.range("healthy_angle_range", -0.2, 0.2)?,
            reset_noise_scale: o.num_in("reset_noise_scale", 5e-3, 0.0, crate::options::MAX_RESET_NOISE)?,
            exclude_current_positions: o.flag("exclude_current_positions_from_observation", true)?,
            sim: Sim::new("hopper.xml", frame_skip)?,
        })
    }

    fn is_healthy(&self) -> bool {
        let (qpos, qvel) = (self.sim.data.qpos(), self.sim.data.qvel());
        let (lo, hi) = self.healthy_state_range;
        let state_ok = qpos[2..].iter().chain(qvel).all(|&x| lo < x && x < hi);
        let (z, angle) = (qpos[1], qpos[2]);
        state_ok
            && self.healthy_z_range.0 < z
            && z < self.healthy_z_range.1
            && self.healthy_angle_range.0 < angle
            && angle < self.healthy_angle_range.1
    }
}

impl MujocoTask for Hopper {
    const QVEL_NOISE: Noise = Noise::Uniform;
    sim_accessors!();
    fn observation_space(&self) -> Space {
        unbounded(self.sim.nq() + self.sim.nv() - self.exclude_current_positions as usize)
    }
    fn obs(&self) -> Vec<f64> {
        let mut obs = Vec::with_capacity(12);
        let skip = self.exclude_current_positions as usize;
        qpos_qvel_obs(&self.sim, skip, Some(10.0), &mut obs);
        obs
    }
    fn step(&mut self, action: &[f64]) -> (Vec<f64>, f64, bool, Info) {
        let x = step_x(&mut self.sim, action);
        let healthy = self.is_healthy();
        let (reward, terminated, info) = self.reward.terms(&self.sim, action, x, healthy);
        (self.obs(), reward, terminated, info)
    }
}
