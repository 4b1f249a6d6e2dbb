//! The generation bundle's file format: one safetensors file with everything `sample`,
//! `complete` and `edit` need — the VAE (its encoder, field decoders and D_occ), the
//! U-Net's EMA weights, the latent statistics, both configs and the category labels —
//! written by [`write_bundle`] and read by [`Bundle::load`]. The pipeline that generates
//! meshes from a loaded bundle is [`crate::model::generate`].
//!
//! On disk: tensors `vae.<name>` (every VAE parameter) and `unet.<name>`. Bundles written
//! before the encoder was kept have no `vae.encoder.*` tensors: they still sample, and
//! what needs the encoder says that it is missing ([`Bundle::require_encoder`];
//! [`crate::model::rebundle::add_encoder`] makes a new file with it). Metadata `kind = "bundle"`, `latent_channels`,
//! `latent_n`, `latent_stats`, `labels`, and where the parts came from; the config entry
//! is `{"vae": VaeConfig, "unet": UnetConfig}`. `qemesh checkpoint-info` shows all of it.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::gpu::Gpu;
use crate::model::config::UnetConfig;
use crate::model::diffusion::Sampler;
use crate::model::files::{latent_metadata, load_diffusion};
use crate::model::latents::LatentStats;
use crate::model::unet::Unet;
use crate::model::vae::ENCODER_PREFIX;
use crate::model::{Vae, VaeConfig};
use crate::nn::Checkpoint;
use crate::tensor::{no_grad, Tensor};
use crate::{Error, Result};

pub const KIND_BUNDLE: &str = "bundle";
/// Name prefixes of the two networks' tensors in a bundle.
pub const VAE_PREFIX: &str = "vae.";
pub const UNET_PREFIX: &str = "unet.";
/// Missing tensor names listed per part in a load error (the count is always given).
const LIST_MISSING: usize = 6;

/// The bundle's config entry.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BundleConfig {
    pub vae: VaeConfig,
    pub unet: UnetConfig,
}

/// A loaded generation bundle.
#[derive(Debug)]
pub struct Bundle {
    pub path: PathBuf,
    /// The VAE with its field decoders and D_occ loaded, and its encoder where the file
    /// has one ([`Bundle::has_encoder`]; otherwise the encoder's parameters keep their
    /// initial values and must not be used).
    pub vae: Vae,
    /// Whether the file holds the VAE's encoder (bundles made before it was kept do not).
    pub has_encoder: bool,
    /// The U-Net with the EMA weights of its training run.
    pub unet: Unet,
    pub stats: LatentStats,
    /// Category labels of a conditional U-Net (label i is row i of its embedding); empty
    /// for an unconditional one.
    pub labels: Vec<String>,
    /// The file's metadata (sources, steps, ...).
    pub metadata: BTreeMap<String, String>,
}

/// What `write_bundle` put in the file.
#[derive(Clone, Debug, PartialEq)]
pub struct BundleSummary {
    pub vae_config: String,
    pub unet_config: String,
    pub vae_tensors: usize,
    pub vae_values: usize,
    /// Of `vae_tensors`, the encoder's (kept so that the bundle can encode meshes).
    pub encoder_tensors: usize,
    pub unet_tensors: usize,
    pub unet_values: usize,
    pub labels: Vec<String>,
    pub latent: (usize, usize),
}

/// The file kind in a checkpoint's metadata, described for error messages.
fn kind_of(ck: &Checkpoint) -> Option<&str> {
    ck.metadata
        .get(crate::model::files::KIND_KEY)
        .map(String::as_str)
}

/// Check that `ck` (given as `--vae`) is a VAE weights file or training checkpoint.
fn check_vae_kind(ck: &Checkpoint) -> Result<()> {
    use crate::model::files::{KIND_DIFFUSION, KIND_DIFFUSION_TRAIN};
    use crate::model::files::{KIND_VAE, KIND_VAE_TRAIN};
    match kind_of(ck) {
        Some(KIND_VAE) | Some(KIND_VAE_TRAIN) => Ok(()),
        Some(KIND_DIFFUSION) | Some(KIND_DIFFUSION_TRAIN) => Err(Error::bad_file(
            &ck.path,
            "is a diffusion file, not a VAE: --vae takes RUN_DIR/vae.safetensors of `train vae`",
        )),
        Some(KIND_BUNDLE) => Err(Error::bad_file(
            &ck.path,
            "is already a generation bundle, not a VAE",
        )),
        other => Err(Error::bad_file(
            &ck.path,
            format!("not a qemesh VAE file (metadata kind {other:?})"),
        )),
    }
}

