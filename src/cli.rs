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
    Bench,
    /// Inspect, replay and benchmark environments.
    Env {
        #[command(subcommand)]
        command: crate::env_cmd::EnvCommand,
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
        Command::Bench => Ok(()),
        Command::Env { command } => crate::env_cmd::run(command),
    }
}
