//! Command-line interface (clap derive): `moderate train | eval | export | bench | sweep | env`.
//! Flags of `train` mirror the config fields one to one (`config.rs`); this file only parses,
//! dispatches and prints. Commands print through [`Stdout`](crate::output::Stdout), so a reader that goes away early
//! (`moderate env list | head -1`) ends the process quietly instead of in a panic.

use crate::config::{resolve, ConfigOverrides};
use crate::export::Format;
use crate::output::{stdout_closed, Stdout};
use crate::train::signals::{self, Interrupted, EXIT_INTERRUPTED};
use crate::train::Trainer;
use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use std::io::Write;
use std::path::PathBuf;

/// moderate: deep-RL actor-critic agents on MuJoCo, every update step compiled by XLA.
#[derive(Parser)]
#[command(name = "moderate", version)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train one algorithm on one env for one or more seeds (one process, one compiled step).
    #[command(allow_negative_numbers = true)]
    Train(Box<TrainArgs>),
    /// Evaluate a checkpoint's (or an exported actor's) deterministic policy; the last line
    /// printed is JSON.
    Eval {
        /// A checkpoint file (RUN_DIR/checkpoints/latest.safetensors).
        #[arg(long, required_unless_present = "policy")]
        checkpoint: Option<PathBuf>,
        /// An exported actor (`moderate export`'s safetensors file) instead of a checkpoint: it
        /// runs on the host without XLA, on the env its metadata names, as its seed.
        #[arg(long, conflicts_with_all = ["checkpoint", "agent_seed", "best"])]
        policy: Option<PathBuf>,
        /// Episodes to run (1 to 10000).
        #[arg(long, default_value_t = 10, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=10_000))]
        episodes: usize,
        /// Which of the run's trained seeds to evaluate (default: its first). `--seed` is the
        /// older name of this flag, kept as an alias; the environment's seeds are `--env-seed`.
        #[arg(long, visible_alias = "seed", value_name = "K")]
        agent_seed: Option<u64>,
        /// The first episode's reset seed; episode i resets with N + i, so the same N repeats
        /// the same episodes (default: seeds derived from the agent seed, apart from training's).
        #[arg(long, value_name = "N")]
        env_seed: Option<u64>,
        /// Use the seed's best actor (the evaluation with the highest mean return so far, from
        /// `best_actors.safetensors` beside the checkpoint) instead of the checkpoint's latest.
        #[arg(long)]
        best: bool,
        /// Also record the episodes to this video file (MP4, H.264; MuJoCo's renderer on a
        /// headless EGL context, Gymnasium's camera, one frame per env step). See docs/cli.md, Videos.
        #[arg(long, value_name = "PATH")]
        video: Option<PathBuf>,
        /// Frame size of --video.
        #[arg(long, value_name = "WxH", default_value = "480x480", value_parser = crate::video::parse_size, requires = "video")]
        video_size: (usize, usize),
        /// Let --video replace an existing file that is not an MP4 video (never a run's file
        /// or a checkpoint).
        #[arg(long, requires = "video")]
        overwrite: bool,
    },
    /// Write one seed's actor alone as safetensors or ONNX (layouts in docs/export.md).
    Export {
        /// A checkpoint file.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Output file.
        #[arg(long)]
        out: PathBuf,
        /// Which of the run's trained seeds to export (default: its first); `--seed` is an
        /// alias, as in `eval`.
        #[arg(long, visible_alias = "seed", value_name = "K")]
        agent_seed: Option<u64>,
        /// Use the seed's best actor (the evaluation with the highest mean return so far, from
        /// `best_actors.safetensors` beside the checkpoint) instead of the checkpoint's latest.
        #[arg(long)]
        best: bool,
        /// `safetensors`: the actor's tensors; `onnx`: its deterministic policy as an ONNX model
        /// (opset 13), observation in, action in the env's bounds out.
        #[arg(long, value_enum, default_value_t = Format::Safetensors)]
        format: Format,
        /// Let --out replace an existing file of another kind than --format's (never a run's
        /// file or a checkpoint).
        #[arg(long)]
        overwrite: bool,
    },
    /// Benchmarks that print one JSON line of figures.
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
    /// The paper's studies as plans of runs, run here or as Slurm job arrays (preemption-safe).
    Sweep {
        #[command(subcommand)]
        command: crate::sweep::SweepCommand,
    },
    /// The paper's tables and figures from a plan's or run directories' runs, with interval
    /// estimates, beside the paper's numbers: REPORT_DIR/index.md, report.json, PNG + SVG.
    Report(crate::report::ReportArgs),
    /// Inspect, replay and benchmark environments.
    Env {
        #[command(subcommand)]
        command: crate::env_cmd::EnvCommand,
    },
}

