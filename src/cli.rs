//! Command-line interface (clap derive).
use clap::{Parser, Subcommand};

/// moderate: deep-RL actor-critic agents on MuJoCo, every update step compiled by XLA.
#[derive(Parser)]
#[command(name = "moderate", version)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Benchmarks that print one JSON line of figures.
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
    /// Inspect, replay and benchmark environments.
    Env {
        #[command(subcommand)]
        command: crate::env_cmd::EnvCommand,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// The array library: donated-call overhead and a SAC-sized update against its matmuls.
    Graphs {
        /// Timed calls per measurement (three measurements, best kept).
        #[arg(long, default_value_t = 100)]
        iters: usize,
    },
}

/// Entry point of the binary: parse, run, map errors to an exit code.
pub fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Bench { command } => match command {
            BenchCommand::Graphs { iters } => {
                let client = graphs::pjrt::Client::cpu()?;
                println!("{}", crate::bench::bench_graphs(&client, iters)?);
                Ok(())
            }
        },
        Command::Env { command } => crate::env_cmd::run(command),
    }
}
