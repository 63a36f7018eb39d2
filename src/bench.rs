//! `moderate bench ...`: benchmarks that print one JSON line of figures. Timings are ratios
//! against a baseline measured in the same process, because this machine is shared and noisy.

use anyhow::Result;
use graphs::nn::{mlp, mlp_init};
use graphs::optim::{polyak, Adam};
use graphs::pjrt::{Client, DeviceBuffer};
use graphs::{grad, Aval, DType, Graph, Tensor, Tree};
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

/// A SAC-shaped update (two critics and a tanh-Gaussian actor, hidden [256, 256]): forward,
/// backward and Adam for all three networks plus the Polyak update of the critic targets,
/// as one traced function of (state, batch). Shapes are SAC's on Hopper: obs 17, act 6.
fn sac_shaped_update(g: &Graph, state: Tree<Tensor>, batch: Vec<Tensor>, act_dim: usize) -> (Tree<Tensor>, Vec<Tensor>) {
    let (obs, action, reward, next_obs, noise) = (&batch[0], &batch[1], &batch[2], &batch[3], &batch[4]);
    let net = |name: &str| state.subtree(name);
    let policy = |p: &Tree<Tensor>, o: &Tensor, eps: &Tensor| {
        let out = mlp(p, o);
        let mu = out.slice_axis(2, 0, act_dim);
        let log_std = out.slice_axis(2, act_dim, 2 * act_dim).clamp(-20.0, 2.0);
        let u = &mu + &(log_std.exp() * eps);
        let a = u.tanh();
        let logp = (eps.square() * -0.5 - &log_std - 0.5 * (2.0 * std::f64::consts::PI).ln()).sum(&[2])
            - (1.0 - a.square() + 1e-6).log().sum(&[2]);
        (a, logp)
    };
    let q = |p: &Tree<Tensor>, o: &Tensor, a: &Tensor| mlp(p, &g.concatenate(&[o, a], 2)).sum(&[2]);
    let (a_next, logp_next) = policy(&net("actor"), next_obs, noise);
    let q_next = q(&net("target_q1"), next_obs, &a_next).minimum(&q(&net("target_q2"), next_obs, &a_next));
    let target = (reward + &((q_next - &(logp_next * 0.2)) * 0.99)).stop_gradient();
    let critic_loss = ((q(&net("q1"), obs, action) - &target).square().mean(&[1])
        + (q(&net("q2"), obs, action) - &target).square().mean(&[1]))
    .sum_all()
        * 0.5;
    let (a_pi, logp_pi) = policy(&net("actor"), obs, noise);
    let q_pi = q(&net("q1"), obs, &a_pi).minimum(&q(&net("q2"), obs, &a_pi));
    let actor_loss = (logp_pi * 0.2 - q_pi).mean(&[1]).sum_all();
    let mut new = Tree::new();
    let adam = Adam::new(3e-4);
    for (loss, nets) in [(&critic_loss, vec!["q1", "q2"]), (&actor_loss, vec!["actor"])] {
        for n in nets {
            let p = net(n);
            let leaves: Vec<&Tensor> = p.values().collect();
            let gr = Tree::unflatten(p.names().map(String::from).collect(), grad(loss, &leaves)).expect("same names");
            let (p2, m2, v2, t2) = adam.step(&p, &gr, &net(&format!("opt_{n}.m")), &net(&format!("opt_{n}.v")), state.get(&format!("opt_{n}.t")).expect("count")).expect("same trees");
            new.merge(p2.prefixed(n)).expect("distinct");
            new.merge(m2.prefixed(&format!("opt_{n}.m"))).expect("distinct");
            new.merge(v2.prefixed(&format!("opt_{n}.v"))).expect("distinct");
            new.insert(format!("opt_{n}.t"), t2);
        }
    }
    for n in ["q1", "q2"] {
        let t = polyak(&net(&format!("target_{n}")), &net(n), 0.005).expect("same trees");
        new.merge(t.prefixed(&format!("target_{n}"))).expect("distinct");
    }
    (new, vec![critic_loss, actor_loss])
}

