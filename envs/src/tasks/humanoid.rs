//! Humanoid-v4 and Humanoid-v5 (humanoid.xml, frame_skip 5): Gymnasium's `humanoid_v4.py`/
//! `humanoid_v5.py`. Obs: qpos[2:], qvel, cinert, cvel, qfrc_actuator, cfrc_ext (unclipped);
//! v4 includes every body's rows and all dofs, v5 drops the world body and the free-joint dofs
//! and can leave each block out. Velocity: finite difference of the mass-weighted COM.
//! Reward: 1.25·x_velocity + survive − 0.1·Σctrl² (− v5: min(5e-7·Σcfrc_ext², 10)).
use super::common::{insert_xy, qpos_qvel_obs, rows, sim_accessors, step_xy, unbounded, MujocoTask, Noise, Survive};
use super::Version;
use crate::mujoco::Sim;
use crate::numpy::{clip, sum, sum_sq};
use crate::options::OptionReader;
use crate::{Info, Space};
use anyhow::Result;

pub struct Humanoid {
    v: Version,
    sim: Sim,
    forward_reward_weight: f64,
    ctrl_cost_weight: f64,
    contact_cost_weight: f64,
    contact_cost_range: (f64, f64),
    survive: Survive,
    healthy_z_range: (f64, f64),
    reset_noise_scale: f64,
    exclude_current_positions: bool,
    include: [bool; 4], // cinert, cvel, qfrc_actuator, cfrc_ext
    /// Σ body_mass, summed as numpy does.
    total_mass: f64,
}

impl Humanoid {
    pub fn new(v: Version, o: &mut OptionReader) -> Result<Humanoid> {
        let frame_skip = super::frame_skip(v, o, 5)?;
        let v5 = v == Version::V5;
        let forward_reward_weight = o.num("forward_reward_weight", 1.25)?;
        let ctrl_cost_weight = o.num("ctrl_cost_weight", 0.1)?;
        let contact_cost_weight = if v5 { o.num("contact_cost_weight", 5e-7)? } else { 0.0 };
        let contact_cost_range = if v5 { o.range("contact_cost_range", f64::NEG_INFINITY, 10.0)? } else { (0.0, 0.0) };
        let healthy_reward = o.num("healthy_reward", 5.0)?;
        let terminate_when_unhealthy = o.flag("terminate_when_unhealthy", true)?;
        let healthy_z_range = o.range("healthy_z_range", 1.0, 2.0)?;
        let reset_noise_scale = o.num_in("reset_noise_scale", 1e-2, 0.0, crate::options::MAX_RESET_NOISE)?;
        let exclude_current_positions = o.flag("exclude_current_positions_from_observation", true)?;
        let mut include = [true; 4];
        if v5 {
            for (flag, name) in include.iter_mut().zip(["cinert", "cvel", "qfrc_actuator", "cfrc_ext"]) {
                *flag = o.flag(&format!("include_{name}_in_observation"), true)?;
            }
        }
        let sim = Sim::new("humanoid.xml", frame_skip)?;
        let total_mass = sum(sim.model.body_mass());
        Ok(Humanoid {
            v,
            sim,
            forward_reward_weight,
            ctrl_cost_weight,
            contact_cost_weight,
            contact_cost_range,
            survive: Survive { v, healthy_reward, terminate_when_unhealthy },
            healthy_z_range,
            reset_noise_scale,
            exclude_current_positions,
            include,
            total_mass,
        })
    }

    fn is_healthy(&self) -> bool {
        let z = self.sim.data.qpos()[2];
        self.healthy_z_range.0 < z && z < self.healthy_z_range.1
    }
}

/// `np.einsum('b,bj->j', body_mass, xipos) / body_mass.sum()`, x and y. einsum accumulates
/// over bodies in order (checked against numpy), unlike `np.sum`'s pairwise order.
fn mass_center(sim: &Sim, total_mass: f64) -> (f64, f64) {
    let mass = sim.model.body_mass();
    let (mut x, mut y) = (0.0, 0.0);
    for (m, p) in mass.iter().zip(sim.data.xipos()) {
        x += m * p[0];
        y += m * p[1];
    }
    (x / total_mass, y / total_mass)
}

