//! Command-line interface: one file per subcommand. `main.rs` only parses and dispatches.
use clap::{Parser, Subcommand};

pub mod check;
pub mod remesh;
pub mod synth;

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
    /// Dataset tools: procedural shapes, merging sharded manifests.
    Data {
        #[command(subcommand)]
        command: DataCommand,
    },
    /// Remesh a mesh through its ground-truth PoNQ into a watertight, manifold,
    /// self-intersection-free mesh.
    Remesh(remesh::RemeshArgs),
    /// Check a mesh: closed, manifold, self-intersections, orientation, genus.
    Check(check::CheckArgs),
}

#[derive(Subcommand, Debug)]
pub enum DataCommand {
    /// Write procedural shapes of one category as OBJ files.
    Synth(synth::SynthArgs),
}

/// Run a parsed command line.
pub fn run(cli: Cli) -> crate::Result<()> {
    match cli.command {
        Command::Data { command } => match command {
            DataCommand::Synth(args) => synth::run(args),
        },
        Command::Remesh(args) => remesh::run(args),
        Command::Check(args) => check::run(args),
    }
}
