//! `moderate env ...`: commands for people who debug environments — list the ids, show a task's
//! spaces and options, replay actions from a given state as exact JSON lines, and benchmark
//! stepping against Gymnasium. The environments themselves live in the `envs` crate.
use crate::out_guard::{Kind, Output};
use crate::output::Stdout;
use anyhow::{bail, Context, Result};
use clap::Subcommand;
use envs::{Env, Options};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Subcommands of `moderate env`.
#[derive(Subcommand, Debug)]
pub enum EnvCommand {
    /// List the known environment ids (Gymnasium's spelling), one per line.
    List,
    /// Show an environment's spaces, dt, frame_skip, TimeLimit and constructor options.
    Info {
        /// Environment id, e.g. Hopper-v4.
        id: String,
        /// Constructor option as key=value (e.g. use_contact_forces=true); repeatable.
        #[arg(long = "opt")]
        opts: Vec<String>,
    },
    /// Set a state, apply actions in order, write one JSON line per step (stops after a
    /// terminated step). Floats are printed so that they parse back to the same double.
    Replay {
        /// Environment id, e.g. Hopper-v4.
        #[arg(long)]
        env: String,
        /// JSON file {"qpos": [...], "qvel": [...]}; set, then mj_forward.
        #[arg(long)]
        init: PathBuf,
        /// JSON file: a list of action lists.
        #[arg(long)]
        actions: PathBuf,
        /// Write the JSON lines here instead of stdout (refused when it is a run's file, a
        /// checkpoint, an input, or an existing file that does not hold JSON lines).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Let --out replace an existing file that does not hold JSON lines (never a run's
        /// file or a checkpoint).
        #[arg(long, requires = "out")]
        overwrite: bool,
        /// Constructor option as key=value; repeatable.
        #[arg(long = "opt")]
        opts: Vec<String>,
    },
    /// Env steps/s with random actions: single thread and S=2 envs on 2 threads; with
    /// --gym-python, also Gymnasium's Python stepping (scripts/gym_bench.py) in the same run.
    Bench {
        /// Benchmark only this id (default: all).
        #[arg(long)]
        env: Option<String>,
        /// Env steps per measurement (per env for S=2).
        #[arg(long, default_value_t = 20_000)]
        steps: usize,
        /// A Python with gymnasium==1.4.0 and mujoco==3.17.0 (e.g. the fixture venv's).
        #[arg(long)]
        gym_python: Option<PathBuf>,
    },
}

/// Run one `moderate env` subcommand.
pub fn run(cmd: EnvCommand) -> Result<()> {
    match cmd {
        EnvCommand::List => {
            for id in envs::ids() {
                writeln!(Stdout, "{id}")?;
            }
            Ok(())
        }
        EnvCommand::Info { id, opts } => info(&id, &envs::parse_options(&opts)?),
        EnvCommand::Replay { env, init, actions, out, opts, overwrite } => {
            // Before any work: where the lines go, never over a run's files or the inputs.
            let inputs: &[(&str, &Path)] = &[("--init", &init), ("--actions", &actions)];
            let check = |path| Output { flag: "--out", path, kind: Kind::JsonLines, inputs, overwrite }.check();
            let out = out.as_deref().map(check).transpose()?;
            replay(&env, &envs::parse_options(&opts)?, &init, &actions, out.as_deref())
        }
        EnvCommand::Bench { env, steps, gym_python } => bench(env.as_deref(), steps, gym_python.as_deref()),
    }
}

/// Bounds printed compactly: one value when all elements agree.
fn bounds(v: &[f64]) -> String {
    if v.iter().all(|x| *x == v[0]) {
        format!("{:?} (all)", v[0])
    } else {
        format!("{v:?}")
    }
}

