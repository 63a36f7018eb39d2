//! What a run is checked against before anything of it is created, beyond its config's own
//! validation: its task built once (the env options' values, the observation and action sizes),
//! the memory it needs against what this machine has ([`memory`](super::memory)), and what this
//! process's environment gives XLA (`XLA_FLAGS`, the thread count). Apart from `TrainConfig::validate`
//! because these answers depend on the task's model and on the machine, not on the config alone.

use anyhow::{Context, Result};

use super::memory::{self, Available};
use crate::config::TrainConfig;

/// Validates `cfg`, builds its task once, checks the run's memory against this machine's and
/// the `XLA_FLAGS` and XLA thread count (`PJRT_NPROC`) of this process; the error names the
/// field, option or variable at fault.
pub fn preflight(cfg: &TrainConfig) -> Result<()> {
    graphs::pjrt::Client::check_cpu_environment()?;
    preflight_within(cfg, memory::available())
}

/// [`preflight`] with `available` bytes of memory (`None`: no limit, as for a plan made on one
/// machine for another).
pub fn preflight_within(cfg: &TrainConfig, available: Option<Available>) -> Result<()> {
    cfg.validate()?;
    let options = envs::parse_options(&cfg.env_options).context("env_options")?;
    cfg.use_gym_python();
    let env = envs::make(&cfg.env, &options)?;
    memory::check(cfg, env.observation_space().size(), env.action_space().size(), available)
}
