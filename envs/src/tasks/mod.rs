//! The registry of tasks and their version switch. One file per task family, v4 and v5 side by
//! side; what the MuJoCo tasks share (the `Task` plumbing, reset noise, observation pieces, reward
//! terms) is in `common.rs`. Facts per task: ../shared/docs/gymnasium-mujoco.md; the Gymnasium
//! 1.4.0 source is the authority.
use crate::options::OptionReader;
use crate::Task;
use anyhow::Result;

mod ant;
mod common;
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
    let v = if version == "4" { Version::V4 } else { Version::V5 };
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
