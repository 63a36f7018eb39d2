//! Walker2d-v4 (walker2d.xml) and Walker2d-v5 (walker2d_v5.xml: both feet friction 1.9),
//! frame_skip 4: Gymnasium's `walker2d_v4.py`/`walker2d_v5.py`.
//! Obs: qpos[1:] then qvel clipped to ±10. Reward: forward + survive − ctrl cost.
//! Healthy: z and angle strictly in range (no state-range check, unlike Hopper).
use super::{survive_reward, Version};
use crate::mujoco::Sim;
use crate::options::OptionReader;
use crate::{Info, Space, Task};
use anyhow::Result;

pub struct Walker2d {
    v: Version,
    sim: Sim,
    forward_reward_weight: f64,
    ctrl_cost_weight: f64,
    healthy_reward: f64,
    terminate_when_unhealthy: bool,
    healthy_z_range: (f64, f64),
    healthy_angle_range: (f64, f64),
    reset_noise_scale: f64,
    exclude_current_positions: bool,
}

impl Walker2d {
    pub fn new(v: Version, o: &mut OptionReader) -> Result<Walker2d> {
        let frame_skip = super::frame_skip(v, o, 4)?;
        let xml = if v == Version::V4 {
            "walker2d.xml"
        } else {
            "walker2d_v5.xml"
        };
        Ok(Walker2d {
            v,
            forward_reward_weight: o.num("forward_reward_weight", 1.0)?,
            ctrl_cost_weight: o.num("ctrl_cost_weight", 1e-3)?,
            healthy_reward: o.num("healthy_reward", 1.0)?,
            terminate_when_unhealthy: o.flag("terminate_when_unhealthy", true)?,
            healthy_z_range: o.range("healthy_z_range", 0.8, 2.0)?,
            healthy_angle_range: o.range("healthy_angle_range", -1.0, 1.0)?,
            reset_noise_scale: o.num("reset_noise_scale", 5e-3)?,
            exclude_current_positions: o
                .flag("exclude_current_positions_from_observation", true)?,
            sim: Sim::new(xml, frame_skip)?,
        })
    }

    fn obs(&self) -> Vec<f64> {
        let mut obs = Vec::with_capacity(18);
        super::qpos_qvel_obs(
            &self.sim,
            self.exclude_current_positions as usize,
            Some(10.0),
            &mut obs,
        );
        obs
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

impl Task for Walker2d {
    fn observation_space(&self) -> Space {
        super::unbounded(self.sim.nq() + self.sim.nv() - self.exclude_current_positions as usize)
    }
    fn action_space(&self) -> Space {
        super::action_space(&self.sim)
    }
    fn dt(&self) -> f64 {
        self.sim.dt()
    }
    fn frame_skip(&self) -> usize {
        self.sim.frame_skip
    }
    fn reset_model(&mut self, rng: &mut crate::rng::Rng) -> Vec<f64> {
        let s = self.reset_noise_scale;
        let qpos = super::uniform_noise(rng, &self.sim.init_qpos, s);
        let qvel = super::uniform_noise(rng, &self.sim.init_qvel, s);
        self.set_state(&qpos, &qvel)
            .expect("noise has the model's sizes")
    }
    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<Vec<f64>> {
        self.sim.reset_to(qpos, qvel)?;
        Ok(self.obs())
    }
    fn state(&self) -> (Vec<f64>, Vec<f64>) {
        super::sim_state(&self.sim)
    }
    fn step(&mut self, action: &[f64]) -> (Vec<f64>, f64, bool, Info) {
        let x_before = self.sim.data.qpos()[0];
        self.sim.do_simulation(action);
        let x_after = self.sim.data.qpos()[0];
        let x_velocity = (x_after - x_before) / self.sim.dt();
        let ctrl_cost = self.ctrl_cost_weight * crate::numpy::sum_sq(action);
        let forward_reward = self.forward_reward_weight * x_velocity;
        let healthy = self.is_healthy();
        let survive = survive_reward(
            self.v,
            healthy,
            self.terminate_when_unhealthy,
            self.healthy_reward,
        );
        let reward = (forward_reward + survive) - ctrl_cost;
        let terminated = !healthy && self.terminate_when_unhealthy;
        let mut info = Info::new();
        info.insert("x_position".into(), x_after);
        info.insert("x_velocity".into(), x_velocity);
        if self.v == Version::V5 {
            let z = self.sim.data.qpos()[1] - self.sim.init_qpos[1];
            info.insert("z_distance_from_origin".into(), z);
            info.insert("reward_forward".into(), forward_reward);
            info.insert("reward_ctrl".into(), -ctrl_cost);
            info.insert("reward_survive".into(), survive);
        }
        self.sim.report_warnings(&mut info);
        (self.obs(), reward, terminated, info)
    }
}
