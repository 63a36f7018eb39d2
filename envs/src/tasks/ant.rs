//! Ant-v4 and Ant-v5 (ant.xml, frame_skip 5): Gymnasium's `ant_v4.py`/`ant_v5.py`.
//! Obs: qpos[2:], qvel, then clipped cfrc_ext: v4 all 14 bodies only with use_contact_forces
//! (default off), v5 bodies 1.. with include_cfrc_ext_in_observation (default on).
//! Reward: forward + survive − ctrl cost − contact cost (v4: only with use_contact_forces; v5:
//! always). Velocity from the torso (v5: main_body) xpos. Healthy: all finite and z in range
//! *inclusive*. Reset noise: qpos uniform (quaternion not renormalised), qvel normal.
use super::common::{insert_xy, qpos_qvel_obs, sim_accessors, step_xy, unbounded, MujocoTask, Noise, Survive};
use super::Version;
use crate::mujoco::Sim;
use crate::numpy::{clip, sum_sq};
use crate::options::OptionReader;
use crate::{Info, Space};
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
    survive: Survive,
    main_body: usize,
    healthy_z_range: (f64, f64),
    contact_force_range: (f64, f64),
    reset_noise_scale: f64,
    exclude_current_positions: bool,
}

impl Ant {
    pub fn new(v: Version, o: &mut OptionReader) -> Result<Ant> {
        let frame_skip = super::frame_skip(v, o, 5)?;
        let forward_reward_weight = if v == Version::V5 { o.num("forward_reward_weight", 1.0)? } else { 1.0 };
        let ctrl_cost_weight = o.num("ctrl_cost_weight", 0.5)?;
        let use_contact_forces = if v == Version::V4 { o.flag("use_contact_forces", false)? } else { true };
        let contact_cost_weight = o.num("contact_cost_weight", 5e-4)?;
        let healthy_reward = o.num("healthy_reward", 1.0)?;
        let main_body = if v == Version::V5 { o.num("main_body", 1.0)? } else { 1.0 };
        let terminate_when_unhealthy = o.flag("terminate_when_unhealthy", true)?;
        let healthy_z_range = o.range("healthy_z_range", 0.2, 1.0)?;
        let contact_force_range = o.range("contact_force_range", -1.0, 1.0)?;
        let reset_noise_scale = o.num_in("reset_noise_scale", 0.1, 0.0, crate::options::MAX_RESET_NOISE)?;
        let exclude_current_positions = o.flag("exclude_current_positions_from_observation", true)?;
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
            survive: Survive { v, healthy_reward, terminate_when_unhealthy },
            main_body: main_body as usize,
            healthy_z_range,
            contact_force_range,
            reset_noise_scale,
            exclude_current_positions,
        })
    }

    /// cfrc_ext of bodies `from..`, clipped to contact_force_range, row-major.
    fn contact_forces(&self, from: usize) -> Vec<f64> {
        let (lo, hi) = self.contact_force_range;
        self.sim.data.cfrc_ext()[from..].iter().flatten().map(|&f| clip(f, lo, hi)).collect()
    }

    fn is_healthy(&self) -> bool {
        let (qpos, qvel) = (self.sim.data.qpos(), self.sim.data.qvel());
        let finite = qpos.iter().chain(qvel).all(|x| x.is_finite());
        let z = qpos[2];
        finite && self.healthy_z_range.0 <= z && z <= self.healthy_z_range.1
    }
}

impl MujocoTask for Ant {
    const QVEL_NOISE: Noise = Noise::Normal;
    sim_accessors!();
    fn observation_space(&self) -> Space {
        let mut n = self.sim.nq() + self.sim.nv() - if self.exclude_current_positions { 2 } else { 0 };
        if self.include_cfrc_ext {
            let nbody = self.sim.data.xpos().len();
            n += 6 * if self.v == Version::V4 { nbody } else { nbody - 1 };
        }
        unbounded(n)
    }
    fn obs(&self) -> Vec<f64> {
        let mut obs = Vec::with_capacity(113);
        let skip = if self.exclude_current_positions { 2 } else { 0 };
        qpos_qvel_obs(&self.sim, skip, None, &mut obs);
        if self.include_cfrc_ext {
            // v4 keeps the world body's (all-zero) row, v5 drops it.
            let from = if self.v == Version::V4 { 0 } else { 1 };
            obs.extend(self.contact_forces(from));
        }
        obs
    }
    fn step(&mut self, action: &[f64]) -> (Vec<f64>, f64, bool, Info) {
        let main_body = self.main_body;
        let (after, (x_velocity, y_velocity)) = step_xy(&mut self.sim, action, |sim| {
            let p = sim.data.xpos()[main_body];
            (p[0], p[1])
        });
        let forward_reward = x_velocity * self.forward_reward_weight;
        let healthy = self.is_healthy();
        let (survive, terminated) = self.survive.terms(healthy);
        let ctrl_cost = self.ctrl_cost_weight * sum_sq(action);
        let contact_cost = self.contact_cost_weight * sum_sq(&self.contact_forces(0));
        let rewards = forward_reward + survive;
        let mut info = Info::new();
        info.insert("reward_forward".into(), forward_reward);
        info.insert("reward_survive".into(), survive);
        info.insert("x_velocity".into(), x_velocity);
        info.insert("y_velocity".into(), y_velocity);
        let reward = match self.v {
            Version::V4 => {
                insert_xy(&mut info, after);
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
                insert_xy(&mut info, (qpos[0], qpos[1]));
                info.insert("reward_ctrl".into(), -ctrl_cost);
                info.insert("reward_contact".into(), -contact_cost);
                rewards - (ctrl_cost + contact_cost)
            }
        };
        (self.obs(), reward, terminated, info)
    }
}
