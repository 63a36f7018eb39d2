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
//! reassociation (1.8e-7 after 3 updates; `tests/integration/train.rs` checks 1e-4 after 100), and a grouped
//! run repeats itself bitwise at the same G. The rest of the trainer (evaluation, bias, best
//! actors, checkpoints) sees the state of all seeds as one tree ([`SeedGroups::assemble`]): the
//! groups' rows of each leaf concatenated, and the rank-0 leaves (Adam's step counts, equal in
//! every group) from the first group. A checkpoint therefore does not depend on G: with
//! `seed_groups = 0`, a run resumed on a machine with another core count goes on with another
//! G (not bitwise, then).

use super::programs::{act, compile_act, compile_update_variants, UpdateVariants};
use crate::agents::{make_agent, AgentState, Batch, Dims};
use crate::config::TrainConfig;
use anyhow::{ensure, Context, Result};
use graphs::pjrt::{Client, DeviceBuffer, Executable};
use graphs::pytree::{self, Pytree};
use graphs::Aval;
use std::ops::Range;

/// The per-executable option that makes a group's programs single-threaded.
const SINGLE_THREADED: &[(&str, bool)] = &[("xla_cpu_multi_thread_eigen", false)];

/// One group: its seeds' rows, its programs and its state.
struct SeedGroup {
    /// The group's seeds: rows `rows` of every state leaf, batch input and observation list.
    rows: Range<usize>,
    updates: UpdateVariants,
    /// Acting with exploration, for the group's seeds.
    act: Executable,
    batch_avals: Batch<Aval>,
    state_avals: AgentState<Aval>,
    state: Option<AgentState<DeviceBuffer>>,
}

/// G >= 2 seed groups of one run (module doc). Without them the trainer runs one batched
/// program set.
pub(super) struct SeedGroups {
    groups: Vec<SeedGroup>,
    seeds: usize,
}

/// Rows `lo..hi` of `aval`'s leading (seed) axis; a rank-0 leaf is shared by all rows.
fn rows_aval(aval: &Aval, rows: &Range<usize>) -> Aval {
    let mut shape = aval.shape.clone();
    if let Some(d) = shape.first_mut() {
        *d = rows.len();
    }
    Aval::new(aval.dtype, &shape)
}

/// The contiguous bounds of `groups` groups of `seeds` seeds, the larger groups last.
fn group_rows(seeds: usize, groups: usize) -> Vec<Range<usize>> {
    (0..groups).map(|k| k * seeds / groups..(k + 1) * seeds / groups).collect()
}

impl SeedGroups {
    /// Compile the update variants and the act program of each of `count` groups of the run's
    /// seeds (at the calling thread's matmul precision). `state_avals` are the batched state's.
    pub fn compile(
        client: &Client,
        cfg: &TrainConfig,
        dims: Dims,
        count: usize,
        state_avals: &AgentState<Aval>,
    ) -> Result<SeedGroups> {
        ensure!(
            (2..=dims.seeds).contains(&count),
            "seed_groups = {count}: a run of {} seed(s) has 2 to {} groups",
            dims.seeds,
            dims.seeds
        );
        if let Some((name, a)) = state_avals.iter().find(|(_, a)| a.shape.first().is_some_and(|&d| d != dims.seeds)) {
            anyhow::bail!("seed groups: state leaf {name} ({a}) has no leading seed axis of {}", dims.seeds);
        }
        let mut groups = vec![];
        for rows in group_rows(dims.seeds, count) {
            let group_dims = Dims { seeds: rows.len(), ..dims };
            let agent = make_agent(cfg, group_dims);
            let group_avals = state_avals.map_ref(&mut |a| rows_aval(a, &rows));
            let batch_avals = Batch::avals(group_dims);
            let what = || format!("compiling the programs of seed group {rows:?}");
            let updates = compile_update_variants(client, agent.as_ref(), &group_avals, &batch_avals, SINGLE_THREADED)
                .with_context(what)?;
            let actor_avals = group_avals.actor.params.clone();
            let act =
                compile_act(client, agent.as_ref(), &actor_avals, rows.len(), dims.obs, false).with_context(what)?;
            groups.push(SeedGroup { rows, updates, act, batch_avals, state_avals: group_avals, state: None });
        }
        Ok(SeedGroups { groups, seeds: dims.seeds })
    }

    /// The number of groups.
    pub fn count(&self) -> usize {
        self.groups.len()
    }

    /// The first group's update variants: every group's have the same variants and metric rows.
    pub fn variants(&self) -> &UpdateVariants {
        &self.groups[0].updates
    }

