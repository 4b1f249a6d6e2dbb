//! The checkpoint files of the models, as inference and training both read them: the
//! metadata that says what a file is (its kind), the loaders of the VAE and U-Net files
//! (weights files and training checkpoints alike), and the metadata the diffusion files
//! carry. Training writes these files; everything that only reads them (the bundle, the
//! generator, `reconstruct`, `diagnose`) stays below `train`.
use std::collections::BTreeMap;
use std::path::Path;

use crate::gpu::Gpu;
use crate::model::config::UnetConfig;
use crate::model::latents::LatentStats;
use crate::model::unet::Unet;
use crate::model::{Vae, VaeConfig};
use crate::nn::Checkpoint;
use crate::tensor::Tensor;
use crate::{Error, Result};

/// Metadata keys of a VAE training checkpoint.
pub const KIND_KEY: &str = "kind";
pub const KIND_VAE_TRAIN: &str = "vae-train";
/// The weights-only file `train vae` writes beside its checkpoints.
pub const KIND_VAE: &str = "vae";
/// A U-Net training checkpoint.
pub const KIND_DIFFUSION_TRAIN: &str = "diffusion-train";
/// The EMA-weights file `train diffusion` writes beside its checkpoints (what `bundle` reads).
pub const KIND_DIFFUSION: &str = "diffusion";
/// Metadata key of a training checkpoint whose `ema.*` tensors are the weight average:
/// the updates it has had.
pub const EMA_UPDATES_KEY: &str = "ema_updates";

/// A metadata value of a checkpoint, parsed, with an error naming the file and key.
pub fn meta_value<T: std::str::FromStr>(ck: &Checkpoint, key: &str) -> Result<T> {
    ck.metadata
        .get(key)
        .ok_or_else(|| Error::bad_file(&ck.path, format!("metadata key {key:?} is missing")))?
        .parse()
        .map_err(|_| Error::bad_file(&ck.path, format!("metadata key {key:?} is malformed")))
}

/// The architecture part of a config (what must match to load weights).
fn architecture(cfg: &VaeConfig) -> serde_json::Value {
    let mut v = serde_json::to_value(cfg).expect("plain JSON");
    if let Some(o) = v.as_object_mut() {
        o.remove("train");
        o.remove("loss");
        o.remove("name");
    }
    v
}

/// Check that a checkpoint's config has this config's architecture.
pub fn check_same_architecture(ck: &Checkpoint, cfg: &VaeConfig) -> Result<VaeConfig> {
    let text = ck
        .config
        .as_deref()
        .ok_or_else(|| Error::bad_file(&ck.path, "no config in the checkpoint metadata"))?;
    let theirs =
        VaeConfig::from_json(text).map_err(|e| Error::bad_file(&ck.path, e.to_string()))?;
    if architecture(&theirs) != architecture(cfg) {
        return Err(Error::bad_file(
            &ck.path,
            format!(
                "its network (config {}) differs from the requested config {}: \
                 grid {} vs {}, K {} vs {}, latent {}×{}³ vs {}×{}³ or layer widths",
                theirs.name,
                cfg.name,
                theirs.grid_n,
                cfg.grid_n,
                theirs.k,
                cfg.k,
                theirs.latent_channels,
                theirs.latent_n,
                cfg.latent_channels,
                cfg.latent_n
            ),
        ));
    }
    Ok(theirs)
}

