//! HalfCheetah-v4 and HalfCheetah-v5 (half_cheetah.xml, frame_skip 5): Gymnasium's
//! `half_cheetah_v4.py`/`half_cheetah_v5.py`. Obs: qpos[1:] then qvel, unclipped.
//! Reward: forward − ctrl cost; never terminates (only the TimeLimit ends an episode).
//! Reset noise: qpos uniform, qvel *normal* (scale · N(0, 1)).
use super::Version;
use crate::mujoco::Sim;
use crate::options::OptionReader;
use crate::{Info, Space, Task};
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
            reset_noise_scale: o.num("reset_noise_scale", 0.1)?,
            exclude_current_positions: o
                .flag("exclude_current_positions_from_observation", true)?,
            sim: Sim::new("half_cheetah.xml", frame_skip)?,
        })
    }

    fn obs(&self) -> Vec<f64> {
        let mut obs = Vec::with_capacity(18);
        super::qpos_qvel_obs(
            &self.sim,
            self.exclude_current_positions as usize,
            None,
            &mut obs,
        );
        obs
    }
}

impl Task for HalfCheetah {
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
        let qvel = super::normal_noise(rng, &self.sim.init_qvel, s);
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
        let reward = forward_reward - ctrl_cost;
        let mut info = Info::new();
        info.insert("x_position".into(), x_after);
        info.insert("x_velocity".into(), x_velocity);
        let forward_name = if self.v == Version::V4 {
            "reward_run"
        } else {
            "reward_forward"
        };
        info.insert(forward_name.into(), forward_reward);
        info.insert("reward_ctrl".into(), -ctrl_cost);
        self.sim.report_warnings(&mut info);
        (self.obs(), reward, false, info)
    }
}
