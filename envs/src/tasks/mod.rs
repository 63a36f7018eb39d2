//! The registry of tasks and what they share: version rules (v4 vs v5 survive reward), reset
//! noise helpers, and observation pieces. One file per task family, v4 and v5 side by side.
//! Facts per task: ../shared/docs/gymnasium-mujoco.md; the Gymnasium 1.4.0 source is the authority.
use crate::mujoco::Sim;
use crate::options::OptionReader;
use crate::rng::Rng;
use crate::{Space, Task};
use anyhow::Result;

mod ant;
mod half_cheetah;
mod hopper;
mod humanoid;
mod pendulum;
mod walker2d;

/// Registered ids, as Gymnasium spells them.
pub const IDS: &[&str] = &[
    "Hopper-v4",
    "Hopper-v5",
    "Walker2d-v4",
    "Walker2d-v5",
    "HalfCheetah-v4",
    "HalfCheetah-v5",
    "Ant-v4",
    "Ant-v5",
    "Humanoid-v4",
    "Humanoid-v5",
    "Pendulum-v1",
];

pub fn build(id: &str, o: &mut OptionReader) -> Result<Box<dyn Task>> {
    let (family, version) = id.split_once("-v").expect("ids have a version");
    let v = if version == "4" {
        Version::V4
    } else {
        Version::V5
    };
    Ok(match family {
        "Hopper" => Box::new(hopper::Hopper::new(v, o)?),
        "Walker2d" => Box::new(walker2d::Walker2d::new(v, o)?),
        "HalfCheetah" => Box::new(half_cheetah::HalfCheetah::new(v, o)?),
        "Ant" => Box::new(ant::Ant::new(v, o)?),
        "Humanoid" => Box::new(humanoid::Humanoid::new(v, o)?),
        "Pendulum" => Box::new(pendulum::Pendulum::new(o)?),
        _ => unreachable!("every id in IDS has a family"),
    })
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Version {
    V4,
    V5,
}

/// The healthy (survive) reward. v4: `float(is_healthy or terminate_when_unhealthy) * reward`,
/// so it is paid on the terminating step too; v5: `is_healthy * reward`.
pub fn survive_reward(
    v: Version,
    healthy: bool,
    terminate_when_unhealthy: bool,
    reward: f64,
) -> f64 {
    let paid = match v {
        Version::V4 => healthy || terminate_when_unhealthy,
        Version::V5 => healthy,
    };
    (paid as u8 as f64) * reward
}

/// v5 tasks take `frame_skip` as a constructor option; v4 tasks fix it.
pub fn frame_skip(v: Version, o: &mut OptionReader, default: usize) -> Result<usize> {
    if v == Version::V4 {
        return Ok(default);
    }
    let n = o.num("frame_skip", default as f64)?;
    if !(n >= 1.0 && n.fract() == 0.0) {
        anyhow::bail!("frame_skip must be a positive integer, got {n}");
    }
    Ok(n as usize)
}

/// `init + U(-scale, scale)` per element, in element order (numpy's `uniform(size=n)`).
pub fn uniform_noise(rng: &mut Rng, init: &[f64], scale: f64) -> Vec<f64> {
    init.iter()
        .map(|&x| x + rng.uniform(-scale, scale))
        .collect()
}

/// `init + scale * N(0, 1)` per element (numpy's `scale * standard_normal(n)`).
pub fn normal_noise(rng: &mut Rng, init: &[f64], scale: f64) -> Vec<f64> {
    init.iter()
        .map(|&x| x + scale * rng.standard_normal())
        .collect()
}

pub fn sim_state(sim: &Sim) -> (Vec<f64>, Vec<f64>) {
    (sim.data.qpos().to_vec(), sim.data.qvel().to_vec())
}

/// Action space of a MuJoCo task: ctrlrange as float32 bounds.
pub fn action_space(sim: &Sim) -> Space {
    let (low, high) = sim.action_bounds();
    Space::new(low, high)
}

pub fn unbounded(n: usize) -> Space {
    Space::unbounded(n)
}

/// qpos without its first `skip` entries, then qvel, each velocity clipped to ±`clip` if given.
pub fn qpos_qvel_obs(sim: &Sim, skip: usize, clip: Option<f64>, obs: &mut Vec<f64>) {
    obs.extend_from_slice(&sim.data.qpos()[skip..]);
    match clip {
        Some(c) => obs.extend(
            sim.data
                .qvel()
                .iter()
                .map(|&v| crate::numpy::clip(v, -c, c)),
        ),
        None => obs.extend_from_slice(sim.data.qvel()),
    }
}

/// Rows `from..` of a per-body array, flattened row-major.
pub fn rows<const N: usize>(a: &[[f64; N]], from: usize, obs: &mut Vec<f64>) {
    for row in &a[from..] {
        obs.extend_from_slice(row);
    }
}