fn info(id: &str, options: &Options) -> Result<()> {
    let env = envs::make(id, options)?;
    let (o, a) = (env.observation_space(), env.action_space());
    writeln!(Stdout, "id: {}", env.id())?;
    writeln!(Stdout, "observation: shape {:?}, low {}, high {}", o.shape, bounds(&o.low), bounds(&o.high))?;
    writeln!(Stdout, "action: shape {:?}, low {}, high {}", a.shape, bounds(&a.low), bounds(&a.high))?;
    writeln!(Stdout, "dt: {:?}", env.dt())?;
    writeln!(Stdout, "frame_skip: {}", env.frame_skip())?;
    writeln!(Stdout, "max_episode_steps: {}", env.max_episode_steps())?;
    writeln!(Stdout, "options (effective; Gymnasium's defaults unless given):")?;
    for (name, value) in env.options() {
        let given = if options.contains_key(name) { "  (given)" } else { "" };
        writeln!(Stdout, "  {name} = {value}{given}")?;
    }
    if id != "Pendulum-v1" {
        let v = envs::mujoco_version();
        writeln!(Stdout, "mujoco: {}.{}.{}", v / 1_000_000, v / 1000 % 1000, v % 1000)?;
        for message in envs::mujoco_messages() {
            writeln!(Stdout, "mujoco log: {message}")?;
        }
    }
    Ok(())
}

fn read_json(path: &Path, what: &str) -> Result<serde_json::Value> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("could not read {what} file {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{what} file {} is not valid JSON", path.display()))
}

fn float_list(v: &serde_json::Value, what: &str) -> Result<Vec<f64>> {
    let Some(items) = v.as_array() else { bail!("{what} is not a list of numbers") };
    items
        .iter()
        .enumerate()
        .map(|(i, x)| x.as_f64().with_context(|| format!("{what}[{i}] is not a number: {x}")))
        .collect()
}

fn replay(id: &str, options: &Options, init: &Path, actions: &Path, out: Option<&Path>) -> Result<()> {
    let mut env = envs::make(id, options)?;
    let state = read_json(init, "init")?;
    let qpos = float_list(&state["qpos"], &format!("{}: qpos", init.display()))?;
    let qvel = float_list(&state["qvel"], &format!("{}: qvel", init.display()))?;
    let actions_doc = read_json(actions, "actions")?;
    let Some(list) = actions_doc.as_array() else {
        bail!("actions file {} must hold a list of action lists", actions.display());
    };
    let actions: Vec<Vec<f64>> = list
        .iter()
        .enumerate()
        .map(|(t, a)| float_list(a, &format!("{}: action {t}", actions.display())))
        .collect::<Result<_>>()?;
    env.set_state(&qpos, &qvel)?;
    // Into a file, the lines go whole or not at all (write_atomic): a replay that fails
    // half-way leaves what was there.
    let mut lines: Vec<u8> = Vec::new();
    let mut sink: Box<dyn Write> = match out {
        Some(_) => Box::new(&mut lines),
        None => Box::new(std::io::BufWriter::new(Stdout)),
    };
    for (t, action) in actions.iter().enumerate() {
        let step = env.step(action).with_context(|| format!("action {t} of {}", actions.len()))?;
        // serde_json prints shortest round-trip floats (ryu), so each line parses back exactly.
        let line = serde_json::json!({
            "obs": step.obs,
            "reward": step.reward,
            "terminated": step.terminated,
            "truncated": step.truncated,
            "info": step.info,
        });
        writeln!(sink, "{line}")?;
        if step.terminated {
            break;
        }
    }
    sink.flush()?;
    drop(sink);
    if let Some(path) = out {
        crate::atomic::write_atomic(path, &lines).with_context(|| format!("--out {}", path.display()))?;
    }
    Ok(())
}

