//! Seed groups (`seed_groups` >= 2): the S seeds of a run split into G contiguous groups, each
//! with update and act programs of its own, compiled single-threaded
//! (`xla_cpu_multi_thread_eigen = false`), and a device state of its own; the G updates of a
//! step run on G threads. The groups never wait for each other's GEMM threads. On two cores,
//! two groups make the loop 1.33x faster than the batched program at S = 10 and f32 (1.82x on
//! the oneDNN backend at bf16), but they are within 7% of it at S = 4 and 6 and up to 26%
//! slower at S = 5, whose split is uneven (docs/benchmarks.md has the figures; `moderate bench
//! train --seed-groups 1,2`). So the batched program stays the default, right for 5 seeds.
//!
//! Each seed's math is the batched program's (its own rows, its own key) up to float
//! reassociation (1.8e-7 after 3 updates; `tests/integration/train.rs` checks 1e-4 after 100),
//! and a grouped run repeats itself bitwise at the same G. The rest of the trainer (evaluation,
//! bias, best actors, checkpoints) sees the state of all seeds as one tree
//! ([`SeedGroups::assemble`], a copy through the host on each call): the groups' rows of each
//! leaf concatenated, and the rank-0 leaves (Adam's step counts, equal in every group) from the
//! first group. A checkpoint therefore does not depend on G: with `seed_groups = 0`, a run
//! resumed on a machine with another core count goes on with another G (not bitwise, then).

use super::packed::PackedMetrics;
use super::programs::{act, compile_act, Learner};
use crate::agents::{make_agent, AgentState, Batch, Dims};
use crate::config::TrainConfig;
use anyhow::{ensure, Context, Result};
use graphs::pjrt::{Client, DeviceBuffer, Executable};
use graphs::pytree::{self, Pytree};
use graphs::Aval;
use std::ops::Range;

/// The per-executable option that makes a group's programs single-threaded.
pub(crate) const SINGLE_THREADED: &[(&str, bool)] = &[("xla_cpu_multi_thread_eigen", false)];

/// One group: its seeds' rows (of every state leaf, batch field and observation list), its
/// learner (update programs and state) and its act program.
struct SeedGroup {
    rows: Range<usize>,
    learner: Learner,
    /// Acting with exploration, for the group's seeds.
    act: Executable,
}

/// G >= 2 seed groups of one run (module doc). Without them the trainer runs one batched
/// program set.
pub(crate) struct SeedGroups {
    groups: Vec<SeedGroup>,
    /// The avals of the state of all seeds (the batched init program's).
    state_avals: AgentState<Aval>,
}

/// Rows `rows` of `aval`'s leading (seed) axis; a rank-0 leaf is shared by all rows.
fn rows_aval(aval: &Aval, rows: &Range<usize>) -> Aval {
    let mut shape = aval.shape.clone();
    if let Some(d) = shape.first_mut() {
        *d = rows.len();
    }
    Aval::new(aval.dtype, &shape)
}

/// Refuses a state with a leaf (but rank 0) whose leading axis is not one of `seeds` seeds.
pub(crate) fn check_seed_axis(state_avals: &AgentState<Aval>, seeds: usize) -> Result<()> {
    match state_avals.iter().find(|(_, a)| a.shape.first().is_some_and(|&d| d != seeds)) {
        Some((name, a)) => anyhow::bail!("seed groups: state leaf {name} ({a}) has no leading seed axis of {seeds}"),
        None => Ok(()),
    }
}

/// The contiguous bounds of `groups` groups of `seeds` seeds, the larger groups last.
pub(crate) fn group_rows(seeds: usize, groups: usize) -> Vec<Range<usize>> {
    (0..groups).map(|k| k * seeds / groups..(k + 1) * seeds / groups).collect()
}

/// Rows `rows` of every field of the host batch `batch` of `seeds` seeds (`[S, B, ...]`).
fn batch_rows<'a>(batch: &'a Batch<Vec<f32>>, rows: &Range<usize>, seeds: usize) -> Batch<&'a [f32]> {
    batch.map(|host| {
        let per_seed = host.len() / seeds;
        &host[rows.start * per_seed..rows.end * per_seed]
    })
}

/// Each group's rows of `state`, the state of all seeds of `state_avals` (copied through the
/// host).
fn split(
    client: &Client,
    state: &AgentState<DeviceBuffer>,
    state_avals: &AgentState<Aval>,
    all_rows: &[Range<usize>],
) -> Result<Vec<AgentState<DeviceBuffer>>> {
    let seeds = all_rows.last().map_or(0, |r| r.end);
    let leaves: Vec<Vec<u8>> = pytree::leaves(state).iter().map(|b| b.to_host_bytes()).collect::<Result<_>>()?;
    let mut states = vec![];
    for rows in all_rows {
        let avals = state_avals.map_ref(&mut |a| rows_aval(a, rows));
        let mut parts = vec![];
        for (bytes, aval) in leaves.iter().zip(pytree::leaves(&avals)) {
            let row = bytes.len() / seeds;
            let part = if aval.shape.is_empty() { &bytes[..] } else { &bytes[rows.start * row..rows.end * row] };
            parts.push(client.buffer_from_bytes(aval, part)?);
        }
        states.push(pytree::rebuild(&avals, parts)?);
    }
    Ok(states)
}