/// Check that `ck` (given as `--diffusion`) is a diffusion file.
fn check_diffusion_kind(ck: &Checkpoint) -> Result<()> {
    use crate::model::files::{KIND_DIFFUSION, KIND_DIFFUSION_TRAIN};
    use crate::model::files::{KIND_VAE, KIND_VAE_TRAIN};
    match kind_of(ck) {
        Some(KIND_DIFFUSION) | Some(KIND_DIFFUSION_TRAIN) => Ok(()),
        Some(KIND_VAE) | Some(KIND_VAE_TRAIN) => Err(Error::bad_file(
            &ck.path,
            "is a VAE file, not a diffusion model: --diffusion takes RUN_DIR/diffusion.safetensors \
             of `train diffusion`",
        )),
        Some(KIND_BUNDLE) => Err(Error::bad_file(
            &ck.path,
            "is already a generation bundle, not a diffusion model",
        )),
        other => Err(Error::bad_file(
            &ck.path,
            format!("not a qemesh diffusion file (metadata kind {other:?})"),
        )),
    }
}

/// Build a bundle from a VAE (weights file or training checkpoint) and a diffusion file
/// (`RUN_DIR/diffusion.safetensors`, or a training checkpoint, whose EMA shadows are
/// taken), and write it to `out` (atomically; parent folders are created).
pub fn write_bundle(
    gpu: &Gpu,
    vae_path: &Path,
    diffusion_path: &Path,
    out: &Path,
) -> Result<BundleSummary> {
    let _g = no_grad();
    let vae_ck = Checkpoint::read(vae_path)?;
    check_vae_kind(&vae_ck)?;
    let text = vae_ck
        .config
        .as_deref()
        .ok_or_else(|| Error::bad_file(vae_path, "no config: not a qemesh VAE file"))?;
    let vcfg = VaeConfig::from_json(text).map_err(|e| Error::bad_file(vae_path, e.to_string()))?;
    let vae = Vae::new(gpu, &vcfg, 0)?;
    vae.store.load_from(&vae_ck, false)?;
    check_diffusion_kind(&Checkpoint::read(diffusion_path)?)?;
    let (unet, stats, labels) = load_diffusion(gpu, diffusion_path)?;
    if (vcfg.latent_channels, vcfg.latent_n) != (unet.latent_channels, unet.latent_n) {
        return Err(Error::config(format!(
            "{} decodes {}×{}³ latents but {} was trained on {}×{}³ latents: not a pair",
            vae_path.display(),
            vcfg.latent_channels,
            vcfg.latent_n,
            diffusion_path.display(),
            unet.latent_channels,
            unet.latent_n
        )));
    }
    let all = vae.store.named_tensors();
    let encoder_tensors = all
        .iter()
        .filter(|(n, _)| n.starts_with(ENCODER_PREFIX))
        .count();
    let vae_t: Vec<(String, Tensor)> = all
        .into_iter()
        .map(|(n, t)| (format!("{VAE_PREFIX}{n}"), t))
        .collect();
    let unet_t: Vec<(String, Tensor)> = unet
        .store
        .named_tensors()
        .into_iter()
        .map(|(n, t)| (format!("{UNET_PREFIX}{n}"), t))
        .collect();
    let mut meta = latent_metadata(&unet, &stats, &labels);
    meta.insert("kind".into(), KIND_BUNDLE.into());
    let source = |p: &Path| p.display().to_string();
    meta.insert("vae_source".into(), source(vae_path));
    meta.insert("diffusion_source".into(), source(diffusion_path));
    if let Some(s) = vae_ck.metadata.get("step") {
        meta.insert("vae_step".into(), s.clone());
    }
    let dck_meta = Checkpoint::read(diffusion_path)?.metadata;
    if let Some(s) = dck_meta.get("step") {
        meta.insert("diffusion_step".into(), s.clone());
    }
    let config = serde_json::to_string(&BundleConfig {
        vae: vcfg.clone(),
        unet: unet.config.clone(),
    })
    .expect("plain JSON");
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    let named: Vec<(&str, &Tensor)> = vae_t
        .iter()
        .chain(&unet_t)
        .map(|(n, t)| (n.as_str(), t))
        .collect();
    crate::nn::checkpoint::save(out, &named, &config, &meta)?;
    let values = |v: &[(String, Tensor)]| v.iter().map(|(_, t)| t.numel()).sum();
    Ok(BundleSummary {
        vae_config: vcfg.name.clone(),
        unet_config: unet.config.name.clone(),
        vae_tensors: vae_t.len(),
        vae_values: values(&vae_t),
        encoder_tensors,
        unet_tensors: unet_t.len(),
        unet_values: values(&unet_t),
        labels,
        latent: (unet.latent_channels, unet.latent_n),
    })
}