#[derive(Args)]
struct TrainArgs {
    /// Run directory (default: runs/<algo>_<env>_<unix time>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// A TOML file setting any subset of the config fields (unknown keys are errors).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Continue the run in this directory from its latest checkpoint (`--steps` may extend it).
    #[arg(long, conflicts_with_all = ["out", "config"])]
    resume: Option<PathBuf>,
    /// No progress bar or lines, and no end-of-run summary on stderr (stdout keeps its JSON line).
    #[arg(long)]
    quiet: bool,
    /// When stderr is not a terminal (a log file, a Slurm job), a progress line is written every
    /// `log_every` steps, at most one per this many seconds (0: one every `log_every` steps).
    #[arg(long, value_name = "SECONDS", default_value_t = crate::train::PROGRESS_EVERY_S, value_parser = parse_seconds)]
    progress_every: f64,
    /// Also write TensorBoard event files under RUN_DIR/tb/seed_<k>/ (`tensorboard --logdir
    /// RUN_DIR/tb`). A switch of this session only: it is not part of the run's config.
    #[arg(long, value_name = "BOOL", default_value_t = true, action = clap::ArgAction::Set)]
    tensorboard: bool,
    #[command(flatten)]
    overrides: ConfigOverrides,
}

#[derive(Subcommand)]
enum BenchCommand {
    /// The array library: donated-call overhead and a SAC-sized update against its matmuls.
    Graphs {
        /// Timed calls per measurement (three measurements, best kept).
        #[arg(long, default_value_t = 100)]
        iters: usize,
    },
    /// XLA:CPU's matmul paths (Eigen, oneDNN, XNNPACK, YNNPACK and their fusion types) and our
    /// oneDNN custom call (`onednn_custom_call`, `dot_backend = "onednn"`): each checked against
    /// the default on the SAC update, then timed beside it, at S = 1 and 5.
    Backends {
        /// Seed counts S to measure.
        #[arg(long, value_delimiter = ',', default_value = "1,5")]
        seeds: Vec<usize>,
        /// Timed calls per measurement (three measurements, best kept).
        #[arg(long, default_value_t = 30)]
        iters: usize,
        /// Only these candidates (and the default), by name.
        #[arg(long, value_delimiter = ',')]
        only: Option<Vec<String>>,
        /// Matmul precisions to measure each candidate at (`f32`, `bf16`).
        #[arg(long, value_enum, value_delimiter = ',', default_value = "f32,bf16")]
        precisions: Vec<crate::config::MatmulPrecision>,
        /// Measure every candidate in this process instead of one child process each (a
        /// candidate that aborts then ends the whole benchmark).
        #[arg(long)]
        in_process: bool,
    },
    /// The training loop: updates/s, env steps/s, compile time, peak RSS, fraction of roofline.
    Train(crate::bench::TrainBenchArgs),
    /// Experiment: S seeds as one batched update on all cores against G seed groups, each a
    /// single-threaded update on its own thread (SAC-sized synthetic update).
    SeedGroups {
        /// Seeds S.
        #[arg(long, default_value_t = 4)]
        seeds: usize,
        /// Groups G (S must be a multiple of G).
        #[arg(long, default_value_t = 2)]
        groups: usize,
        /// Timed updates per variant.
        #[arg(long, default_value_t = 50)]
        iters: usize,
    },
}

