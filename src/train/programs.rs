//! The compiled programs of one agent: init (run once for the initial state), the update
//! variants with their packed metrics, and the act programs, all compiled at start-up, plus the
//! calls that run them from the host: a [`Learner`] is one set of update programs with the
//! state they run on (all seeds of a batched run, or one seed group's).

use super::packed::PackedMetrics;
use crate::agents::{Actor, Agent, AgentState, Batch, Dims, Noise};
use anyhow::{Context, Result};
use graphs::jit::{run_init, StepProgram};
use graphs::pjrt::{Client, DeviceBuffer, Executable};
use graphs::pytree::{self, Pytree};
use graphs::random::{key_words, threefry2x32_host};
use graphs::{Aval, DType, Graph, Tensor};
use std::sync::Arc;

/// Key words `[S, 2]` for a device program, one row per seed, from (seed, purpose, counter).
pub(super) fn keys(seeds: &[u64], purpose: u32, counter: u64) -> Vec<u32> {
    seeds
        .iter()
        .flat_map(|&s| threefry2x32_host(key_words(s), [counter as u32, (counter >> 32) as u32 ^ purpose]))
        .collect()
}

/// One compiled variant of the update and which [`UpdateMetrics`] fields its packed metrics
/// output `[n + 1, S]` holds, in field order; the last row is 1 where every parameter of the
/// updated networks is finite, else 0.
pub struct UpdateProgram {
    /// `(state, batch) -> (state', metrics [n + 1, S])`.
    pub program: StepProgram<AgentState<Aval>, Batch<Aval>>,
    /// `present[j]`: field j of [`UpdateMetrics::into_vec`] is a row of the output (shared with
    /// each update's [`PackedMetrics`](super::packed::PackedMetrics), without a copy).
    pub present: Arc<[bool]>,
}

/// The update variants of one program set: the full update, and the critic-only one where the
/// actor updates every `policy_delay` > 1 steps (TD3, MPG-SD).
pub struct UpdateVariants {
    /// The full update (critic, protester, actor, temperature, targets).
    pub update: UpdateProgram,
    /// The critic-only variant for delayed actor updates, with the agent's `policy_delay`.
    pub update_critic: Option<(UpdateProgram, usize)>,
}

impl UpdateVariants {
    /// The variant that runs update `n` (1-based), and whether it is the critic-only one: all
    /// but every `policy_delay`-th update, where there is a critic-only variant.
    pub fn pick(&self, n: u64) -> (bool, &UpdateProgram) {
        match &self.update_critic {
            Some((p, delay)) if !n.is_multiple_of(*delay as u64) => (true, p),
            _ => (false, &self.update),
        }
    }
}

/// `[S]` f32: 1 where every value of `t` (leading seed axis) is finite, else 0. The comparison
/// is false for NaN as well as for inf.
fn all_finite(t: &Tensor) -> Tensor {
    let ok = t.abs().le(&t.lit(f32::MAX as f64)).convert(DType::F32);
    let axes: Vec<usize> = (1..t.rank()).collect();
    if axes.is_empty() {
        ok
    } else {
        ok.min_over(&axes)
    }
}

/// The compiled programs of one agent that read the state of all seeds (the updates and
/// exploration are the [`Updater`](super::Updater)'s).
pub struct Programs {
    /// Acting deterministically (evaluation): tanh(mu) or the deterministic actor.
    pub act_det: Executable,
    /// The state's avals (names: the checkpoint's `state.*` tensors).
    pub state_avals: AgentState<Aval>,
    /// The batch's avals, host arrays uploaded in this shape.
    pub batch_avals: Batch<Aval>,
    /// Seconds spent tracing and compiling.
    pub compile_s: f64,
}

