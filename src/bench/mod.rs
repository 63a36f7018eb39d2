//! `moderate bench ...`: benchmarks that print one JSON line of figures. Timings are ratios
//! against a baseline measured in the same process, because this machine is shared and noisy.
//! They run the real agents' compiled programs; `cost.rs` counts their FLOPs and builds the
//! matmuls-alone roofline, `donation.rs` measures the per-call overhead of donated buffers.

pub mod backends;
pub mod cost;
pub mod donation;
pub mod gemm;

use crate::agents::{make_agent, Agent, AgentState, Batch, Dims};
use crate::config::{default_config, Algo, TrainConfig};
use crate::train::{
    build_programs, group_rows, init_programs, traced_update, Learner, Programs, UpdateProgram, UpdateVariants, Updater,
};
use anyhow::Result;
use graphs::jit::StepProgram;
use graphs::pjrt::{Client, DeviceBuffer};
use graphs::pytree::{self, Pytree};
use graphs::{Aval, DType, Tensor};
use std::time::Instant;

/// Mean seconds per call of `f` over `iters` calls after `warmup` calls.
pub fn time_per_call(warmup: usize, iters: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    for _ in 0..warmup {
        f()?;
    }
    let t = Instant::now();
    for _ in 0..iters {
        f()?;
    }
    Ok(t.elapsed().as_secs_f64() / iters as f64)
}

/// The real SAC agent, its compiled programs, its updater (from the initial state) and a filled
/// host batch, updated as the trainer updates: upload, the compiled update, its metrics back.
struct SacBench {
    client: Client,
    agent: Box<dyn Agent>,
    programs: Programs,
    updater: Updater,
    batch: Batch<Vec<f32>>,
    /// Updates run so far.
    updates: u64,
}

/// The real SAC agent's config (paper defaults: two critics and a tanh-Gaussian actor, hidden
/// [256, 256], batch 256) at HalfCheetah-v4's sizes (obs 17, act 6) for `s` seeds.
fn sac_config(s: usize) -> (TrainConfig, Dims) {
    let cfg = TrainConfig { seeds: (0..s as u64).collect(), ..default_config(Algo::Sac, "HalfCheetah-v4") };
    let dims = Dims { seeds: s, obs: 17, act: 6, batch: cfg.batch_size };
    (cfg, dims)
}

/// [`SacBench`] for `s` seeds in `groups` seed groups (1: one batched program, its update
/// compiled with the given XLA options).
fn sac_programs(client: &Client, s: usize, groups: usize, options: &[(&str, bool)]) -> Result<SacBench> {
    let (cfg, dims) = sac_config(s);
    let (programs, updater) = build_programs(client, &cfg, dims, groups, options)?;
    let batch = programs.batch_avals.map(|a| pattern(a.numel(), 0.1));
    Ok(SacBench { client: client.clone(), agent: make_agent(&cfg, dims), programs, updater, batch, updates: 0 })
}

impl SacBench {
    /// One update of every seed.
    fn update(&mut self) -> Result<()> {
        self.updates += 1;
        self.updater.update(&self.client, &self.batch, self.updates).map(drop)
    }
}

/// The f32 leaves of `state` on the host, by name.
pub(super) fn snapshot(state: &AgentState<DeviceBuffer>) -> Result<backends::Snapshot> {
    state
        .iter()
        .filter(|(_, b)| b.aval().dtype == DType::F32)
        .map(|(n, b)| Ok((n.to_string(), b.to_host::<f32>()?)))
        .collect()
}

