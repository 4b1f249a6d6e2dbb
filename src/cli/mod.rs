//! Command-line interface: one file per subcommand. `main.rs` only parses and dispatches.
use clap::{Parser, Subcommand};

pub mod checkpoint_info;
pub mod devices;

#[derive(Parser, Debug)]
#[command(
    name = "qemesh",
    version,
    about = "Watertight 3D mesh generation with PoNQ (QEMesh)"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// List the GPU adapters: name, backend, type, driver, key limits and features.
    Devices(devices::DevicesArgs),
    /// Show a checkpoint's config, metadata and tensors (dtype, shape, value statistics).
    CheckpointInfo(checkpoint_info::CheckpointInfoArgs),
}

/// Run a parsed command line.
pub fn run(cli: Cli) -> crate::Result<()> {
    match cli.command {
        Command::Devices(args) => devices::run(&args),
        Command::CheckpointInfo(args) => checkpoint_info::run(&args),
    }
}
