//! `qemesh reconstruct`: mesh → SDF → encoder (μ) → decoders → occupancy mask → PoNQ →
//! watertight mesh, in the input's coordinates. A learned repair of broken or open meshes.
use std::path::{Path, PathBuf};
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
    /// VAE weights: RUN_DIR/vae.safetensors from `train vae`, one of its checkpoints, or
    /// a generation bundle that holds the encoder (what `qemesh bundle` writes; older
    /// bundles without one are refused, saying so).
    #[arg(long)]
    pub weights: PathBuf,
    /// Input mesh (.obj or .ply), in any frame; it need not be closed. Or a folder: every
    /// .obj / .ply in it (and its subfolders) in one run, the networks loaded once.
    #[arg(long)]
    pub input: PathBuf,
    /// Output mesh (.obj or .ply); for a folder --input, a folder that gets the same
    /// relative paths with the extension .obj.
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
    let gpu = Gpu::new()?;
    let vae = load_reconstruction_vae(&gpu, &args.weights)?;
    if !args.input.is_dir() {
        return print_lines(&reconstruct_one(&gpu, &vae, &args.input, &args.output, &args)?.0);
    }
    let mut inputs = Vec::new();
    mesh_files(&args.input, &mut inputs)?;
    if inputs.is_empty() {
        return Err(Error::input(format!(
            "{}: no .obj or .ply file in this folder",
            args.input.display()
        )));
    }
    let t = Instant::now();
    let (mut valid, mut failed) = (0usize, Vec::new());
    for input in &inputs {
        let rel = input.strip_prefix(&args.input).unwrap_or(input);
        let output = args.output.join(rel).with_extension("obj");
        if let Some(dir) = output.parent() {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
        match reconstruct_one(&gpu, &vae, input, &output, &args) {
            Ok((lines, is_valid)) => {
                valid += is_valid as usize;
                print_lines(&lines)?;
            }
            Err(e) => {
                eprintln!("{}: {e}", input.display());
                failed.push(input.display().to_string());
            }
        }
    }
    println!(
        "reconstructed {} of {} meshes into {} in {:.1} s; {valid} valid solids",
        inputs.len() - failed.len(),
        inputs.len(),
        args.output.display(),
        t.elapsed().as_secs_f64()
    );
    if failed.is_empty() {
        Ok(())
    } else {
        Err(Error::input(format!(
            "{} of {} inputs failed (named above): {}",
            failed.len(),
            inputs.len(),
            failed.join(", ")
        )))
    }
}

/// The VAE of a VAE file, or of a bundle that has the encoder.
pub fn load_reconstruction_vae(gpu: &Gpu, path: &Path) -> Result<crate::model::Vae> {
    let ck = crate::nn::Checkpoint::read(path)?;
    if ck.metadata.get("kind").map(String::as_str) != Some(crate::model::bundle::KIND_BUNDLE) {
        return load_vae(gpu, path);
    }
    let bundle = crate::model::bundle::Bundle::from_checkpoint(gpu, &ck)?;
    bundle.require_encoder("`reconstruct`")?;
    Ok(bundle.vae)
}

/// The .obj and .ply files under `dir`, sorted.
fn mesh_files(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            mesh_files(&p, out)?;
        } else if matches!(
            p.extension()
                .and_then(|e| e.to_str())
                .map(str::to_ascii_lowercase)
                .as_deref(),
            Some("obj" | "ply")
        ) {
            out.push(p);
        }
    }
    Ok(())
}

/// Reconstruct one mesh; the report lines, and whether the written mesh is a valid solid.
fn reconstruct_one(
    gpu: &Gpu,
    vae: &crate::model::Vae,
    input: &Path,
    output: &Path,
    args: &ReconstructArgs,
) -> Result<(Vec<String>, bool)> {
    let t = Instant::now();
    let cfg = vae.config.clone();
    let mesh = load_mesh(input)?;
    mesh.validate().map_err(|e| e.in_file(input))?;
    let mut popts = PrepareOptions {
        resolution: cfg.grid_n,
        seed: args.seed,
        ..Default::default()
    };
    popts.targets.k = cfg.k;
    let source = input.display().to_string();
    let (record, _) =
        prepare_mesh(mesh, "input", &source, None, &popts).map_err(|e| e.in_file(input))?;
    let ms_prepare = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    let band = (SDF_INPUT_BAND_CELLS * Grid::new(cfg.grid_n).h()) as f32;
    let sdf: Vec<f32> = record
        .sdf
        .iter()
        .map(|v| v.clamp(-band, band) / band)
        .collect();
    let m = cfg.grid_n + 1;
    let x = Tensor::from_vec(gpu, &[1, 1, m, m, m], sdf)?;
    let (mu, _) = vae.encode(&x, &Ctx::eval())?;
    let decoded = bridge::decode(vae, &mu)?.remove(0);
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
    let check = crate::ponq::snap::write_solid(output, &out)?.check;
    let lines = vec![
        format!(
            "{} -> {} ({} active cells of {}³, K = {})",
            input.display(),
            output.display(),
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
    ];
    Ok((lines, check.is_valid_solid()))
}