/// "N missing: a, b, c, ..." for one part of a bundle.
fn describe_missing(part: &str, names: &[String]) -> String {
    let shown: Vec<&str> = names
        .iter()
        .take(LIST_MISSING)
        .map(String::as_str)
        .collect();
    let more = if names.len() > LIST_MISSING {
        format!(", and {} more", names.len() - LIST_MISSING)
    } else {
        String::new()
    };
    format!(
        "{} tensors of {part} are missing ({}{more})",
        names.len(),
        shown.join(", ")
    )
}

impl Bundle {
    /// Read a bundle; every tensor, config and statistic it needs is checked, and a load
    /// error names what is missing (or that the file is a VAE or diffusion file alone).
    pub fn load(gpu: &Gpu, path: impl AsRef<Path>) -> Result<Bundle> {
        Bundle::from_checkpoint(gpu, &Checkpoint::read(path)?)
    }

    /// [`Bundle::load`] from the bytes of a bundle file held in memory (the weights built
    /// into the binary); `name` stands for the file in errors.
    pub fn from_bytes(gpu: &Gpu, name: impl AsRef<Path>, bytes: &[u8]) -> Result<Bundle> {
        Bundle::from_checkpoint(gpu, &Checkpoint::from_bytes(name, bytes)?)
    }

