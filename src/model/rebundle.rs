//! A new bundle from an existing one plus the encoder of the VAE it was made from
//! (`qemesh bundle --from OLD --vae VAE --out NEW`): for bundles written before `bundle`
//! kept the encoder, whose U-Net run folder may be gone. The VAE must be the bundle's:
//! the same config and, tensor for tensor, bitwise the same decoders and D_occ.
use std::path::Path;

use crate::gpu::Gpu;
use crate::model::bundle::{Bundle, BundleConfig, KIND_BUNDLE, VAE_PREFIX};
use crate::model::vae::ENCODER_PREFIX;
use crate::model::VaeConfig;
use crate::nn::Checkpoint;
use crate::{Error, Result};

/// What [`add_encoder`] wrote.
#[derive(Clone, Debug, PartialEq)]
pub struct AddEncoderSummary {
    pub encoder_tensors: usize,
    pub encoder_values: usize,
    /// Decoder and D_occ tensors found bitwise equal in both files.
    pub decoder_tensors_checked: usize,
    pub bytes_before: u64,
    pub bytes_after: u64,
}

/// Check that `vae` is the VAE `bundle` was made from: the same config, every `vae.*`
/// tensor of the bundle present in the VAE file with the same shape and bits.
fn check_same_decoders(bundle: &Checkpoint, cfg: &BundleConfig, vae: &Checkpoint) -> Result<usize> {
    let text = vae
        .config
        .as_deref()
        .ok_or_else(|| Error::bad_file(&vae.path, "no config: not a qemesh VAE file"))?;
    let vcfg = VaeConfig::from_json(text).map_err(|e| Error::bad_file(&vae.path, e.to_string()))?;
    let as_json = |c: &VaeConfig| serde_json::to_value(c).expect("plain JSON");
    if as_json(&vcfg) != as_json(&cfg.vae) {
        return Err(Error::bad_file(
            &vae.path,
            format!(
                "its VAE config ({}) differs from the one in {} ({}): not the VAE the bundle \
                 was made from",
                vcfg.name,
                bundle.path.display(),
                cfg.vae.name
            ),
        ));
    }
    let mut checked = 0;
    for (name, t) in &bundle.tensors {
        let Some(own) = name.strip_prefix(VAE_PREFIX) else {
            continue;
        };
        let same = vae.tensors.get(own).is_some_and(|v| {
            v.shape == t.shape
                && v.data.len() == t.data.len()
                && v.data
                    .iter()
                    .zip(&t.data)
                    .all(|(a, b)| a.to_bits() == b.to_bits())
        });
        if !same {
            return Err(Error::bad_file(
                &vae.path,
                format!(
                    "tensor {own} is missing or differs from {name} in {}: not the VAE the \
                     bundle was made from",
                    bundle.path.display()
                ),
            ));
        }
        checked += 1;
    }
    Ok(checked)
}

/// Write `out`: every tensor, the config and the metadata of the bundle `from`, plus the
/// encoder tensors of `vae` as `vae.encoder.*`. The result is loaded (on `gpu`) before it is
/// written, so a file that would not load is never written.
pub fn add_encoder(gpu: &Gpu, from: &Path, vae: &Path, out: &Path) -> Result<AddEncoderSummary> {
    let old = Checkpoint::read(from)?;
    if old.metadata.get("kind").map(String::as_str) != Some(KIND_BUNDLE) {
        return Err(Error::bad_file(
            from,
            "not a generation bundle: --from takes a bundle made by `qemesh bundle`",
        ));
    }
    let text = old
        .config
        .as_deref()
        .ok_or_else(|| Error::bad_file(from, "no config entry (the VAE and U-Net configs)"))?;
    let cfg: BundleConfig = serde_json::from_str(text)
        .map_err(|e| Error::bad_file(from, format!("the config entry: {e}")))?;
    let encoder_prefix = format!("{VAE_PREFIX}{ENCODER_PREFIX}");
    if old.tensors.keys().any(|k| k.starts_with(&encoder_prefix)) {
        return Err(Error::bad_file(from, "this bundle already has an encoder"));
    }
    let v = Checkpoint::read(vae)?;
    let checked = check_same_decoders(&old, &cfg, &v)?;
    let encoder: Vec<(String, &crate::nn::checkpoint::HostTensor)> = v
        .tensors
        .iter()
        .filter(|(n, _)| n.starts_with(ENCODER_PREFIX))
        .map(|(n, t)| (format!("{VAE_PREFIX}{n}"), t))
        .collect();
    if encoder.is_empty() {
        return Err(Error::bad_file(vae, "the VAE file has no encoder tensors"));
    }
    let mut tensors: Vec<(&str, &[usize], &[f32])> = old
        .tensors
        .iter()
        .map(|(n, t)| (n.as_str(), t.shape.as_slice(), t.data.as_slice()))
        .collect();
    tensors.extend(
        encoder
            .iter()
            .map(|(n, t)| (n.as_str(), t.shape.as_slice(), t.data.as_slice())),
    );
    let mut meta = old.metadata.clone();
    meta.insert("encoder_source".into(), vae.display().to_string());
    let bytes = crate::nn::checkpoint::to_bytes(&tensors, text, &meta)?;
    let loaded = Bundle::from_bytes(gpu, out, &bytes)?;
    if !loaded.has_encoder {
        return Err(Error::bad_file(
            vae,
            "its encoder tensors are not the config's encoder",
        ));
    }
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    crate::error::write_atomic(out, &bytes)?;
    let bytes_before = std::fs::metadata(from)
        .map_err(|e| Error::io(from, e))?
        .len();
    Ok(AddEncoderSummary {
        encoder_tensors: encoder.len(),
        encoder_values: encoder.iter().map(|(_, t)| t.data.len()).sum(),
        decoder_tensors_checked: checked,
        bytes_before,
        bytes_after: bytes.len() as u64,
    })
}