/// The full update of `agent` as `groups` seed groups inside one single-threaded program
/// (`xla_cpu_multi_thread_eigen = false`): each group's update traced on its seeds' rows of the
/// state and batch (the seed groups' rows, [`group_rows`]), the results concatenated, the
/// metrics in the batched program's layout. An experiment of `bench seed-groups`, to see
/// whether XLA:CPU overlaps independent halves of one program as two threads would. Each seed's
/// math is unchanged (its noise comes from its own key); rank-0 leaves (Adam's step counts) are
/// the same for every seed and are taken from the first group.
fn grouped_update(client: &Client, agent: &dyn Agent, programs: &Programs, groups: usize) -> Result<UpdateProgram> {
    let seeds = programs.batch_avals.obs.shape[0];
    crate::train::check_seed_axis(&programs.state_avals, seeds)?;
    let bounds = group_rows(seeds, groups);
    let mut present = vec![];
    let program = StepProgram::build_with(
        client,
        &programs.state_avals,
        &programs.batch_avals,
        crate::train::SINGLE_THREADED,
        |g, st, bt| {
            let rows_of = |t: &Tensor, b: &std::ops::Range<usize>| {
                if t.rank() == 0 {
                    t.clone()
                } else {
                    t.slice_axis(0, b.start, b.end)
                }
            };
            let parts: Vec<(AgentState<Tensor>, Tensor)> = bounds
                .iter()
                .map(|b| {
                    let (next, metrics, fields) = traced_update(
                        g,
                        agent,
                        st.map_ref(&mut |t| rows_of(t, b)),
                        bt.map_ref(&mut |t| rows_of(t, b)),
                        true,
                    );
                    present = fields;
                    (next, metrics)
                })
                .collect();
            let per_group: Vec<Vec<&Tensor>> = parts.iter().map(|(next, _)| pytree::leaves(next)).collect();
            let mut i = 0;
            let next = parts[0].0.map_ref(&mut |first| {
                let leaves: Vec<&Tensor> = per_group.iter().map(|g| g[i]).collect();
                i += 1;
                if first.rank() == 0 {
                    first.clone()
                } else {
                    g.concatenate(&leaves, 0)
                }
            });
            let metrics: Vec<&Tensor> = parts.iter().map(|(_, m)| m).collect();
            (next, vec![g.concatenate(&metrics, 1)])
        },
    )?;
    Ok(UpdateProgram { program, present: present.into() })
}

/// Seeds as one batched program on all cores against seed groups: the trainer's G
/// single-threaded programs on threads of their own, and the same G groups inside one program
/// ([`grouped_update`]), each updated as the trainer updates. Returns (ms per update of `s`
/// seeds batched, ms as `groups` threads, ms as `groups` groups in one program, and the largest
/// relative difference of that program's f32 state after 3 updates from the batched one's).
pub fn bench_seed_groups(client: &Client, s: usize, groups: usize, iters: usize) -> Result<(f64, f64, f64, f64)> {
    let mut batched = sac_programs(client, s, 1, &[])?;
    let variants = UpdateVariants {
        update: grouped_update(client, batched.agent.as_ref(), &batched.programs, groups)?,
        update_critic: None,
    };
    // A second initial state (the same seeds give the same one) for the grouped program.
    let (cfg, dims) = sac_config(s);
    let (_, state) = init_programs(client, batched.agent.as_ref(), dims, &cfg.seeds)?;
    let mut in_one = Learner::new(variants, dims, state);
    let (batch, mut one_updates) = (batched.batch.clone(), 0);
    let mut one = |in_one: &mut Learner| -> Result<()> {
        one_updates += 1;
        in_one.update(client, batch.map(|host| &host[..]), one_updates).map(drop)
    };
    for _ in 0..3 {
        batched.update()?;
        one(&mut in_one)?;
    }
    let difference = backends::difference(&snapshot(in_one.state()?)?, &snapshot(&*batched.updater.state(client)?)?).0;
    let mut threads = sac_programs(client, s, groups, &[])?;
    let (mut t_batched, mut t_threads, mut t_one) = (f64::MAX, f64::MAX, f64::MAX);
    // Interleaved rounds, best of each, so that machine noise hits all three alike.
    for _ in 0..3 {
        t_batched = t_batched.min(time_per_call(3, iters, || batched.update())?);
        t_threads = t_threads.min(time_per_call(3, iters, || threads.update())?);
        t_one = t_one.min(time_per_call(3, iters, || one(&mut in_one))?);
    }
    Ok((t_batched * 1e3, t_threads * 1e3, t_one * 1e3, difference))
}