/// Load a VAE from a weights file or checkpoint (the config comes from the file). A
/// training checkpoint of a run with a weight average loads the averaged weights, which
/// are what its validation measured and what `vae.safetensors` holds.
pub fn load_vae(gpu: &Gpu, path: &Path) -> Result<Vae> {
    let ck = Checkpoint::read(path)?;
    let text = ck
        .config
        .as_deref()
        .ok_or_else(|| Error::bad_file(path, "no config in the metadata: not a qemesh VAE file"))?;
    let cfg = VaeConfig::from_json(text).map_err(|e| Error::bad_file(path, e.to_string()))?;
    let vae = Vae::new(gpu, &cfg, 0)?;
    let averaged = ck.metadata.get(KIND_KEY).map(String::as_str) == Some(KIND_VAE_TRAIN)
        && ck.metadata.contains_key(EMA_UPDATES_KEY);
    if averaged {
        let named: Vec<(String, crate::tensor::Tensor)> = vae
            .store
            .named_tensors()
            .into_iter()
            .map(|(n, t)| (format!("ema.{n}"), t))
            .collect();
        let targets: Vec<(&str, &crate::tensor::Tensor)> =
            named.iter().map(|(n, t)| (n.as_str(), t)).collect();
        ck.load_tensors(&targets, false)?;
    } else {
        vae.store.load_from(&ck, false)?;
    }
    Ok(vae)
}

/// Metadata every diffusion file carries: latent shape, statistics, labels.
pub fn latent_metadata(
    unet: &Unet,
    stats: &LatentStats,
    labels: &[String],
) -> BTreeMap<String, String> {
    let mut m = BTreeMap::new();
    m.insert("latent_channels".into(), unet.latent_channels.to_string());
    m.insert("latent_n".into(), unet.latent_n.to_string());
    m.insert("latent_stats".into(), stats.to_json());
    m.insert(
        "labels".into(),
        serde_json::to_string(labels).expect("plain JSON"),
    );
    m
}

/// A U-Net as a diffusion file describes it (config, latent shape, labels), and the
/// statistics; its parameters are not loaded.
pub fn unet_from_file(gpu: &Gpu, ck: &Checkpoint) -> Result<(Unet, LatentStats, Vec<String>)> {
    let text = ck
        .config
        .as_deref()
        .ok_or_else(|| Error::bad_file(&ck.path, "no config: not a qemesh diffusion file"))?;
    let cfg = UnetConfig::from_json(text).map_err(|e| Error::bad_file(&ck.path, e.to_string()))?;
    let c: usize = meta_value(ck, "latent_channels")?;
    let n: usize = meta_value(ck, "latent_n")?;
    let stats = LatentStats::from_json(
        ck.metadata
            .get("latent_stats")
            .ok_or_else(|| Error::bad_file(&ck.path, "no latent statistics"))?,
        &ck.path,
    )?;
    let labels: Vec<String> = serde_json::from_str(
        ck.metadata
            .get("labels")
            .ok_or_else(|| Error::bad_file(&ck.path, "no labels"))?,
    )
    .map_err(|e| Error::bad_file(&ck.path, format!("labels: {e}")))?;
    if stats.min.len() != c {
        return Err(Error::bad_file(
            &ck.path,
            format!(
                "statistics of {} channels for a {c}-channel latent",
                stats.min.len()
            ),
        ));
    }
    Ok((Unet::new(gpu, &cfg, c, n, labels.len(), 0)?, stats, labels))
}

/// Load the EMA-weights file `RUN_DIR/diffusion.safetensors` (or a training checkpoint's
/// EMA shadows).
pub fn load_diffusion(gpu: &Gpu, path: &Path) -> Result<(Unet, LatentStats, Vec<String>)> {
    let ck = Checkpoint::read(path)?;
    let (unet, stats, labels) = unet_from_file(gpu, &ck)?;
    match ck.metadata.get("kind").map(String::as_str) {
        Some(KIND_DIFFUSION) => {
            unet.store.load_from(&ck, false)?;
        }
        Some(KIND_DIFFUSION_TRAIN) => {
            let named: Vec<(String, Tensor)> = unet
                .store
                .named_tensors()
                .into_iter()
                .map(|(n, t)| (format!("ema.{n}"), t))
                .collect();
            let targets: Vec<(&str, &Tensor)> =
                named.iter().map(|(n, t)| (n.as_str(), t)).collect();
            ck.load_tensors(&targets, false)?;
        }
        _ => return Err(Error::bad_file(path, "not a qemesh diffusion file")),
    }
    Ok((unet, stats, labels))
}