/// One update of `agent` traced on the state's and the batch's tensors: the
/// next state, the packed metrics `[n + 1, S]` (the fields present, then the finiteness row),
/// and which [`UpdateMetrics`] fields are rows of it.
pub(crate) fn traced_update(
    g: &Graph,
    agent: &dyn Agent,
    state: AgentState<Tensor>,
    batch: Batch<Tensor>,
    policy_step: bool,
) -> (AgentState<Tensor>, Tensor, Vec<bool>) {
    let (next, metrics) = agent.update(&state, &batch, policy_step, Noise::FromKey);
    let fields = metrics.into_vec();
    let present = fields.iter().map(Option::is_some).collect();
    let mut rows: Vec<Tensor> = fields.into_iter().flatten().map(|m| m.expand_dims(0)).collect();
    // Finite losses can still take a step to inf parameters, whose NaN shows only in the
    // next update's losses, after the actor has acted on them. The online networks suffice:
    // targets and Adam moments follow from them.
    let mut params = pytree::leaves(&next.actor.params);
    params.extend(next.critics.iter().flat_map(|c| pytree::leaves(&c.params)));
    params.extend(next.protester.iter().flat_map(|p| pytree::leaves(&p.params)));
    params.extend(next.log_alpha.iter().map(|a| &a.params.value));
    let params_finite =
        params.into_iter().map(all_finite).reduce(|a, b| a.minimum(&b)).expect("every agent has an actor");
    rows.push(params_finite.expand_dims(0));
    let refs: Vec<&Tensor> = rows.iter().collect();
    (next, g.concatenate(&refs, 0), present)
}

/// Compile the update variant `policy_step` of `agent` with per-executable XLA `options`.
fn compile_update(
    client: &Client,
    agent: &dyn Agent,
    (state_avals, batch_avals): (&AgentState<Aval>, &Batch<Aval>),
    policy_step: bool,
    options: &[(&str, bool)],
) -> Result<UpdateProgram> {
    let mut present = vec![];
    let program = StepProgram::build_with(client, state_avals, batch_avals, options, |g, st, bt| {
        let (next, metrics, fields) = traced_update(g, agent, st, bt, policy_step);
        present = fields;
        (next, vec![metrics])
    })
    .with_context(|| format!("compiling the update program (policy_step = {policy_step})"))?;
    Ok(UpdateProgram { program, present: present.into() })
}

/// Compile an act program of `agent` for `seeds` observations of width `obs`, reading the actor
/// parameters of these avals: `(actor, obs [S, obs], key [S, 2]) -> action [S, act]`.
pub fn compile_act(
    client: &Client,
    agent: &dyn Agent,
    actor_avals: &Actor<Aval>,
    seeds: usize,
    obs: usize,
    deterministic: bool,
) -> Result<Executable> {
    let g = Graph::new();
    let actor = actor_avals.map_ref(&mut |a| g.input_aval(a));
    let obs = g.input(DType::F32, &[seeds, obs]);
    let key = g.input(DType::U32, &[seeds, 2]);
    let a = agent.act(&actor, &obs, &key, deterministic);
    graphs::jit::compile(client, &g, &[a], &[]).context("compiling the act program")
}

/// Trace and compile the init and deterministic act programs; returns them (`compile_s` is the
/// caller's to set) and the initial state of all seeds.
pub(crate) fn init_programs(
    client: &Client,
    agent: &dyn Agent,
    dims: Dims,
    seeds: &[u64],
) -> Result<(Programs, AgentState<DeviceBuffer>)> {
    let init_key = client.buffer(&keys(seeds, 0x696e_6974, 0), &[dims.seeds, 2])?;
    let state = run_init(client, &[&init_key], |_, k| agent.init(&k[0])).context("compiling the init program")?;
    let state_avals = state.map_ref(&mut |b| b.aval().clone());
    let batch_avals = Batch::avals(dims);
    let act_det = compile_act(client, agent, &state_avals.actor.params, dims.seeds, dims.obs, true)?;
    Ok((Programs { act_det, state_avals, batch_avals, compile_s: 0.0 }, state))
}

/// One set of update programs and the state they run on: all seeds of a batched run, or one
/// seed group's (`groups.rs`). Its update is the one upload -> run -> read-metrics path.
pub(crate) struct Learner {
    variants: UpdateVariants,
    batch_avals: Batch<Aval>,
    /// `None` only after an update that failed: its buffers were donated to it.
    state: Option<AgentState<DeviceBuffer>>,
}

