//! `qemesh bundle`: one generation file from a trained VAE and a trained diffusion U-Net
//! (see `model::bundle`), or an existing bundle plus the encoder of its VAE (see
//! `model::rebundle`).
use std::path::PathBuf;

use crate::gpu::Gpu;
use crate::model::bundle::write_bundle;
use crate::model::rebundle::add_encoder;
use crate::{Error, Result};

#[derive(clap::Args, Debug)]
pub struct BundleArgs {
    /// VAE weights: RUN_DIR/vae.safetensors of `train vae` (or one of its checkpoints).
    /// The whole VAE goes in: its decoders and D_occ to generate, its encoder for
    /// `complete`, `edit` and `reconstruct`. With --from: the VAE the bundle was made from,
    /// whose encoder is added.
    #[arg(long)]
    pub vae: PathBuf,
    /// Diffusion weights: RUN_DIR/diffusion.safetensors of `train diffusion` (its EMA), or
    /// one of its checkpoints (whose EMA shadows are taken).
    #[arg(long, required_unless_present = "from", conflicts_with = "from")]
    pub diffusion: Option<PathBuf>,
    /// An existing bundle without an encoder (made before bundles kept one): the new file
    /// is that bundle plus the encoder of --vae, whose config and decoders must be the
    /// bundle's, bit for bit.
    #[arg(long, value_name = "BUNDLE")]
    pub from: Option<PathBuf>,
    /// The bundle to write, e.g. weights/chair.safetensors (folders are created).
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: &BundleArgs) -> Result<()> {
    let gpu = Gpu::new()?;
    if let Some(from) = &args.from {
        let s = add_encoder(&gpu, from, &args.vae, &args.out)?;
        println!(
            "{}: {} plus the encoder of {} ({} tensors, {} values; {} decoder and D_occ tensors \
             checked bitwise equal); {} -> {} bytes ({:+})",
            args.out.display(),
            from.display(),
            args.vae.display(),
            s.encoder_tensors,
            s.encoder_values,
            s.decoder_tensors_checked,
            s.bytes_before,
            s.bytes_after,
            s.bytes_after as i64 - s.bytes_before as i64
        );
        return Ok(());
    }
    let diffusion = args
        .diffusion
        .as_ref()
        .ok_or_else(|| Error::config("--diffusion is needed (or --from BUNDLE)"))?;
    let s = write_bundle(&gpu, &args.vae, diffusion, &args.out)?;
    let bytes = std::fs::metadata(&args.out).map_or(0, |m| m.len());
    println!(
        "{}: VAE {} with its encoder ({} tensors, {} values, {} of them the encoder's), \
         U-Net {} EMA ({} tensors, {} values), latent {}×{}³, {}; {bytes} bytes",
        args.out.display(),
        s.vae_config,
        s.vae_tensors,
        s.vae_values,
        s.encoder_tensors,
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
