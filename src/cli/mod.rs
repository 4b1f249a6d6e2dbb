//! Command-line interface: one file per subcommand. `main.rs` only parses and dispatches.
use clap::{Parser, Subcommand};

pub mod bundle;
pub mod check;
pub mod checkpoint_info;
pub mod complete;
pub mod devices;
pub mod diagnose;
pub mod eval;
pub mod eval_completion;
pub mod extract;
pub mod inspect;
pub mod model_info;
pub mod prepare;
pub mod reconstruct;
pub mod remesh;
pub mod render;
pub mod sample;
pub mod synth;
pub mod train;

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
    /// Dataset tools: procedural shapes, merging sharded manifests.
    Data {
        #[command(subcommand)]
        command: DataCommand,
    },
    /// Evaluate generated shapes against reference shapes: MMD / COV / 1-NNA with CD, EMD
    /// and LFD, JSD, and mesh-quality rates, in the paper's layout.
    Eval(eval::EvalArgs),
    /// Turn a folder of OBJ/PLY files or a ShapeNet root into a dataset (SDF, samples,
    /// PoNQ targets, occupancy points).
    Prepare(prepare::PrepareArgs),
    /// Print what a prepared dataset file holds.
    Inspect(inspect::InspectArgs),
    /// Show a checkpoint's config, metadata and tensors (dtype, shape, value statistics).
    CheckpointInfo(checkpoint_info::CheckpointInfoArgs),
    /// Remesh a mesh through its ground-truth PoNQ into a watertight, manifold,
    /// self-intersection-free mesh.
    Remesh(remesh::RemeshArgs),
    /// Check a mesh: closed, manifold, self-intersections, orientation, genus.
    ///
    /// Exit status: 0 when the mesh is a valid solid (closed, edge- and vertex-manifold,
    /// no self-intersection, no degenerate face, outward), 3 when it is not, 1 on an error
    /// (unreadable or malformed file), 2 on a usage error (a wrong flag or argument).
    Check(check::CheckArgs),
    /// Train a network: `train vae` (the PoNQ VAE) or `train diffusion` (the latent U-Net).
    Train {
        #[command(subcommand)]
        command: train::TrainCommand,
    },
    /// Reconstruct a mesh through a trained VAE into a watertight mesh (learned repair).
    Reconstruct(reconstruct::ReconstructArgs),
    /// Measure a trained VAE against its representation's ceiling: each loss term at the
    /// prediction and at the ground-truth PoNQ, point offsets, normal angles, occupancy,
    /// reconstructions and each term's share of the gradient, per category.
    Diagnose(diagnose::DiagnoseArgs),
    /// Parameter count and forward GFLOP per shape of each network of a config.
    ModelInfo(model_info::ModelInfoArgs),
    /// Render a shaded preview PNG of a mesh (views around it in a grid, ground shadow),
    /// headless on the GPU.
    Render(render::RenderArgs),
    /// Extract the watertight mesh of a PoNQ file: the published PoNQ code's tensors
    /// (safetensors or .npz: vstars, normals, quadrics, grid_scale) or a qemesh prepared
    /// shape; written float32-exact and checked on the written coordinates.
    Extract(extract::ExtractArgs),
    /// Make a generation bundle: the VAE's decoders and D_occ, the U-Net's EMA weights,
    /// the latent statistics, both configs and the category labels in one file.
    Bundle(bundle::BundleArgs),
    /// Generate meshes with a bundle (default: the shipped weights): noise -> sampler ->
    /// decoders -> PoNQ -> extraction; one float32-exact, checked mesh per sample,
    /// samples.json and contact_sheet.png.
    ///
    /// Exit status: 0 when every sample is a valid solid, 3 when one is not or has no
    /// surface (everything else is written), 1 on an error, 2 on a usage error.
    Sample(sample::SampleArgs),
    /// Complete a partial shape with a bundle: keep the latent cells the input gives,
    /// generate the rest (masked diffusion), N float32-exact, checked meshes in the
    /// input's frame, completions.json and a contact sheet.
    ///
    /// The frame: the networks work in the training frame of `prepare` (the whole shape's
    /// bounding box centred at the origin, its longest side scaled to 1.8, inside
    /// [-1, 1]^3). --bounds X0 Y0 Z0 X1 Y1 Z1 gives the whole shape's box in the input's
    /// units; --normalized says the input is in that frame already; without either, the
    /// input's own bounding box is taken for the whole shape's, with a warning (a part's
    /// box is smaller than the shape's). The outputs are written in the input's frame.
    ///
    /// The mask, on the latent grid (8^3 cells for the shipped weights, each 2/8 of the
    /// frame wide; BOX and VALUE are in the normalised frame): --keep BOX keeps the cells
    /// wholly inside the box; --keep-side AXIS>VALUE (or AXIS<VALUE) the cells wholly on
    /// that side of the plane; --keep-from-input (the default) the cells the input's
    /// surface passes through, less every cell within --margin cells of one that its open
    /// boundary (the cut) passes through, so that the encoding of the cut itself is
    /// regenerated. Kept cells are the encoded input's; at each reverse step they are
    /// replaced by it, noised to that step's level (RePaint).
    ///
    /// Exit status: 0 when every completion is a valid solid, 3 when one is not or has no
    /// surface (everything else is written), 1 on an error (nothing is written when the
    /// input, the mask or the bundle is wrong), 2 on a usage error.
    Complete(complete::CompleteArgs),
    /// Regenerate a region of a shape: keep every latent cell outside --region, generate
    /// N variants of the region (the machinery of `complete`, the other way round).
    ///
    /// --region X0 Y0 Z0 X1 Y1 Z1 is in the normalised frame of `prepare` ([-1, 1]^3; the
    /// input's own bounding box, centred, longest side 1.8, unless --bounds or
    /// --normalized say otherwise); every latent cell that overlaps it is regenerated.
    /// The variants are written in the input's frame.
    ///
    /// Exit status as for `complete`.
    Edit(complete::EditArgs),
    /// Score completions the shape-completion literature's way: test shapes cut by a plane
    /// at a fixed height (or with an octant removed), completed, and measured by UHD
    /// (fidelity), TMD (diversity), MMD-CD against the category's test split
    /// (plausibility) and validity (docs/evaluation.md).
    EvalCompletion(eval_completion::EvalCompletionArgs),
}

