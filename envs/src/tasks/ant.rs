//! Ant-v4 and Ant-v5 (ant.xml, frame_skip 5): Gymnasium's `ant_v4.py`/`ant_v5.py`.
//! Obs: qpos[2:], qvel, then clipped cfrc_ext: v4 all 14 bodies only with use_contact_forces
//! (default off), v5 bodies 1.. with include_cfrc_ext_in_observation (default on).
//! Reward: forward + survive − ctrl cost − contact cost (v4: only with use_contact_forces; v5:
//! always). Velocity from the torso (v5: main_body) xpos. Healthy: all finite and z in range
//! *inclusive*. Reset noise: qpos uniform (quaternion not renormalised), qvel normal.
use super::{survive_reward, Version};
use crate::mujoco::Sim;
use crate::numpy::{clip, norm2, sum_sq};
use crate::options::OptionReader;
use crate::{Info, Space, Task};
use anyhow::{bail, Result};

pub struct Ant {
    v: Version,
    sim: Sim,
    forward_reward_weight: f64,
    ctrl_cost_weight: f64,
    /// v4 `use_contact_forces` (obs and cost); v5: cost always, obs per `include_cfrc_ext`.
    use_contact_forces: bool,
    include_cfrc_ext: bool,
    contact_cost_weight: f64,
    healthy_reward: f64,
    main_body: usize,
    terminate_when_unhealthy: bool,
    healthy_z_range: (f64, f64),
    contact_force_range: (f64, f64),
    reset_noise_scale: f64,
    exclude_current_positions: bool,
}

impl Ant {
    pub fn new(v: Version, o: &mut OptionReader) -> Result<Ant> {
        let frame_skip = super::frame_skip(v, o, 5)?;
        let forward_reward_weight = if v == Version::V5 {
            o.num("forward_reward_weight", 1.0)?
        } else {
            1.0
        };
        let ctrl_cost_weight = o.num("ctrl_cost_weight", 0.5)?;
        let use_contact_forces = if v == Version::V4 {
            o.flag("use_contact_forces", false)?
        } else {
            true
        };
        let contact_cost_weight = o.num("contact_cost_weight", 5e-4)?;
        let healthy_reward = o.num("healthy_reward", 1.0)?;
        let main_body = if v == Version::V5 {
            o.num("main_body", 1.0)?
        } else {
            1.0
        };
        let terminate_when_unhealthy = o.flag("terminate_when_unhealthy", true)?;
        let healthy_z_range = o.range("healthy_z_range", 0.2, 1.0)?;
        let contact_force_range = o.range("contact_force_range", -1.0, 1.0)?;
        let reset_noise_scale = o.num("reset_noise_scale", 0.1)?;
        let exclude_current_positions =
            o.flag("exclude_current_positions_from_observation", true)?;
        let include_cfrc_ext = match v {
            Version::V4 => use_contact_forces,
            Version::V5 => o.flag("include_cfrc_ext_in_observation", true)?,
        };
        let sim = Sim::new("ant.xml", frame_skip)?;
        let nbody = sim.data.xpos().len();
        if !(main_body >= 0.0 && main_body.fract() == 0.0 && (main_body as usize) < nbody) {
            bail!("main_body must be a body index below {nbody}, got {main_body}");
        }
        Ok(Ant {
            v,
            sim,
            forward_reward_weight,
            ctrl_cost_weight,
            use_contact_forces,
            include_cfrc_ext,
            contact_cost_weight,
            healthy_reward,
            main_body: main_body as usize,
            terminate_when_unhealthy,
            healthy_z_range,
            contact_force_range,
            reset_noise_scale,
            exclude_current_positions,
        })
    }

    /// cfrc_ext of bodies `from..`, clipped to contact_force_range, row-major.
    fn contact_forces(&self, from: usize) -> Vec<f64> {
        let (lo, hi) = self.contact_force_range;
        self.sim.data.cfrc_ext()[from..]
            .iter()
            .flatten()
            .map(|&f| clip(f, lo, hi))
            .collect()
    }

    fn obs(&self) -> Vec<f64> {
        let mut obs = Vec::with_capacity(113);
        let skip = if self.exclude_current_positions { 2 } else { 0 };
        super::qpos_qvel_obs(&self.sim, skip, None, &mut obs);
        if self.include_cfrc_ext {
            // v4 keeps the world body's (all-zero) row, v5 drops it.
            let from = if self.v == Version::V4 { 0 } else { 1 };
            obs.extend(self.contact_forces(from));
        }
        obs
    }

    fn is_healthy(&self) -> bool {
        let (qpos, qvel) = (self.sim.data.qpos(), self.sim.data.qvel());
        let finite = qpos.iter().chain(qvel).all(|x| x.is_finite());
        let z = qpos[2];
        finite && self.healthy_z_range.0 <= z && z <= self.healthy_z_range.1
    }
}

impl Task for Ant {
    fn observation_space(&self) -> Space {
        let mut n =
            self.sim.nq() + self.sim.nv() - if self.exclude_current_positions { 2 } else { 0 };
        if self.include_cfrc_ext {
            let nbody = self.sim.data.xpos().len();
            n += 6 * if self.v == Version::V4 {
                nbody
            } else {
                nbody - 1
            };
        }
        super::unbounded(n)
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
        let before = self.sim.data.xpos()[self.main_body];
        self.sim.do_simulation(action);
        let after = self.sim.data.xpos()[self.main_body];
        let dt = self.sim.dt();
        let (x_velocity, y_velocity) = ((after[0] - before[0]) / dt, (after[1] - before[1]) / dt);
        let forward_reward = x_velocity * self.forward_reward_weight;
        let healthy = self.is_healthy();
        let survive = survive_reward(
            self.v,
            healthy,
            self.terminate_when_unhealthy,
            self.healthy_reward,
        );
        let ctrl_cost = self.ctrl_cost_weight * sum_sq(action);
        let contact_cost = self.contact_cost_weight * sum_sq(&self.contact_forces(0));
        let rewards = forward_reward + survive;
        let terminated = !healthy && self.terminate_when_unhealthy;
        let mut info = Info::new();
        info.insert("reward_forward".into(), forward_reward);
        info.insert("reward_survive".into(), survive);
        info.insert("x_velocity".into(), x_velocity);
        info.insert("y_velocity".into(), y_velocity);
        let reward = match self.v {
            Version::V4 => {
                info.insert("x_position".into(), after[0]);
                info.insert("y_position".into(), after[1]);
                info.insert("distance_from_origin".into(), norm2(after[0], after[1]));
                info.insert("forward_reward".into(), forward_reward);
                if self.use_contact_forces {
                    // Gymnasium v4 overwrites reward_ctrl with the contact cost here (a quirk).
                    info.insert("reward_ctrl".into(), -contact_cost);
                    rewards - (ctrl_cost + contact_cost)
                } else {
                    info.insert("reward_ctrl".into(), -ctrl_cost);
                    rewards - ctrl_cost
                }
            }
            Version::V5 => {
                let qpos = self.sim.data.qpos();
                info.insert("x_position".into(), qpos[0]);
                info.insert("y_position".into(), qpos[1]);
                info.insert("distance_from_origin".into(), norm2(qpos[0], qpos[1]));
                info.insert("reward_ctrl".into(), -ctrl_cost);
                info.insert("reward_contact".into(), -contact_cost);
                rewards - (ctrl_cost + contact_cost)
            }
        };
        self.sim.report_warnings(&mut info);
        (self.obs(), reward, terminated, info)
    }
}