impl SeedGroups {
    /// Compile the update variants and the act program of each of `count` groups of the run's
    /// seeds (at the calling thread's matmul precision), each group starting from its rows of
    /// `state`, the state of all seeds.
    pub fn compile(
        client: &Client,
        cfg: &TrainConfig,
        dims: Dims,
        count: usize,
        state: &AgentState<DeviceBuffer>,
    ) -> Result<SeedGroups> {
        let s = dims.seeds;
        ensure!((2..=s).contains(&count), "seed_groups = {count}: a run of {s} seed(s) has 2 to {s} groups");
        let state_avals = state.map_ref(&mut |b| b.aval().clone());
        check_seed_axis(&state_avals, dims.seeds)?;
        let all_rows = group_rows(dims.seeds, count);
        let states = split(client, state, &state_avals, &all_rows)?;
        let mut groups = vec![];
        for (rows, state) in all_rows.into_iter().zip(states) {
            let group_dims = Dims { seeds: rows.len(), ..dims };
            let agent = make_agent(cfg, group_dims);
            let what = || format!("compiling the programs of seed group {rows:?}");
            let actor_avals = state.actor.params.map_ref(&mut |b| b.aval().clone());
            let act =
                compile_act(client, agent.as_ref(), &actor_avals, rows.len(), dims.obs, false).with_context(what)?;
            let learner =
                Learner::compile(client, agent.as_ref(), group_dims, state, SINGLE_THREADED).with_context(what)?;
            groups.push(SeedGroup { rows, learner, act });
        }
        Ok(SeedGroups { groups, state_avals })
    }

    /// The number of groups.
    pub fn count(&self) -> usize {
        self.groups.len()
    }

    /// Gives every group its rows of `state`, the state of all seeds (copied through the host).
    pub fn load(&mut self, client: &Client, state: &AgentState<DeviceBuffer>) -> Result<()> {
        let all_rows: Vec<Range<usize>> = self.groups.iter().map(|g| g.rows.clone()).collect();
        for (g, part) in self.groups.iter_mut().zip(split(client, state, &self.state_avals, &all_rows)?) {
            g.learner.set_state(part);
        }
        Ok(())
    }

    /// The state of all seeds, assembled from the groups' states through the host.
    pub fn assemble(&self, client: &Client) -> Result<AgentState<DeviceBuffer>> {
        let per_group: Vec<Vec<&DeviceBuffer>> =
            self.groups.iter().map(|g| g.learner.state().map(pytree::leaves)).collect::<Result<_>>()?;
        let mut leaves = vec![];
        for (i, aval) in pytree::leaves(&self.state_avals).into_iter().enumerate() {
            let parts: Vec<&DeviceBuffer> = per_group.iter().map(|g| g[i]).collect();
            // A rank-0 leaf has no seed axis to join: the first group's is taken.
            let joined = if aval.shape.is_empty() { &parts[..1] } else { &parts[..] };
            let mut bytes = Vec::with_capacity(aval.size_bytes());
            for p in joined {
                bytes.extend(p.to_host_bytes()?);
            }
            leaves.push(client.buffer_from_bytes(aval, &bytes)?);
        }
        pytree::rebuild(&self.state_avals, leaves)
    }

    /// Update `n` (1-based) of every group, each on a thread of its own, on its rows of the host
    /// batch of all seeds `batch` (`[S, B, ...]` per field): the packed metrics of all seeds,
    /// as the batched program's.
    pub fn update(&mut self, client: &Client, batch: &Batch<Vec<f32>>, n: u64) -> Result<PackedMetrics> {
        let seeds = self.groups.last().map_or(0, |g| g.rows.end);
        let per_group: Vec<Result<PackedMetrics>> = std::thread::scope(|scope| {
            let handles: Vec<_> = self
                .groups
                .iter_mut()
                .map(|g| scope.spawn(move || g.learner.update(client, batch_rows(batch, &g.rows, seeds), n)))
                .collect();
            handles.into_iter().map(|h| h.join().expect("a seed group's update thread panicked")).collect()
        });
        Ok(PackedMetrics::join(per_group.into_iter().collect::<Result<_>>()?))
    }

    /// Exploration actions `[S][act]` of all seeds: each group's act program on its rows of
    /// `obs` and `key` (`[S, 2]` flattened).
    pub fn act(&self, client: &Client, obs: &[Vec<f64>], key: &[u32]) -> Result<Vec<Vec<f32>>> {
        let mut actions = Vec::with_capacity(obs.len());
        for g in &self.groups {
            let r = &g.rows;
            let actor = &g.learner.state()?.actor.params;
            actions.extend(act(client, &g.act, actor, &obs[r.clone()], &key[2 * r.start..2 * r.end])?);
        }
        Ok(actions)
    }
}
