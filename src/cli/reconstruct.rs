//! `qemesh reconstruct`: mesh → SDF → encoder (μ) → decoders → occupancy mask → PoNQ →
//! watertight mesh, in the input's coordinates. A learned repair of broken or open meshes.
use std::path::PathBuf;
use std::time::Instant;

use super::remesh::{print_lines, summary_line};
use crate::data::batch::SDF_INPUT_BAND_CELLS;
use crate::data::prepare::{prepare_mesh, PrepareOptions};
use crate::geometry::io::load_mesh;
use crate::geometry::Grid;
use crate::gpu::Gpu;
use crate::model::bridge;
use crate::nn::Ctx;
use crate::ponq::extract::{extract, ExtractOptions};
use crate::ponq::metrics::{metrics_against, MetricOptions};
use crate::tensor::{no_grad, Tensor};
use crate::train::vae::{load_vae, reference_samples};
use crate::{Error, Result};

#[derive(clap::Args, Debug)]
pub struct ReconstructArgs {
    /// VAE weights: RUN_DIR/vae.safetensors from `train vae`, or one of its checkpoints.
    #[arg(long)]
    pub weights: PathBuf,
    /// Input mesh (.obj or .ply), in any frame; it need not be closed.
    #[arg(long)]
    pub input: PathBuf,
    /// Output mesh (.obj or .ply).
    #[arg(long)]
    pub output: PathBuf,
    /// Keep the output in the [-1, 1] frame instead of the input's coordinates.
    #[arg(long)]
    pub normalized: bool,
    /// Seed of the surface sampling used for the SDF signs and the Chamfer figure.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

pub fn run(args: ReconstructArgs) -> Result<()> {
    let _g = no_grad();
    let t = Instant::now();
    let gpu = Gpu::new()?;
    let vae = load_vae(&gpu, &args.weights)?;
    let cfg = vae.config.clone();
    let mesh = load_mesh(&args.input)?;
    mesh.validate().map_err(|e| e.in_file(&args.input))?;
    let mut popts = PrepareOptions {
        resolution: cfg.grid_n,
        seed: args.seed,
        ..Default::default()
    };
    popts.targets.k = cfg.k;
    let source = args.input.display().to_string();
    let (record, _) =
        prepare_mesh(mesh, "input", &source, None, &popts).map_err(|e| e.in_file(&args.input))?;
    let ms_prepare = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    let band = (SDF_INPUT_BAND_CELLS * Grid::new(cfg.grid_n).h()) as f32;
    let sdf: Vec<f32> = record
        .sdf
        .iter()
        .map(|v| v.clamp(-band, band) / band)
        .collect();
    let m = cfg.grid_n + 1;
    let x = Tensor::from_vec(&gpu, &[1, 1, m, m, m], sdf)?;
    let (mu, _) = vae.encode(&x, &Ctx::eval())?;
    let decoded = bridge::decode(&vae, &mu)?.remove(0);
    let ms_network = t.elapsed().as_secs_f64() * 1e3;
    if decoded.ponq.cells.is_empty() {
        return Err(Error::input(format!(
            "{}: the occupancy decoder found no surface cell (is the input a shape like the \
             training data, and are these trained weights?)",
            args.input.display()
        )));
    }
    let t = Instant::now();
    let (mut out, _) = extract(&decoded.ponq, &ExtractOptions::default());
    let ms_extract = t.elapsed().as_secs_f64() * 1e3;
    let metric = MetricOptions {
        samples: 50_000,
        ..Default::default()
    };
    let chamfer = metrics_against(
        &reference_samples(&record, 50_000),
        &out,
        &metric,
        args.seed,
    );
    if !args.normalized {
        record.meta.normalization.invert_mesh(&mut out);
    }
    // float32-exact as written, checked on exactly the written coordinates
    let check = crate::ponq::snap::write_solid(&args.output, &out)?.check;
    print_lines(&[
        format!(
            "{} -> {} ({} active cells of {}³, K = {})",
            args.input.display(),
            args.output.display(),
            decoded.ponq.cells.len(),
            cfg.grid_n,
            cfg.k
        ),
        format!("check: {}", summary_line(&check)),
        format!(
            "valid solid: {}",
            if check.is_valid_solid() { "yes" } else { "NO" }
        ),
        format!(
            "Chamfer (squared, both ways, [-1,1] frame) to the input's outer surface: {:.4e}; \
             normal consistency {:.4}; F-score@{} {:.4}",
            chamfer.chamfer, chamfer.normal_consistency, chamfer.f_threshold, chamfer.f_score
        ),
        format!(
            "time ms: prepare {ms_prepare:.0}, networks {ms_network:.0}, extraction {ms_extract:.0}"
        ),
    ])
}