#[derive(Subcommand, Debug)]
pub enum DataCommand {
    /// Write procedural shapes of one category as OBJ files.
    Synth(synth::SynthArgs),
    /// Merge shard manifests (from `prepare --shard I/N`) into manifest.json and splits.
    Merge {
        /// The dataset folder holding manifest.shard-*-of-*.json.
        dir: std::path::PathBuf,
        /// Folder with train.txt / test.txt / val.txt to use instead of the hash split.
        #[arg(long)]
        split_lists: Option<std::path::PathBuf>,
    },
}

/// Run a parsed command line.
pub fn run(cli: Cli) -> crate::Result<()> {
    // A bad kernel switch is reported before any work starts.
    crate::ops::policy::check_env()?;
    match cli.command {
        Command::Devices(args) => devices::run(&args),
        Command::Data { command } => match command {
            DataCommand::Synth(args) => synth::run(args),
            DataCommand::Merge { dir, split_lists } => {
                prepare::run_merge(&dir, split_lists.as_deref())
            }
        },
        Command::Eval(args) => eval::run(args),
        Command::Prepare(args) => prepare::run_prepare(args),
        Command::Inspect(args) => inspect::run(args),
        Command::CheckpointInfo(args) => checkpoint_info::run(&args),
        Command::Remesh(args) => remesh::run(args),
        Command::Train { command } => train::run(command),
        Command::Reconstruct(args) => reconstruct::run(args),
        Command::Diagnose(args) => diagnose::run(args),
        Command::ModelInfo(args) => model_info::run(&args),
        Command::Check(args) => {
            if !check::run(args)? {
                // the report is already on stdout; the status tells scripts the verdict
                std::process::exit(check::EXIT_NOT_A_VALID_SOLID);
            }
            Ok(())
        }
        Command::Render(args) => render::run(args),
        Command::Extract(args) => extract::run(args),
        Command::Bundle(args) => bundle::run(&args),
        Command::Sample(args) => {
            if !sample::run(&args)? {
                std::process::exit(check::EXIT_NOT_A_VALID_SOLID);
            }
            Ok(())
        }
        Command::Complete(args) => {
            if !complete::run_complete(&args)? {
                std::process::exit(check::EXIT_NOT_A_VALID_SOLID);
            }
            Ok(())
        }
        Command::Edit(args) => {
            if !complete::run_edit(&args)? {
                std::process::exit(check::EXIT_NOT_A_VALID_SOLID);
            }
            Ok(())
        }
        Command::EvalCompletion(args) => eval_completion::run(&args),
    }
}