/// The SAC-shaped update for `s` seeds compiled with the given XLA options, its initial state,
/// and its batch avals (obs, action, reward, next_obs, noise).
pub fn sac_shaped_program(client: &Client, s: usize, options: &[(&str, bool)]) -> Result<(graphs::jit::StepProgram, Tree<DeviceBuffer>, Vec<Aval>)> {
    let (b, obs, act, hidden) = (256usize, 17usize, 6usize, [256usize, 256]);
    let key = client.buffer(&[0u32, 1], &[2])?;
    let state = graphs::jit::run_tree(client, &[&key], |g, k| {
        let mut t = Tree::new();
        let keys = graphs::random::split(&k[0], 4);
        let key_i = |i: usize| keys.slice_axis(0, i, i + 1).reshape(&[1, 2]).broadcast_in_dim(&[s, 2], &[0, 1]);
        let actor = mlp_init(&key_i(0), &[obs, hidden[0], hidden[1], 2 * act], DType::F32);
        let q1 = mlp_init(&key_i(1), &[obs + act, hidden[0], hidden[1], 1], DType::F32);
        let q2 = mlp_init(&key_i(2), &[obs + act, hidden[0], hidden[1], 1], DType::F32);
        for (n, p) in [("actor", &actor), ("q1", &q1), ("q2", &q2)] {
            t.merge(p.map(|_, x| g.zeros(x.dtype(), x.shape())).prefixed(&format!("opt_{n}.m"))).unwrap();
            t.merge(p.map(|_, x| g.zeros(x.dtype(), x.shape())).prefixed(&format!("opt_{n}.v"))).unwrap();
            t.insert(format!("opt_{n}.t"), g.scalar(0.0, DType::F32));
        }
        t.merge(q1.clone().prefixed("target_q1")).unwrap();
        t.merge(q2.clone().prefixed("target_q2")).unwrap();
        t.merge(actor.prefixed("actor")).unwrap();
        t.merge(q1.prefixed("q1")).unwrap();
        t.merge(q2.prefixed("q2")).unwrap();
        t
    })?;
    let batch_avals = vec![
        Aval::new(DType::F32, &[s, b, obs]),
        Aval::new(DType::F32, &[s, b, act]),
        Aval::new(DType::F32, &[s, b]),
        Aval::new(DType::F32, &[s, b, obs]),
        Aval::new(DType::F32, &[s, b, act]),
    ];
    let state_avals = state.map(|_, d| d.aval().clone());
    let step = graphs::jit::StepProgram::build_with(client, &state_avals, &batch_avals, options, |g, st, bt| sac_shaped_update(g, st, bt, act))?;
    Ok((step, state, batch_avals))
}

/// Experiment: seeds as one batched program on all cores against seed groups, each a
/// single-threaded program on its own thread. Returns (ms per update of `s` seeds batched,
/// ms per update of the same seeds as `groups` concurrent groups).
pub fn bench_seed_groups(client: &Client, s: usize, groups: usize, iters: usize) -> Result<(f64, f64)> {
    let (step, state, avals) = sac_shaped_program(client, s, &[])?;
    let batch: Vec<DeviceBuffer> = avals.iter().map(|a| filled(client, a, 0.1)).collect::<Result<_>>()?;
    let refs: Vec<&DeviceBuffer> = batch.iter().collect();
    let mut cur = Some(state);
    let batched = time_per_call(5, iters, || {
        let (s2, _) = step.run(cur.take().expect("state"), &refs)?;
        cur = Some(s2);
        Ok(())
    })?;
    let per = s / groups;
    let mut progs = vec![];
    for _ in 0..groups {
        let (p, st, avals) = sac_shaped_program(client, per, &[("xla_cpu_multi_thread_eigen", false)])?;
        let batch: Vec<DeviceBuffer> = avals.iter().map(|a| filled(client, a, 0.1)).collect::<Result<_>>()?;
        progs.push((p, Some(st), batch));
    }
    let grouped = time_per_call(5, iters, || {
        std::thread::scope(|sc| -> Result<()> {
            let handles: Vec<_> = progs
                .iter_mut()
                .map(|(p, st, batch)| {
                    sc.spawn(move || -> Result<()> {
                        let refs: Vec<&DeviceBuffer> = batch.iter().collect();
                        let (s2, _) = p.run(st.take().expect("state"), &refs)?;
                        *st = Some(s2);
                        Ok(())
                    })
                })
                .collect();
            for h in handles {
                h.join().expect("group thread")?;
            }
            Ok(())
        })
    })?;
    Ok((batched * 1e3, grouped * 1e3))
}