/// Figures of `moderate bench graphs`: donation overhead, and the real SAC update against its
/// matmuls alone, all in this process.
pub fn bench_graphs(client: &Client, iters: usize) -> Result<serde_json::Value> {
    let overhead_us = donation::bench_donated_chain(client, 150, 2000)?;
    // The same chain with fewer buffers: the slope is the plugin's cost per donated buffer,
    // which only fewer state buffers would cut.
    let mut smaller = serde_json::Map::new();
    for n in [1, 50] {
        smaller.insert(n.to_string(), round(donation::bench_donated_chain(client, n, 2000)?, 1).into());
    }
    let t0 = Instant::now();
    let mut sac = sac_programs(client, 1, 1, &[])?;
    let compile_s = t0.elapsed().as_secs_f64();
    let roofline = cost::Roofline::of(client, sac.agent.as_ref(), &sac.programs)?;
    // Interleave the two measurements so that machine noise hits both alike.
    let (mut tu, mut tm) = (f64::MAX, f64::MAX);
    for _ in 0..3 {
        tu = tu.min(time_per_call(5, iters, || sac.update())?);
        tm = tm.min(roofline.time(iters)?);
    }
    let flops = roofline.flops;
    Ok(serde_json::json!({
        "bench": "graphs",
        "plugin": client.plugin_path().file_name().map(|n| n.to_string_lossy().to_string()),
        "pjrt_api": format!("{}.{}", client.api_version().0, client.api_version().1),
        "donated_chain_150xf32[4]_us_per_call": round(overhead_us, 1),
        "donated_chain_us_per_call_with_fewer_buffers": smaller,
        "sac_update_ms": round(tu * 1e3, 3),
        "sac_update_matmuls_alone_ms": round(tm * 1e3, 3),
        "update_over_matmuls": round(tu / tm, 3),
        "matmuls": roofline.matmuls,
        "update_gflop": round(flops / 1e9, 4),
        "update_gflops_per_s": round(flops / tu / 1e9, 1),
        "matmuls_gflops_per_s": round(roofline.matmul_flops / tm / 1e9, 1),
        "programs_compile_s": round(compile_s, 3),
    }))
}

fn round(x: f64, digits: i32) -> f64 {
    let p = 10f64.powi(digits);
    (x * p).round() / p
}

/// `n` values of a small constant pattern.
fn pattern(n: usize, scale: f32) -> Vec<f32> {
    (0..n).map(|i| scale * ((i % 7) as f32 - 3.0)).collect()
}

/// A device buffer of the given aval filled with a small constant pattern.
fn filled(client: &Client, a: &Aval, scale: f32) -> Result<DeviceBuffer> {
    let n = a.numel();
    match a.dtype {
        DType::F32 => client.buffer(&pattern(n, scale), &a.shape),
        DType::U32 => client.buffer(&(0..n).map(|i| i as u32).collect::<Vec<_>>(), &a.shape),
        // bf16 is the top half of an f32's bits (the pattern's values are exact in bf16).
        DType::BF16 => {
            let bytes: Vec<u8> =
                pattern(n, scale).iter().flat_map(|x| ((x.to_bits() >> 16) as u16).to_le_bytes()).collect();
            client.buffer_from_bytes(a, &bytes)
        }
        _ => anyhow::bail!("bench: no filler for {a}"),
    }
}

/// Flags of `moderate bench train`.
#[derive(clap::Args, Debug, Clone)]
pub struct TrainBenchArgs {
    /// Algorithm.
    #[arg(long, default_value = "sac")]
    pub algo: crate::config::Algo,
    /// Environment id.
    #[arg(long, default_value = "Hopper-v4")]
    pub env: String,
    /// Seeds trained side by side (`--seeds 0,1,2,3,4`).
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub seeds: Vec<u64>,
    /// Timed update steps (each with one env step per seed).
    #[arg(long, default_value_t = 300)]
    pub updates: usize,
    /// Operand precision of the matmuls (the config field `matmul_precision`).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "f32")]
    pub matmul_precision: Vec<crate::config::MatmulPrecision>,
    /// Seed groups (the config field `seed_groups`): 1 = one batched program, 0 = one per
    /// core, at most one per seed.
    #[arg(long, value_delimiter = ',', default_value = "1")]
    pub seed_groups: Vec<usize>,
    /// The library of the matmuls (the config field `dot_backend`).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "xla")]
    pub dot_backend: Vec<crate::config::DotBackend>,
    /// How XLA's dots are written (`graphs::prims::DotForms`): plain (the trainer's: no
    /// transposed-lhs dot, so the bits do not depend on the threads), as traced, outer products
    /// as multiplies, transposed operands made canonical, or both.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "plain")]
    pub dot_forms: Vec<FormsArg>,
    /// Alternating rounds of a comparison (several variants).
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u64).range(1..))]
    pub rounds: u64,
    /// Also time the reference GEMM ([`gemm`]): each of the update's dots alone on XLA's dot and
    /// oneDNN, the best per dot, and the loop's fraction of that roofline.
    #[arg(long)]
    pub reference: bool,
    /// With `--reference`: a Python with numpy, whose OpenBLAS joins the reference on one thread.
    #[arg(long, requires = "reference")]
    pub openblas_python: Option<std::path::PathBuf>,
}