/// Entry point of the binary: parse, run, map errors to an exit code: 0 done, 1 error, 2 usage
/// error, [`EXIT_INTERRUPTED`] (75) stopped by a signal with its state saved (resumable), 130 a
/// second Ctrl-C. A closed stdout is a success: the reader asked for no more, and every command
/// prints only after its work.
pub fn main() -> std::process::ExitCode {
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) if e.is::<Interrupted>() => {
            let _ = writeln!(std::io::stderr(), "{e}");
            std::process::ExitCode::from(EXIT_INTERRUPTED)
        }
        Err(e) if e.is::<crate::sweep::ExitCode>() => {
            let exit = e.downcast_ref::<crate::sweep::ExitCode>().expect("checked");
            if !exit.message.is_empty() {
                let _ = writeln!(std::io::stderr(), "{}", exit.message);
            }
            std::process::ExitCode::from(exit.code)
        }
        Err(_) if stdout_closed() => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // Not eprintln!: it panics if stderr is closed too.
            let _ = writeln!(std::io::stderr(), "error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    // A cap that names no CPU level is refused before any command acts on it.
    graphs::cpu::cpu().map_err(anyhow::Error::msg)?;
    match cli.command {
        Command::Train(args) => train(*args),
        Command::Eval { checkpoint, policy, episodes, agent_seed, env_seed, best, video, video_size, overwrite } => {
            let checkpoint = match (checkpoint, best) {
                (Some(c), true) => Some(crate::train::best::best_actors_beside(&c)?),
                (c, _) => c,
            };
            let source = match (&policy, &checkpoint) {
                (Some(p), _) => crate::eval::Source::Policy(p),
                (None, Some(c)) => crate::eval::Source::Checkpoint { path: c, agent_seed },
                (None, None) => unreachable!("clap requires --checkpoint without --policy"),
            };
            let video = video.as_deref().map(|out| crate::eval::Video { out, size: video_size, overwrite });
            let (e, recorded) = crate::eval::evaluate(source, episodes, env_seed, video)?;
            if let Some(r) = &e.best {
                let (seed, step, mean) = (r.seed, r.step, r.mean_return);
                writeln!(Stdout, "the best actor of seed {seed}: from step {step} (evaluation mean return {mean:.3})")?;
            }
            for (i, (r, reset)) in e.returns.iter().zip(&e.reset_seeds).enumerate() {
                writeln!(Stdout, "episode {i} (reset seed {reset}): return {r:.3}")?;
            }
            let mut json = serde_json::json!({"mean_return": e.mean_return, "std_return": e.std_return, "episodes": episodes,
                "returns": e.returns, "agent_seed": e.agent_seed, "env_seed": env_seed, "reset_seeds": e.reset_seeds,
                "best_step": e.best.as_ref().map(|r| r.step)});
            if let Some(v) = recorded {
                let ((w, h), path) = (video_size, v.path.display());
                writeln!(Stdout, "wrote {path} ({} frames at {:.4} fps, {w}x{h})", v.frames, v.fps)?;
                json["video"] = serde_json::json!({"path": v.path, "frames": v.frames, "fps": v.fps, "steps": v.steps});
            }
            writeln!(Stdout, "{json}")?;
            Ok(())
        }
        Command::Export { checkpoint, out, agent_seed, best, format, overwrite } => {
            let checkpoint = if best { crate::train::best::best_actors_beside(&checkpoint)? } else { checkpoint };
            let actor = crate::trained_actor::load_actor(&checkpoint, agent_seed)?;
            crate::export::export_to(&actor, &out, format, overwrite)?;
            let (seed, n) = (actor.seed, graphs::pytree::leaves(&actor.actor).len());
            let from = actor.best.as_ref().map_or(String::new(), |r| format!(" (its best, from step {})", r.step));
            let what = match format {
                Format::Safetensors => format!("the actor of seed {seed}{from} ({n} tensors)"),
                Format::Onnx => format!("the deterministic policy of seed {seed}{from} as an ONNX model"),
            };
            writeln!(Stdout, "wrote {what} to {}", out.display())?;
            Ok(())
        }
        Command::Bench { command } => {
            let json = match command {
                BenchCommand::Graphs { iters } => crate::bench::bench_graphs(&graphs::pjrt::Client::cpu()?, iters)?,
                BenchCommand::SeedGroups { seeds, groups, iters } => {
                    anyhow::ensure!(
                        groups >= 1 && seeds % groups == 0,
                        "--seeds {seeds} must be a positive multiple of --groups {groups}"
                    );
                    let client = graphs::pjrt::Client::cpu()?;
                    let (one, ..) = crate::bench::bench_seed_groups(&client, 1, 1, iters)?;
                    let (batched, grouped, in_one, difference) =
                        crate::bench::bench_seed_groups(&client, seeds, groups, iters)?;
                    serde_json::json!({"bench": "seed_groups", "seeds": seeds, "groups": groups,
                        "s1_update_ms": one, "batched_update_ms": batched, "grouped_update_ms": grouped, "groups_in_one_program_update_ms": in_one,
                        "groups_in_one_program_max_relative_difference_after_3_updates": difference,
                        "batched_seed_updates_per_s_over_s1": (seeds as f64 / batched) / (1.0 / one),
                        "grouped_seed_updates_per_s_over_s1": (seeds as f64 / grouped) / (1.0 / one),
                        "groups_in_one_program_seed_updates_per_s_over_s1": (seeds as f64 / in_one) / (1.0 / one)})
                }
                BenchCommand::Backends { seeds, iters, only, precisions, in_process } => {
                    use crate::bench::backends::{bench_backends, bench_backends_isolated, candidates};
                    if let Some(unknown) = only.iter().flatten().find(|n| !candidates().iter().any(|c| &c.name == *n)) {
                        let names = candidates().into_iter().map(|c| c.name).collect::<Vec<_>>().join(", ");
                        anyhow::bail!("--only: no backend candidate named {unknown:?} (candidates: {names})");
                    }
                    if in_process {
                        bench_backends(&graphs::pjrt::Client::cpu()?, &seeds, iters, only.as_deref(), &precisions)?
                    } else {
                        bench_backends_isolated(&seeds, iters, only.as_deref(), &precisions)?
                    }
                }
                BenchCommand::Train(args) if args.variants().len() > 1 => crate::bench::bench_train_compare(&args)?,
                BenchCommand::Train(args) => crate::bench::bench_train(&args)?,
            };
            writeln!(Stdout, "{json}")?;
            Ok(())
        }
        Command::Env { command } => crate::env_cmd::run(command),
        Command::Sweep { command } => crate::sweep::main(command),
        Command::Report(args) => crate::report::main(args),
    }
}