impl Learner {
    /// The update `variants` for batches of `dims`, on `state` (of the avals they were compiled
    /// for).
    pub fn new(variants: UpdateVariants, dims: Dims, state: AgentState<DeviceBuffer>) -> Learner {
        Learner { variants, batch_avals: Batch::avals(dims), state: Some(state) }
    }

    /// Compiles the update variants of `agent` (with the per-executable XLA `options`) for
    /// `state`, a state of `dims.seeds` seeds, which it then holds.
    pub fn compile(
        client: &Client,
        agent: &dyn Agent,
        dims: Dims,
        state: AgentState<DeviceBuffer>,
        options: &[(&str, bool)],
    ) -> Result<Learner> {
        let state_avals = state.map_ref(&mut |b| b.aval().clone());
        let avals = (&state_avals, &Batch::avals(dims));
        let update = compile_update(client, agent, avals, true, options)?;
        let delay = agent.policy_delay();
        let update_critic = (delay > 1)
            .then(|| compile_update(client, agent, avals, false, options).map(|p| (p, delay)))
            .transpose()?;
        Ok(Learner::new(UpdateVariants { update, update_critic }, dims, state))
    }

    /// The state its programs run on.
    pub fn state(&self) -> Result<&AgentState<DeviceBuffer>> {
        self.state.as_ref().context("the agent's state was lost in an update that failed")
    }

    /// Replaces the state (of the same avals: a restored checkpoint's).
    pub fn set_state(&mut self, state: AgentState<DeviceBuffer>) {
        self.state = Some(state);
    }

    /// Update `n` (1-based; it picks the variant) on the host batch `batch` of this learner's
    /// seeds, uploaded; its packed metrics, copied to the host.
    pub fn update(&mut self, client: &Client, batch: Batch<&[f32]>, n: u64) -> Result<PackedMetrics> {
        let uploads = pytree::leaves(&batch).into_iter().zip(pytree::leaves(&self.batch_avals));
        let uploaded = uploads.map(|(host, aval)| client.buffer(host, &aval.shape)).collect::<Result<Vec<_>>>()?;
        let batch = pytree::rebuild(&self.batch_avals, uploaded)?;
        let (critic_only, prog) = self.variants.pick(n);
        let state = self.state.take().context("the agent's state was lost in an update that failed")?;
        let (state, outs) = prog.program.run(state, &batch)?;
        self.state = Some(state);
        let [metrics] = &outs[..] else { anyhow::bail!("an update returns its metrics only, not {}", outs.len()) };
        let seeds = self.batch_avals.obs.shape[0];
        Ok(PackedMetrics::new(n, critic_only, prog.present.clone(), metrics.to_host::<f32>()?, seeds))
    }
}

/// Run an act program on borrowed actor buffers: actions `[S][act]` in [-1, 1].
pub fn act(
    client: &Client,
    exe: &Executable,
    actor: &Actor<DeviceBuffer>,
    obs: &[Vec<f64>],
    key: &[u32],
) -> Result<Vec<Vec<f32>>> {
    let out = run_on_actor(client, exe, actor, obs, key)?.remove(0).to_host::<f32>()?;
    Ok(out.chunks(out.len() / obs.len()).map(|c| c.to_vec()).collect())
}

/// Runs a program of (actor params..., obs `[S, obs]`, key `[S, 2]`) on borrowed actor buffers;
/// its outputs.
pub(crate) fn run_on_actor(
    client: &Client,
    exe: &Executable,
    actor: &Actor<DeviceBuffer>,
    obs: &[Vec<f64>],
    key: &[u32],
) -> Result<Vec<DeviceBuffer>> {
    let s = obs.len();
    let flat: Vec<f32> = obs.iter().flat_map(|o| o.iter().map(|&x| x as f32)).collect();
    let obs_buf = client.buffer(&flat, &[s, obs[0].len()])?;
    let key_buf = client.buffer(key, &[s, 2])?;
    let mut args: Vec<&DeviceBuffer> = pytree::leaves(actor);
    args.extend([&obs_buf, &key_buf]);
    exe.execute_borrowed(&args)
}