/// Steps/s of one env over `steps` random-action steps, resetting at episode ends.
fn bench_single(env: &mut Box<dyn Env + Send>, steps: usize) -> Result<f64> {
    let mut rng = envs::rng::Rng::new(0);
    let (low, high) = (env.action_space().low.clone(), env.action_space().high.clone());
    let mut action = vec![0.0; low.len()];
    env.reset(0)?;
    let start = Instant::now();
    for _ in 0..steps {
        for (a, (l, h)) in action.iter_mut().zip(low.iter().zip(&high)) {
            *a = rng.uniform(*l, *h);
        }
        let step = env.step(&action)?;
        if step.terminated || step.truncated {
            env.reset_unseeded()?;
        }
    }
    Ok(steps as f64 / start.elapsed().as_secs_f64())
}

/// Aggregate env steps/s of S=2 envs on 2 threads.
fn bench_vector(id: &str, steps: usize) -> Result<f64> {
    let mut venv = envs::VecEnv::new(id, &Options::new(), &[0, 1], 2)?;
    venv.reset()?;
    let mut rng = envs::rng::Rng::new(0);
    let (low, high) = (venv.action_space().low.clone(), venv.action_space().high.clone());
    let start = Instant::now();
    for _ in 0..steps {
        let actions: Vec<Vec<f64>> =
            (0..2).map(|_| low.iter().zip(&high).map(|(l, h)| rng.uniform(*l, *h)).collect()).collect();
        venv.step(&actions)?;
    }
    Ok((2 * steps) as f64 / start.elapsed().as_secs_f64())
}

/// Gymnasium's steps/s per id, from scripts/gym_bench.py run by `python`.
fn bench_gym(python: &Path, ids: &[&str], steps: usize) -> Result<std::collections::BTreeMap<String, f64>> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/gym_bench.py");
    let output = std::process::Command::new(python)
        .arg(&script)
        .arg("--steps")
        .arg(steps.to_string())
        .args(ids)
        .current_dir(std::env::temp_dir()) // MuJoCo's Python log writes MUJOCO_LOG.TXT into the cwd
        .output()
        .with_context(|| format!("could not run {} {}", python.display(), script.display()))?;
    if !output.status.success() {
        let (python, script, stderr) = (python.display(), script.display(), String::from_utf8_lossy(&output.stderr));
        bail!("{python} {script} failed (does it have gymnasium==1.4.0 and mujoco==3.17.0?):\n{stderr}");
    }
    let mut rates = std::collections::BTreeMap::new();
    for line in String::from_utf8_lossy(&output.stdout).lines() {
        let v: serde_json::Value =
            serde_json::from_str(line).with_context(|| format!("gym_bench.py printed {line:?}"))?;
        rates.insert(v["id"].as_str().unwrap_or_default().to_string(), v["steps_per_s"].as_f64().unwrap_or(f64::NAN));
    }
    Ok(rates)
}

fn bench(only: Option<&str>, steps: usize, gym_python: Option<&Path>) -> Result<()> {
    let ids: Vec<&str> = match only {
        Some(id) => {
            envs::make(id, &Options::new())?; // unknown ids fail here, with the list
            vec![id]
        }
        None => envs::ids().to_vec(),
    };
    writeln!(Stdout, "{:<16} {:>14} {:>14} {:>14} {:>8}", "env", "rust 1 thread", "rust S=2", "gymnasium", "ratio")?;
    for id in ids {
        // Gymnasium is measured right before Rust, task by task, so both see the same machine
        // load (on a shared machine the rates drift by tens of percent over a minute).
        let gym =
            gym_python.map(|python| bench_gym(python, &[id], steps)).transpose()?.and_then(|r| r.get(id).copied());
        let mut env = envs::make(id, &Options::new())?;
        let single = bench_single(&mut env, steps)?;
        let vector = bench_vector(id, steps)?;
        let (g, ratio) = gym.map_or(("-".into(), "-".into()), |g| (format!("{g:.0}"), format!("{:.1}x", single / g)));
        writeln!(Stdout, "{id:<16} {single:>14.0} {vector:>14.0} {g:>14} {ratio:>8}")?;
    }
    writeln!(Stdout, "(env steps/s with uniform random actions; S=2 is the aggregate of 2 envs on 2 threads)")?;
    Ok(())
}
