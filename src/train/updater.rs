//! The agent's state and the programs that update it: one [`Updater`], either one batched
//! program set for all seeds or G >= 2 seed groups (`groups.rs`). It owns the state (so none
//! apart from it can be stale), runs every update ([`Learner::update`]) and the exploration act
//! program for the trainer and `bench`, and gives the state of all seeds to whatever reads it.
//!
//! Not here: the loop and its schedule (`mod.rs`), compiling the programs (`programs.rs`), what
//! the metrics say (`packed.rs`).

use super::groups::SeedGroups;
use super::packed::PackedMetrics;
use super::programs::{act, compile_act, init_programs, Learner, Programs};
use crate::agents::{make_agent, AgentState, Batch, Dims};
use crate::config::TrainConfig;
use anyhow::Result;
use graphs::pjrt::{Client, DeviceBuffer, Executable};
use std::ops::Deref;
use std::time::Instant;

/// The state of one run's agents and the programs that update it and explore with it.
// One per run, so the batched variant's size (its programs inline) costs nothing.
#[allow(clippy::large_enum_variant)]
pub(crate) enum Updater {
    /// All seeds in one batched program set (`seed_groups = 1`), which XLA spreads over the
    /// cores, and its act program with exploration (stochastic policies sample; deterministic
    /// ones add host noise).
    Batched { learner: Learner, act: Executable },
    /// G >= 2 seed groups, each single-threaded with a state of its own, updated on threads of
    /// their own.
    Groups(SeedGroups),
}

/// The state of all seeds, as an [`Updater`] gives it: its own, or assembled from the seed
/// groups' (a copy, as of the last update).
pub enum StateView<'a> {
    Own(&'a AgentState<DeviceBuffer>),
    /// The groups' rows of every leaf, concatenated on the host.
    Assembled(Box<AgentState<DeviceBuffer>>),
}

impl Deref for StateView<'_> {
    type Target = AgentState<DeviceBuffer>;

    fn deref(&self) -> &AgentState<DeviceBuffer> {
        match self {
            StateView::Own(s) => s,
            StateView::Assembled(s) => s,
        }
    }
}

/// Trace and compile the programs of `cfg`'s agent for `dims`, at the calling thread's matmul
/// settings: the init program (run once), the deterministic act program, and the updater of
/// `groups` seed groups (1: one batched program set, its updates compiled with the
/// per-executable XLA `options`) holding the initial state. The groups start from the batched
/// init program's state, so that G does not change a run's initialisation.
pub(crate) fn build_programs(
    client: &Client,
    cfg: &TrainConfig,
    dims: Dims,
    groups: usize,
    options: &[(&str, bool)],
) -> Result<(Programs, Updater)> {
    let t0 = Instant::now();
    let agent = make_agent(cfg, dims);
    let (mut programs, state) = init_programs(client, agent.as_ref(), dims, &cfg.seeds)?;
    let updater = if groups > 1 {
        Updater::Groups(SeedGroups::compile(client, cfg, dims, groups, &state)?)
    } else {
        let act = compile_act(client, agent.as_ref(), &programs.state_avals.actor.params, dims.seeds, dims.obs, false)?;
        Updater::Batched { learner: Learner::compile(client, agent.as_ref(), dims, state, options)?, act }
    };
    programs.compile_s = t0.elapsed().as_secs_f64();
    Ok((programs, updater))
}

impl Updater {
    /// 1 for the batched program set.
    pub fn seed_groups(&self) -> usize {
        match self {
            Updater::Batched { .. } => 1,
            Updater::Groups(groups) => groups.count(),
        }
    }

    /// Gradient update `n` (1-based: it picks the critic-only variant of delayed actor updates)
    /// of every seed on the host batch `batch` (`[S, B, ...]` per field); its packed metrics,
    /// already on the host. The copy waits for the update, which the next act waits for
    /// anyway.
    pub fn update(&mut self, client: &Client, batch: &Batch<Vec<f32>>, n: u64) -> Result<PackedMetrics> {
        match self {
            Updater::Batched { learner, .. } => learner.update(client, batch.map(|host| &host[..]), n),
            Updater::Groups(groups) => groups.update(client, batch, n),
        }
    }

    /// Exploration actions `[S][act]` in [-1, 1] of the current actors for the observations
    /// `obs` (`[S][obs]`), with the key words `key` (`[S, 2]`).
    pub fn act(&self, client: &Client, obs: &[Vec<f64>], key: &[u32]) -> Result<Vec<Vec<f32>>> {
        match self {
            Updater::Batched { learner, act: exe } => act(client, exe, &learner.state()?.actor.params, obs, key),
            Updater::Groups(groups) => groups.act(client, obs, key),
        }
    }

    /// The state of all seeds (with seed groups assembled anew on every call: take it once per
    /// use).
    pub fn state(&self, client: &Client) -> Result<StateView<'_>> {
        match self {
            Updater::Batched { learner, .. } => learner.state().map(StateView::Own),
            Updater::Groups(groups) => groups.assemble(client).map(|s| StateView::Assembled(Box::new(s))),
        }
    }

    /// Replaces the state of all seeds (a restored checkpoint's, of the same avals).
    pub fn load(&mut self, client: &Client, state: AgentState<DeviceBuffer>) -> Result<()> {
        match self {
            Updater::Batched { learner, .. } => learner.set_state(state),
            Updater::Groups(groups) => groups.load(client, &state)?,
        }
        Ok(())
    }
}