/// Figures of `moderate bench graphs`: donation overhead and a SAC-sized update against its
/// matmuls alone, all in this process.
pub fn bench_graphs(client: &Client, iters: usize) -> Result<serde_json::Value> {
    let overhead_us = graphs::pjrt::bench::bench_donated_chain(client, 150, 2000)?;
    let s = 1usize;
    let t0 = Instant::now();
    let (step, state, batch_avals) = sac_shaped_program(client, s, &[])?;
    let compile_s = t0.elapsed().as_secs_f64();
    let state_avals = state.map(|_, d| d.aval().clone());
    let act = 6usize;
    let batch: Vec<DeviceBuffer> = batch_avals.iter().map(|a| filled(client, a, 0.1)).collect::<Result<_>>()?;
    let brefs: Vec<&DeviceBuffer> = batch.iter().collect();

    // The matmuls of the same program, alone, on resident inputs.
    let g = Graph::new();
    let st = state_avals.map(|_, a| g.input_aval(a));
    let bt: Vec<Tensor> = batch_avals.iter().map(|a| g.input_aval(a)).collect();
    let (st2, extra) = sac_shaped_update(&g, st, bt, act);
    let mut outs: Vec<Tensor> = st2.values().cloned().collect();
    outs.extend(extra);
    let flops = graphs::cost::dot_flops(&g, &outs);
    let (mg, mouts) = graphs::cost::matmuls_only(&g, &outs);
    let n_matmuls = mouts.len();
    let mexe = graphs::jit::compile(client, &mg, &mouts, &[])?;
    let minputs: Vec<DeviceBuffer> = mg.inputs().iter().map(|v| filled(client, &mg.aval(*v), 0.01)).collect::<Result<_>>()?;
    let mrefs: Vec<&DeviceBuffer> = minputs.iter().collect();

    let mut cur = Some(state);
    let mut update = || -> Result<()> {
        let (s2, _) = step.run(cur.take().expect("state present"), &brefs)?;
        cur = Some(s2);
        Ok(())
    };
    let mut matmuls = || -> Result<()> { mexe.execute_borrowed(&mrefs).map(|_| ()) };
    // Interleave the two measurements so that machine noise hits both alike.
    let (mut tu, mut tm) = (f64::MAX, f64::MAX);
    for _ in 0..3 {
        tu = tu.min(time_per_call(5, iters, &mut update)?);
        tm = tm.min(time_per_call(5, iters, &mut matmuls)?);
    }
    Ok(serde_json::json!({
        "bench": "graphs",
        "plugin": client.plugin_path().file_name().map(|n| n.to_string_lossy().to_string()),
        "pjrt_api": format!("{}.{}", client.api_version().0, client.api_version().1),
        "donated_chain_150xf32[4]_us_per_call": round(overhead_us, 1),
        "sac_update_ms": round(tu * 1e3, 3),
        "sac_update_matmuls_alone_ms": round(tm * 1e3, 3),
        "update_over_matmuls": round(tu / tm, 3),
        "matmuls": n_matmuls,
        "update_gflop": round(flops / 1e9, 4),
        "update_gflops_per_s": round(flops / tu / 1e9, 1),
        "matmuls_gflops_per_s": round(flops / tm / 1e9, 1),
        "update_compile_s": round(compile_s, 3),
    }))
}

fn round(x: f64, digits: i32) -> f64 {
    let p = 10f64.powi(digits);
    (x * p).round() / p
}