/// `--dot-forms` values.
#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum FormsArg {
    Plain,
    Traced,
    Outer,
    Canonical,
    Both,
}

impl FormsArg {
    fn forms(self) -> graphs::prims::DotForms {
        let (outer_as_multiply, canonical) = match self {
            FormsArg::Traced => return graphs::prims::DotForms::AS_TRACED,
            FormsArg::Plain => (false, false),
            FormsArg::Outer => (true, false),
            FormsArg::Canonical => (false, true),
            FormsArg::Both => (true, true),
        };
        graphs::prims::DotForms { outer_as_multiply, canonical, ..Default::default() }
    }
}

/// One configuration `moderate bench train` times.
#[derive(Clone, Copy, Debug)]
pub struct Variant {
    pub precision: crate::config::MatmulPrecision,
    pub seed_groups: usize,
    pub dot_backend: crate::config::DotBackend,
    pub forms: FormsArg,
}

impl TrainBenchArgs {
    /// Every (dot backend, matmul precision, seed groups) combination the flags name, in that
    /// nesting: several (`--dot-backend xla,onednn`, `--matmul-precision f32,bf16`,
    /// `--seed-groups 1,2`) make a side-by-side comparison ([`bench_train_compare`]), whose
    /// first is the baseline.
    pub fn variants(&self) -> Vec<Variant> {
        let mut all = vec![];
        for &dot_backend in &self.dot_backend {
            for &precision in &self.matmul_precision {
                for &seed_groups in &self.seed_groups {
                    for &forms in &self.dot_forms {
                        all.push(Variant { precision, seed_groups, dot_backend, forms });
                    }
                }
            }
        }
        all
    }
}

/// A trainer of `moderate bench train`'s config with `seed_groups`, in a scratch directory (its
/// `dir()`), run past its first update (compiles) and a warm-up; with its config, compile seconds
/// and seconds to the first update.
fn bench_trainer(args: &TrainBenchArgs, variant: Variant) -> Result<(crate::train::Trainer, TrainConfig, f64, f64)> {
    let mut cfg = default_config(args.algo, &args.env);
    cfg.seeds = args.seeds.clone();
    cfg.matmul_precision = variant.precision;
    cfg.seed_groups = variant.seed_groups;
    cfg.dot_backend = variant.dot_backend;
    cfg.learning_starts = cfg.batch_size as u64;
    cfg.buffer_size = 50_000;
    cfg.eval_every = 0;
    cfg.eval_episodes = 1;
    cfg.checkpoint_every = 0;
    cfg.log_every = 1_000_000_000;
    let warmup = 20u64;
    cfg.steps = cfg.learning_starts + warmup + args.updates as u64;
    let dir = tempfile_dir()?;
    let t0 = Instant::now();
    let mut trainer =
        graphs::prims::with_dot_forms(variant.forms.forms(), || crate::train::Trainer::new(cfg.clone(), &dir))?;
    trainer.progress_bar = false;
    let compile_s = trainer.programs().compile_s;
    trainer.run_until(cfg.learning_starts + 1)?;
    let first_update_s = t0.elapsed().as_secs_f64();
    trainer.run_until(cfg.learning_starts + warmup)?;
    Ok((trainer, cfg, compile_s, first_update_s))
}

/// Seconds for `n` loop steps of `trainer` without the loop's schedule: `run_until` would add
/// evaluations, and a checkpoint where it stops.
fn loop_steps_s(trainer: &mut crate::train::Trainer, n: u64) -> Result<f64> {
    let t = Instant::now();
    for _ in 0..n {
        trainer.train_step()?;
    }
    Ok(t.elapsed().as_secs_f64())
}

