//! Walker2d-v4 (walker2d.xml) and Walker2d-v5 (walker2d_v5.xml: both feet friction 1.9),
//! frame_skip 4: Gymnasium's `walker2d_v4.py`/`walker2d_v5.py`.
//! Obs: qpos[1:] then qvel clipped to ±10. Reward: forward + survive − ctrl cost (shared with
//! Hopper: `common::PlanarReward`). Reset noise: qpos and qvel uniform.
//! Healthy: z and angle strictly in range (no state-range check, unlike Hopper).
use super::common::{qpos_qvel_obs, sim_accessors, step_x, unbounded, MujocoTask, Noise, PlanarReward};
use super::Version;
use crate::mujoco::Sim;
use crate::options::OptionReader;
use crate::{Info, Space};
use anyhow::Result;

pub struct Walker2d {
    sim: Sim,
    reward: PlanarReward,
    healthy_z_range: (f64, f64),
    healthy_angle_range: (f64, f64),
    reset_noise_scale: f64,
    exclude_current_positions: bool,
}

impl Walker2d {
    pub fn new(v: Version, o: &mut OptionReader) -> Result<Walker2d> {
        let frame_skip = super::frame_skip(v, o, 4)?;
        let xml = if v == Version::V4 { "walker2d.xml" } else { "walker2d_v5.xml" };
        Ok(Walker2d {
            reward: PlanarReward::read(v, o)?,
            healthy_z_range: o.range("healthy_z_range", 0.8, 2.0)?,
            healthy_angle_range: o.range("healthy_angle_range", -1.0, 1.0)?,
            reset_noise_scale: o.num_in("reset_noise_scale", 5e-3, 0.0, crate::options::MAX_RESET_NOISE)?,
            exclude_current_positions: o.flag("exclude_current_positions_from_observation", true)?,
            sim: Sim::new(xml, frame_skip)?,
        })
    }

    fn is_healthy(&self) -> bool {
        let qpos = self.sim.data.qpos();
        let (z, angle) = (qpos[1], qpos[2]);
        self.healthy_z_range.0 < z
            && z < self.healthy_z_range.1
            && self.healthy_angle_range.0 < angle
            && angle < self.healthy_angle_range.1
    }
}

impl MujocoTask for Walker2d {
    const QVEL_NOISE: Noise = Noise::Uniform;
    sim_accessors!();
    fn observation_space(&self) -> Space {
        unbounded(self.sim.nq() + self.sim.nv() - self.exclude_current_positions as usize)
    }
    fn obs(&self) -> Vec<f64> {
        let mut obs = Vec::with_capacity(18);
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
