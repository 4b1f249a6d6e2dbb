//! `qemesh bundle`: one generation file from a trained VAE and a trained diffusion U-Net
//! (see `model::bundle`).
use std::path::PathBuf;

use crate::gpu::Gpu;
use crate::model::bundle::write_bundle;
use crate::Result;

#[derive(clap::Args, Debug)]
pub struct BundleArgs {
    /// VAE weights: RUN_DIR/vae.safetensors of `train vae` (or one of its checkpoints).
    /// Its encoder is left out of the bundle.
    #[arg(long)]
    pub vae: PathBuf,
    /// Diffusion weights: RUN_DIR/diffusion.safetensors of `train diffusion` (its EMA), or
    /// one of its checkpoints (whose EMA shadows are taken).
    #[arg(long)]
    pub diffusion: PathBuf,
    /// The bundle to write, e.g. weights/chair.safetensors (folders are created).
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: &BundleArgs) -> Result<()> {
    let gpu = Gpu::new()?;
    let s = write_bundle(&gpu, &args.vae, &args.diffusion, &args.out)?;
    println!(
        "{}: VAE {} decoders + D_occ ({} tensors, {} values; {} encoder tensors left out), \
         U-Net {} EMA ({} tensors, {} values), latent {}×{}³, {}",
        args.out.display(),
        s.vae_config,
        s.vae_tensors,
        s.vae_values,
        s.encoder_tensors_dropped,
        s.unet_config,
        s.unet_tensors,
        s.unet_values,
        s.latent.0,
        s.latent.1,
        if s.labels.is_empty() {
            "unconditional".to_string()
        } else {
            format!("categories {}", s.labels.join(", "))
        }
    );
    Ok(())
}