/// A non-negative, finite number of seconds.
fn parse_seconds(s: &str) -> std::result::Result<f64, String> {
    match s.parse::<f64>() {
        Ok(x) if x.is_finite() && x >= 0.0 => Ok(x),
        _ => Err(format!("`{s}` is not a number of seconds (a number >= 0, e.g. 30 or 0.5)")),
    }
}

fn train(args: TrainArgs) -> Result<()> {
    let started = std::time::Instant::now();
    // First, so that a signal during start-up (compiling, loading) stops the run cleanly too.
    signals::install().context("cannot install the SIGINT/SIGTERM/SIGUSR1 handlers")?;
    let mut trainer = match &args.resume {
        Some(dir) => {
            if (ConfigOverrides { steps: None, ..args.overrides.clone() }) != ConfigOverrides::default() {
                anyhow::bail!("--resume continues a run with the config it was started with: only --steps may be given with it (remove the other config flags)");
            }
            Trainer::resume(dir, args.overrides.steps)?
        }
        None => {
            let cfg = resolve(args.config.as_deref(), &args.overrides)?;
            let dir = args.out.clone().unwrap_or_else(|| {
                let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
                PathBuf::from("runs").join(format!("{}_{}_{t}", cfg.algo.name(), cfg.env))
            });
            Trainer::new(cfg, &dir)?
        }
    };
    trainer.progress_bar = !args.quiet;
    trainer.progress_every_s = args.progress_every;
    trainer.tensorboard = args.tensorboard;
    if trainer.is_finished() {
        let (dir, step) = (trainer.dir().display(), trainer.step());
        eprintln!(
            "{dir} is finished at step {step}: nothing to do (extend it with --resume {dir} --steps N, N > {step})"
        );
    }
    let (loop_start, step0, updates0) = (std::time::Instant::now(), trainer.step(), trainer.updates());
    let summary = trainer.run()?;
    if !args.quiet && !trainer.is_finished() {
        let session = crate::train::Session {
            wall_s: started.elapsed().as_secs_f64(),
            loop_s: loop_start.elapsed().as_secs_f64(),
            steps: summary.steps - step0,
            updates: summary.updates - updates0,
            peak_rss_mib: crate::train::peak_rss_mib(),
        };
        let report = crate::train::end_of_run(trainer.config(), &summary, &session, trainer.dir());
        let _ = write!(std::io::stderr(), "{report}");
    }
    // An interrupted run's status (75: resumable) matters more than a closed stdout.
    let printed = writeln!(Stdout, "{}", serde_json::to_string(&summary)?);
    if summary.interrupted {
        let (signal, dir) = (summary.signal.clone().unwrap_or_else(|| "a signal".into()), trainer.dir().to_path_buf());
        return Err(Interrupted { signal, step: summary.steps, dir, resume_with: None }.into());
    }
    printed?;
    Ok(())
}
