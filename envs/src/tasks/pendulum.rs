//! Pendulum-v1 in pure Rust (no MuJoCo): Gymnasium's `classic_control/pendulum.py`, for fast
//! learning tests. State (θ, θ̇) in float64; the observation [cos θ, sin θ, θ̇] is float32 in
//! Gymnasium, so it is rounded to f32 here too (then widened back to f64).
//! The reset bounds `x_init`, `y_init` are reset options in Gymnasium; here they are
//! constructor options that apply to every reset. As everywhere in this crate, qpos = [θ] and
//! qvel = [θ̇] for `set_state`.
use crate::numpy::{clip, remainder};
use crate::options::OptionReader;
use crate::{Info, Space, Task};
use anyhow::{bail, Result};
use std::f64::consts::PI;

const MAX_SPEED: f64 = 8.0;
const MAX_TORQUE: f64 = 2.0;
const DT: f64 = 0.05;
const M: f64 = 1.0;
const L: f64 = 1.0;

pub struct Pendulum {
    g: f64,
    x_init: f64,
    y_init: f64,
    th: f64,
    thdot: f64,
}

/// `((x + π) % (2π)) − π` with numpy's float remainder.
fn angle_normalize(x: f64) -> f64 {
    remainder(x + PI, 2.0 * PI) - PI
}

/// `x ** 2` for a numpy float64 scalar: numpy calls libm's `pow(x, 2.0)`, which is not always
/// the correctly rounded `x * x` (about 1 in 1,000 arguments differ by an ulp). `black_box`
/// keeps LLVM from rewriting `pow(x, 2.0)` into `x * x`.
fn sq(x: f64) -> f64 {
    x.powf(std::hint::black_box(2.0))
}

impl Pendulum {
    pub fn new(o: &mut OptionReader) -> Result<Pendulum> {
        Ok(Pendulum {
            g: o.num("g", 10.0)?,
            x_init: o.num("x_init", PI)?,
            y_init: o.num("y_init", 1.0)?,
            th: 0.0,
            thdot: 0.0,
        })
    }

    fn obs(&self) -> Vec<f64> {
        [self.th.cos(), self.th.sin(), self.thdot].iter().map(|&x| x as f32 as f64).collect()
    }
}

impl Task for Pendulum {
    fn observation_space(&self) -> Space {
        let high = vec![1.0, 1.0, MAX_SPEED];
        Space::new(high.iter().map(|h| -h).collect(), high)
    }
    fn action_space(&self) -> Space {
        Space::new(vec![-MAX_TORQUE], vec![MAX_TORQUE])
    }
    fn dt(&self) -> f64 {
        DT
    }
    fn frame_skip(&self) -> usize {
        1
    }
    fn reset_model(&mut self, rng: &mut crate::rng::Rng) -> Vec<f64> {
        self.th = rng.uniform(-self.x_init, self.x_init);
        self.thdot = rng.uniform(-self.y_init, self.y_init);
        self.obs()
    }
    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<Vec<f64>> {
        if qpos.len() != 1 || qvel.len() != 1 {
            bail!(
                "a Pendulum state is qpos = [theta], qvel = [theta_dot], got {} and {} values",
                qpos.len(),
                qvel.len()
            );
        }
        (self.th, self.thdot) = (qpos[0], qvel[0]);
        Ok(self.obs())
    }
    fn state(&self) -> (Vec<f64>, Vec<f64>) {
        (vec![self.th], vec![self.thdot])
    }
    fn step(&mut self, action: &[f64]) -> (Vec<f64>, f64, bool, Info) {
        let (th, thdot, g) = (self.th, self.thdot, self.g);
        let u = clip(action[0], -MAX_TORQUE, MAX_TORQUE);
        let costs = sq(angle_normalize(th)) + 0.1 * sq(thdot) + 0.001 * sq(u);
        let newthdot = thdot + (3.0 * g / (2.0 * L) * th.sin() + 3.0 / (M * L * L) * u) * DT;
        let newthdot = clip(newthdot, -MAX_SPEED, MAX_SPEED);
        self.th = th + newthdot * DT;
        self.thdot = newthdot;
        (self.obs(), -costs, false, Info::new())
    }
    fn mujoco_sim(&self) -> Option<&crate::mujoco::Sim> {
        None
    }
}