impl MujocoTask for Humanoid {
    const QVEL_NOISE: Noise = Noise::Uniform;
    sim_accessors!();
    fn observation_space(&self) -> Space {
        let nbody = self.sim.data.xpos().len();
        let nv = self.sim.nv();
        let mut n = self.sim.nq() + nv - if self.exclude_current_positions { 2 } else { 0 };
        let (bodies, dofs) = if self.v == Version::V4 { (nbody, nv) } else { (nbody - 1, nv - 6) };
        let sizes = [10 * bodies, 6 * bodies, dofs, 6 * bodies];
        n += sizes.iter().zip(self.include).filter(|(_, on)| *on).map(|(s, _)| s).sum::<usize>();
        unbounded(n)
    }
    fn obs(&self) -> Vec<f64> {
        let d = &self.sim.data;
        let mut obs = Vec::with_capacity(378);
        let skip = if self.exclude_current_positions { 2 } else { 0 };
        qpos_qvel_obs(&self.sim, skip, None, &mut obs);
        // v4 keeps the world body (row 0) and the free joint's 6 dofs; v5 drops them.
        let (body0, dof0) = if self.v == Version::V4 { (0, 0) } else { (1, 6) };
        if self.include[0] {
            rows(d.cinert(), body0, &mut obs);
        }
        if self.include[1] {
            rows(d.cvel(), body0, &mut obs);
        }
        if self.include[2] {
            obs.extend_from_slice(&d.qfrc_actuator()[dof0..]);
        }
        if self.include[3] {
            rows(d.cfrc_ext(), body0, &mut obs);
        }
        obs
    }
    fn step(&mut self, action: &[f64]) -> (Vec<f64>, f64, bool, Info) {
        let total_mass = self.total_mass;
        let (after, (x_velocity, y_velocity)) = step_xy(&mut self.sim, action, |sim| mass_center(sim, total_mass));
        // Humanoid squares data.ctrl, not the action (the same f64 values here).
        let ctrl_cost = self.ctrl_cost_weight * sum_sq(self.sim.data.ctrl());
        let forward_reward = self.forward_reward_weight * x_velocity;
        let healthy = self.is_healthy();
        let (survive, terminated) = self.survive.terms(healthy);
        let rewards = forward_reward + survive;
        let mut info = Info::new();
        info.insert("x_velocity".into(), x_velocity);
        info.insert("y_velocity".into(), y_velocity);
        let reward = match self.v {
            Version::V4 => {
                info.insert("reward_linvel".into(), forward_reward);
                info.insert("reward_quadctrl".into(), -ctrl_cost);
                info.insert("reward_alive".into(), survive);
                insert_xy(&mut info, after);
                info.insert("forward_reward".into(), forward_reward);
                rewards - ctrl_cost
            }
            Version::V5 => {
                let forces: Vec<f64> = self.sim.data.cfrc_ext().iter().flatten().copied().collect();
                let (lo, hi) = self.contact_cost_range;
                let contact_cost = clip(self.contact_cost_weight * sum_sq(&forces), lo, hi);
                let d = &self.sim.data;
                let qpos = d.qpos();
                insert_xy(&mut info, (qpos[0], qpos[1]));
                for (i, l) in d.ten_length().iter().enumerate() {
                    info.insert(format!("tendon_length[{i}]"), *l);
                }
                for (i, l) in d.ten_velocity().iter().enumerate() {
                    info.insert(format!("tendon_velocity[{i}]"), *l);
                }
                info.insert("reward_survive".into(), survive);
                info.insert("reward_forward".into(), forward_reward);
                info.insert("reward_ctrl".into(), -ctrl_cost);
                info.insert("reward_contact".into(), -contact_cost);
                rewards - (ctrl_cost + contact_cost)
            }
        };
        (self.obs(), reward, terminated, info)
    }
}
