//! `moderate env ...`: commands for people who debug environments.
use clap::Subcommand;

/// Subcommands of `moderate env`.
#[derive(Subcommand, Debug)]
pub enum EnvCommand {
    /// List the known environment ids.
    List,
}

/// Run one `moderate env` subcommand.
pub fn run(cmd: EnvCommand) -> anyhow::Result<()> {
    match cmd {
        EnvCommand::List => Ok(()),
    }
}
