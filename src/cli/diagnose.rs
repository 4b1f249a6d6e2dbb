//! `qemesh diagnose`: a trained VAE against its representation's ceiling (`train::diagnose`).
use std::path::PathBuf;

use crate::gpu::Gpu;
use crate::train::diagnose::{diagnose, format_report, DiagnoseOptions};
use crate::train::vae::load_vae;
use crate::{Error, Result};

#[derive(clap::Args, Debug)]
pub struct DiagnoseArgs {
    /// VAE weights: RUN_DIR/vae.safetensors from `train vae`, or one of its checkpoints.
    #[arg(long)]
    pub weights: PathBuf,
    /// Prepared dataset folder (from `prepare`) at the VAE's resolution and K.
    #[arg(long)]
    pub data: PathBuf,
    /// Which split to measure.
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Shapes per category, the first of each in the split's sorted order.
    #[arg(long, default_value_t = 8)]
    pub shapes: usize,
    /// Shapes in the batch whose per-term gradient norms are measured (0: skip).
    #[arg(long, default_value_t = 8)]
    pub gradient_batch: usize,
    /// Surface samples of the reconstruction metrics.
    #[arg(long, default_value_t = 20_000)]
    pub metric_samples: usize,
    /// Also write the whole report (every shape's figures) as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Seed of the sample subsets (the training batches' surface samples and query points).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

pub fn run(args: DiagnoseArgs) -> Result<()> {
    if args.shapes == 0 {
        return Err(Error::config("--shapes must be at least 1"));
    }
    let gpu = Gpu::new()?;
    let vae = load_vae(&gpu, &args.weights)?;
    let mut d = diagnose(
        &vae,
        &args.data,
        &args.split,
        &DiagnoseOptions {
            per_category: args.shapes,
            gradient_batch: args.gradient_batch,
            metric_samples: args.metric_samples,
            seed: args.seed,
        },
    )?;
    d.weights = args.weights.display().to_string();
    print!("{}", format_report(&d));
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&d).expect("plain data");
        crate::error::write_atomic(path, text.as_bytes())?;
        println!("wrote {}", path.display());
    }
    Ok(())
}