    /// Build a bundle from a parsed file (the one path of [`Bundle::load`] and
    /// [`Bundle::from_bytes`]).
    pub fn from_checkpoint(gpu: &Gpu, ck: &Checkpoint) -> Result<Bundle> {
        let path = ck.path.as_path();
        let make = "make one with `qemesh bundle --vae RUN_DIR/vae.safetensors --diffusion \
                    RUN_DIR/diffusion.safetensors --out weights/NAME.safetensors`";
        match kind_of(ck) {
            Some(KIND_BUNDLE) => {}
            Some(k @ ("vae" | "vae-train")) => {
                return Err(Error::bad_file(
                    path,
                    format!("is a VAE file (kind {k}) without a diffusion model, not a generation bundle: {make}"),
                ))
            }
            Some(k @ ("diffusion" | "diffusion-train")) => {
                return Err(Error::bad_file(
                    path,
                    format!("is a diffusion file (kind {k}) without the VAE decoders, not a generation bundle: {make}"),
                ))
            }
            other => {
                return Err(Error::bad_file(
                    path,
                    format!("not a qemesh generation bundle (metadata kind {other:?}): {make}"),
                ))
            }
        }
        let text = ck
            .config
            .as_deref()
            .ok_or_else(|| Error::bad_file(path, "no config entry (the VAE and U-Net configs)"))?;
        let cfg: BundleConfig = serde_json::from_str(text)
            .map_err(|e| Error::bad_file(path, format!("the config entry: {e}")))?;
        cfg.vae
            .validate()
            .and_then(|_| cfg.unet.validate())
            .map_err(|e| Error::bad_file(path, e.to_string()))?;
        let meta = |k: &str| -> Result<&String> {
            ck.metadata
                .get(k)
                .ok_or_else(|| Error::bad_file(path, format!("metadata key {k:?} is missing")))
        };
        let c: usize = crate::model::files::meta_value(ck, "latent_channels")?;
        let n: usize = crate::model::files::meta_value(ck, "latent_n")?;
        let stats = LatentStats::from_json(meta("latent_stats")?, path)?;
        let labels: Vec<String> = serde_json::from_str(meta("labels")?)
            .map_err(|e| Error::bad_file(path, format!("labels: {e}")))?;
        if stats.min.len() != c || (cfg.vae.latent_channels, cfg.vae.latent_n) != (c, n) {
            return Err(Error::bad_file(
                path,
                format!(
                    "inconsistent latent shape: metadata {c}×{n}³, statistics of {} channels, \
                     VAE config {}×{}³",
                    stats.min.len(),
                    cfg.vae.latent_channels,
                    cfg.vae.latent_n
                ),
            ));
        }
        let vae = Vae::new(gpu, &cfg.vae, 0)?;
        let unet = Unet::new(gpu, &cfg.unet, c, n, labels.len(), 0)?;
        let (encoder_named, vae_named): (Vec<(String, Tensor)>, Vec<(String, Tensor)>) = vae
            .store
            .named_tensors()
            .into_iter()
            .map(|(name, t)| (format!("{VAE_PREFIX}{name}"), t))
            .partition(|(name, _)| name[VAE_PREFIX.len()..].starts_with(ENCODER_PREFIX));
        let unet_named: Vec<(String, Tensor)> = unet
            .store
            .named_tensors()
            .into_iter()
            .map(|(name, t)| (format!("{UNET_PREFIX}{name}"), t))
            .collect();
        let missing = |v: &[(String, Tensor)]| -> Vec<String> {
            v.iter()
                .filter(|(name, _)| !ck.tensors.contains_key(name))
                .map(|(name, _)| name.clone())
                .collect()
        };
        let (mv, mu, me) = (
            missing(&vae_named),
            missing(&unet_named),
            missing(&encoder_named),
        );
        // no encoder tensor at all: a bundle from before the encoder was kept
        let has_encoder = me.len() < encoder_named.len();
        if !mv.is_empty() || !mu.is_empty() || (has_encoder && !me.is_empty()) {
            let mut parts = Vec::new();
            if !mv.is_empty() {
                parts.push(describe_missing("the VAE decoders and D_occ", &mv));
            }
            if !mu.is_empty() {
                parts.push(describe_missing("the U-Net", &mu));
            }
            if has_encoder && !me.is_empty() {
                parts.push(describe_missing("the VAE encoder", &me));
            }
            return Err(Error::bad_file(path, parts.join("; ")));
        }
        let encoder_part: &[(String, Tensor)] = if has_encoder { &encoder_named } else { &[] };
        let targets: Vec<(&str, &Tensor)> = vae_named
            .iter()
            .chain(encoder_part)
            .chain(&unet_named)
            .map(|(name, t)| (name.as_str(), t))
            .collect();
        // strict: a tensor no network has means a mixed-up or foreign file
        ck.load_tensors(&targets, true)?;
        Ok(Bundle {
            path: path.to_path_buf(),
            vae,
            has_encoder,
            unet,
            stats,
            labels,
            metadata: ck.metadata.clone(),
        })
    }

    /// An error naming the file when the bundle has no encoder; `what` is what needed it.
    pub fn require_encoder(&self, what: &str) -> Result<()> {
        if self.has_encoder {
            return Ok(());
        }
        Err(Error::bad_file(
            &self.path,
            format!(
                "this bundle has no encoder, which {what} needs (it was made before `qemesh \
                 bundle` kept the encoder; it still samples). Add the encoder of the VAE it \
                 was made from: `qemesh bundle --from {} --vae RUN_DIR/vae.safetensors --out \
                 NEW.safetensors`",
                self.path.display()
            ),
        ))
    }

    /// The U-Net evaluations per sample of `sampler` on this bundle's noise schedule (an
    /// error for a sampler the schedule does not allow, such as more steps than T).
    pub fn sampler_steps(&self, sampler: &Sampler) -> Result<usize> {
        let schedule = crate::model::diffusion::Schedule::from_config(&self.unet.config.diffusion);
        Ok(sampler.plan(&schedule)?.len())
    }

    /// The U-Net label of `category` (`None`: unconditional — the null label of a
    /// conditional model); an error names the known categories.
    pub fn label(&self, category: Option<&str>) -> Result<Option<usize>> {
        match (category, self.labels.is_empty()) {
            (None, true) => Ok(None),
            (None, false) => Ok(Some(self.unet.null_label())),
            (Some(c), true) => Err(Error::input(format!(
                "{}: the model is unconditional (trained without categories); leave out \
                 --category {c}",
                self.path.display()
            ))),
            (Some(c), false) => self
                .labels
                .iter()
                .position(|l| l == c)
                .map(Some)
                .ok_or_else(|| {
                    Error::input(format!(
                        "{}: unknown category {c:?}; this model knows {}",
                        self.path.display(),
                        self.labels.join(", ")
                    ))
                }),
        }
    }
}