    /// Gives every group its rows of `state`, the state of all seeds (copied through the host).
    pub fn load(&mut self, client: &Client, state: &AgentState<DeviceBuffer>) -> Result<()> {
        let leaves: Vec<Vec<u8>> = pytree::leaves(state).iter().map(|b| b.to_host_bytes()).collect::<Result<_>>()?;
        for g in &mut self.groups {
            let mut parts = vec![];
            for (bytes, aval) in leaves.iter().zip(pytree::leaves(&g.state_avals)) {
                let part = if aval.shape.is_empty() {
                    &bytes[..]
                } else {
                    let row = bytes.len() / self.seeds;
                    &bytes[g.rows.start * row..g.rows.end * row]
                };
                parts.push(client.buffer_from_bytes(aval, part)?);
            }
            g.state = Some(pytree::rebuild(&g.state_avals, parts)?);
        }
        Ok(())
    }

    /// The state of all seeds, of `state_avals` (the batched state's), assembled from the
    /// groups' states through the host.
    pub fn assemble(&self, client: &Client, state_avals: &AgentState<Aval>) -> Result<AgentState<DeviceBuffer>> {
        let per_group: Vec<Vec<&DeviceBuffer>> = self.groups.iter().map(|g| pytree::leaves(g.state())).collect();
        let mut leaves = vec![];
        for (i, aval) in pytree::leaves(state_avals).into_iter().enumerate() {
            let parts: Vec<&DeviceBuffer> = per_group.iter().map(|g| g[i]).collect();
            let bytes = if aval.shape.is_empty() {
                parts[0].to_host_bytes()?
            } else {
                let mut all = Vec::with_capacity(aval.size_bytes());
                for p in parts {
                    all.extend(p.to_host_bytes()?);
                }
                all
            };
            leaves.push(client.buffer_from_bytes(aval, &bytes)?);
        }
        pytree::rebuild(state_avals, leaves)
    }

    /// One update of every group, each on a thread of its own, from the host batch of all
    /// seeds `batch` (`[S, B, ...]` per field): the packed metrics of all seeds, `[n + 1, S]` as
    /// the batched program's (see [`UpdateProgram`](super::UpdateProgram)). `critic_only` picks
    /// the critic-only variant (delayed actor updates).
    pub fn update(&mut self, client: &Client, batch: &Batch<Vec<f32>>, critic_only: bool) -> Result<Vec<f32>> {
        let s = self.seeds;
        let per_group: Vec<Result<Vec<f32>>> = std::thread::scope(|scope| {
            let handles: Vec<_> =
                self.groups.iter_mut().map(|g| scope.spawn(move || g.update(client, batch, s, critic_only))).collect();
            handles.into_iter().map(|h| h.join().expect("a seed group's update thread panicked")).collect()
        });
        let per_group: Vec<Vec<f32>> = per_group.into_iter().collect::<Result<_>>()?;
        // Row r of the batched layout is row r of every group, side by side.
        let rows = per_group[0].len() / self.groups[0].rows.len();
        let mut packed = Vec::with_capacity(rows * s);
        for r in 0..rows {
            for (g, host) in self.groups.iter().zip(&per_group) {
                let n = g.rows.len();
                packed.extend_from_slice(&host[r * n..(r + 1) * n]);
            }
        }
        Ok(packed)
    }

    /// Exploration actions `[S][act]` of all seeds: each group's act program on its rows of
    /// `obs` and `key` (`[S, 2]` flattened).
    pub fn act(&self, client: &Client, obs: &[Vec<f64>], key: &[u32]) -> Result<Vec<Vec<f32>>> {
        let mut actions = Vec::with_capacity(obs.len());
        for g in &self.groups {
            let r = &g.rows;
            actions.extend(act(
                client,
                &g.act,
                &g.state().actor.params,
                &obs[r.clone()],
                &key[2 * r.start..2 * r.end],
            )?);
        }
        Ok(actions)
    }
}

impl SeedGroup {
    fn state(&self) -> &AgentState<DeviceBuffer> {
        self.state.as_ref().expect("a seed group's state is loaded before its first use")
    }

    /// This group's update on its rows of `batch` (of all `seeds`); its packed metrics.
    fn update(
        &mut self,
        client: &Client,
        batch: &Batch<Vec<f32>>,
        seeds: usize,
        critic_only: bool,
    ) -> Result<Vec<f32>> {
        let rows = &self.rows;
        let uploads = batch.zip(&self.batch_avals).map(|(host, aval)| {
            let per_seed = host.len() / seeds;
            client.buffer(&host[rows.start * per_seed..rows.end * per_seed], &aval.shape)
        });
        let bufs: Vec<DeviceBuffer> = uploads.into_vec().into_iter().collect::<Result<_>>()?;
        let refs: Vec<&DeviceBuffer> = bufs.iter().collect();
        let prog = self.updates.pick(critic_only);
        let state = self.state.take().expect("a seed group's state is loaded before its first update");
        let (state, mut outs) = prog.program.run(state, &refs)?;
        self.state = Some(state);
        outs.pop().expect("the update returns its metrics").to_host::<f32>()
    }
}