/// A device buffer of the given aval filled with a small constant pattern.
fn filled(client: &Client, a: &Aval, scale: f32) -> Result<DeviceBuffer> {
    let n = a.numel();
    match a.dtype {
        DType::F32 => client.buffer(&(0..n).map(|i| scale * ((i % 7) as f32 - 3.0)).collect::<Vec<_>>(), &a.shape),
        DType::U32 => client.buffer(&(0..n).map(|i| i as u32).collect::<Vec<_>>(), &a.shape),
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
}

/// Peak resident memory of this process in MiB (Linux: VmHWM), if readable.
fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Figures of `moderate bench train`: the whole training loop (env steps, replay sampling,
/// uploads, the compiled update) timed over `updates` steps after a warm-up, next to the
/// matmuls of one update run alone on resident inputs in the same process (the roofline).
pub fn bench_train(args: &TrainBenchArgs) -> Result<serde_json::Value> {
    use crate::agents::{make_agent, Batch as GraphBatch, Dims};
    let mut cfg = crate::config::default_config(args.algo, &args.env);
    cfg.seeds = args.seeds.clone();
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
    let mut trainer = crate::train::Trainer::new(cfg.clone(), &dir)?;
    trainer.progress_bar = false;
    let compile_s = trainer.programs().compile_s;
    trainer.run_until(cfg.learning_starts + 1)?;
    let first_update_s = t0.elapsed().as_secs_f64();
    trainer.run_until(cfg.learning_starts + warmup)?;
    let t = Instant::now();
    trainer.run_until(cfg.steps)?;
    let wall = t.elapsed().as_secs_f64();
    let updates_per_s = args.updates as f64 / wall;
    let s = cfg.seeds.len();
    // The loop's parts alone: the compiled update (sampling + upload included) and acting.
    let n_parts = (args.updates / 3).max(10);
    let update_ms = time_per_call(2, n_parts, || trainer.update())? * 1e3;
    let obs = vec![vec![0.1; trainer.programs().state_avals.get("actor.trunk.l0.w").or(trainer.programs().state_avals.get("actor.l0.w")).map_or(1, |a| a.shape[1])]; s];
    let key = vec![0u32; 2 * s];
    let act_ms = time_per_call(2, n_parts, || crate::train::act(trainer.client(), &trainer.programs().act, trainer.state(), &obs, &key).map(|_| ()))? * 1e3;

    // FLOPs and the matmuls-alone roofline of the full update, traced again (not compiled).
    let env = envs::make(&cfg.env, &envs::parse_options(&cfg.env_options)?)?;
    let dims = Dims { seeds: s, obs: env.observation_space().size(), act: env.action_space().size(), batch: cfg.batch_size };
    let agent = make_agent(&cfg, dims);
    let g = Graph::new();
    let state = trainer.programs().state_avals.map(|_, a| g.input_aval(a));
    let b = dims.batch;
    let batch = GraphBatch {
        obs: g.input(DType::F32, &[s, b, dims.obs]),
        action: g.input(DType::F32, &[s, b, dims.act]),
        reward: g.input(DType::F32, &[s, b]),
        next_obs: g.input(DType::F32, &[s, b, dims.obs]),
        terminated: g.input(DType::F32, &[s, b]),
    };
    let (next, metrics) = agent.update(&g, &state, &batch, true);
    let mut outs: Vec<Tensor> = next.values().cloned().collect();
    outs.extend(metrics.values().cloned());
    let mut flops = graphs::cost::dot_flops(&g, &outs);
    if agent.policy_delay() > 1 {
        // Average over the delay cycle: the actor's matmuls run once per `policy_delay` updates.
        let (next_c, metrics_c) = agent.update(&g, &state, &batch, false);
        let mut outs_c: Vec<Tensor> = next_c.values().cloned().collect();
        outs_c.extend(metrics_c.values().cloned());
        let fc = graphs::cost::dot_flops(&g, &outs_c);
        let d = agent.policy_delay() as f64;
        flops = (flops + (d - 1.0) * fc) / d;
    }
    let client = trainer.client();
    let (mg, mouts) = graphs::cost::matmuls_only(&g, &outs);
    let mflops = graphs::cost::dot_flops(&mg, &mouts);
    let mexe = graphs::jit::compile(client, &mg, &mouts, &[])?;
    let minputs: Vec<DeviceBuffer> = mg.inputs().iter().map(|v| filled(client, &mg.aval(*v), 0.01)).collect::<Result<_>>()?;
    let mrefs: Vec<&DeviceBuffer> = minputs.iter().collect();
    let mut tm = f64::MAX;
    for _ in 0..3 {
        tm = tm.min(time_per_call(3, 30, || mexe.execute_borrowed(&mrefs).map(|_| ()))?);
    }
    let matmul_gflops = mflops / tm / 1e9;
    let achieved_gflops = flops * updates_per_s / 1e9;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(serde_json::json!({
        "bench": "train",
        "algo": cfg.algo.name(),
        "env": cfg.env,
        "seeds": s,
        "updates": args.updates,
        "updates_per_s": round(updates_per_s, 1),
        "env_steps_per_s": round(updates_per_s, 1),
        "seed_steps_per_s": round(updates_per_s * s as f64, 1),
        "loop_step_ms": round(1e3 / updates_per_s, 3),
        "update_ms": round(update_ms, 3),
        "act_ms": round(act_ms, 3),
        "compile_s": round(compile_s, 3),
        "seconds_to_first_update": round(first_update_s, 3),
        "peak_rss_mib": peak_rss_mib().map(|m| round(m, 1)),
        "update_gflop": round(flops / 1e9, 4),
        "matmul_gflops_per_s": round(matmul_gflops, 1),
        "achieved_gflops_per_s": round(achieved_gflops, 1),
        "fraction_of_roofline": round(achieved_gflops / matmul_gflops, 3),
        "plugin": client.plugin_path().file_name().map(|n| n.to_string_lossy().to_string()),
    }))
}

/// A fresh scratch run directory under the system temp dir.
fn tempfile_dir() -> Result<std::path::PathBuf> {
    let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    let dir = std::env::temp_dir().join(format!("moderate-bench-{}-{t}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}