/// `moderate bench train` with several variants ([`TrainBenchArgs::variants`]): one trainer
/// per variant, the first the baseline, their loop steps
/// ([`Trainer::train_step`](crate::train::Trainer::train_step): env steps, sampling, uploads,
/// updates) timed in 5 alternating rounds of `updates / 5` steps each, so that the machine's
/// noise hits all alike.
pub fn bench_train_compare(args: &TrainBenchArgs) -> Result<serde_json::Value> {
    let rounds = args.rounds as usize;
    let chunk = (args.updates / rounds).max(1) as u64;
    let mut runs = vec![];
    for variant in args.variants() {
        let (trainer, _, compile_s, _) =
            bench_trainer(&TrainBenchArgs { updates: chunk as usize * rounds, ..args.clone() }, variant)?;
        runs.push((trainer, compile_s, vec![], variant.forms));
    }
    for _ in 0..rounds {
        for (trainer, _, rates, _) in runs.iter_mut() {
            rates.push(chunk as f64 / loop_steps_s(trainer, chunk)?);
        }
    }
    let s = args.seeds.len() as f64;
    let median = |v: &[f64]| {
        let mut v = v.to_vec();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let first = median(&runs[0].2);
    let rows: Vec<serde_json::Value> = runs
        .iter()
        .map(|(trainer, compile_s, rates, forms)| {
            let _ = std::fs::remove_dir_all(trainer.dir());
            serde_json::json!({
                "dot_forms": format!("{forms:?}").to_lowercase(),
                "matmul_precision": trainer.config().matmul_precision.name(),
                "seed_groups": trainer.seed_groups(),
                "matmuls": trainer.matmuls().record(),
                "updates_per_s_median": round(median(rates), 1),
                "updates_per_s_rounds": rates.iter().map(|r| round(*r, 1)).collect::<Vec<_>>(),
                "seed_steps_per_s_median": round(median(rates) * s, 1),
                "median_over_first": round(median(rates) / first, 3),
                "compile_s": round(*compile_s, 3),
            })
        })
        .collect();
    Ok(serde_json::json!({
        "bench": "train_compare",
        "algo": args.algo.name(),
        "env": args.env,
        "seeds": args.seeds.len(),
        "updates_per_round": chunk,
        "rounds": rounds,
        "runs": rows,
    }))
}

/// Figures of `moderate bench train`: the whole training loop (env steps, replay sampling,
/// uploads, the compiled update) timed over `updates` steps after a warm-up, next to the
/// matmuls of one update run alone on resident inputs in the same process (the roofline).
pub fn bench_train(args: &TrainBenchArgs) -> Result<serde_json::Value> {
    let [variant] = args.variants()[..] else {
        anyhow::bail!(
            "bench train: one --seed-groups, --matmul-precision and --dot-backend value, or bench_train_compare for several"
        );
    };
    let (mut trainer, cfg, compile_s, first_update_s) = bench_trainer(args, variant)?;
    let updates_per_s = args.updates as f64 / loop_steps_s(&mut trainer, args.updates as u64)?;
    let s = cfg.seeds.len();
    // The loop's parts alone: the compiled update (sampling + upload included) and acting.
    let n_parts = (args.updates / 3).max(10);
    let update_ms = time_per_call(2, n_parts, || trainer.update())? * 1e3;
    let obs = vec![vec![0.1; trainer.programs().batch_avals.obs.shape[2]]; s];
    let key = vec![0u32; 2 * s];
    let act_ms = time_per_call(2, n_parts, || trainer.act(&obs, &key).map(|_| ()))? * 1e3;
    // The host work of the state schema on every update: the state's leaves out in field order
    // and back into the struct (here on avals, plus a copy of them: an upper bound of the loop's
    // cost).
    let avals = &trainer.programs().state_avals;
    let schema_us =
        time_per_call(10, 1000, || pytree::rebuild(avals, pytree::into_leaves(avals.clone())).map(drop))? * 1e6;
    let bias = bias_cost(&mut trainer, &cfg, 1e3 / updates_per_s)?;

    // FLOPs and the matmuls-alone roofline of the same agent's update.
    let env = envs::make(&cfg.env, &envs::parse_options(&cfg.env_options)?)?;
    let dims =
        Dims { seeds: s, obs: env.observation_space().size(), act: env.action_space().size(), batch: cfg.batch_size };
    let agent = make_agent(&cfg, dims);
    let client = trainer.client();
    // With the run's matmul settings, so a bf16 or oneDNN run is measured against its own
    // matmuls.
    let roofline = trainer.matmuls().apply(|| cost::Roofline::of(client, agent.as_ref(), trainer.programs()))?;
    let mut tm = f64::MAX;
    for _ in 0..3 {
        tm = tm.min(roofline.time(30)?);
    }
    let flops = roofline.flops;
    let matmul_gflops = roofline.matmul_flops / tm / 1e9;
    let achieved_gflops = flops * updates_per_s / 1e9;
    let reference =
        args.reference.then(|| gemm::reference(client, &roofline.dots, args.openblas_python.as_deref())).transpose()?;
    let _ = std::fs::remove_dir_all(trainer.dir());
    let mut json = serde_json::json!({
        "bench": "train",
        "algo": cfg.algo.name(),
        "matmul_precision": cfg.matmul_precision.name(),
        "seed_groups": trainer.seed_groups(),
        "matmuls": trainer.matmuls().record(),
        "env": cfg.env,
        "seeds": s,
        "updates": args.updates,
        "updates_per_s": round(updates_per_s, 1),
        "env_steps_per_s": round(updates_per_s, 1),
        "seed_steps_per_s": round(updates_per_s * s as f64, 1),
        "loop_step_ms": round(1e3 / updates_per_s, 3),
        "update_ms": round(update_ms, 3),
        "act_ms": round(act_ms, 3),
        "state_schema_round_trip_us": round(schema_us, 1),
        "compile_s": round(compile_s, 3),
        "seconds_to_first_update": round(first_update_s, 3),
        "peak_rss_mib": crate::train::peak_rss_mib().map(|m| round(m, 1)),
        "update_gflop": round(flops / 1e9, 4),
        "matmul_gflops_per_s": round(matmul_gflops, 1),
        "achieved_gflops_per_s": round(achieved_gflops, 1),
        "fraction_of_roofline": round(achieved_gflops / matmul_gflops, 3),
        "reference_gemm": reference.as_ref().map(|r| &r.json),
        "fraction_of_reference_roofline": reference.as_ref().map(|r| round(achieved_gflops / (r.flops / r.best_s / 1e9), 3)),
        "plugin": client.plugin_path().file_name().map(|n| n.to_string_lossy().to_string()),
    });
    for (key, value) in bias.as_object().expect("an object") {
        json[key] = value.clone();
    }
    Ok(json)
}

/// The cost of one bias evaluation (`train/bias.rs`) of the trainer's current agent, as the
/// `bias_eval_*` fields of `bench train`: the best of three timed evaluations, the env steps (per
/// seed, the longest) one ran, and that against the training time between two evaluations at the
/// default `bias_every` (bias_every loop steps of `loop_step_ms`).
fn bias_cost(trainer: &mut crate::train::Trainer, cfg: &TrainConfig, loop_step_ms: f64) -> Result<serde_json::Value> {
    // The first call compiles the bias programs (as start-up compiles): not timed.
    trainer.evaluate_bias()?;
    let (mut ms, mut env_steps) = (f64::MAX, 0);
    for _ in 0..3 {
        let t = Instant::now();
        let r = trainer.evaluate_bias()?;
        ms = ms.min(t.elapsed().as_secs_f64() * 1e3);
        env_steps = r.iter().map(|e| e.episodes.iter().map(|ep| ep.rewards.len()).sum()).max().unwrap_or(0);
    }
    let between_ms = default_config(cfg.algo, &cfg.env).bias_every as f64 * loop_step_ms;
    // An untrained agent's episodes end early; a trained one's run to the time limit, so an
    // evaluation runs ceil(min_pairs / kept per episode) whole episodes: their cost at this
    // evaluation's measured cost per env step (an estimate, not a measurement).
    let episode_steps = envs::make(&cfg.env, &envs::parse_options(&cfg.env_options)?)?.max_episode_steps();
    let kept = cfg.bias_pairs_per_episode.min(episode_steps);
    let full_steps = cfg.bias_min_pairs.div_ceil(kept) * episode_steps;
    let full_length_ms = ms / env_steps.max(1) as f64 * full_steps as f64;
    Ok(serde_json::json!({
        "bias_eval_ms": round(ms, 1),
        "bias_eval_env_steps": env_steps,
        "bias_eval_fraction_at_default_interval": round(ms / between_ms, 5),
        "bias_eval_ms_full_length_episodes_est": round(full_length_ms, 1),
        "bias_eval_fraction_full_length_est": round(full_length_ms / between_ms, 5),
    }))
}

/// A fresh scratch run directory under the system temp dir.
fn tempfile_dir() -> Result<std::path::PathBuf> {
    let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    let dir = std::env::temp_dir().join(format!("moderate-bench-{}-{t}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}
