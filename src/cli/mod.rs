//! Command-line interface: one file per subcommand. `main.rs` only parses and dispatches.
use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(name = "qemesh", version, about = "Watertight 3D mesh generation with PoNQ (QEMesh)")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {}

/// Run a parsed command line.
pub fn run(cli: Cli) -> crate::Result<()> {
    match cli.command {}
}
