//! The generation bundle: one safetensors file with everything `sample`, `complete` and
//! `edit` need — the VAE (its encoder, field decoders and D_occ), the U-Net's EMA weights,
//! the latent statistics, both configs and the category labels — and the generator on top
//! of it: noise → sampler → de-normalise → decoders at every cell → PoNQ → extraction →
//! float32-exact, checked meshes.
//!
//! On disk: tensors `vae.<name>` (every VAE parameter) and `unet.<name>`. Bundles written
//! before the encoder was kept have no `vae.encoder.*` tensors: they still sample, and
//! what needs the encoder says that it is missing ([`Bundle::require_encoder`];
//! [`add_encoder`] makes a new file with it). Metadata `kind = "bundle"`, `latent_channels`,
//! `latent_n`, `latent_stats`, `labels`, and where the parts came from; the config entry
//! is `{"vae": VaeConfig, "unet": UnetConfig}`. `qemesh checkpoint-info` shows all of it.
use crate::time::Instant;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use serde::{Deserialize, Serialize};

use crate::geometry::Mesh;
use crate::gpu::Gpu;
use crate::model::bridge::{self, DecodedShape};
use crate::model::config::UnetConfig;
use crate::model::diffusion::{sample_from, sample_noise, slerp, ClipRange, Guidance, Sampler};
use crate::model::files::{latent_metadata, load_diffusion};
use crate::model::inpaint::{sample_inpaint, Inpaint, LatentMask, Resample};
use crate::model::latents::LatentStats;
use crate::model::unet::Unet;
use crate::model::vae::ENCODER_PREFIX;
use crate::model::{Vae, VaeConfig};
use crate::nn::Checkpoint;
use crate::ponq::check::MeshCheck;
use crate::ponq::extract::{extract, ExtractOptions};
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

/// How to generate.
#[derive(Clone, Debug)]
pub struct GenerateOptions {
    pub sampler: Sampler,
    pub seed: u64,
    /// A category of a conditional model (`None`: unconditional).
    pub category: Option<String>,
    /// Cycle a conditional model's categories over the samples: sample id `i` gets label
    /// `i mod L` (so a sample's category does not depend on its batch). Needs `category`
    /// `None` and a conditional model; [`interpolate`] refuses it.
    pub cycle_categories: bool,
    /// Samples per denoising batch.
    pub batch: usize,
    pub extract: ExtractOptions,
    /// Extract a batch on a second thread while the next batch is denoised and decoded.
    pub overlap: bool,
    /// Clip the sampler's estimate of x_0 to the training latents' range at every step
    /// ([`crate::model::diffusion::ClipRange`]).
    pub clip_x0: bool,
    /// Classifier-free guidance of a conditional model (`None`: the plain model).
    pub guidance: Option<Guidance>,
}

impl Default for GenerateOptions {
    fn default() -> Self {
        GenerateOptions {
            sampler: Sampler::Ddim {
                spacing: crate::model::diffusion::Spacing::Leading,
                steps: 50,
                eta: 0.0,
            },
            seed: 0,
            category: None,
            cycle_categories: false,
            batch: 4,
            extract: ExtractOptions::default(),
            overlap: true,
            clip_x0: true,
            guidance: None,
        }
    }
}

/// Figures of one generated sample (a row of samples.json). The denoising and decoding
/// times are the sample's batch's divided by its size; the extraction time is its own
/// (extraction, float32 snap and the exact check).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct SampleStats {
    pub seed: u64,
    pub id: u64,
    /// The slerp weight of an interpolation frame.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub weight: Option<f64>,
    pub category: Option<String>,
    pub active_cells: usize,
    pub vertices: usize,
    pub faces: usize,
    pub closed: bool,
    pub manifold: bool,
    pub self_intersecting: bool,
    pub valid: bool,
    pub ms_denoise: f64,
    pub ms_decode: f64,
    pub ms_extract: f64,
    /// Why there is no mesh (no active cell, an empty extraction).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

/// One generated sample.
#[derive(Clone, Debug)]
pub struct GeneratedShape {
    pub stats: SampleStats,
    /// The mesh in the [-1, 1] frame with float32 coordinates (snapped, repaired where
    /// snapping broke it, see [`crate::ponq::snap`]); `None` when there is no surface.
    pub mesh: Option<Mesh>,
    /// The exact check of exactly those coordinates.
    pub check: Option<MeshCheck>,
}

/// What a generation is doing (the main thread's stage: with overlapped extraction, the
/// previous batch is extracted while the next one is denoised).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum Stage {
    /// Not started yet (a job waiting for the GPU).
    Queued,
    /// Running the diffusion sampler: [`Progress::step`] of [`Progress::steps`].
    Denoising,
    /// Running the VAE's decoders on the denoised latents.
    Decoding,
    /// Extracting meshes from the decoded PoNQ (CPU) and checking them.
    Extracting,
    /// Every sample is finished.
    Done,
}

/// Where a generation stands: reported to the progress callback at every denoising step,
/// at each stage change and after each extracted batch.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub struct Progress {
    /// The current stage.
    pub stage: Stage,
    /// Denoising steps done in the current batch (0 outside [`Stage::Denoising`]).
    pub step: usize,
    /// The sampler's steps per batch.
    pub steps: usize,
    /// Samples finished (extracted) so far.
    pub finished: usize,
    /// Samples asked for.
    pub total: usize,
}

impl Progress {
    /// The progress of a generation of `total` samples that has not started.
    pub fn queued(total: usize, steps: usize) -> Progress {
        Progress {
            stage: Stage::Queued,
            step: 0,
            steps,
            finished: 0,
            total,
        }
    }

    /// The fraction done in [0, 1], counting each sample's denoising as its cost (decoding
    /// and extraction are counted as done with the sample).
    pub fn fraction(&self) -> f64 {
        if self.total == 0 {
            return 1.0;
        }
        let partial = match self.stage {
            Stage::Denoising if self.steps > 0 => self.step as f64 / self.steps as f64,
            _ => 0.0,
        };
        ((self.finished as f64 + partial) / self.total as f64).min(1.0)
    }
}

/// The progress callback. Returning an error (such as [`Error::Cancelled`]) stops the
/// generation at that point: its tensors are dropped and the error is returned (except at
/// [`Stage::Done`], when there is nothing left to stop).
pub type OnProgress<'a> = &'a mut dyn FnMut(Progress) -> Result<()>;

/// One decoded sample waiting for its extraction.
struct Pending {
    pub stats: SampleStats,
    pub decoded: DecodedShape,
}

fn extract_one(p: Pending, opts: &ExtractOptions) -> Result<GeneratedShape> {
    finish_sample(p.stats, &p.decoded, opts)
}

/// A decoded sample made a mesh, the one rule of every generation path (`sample`,
/// `complete`, the training's sample check): extract the PoNQ, snap it to float32 as it
/// will be written and judge that mesh. `stats` gets the mesh's figures, validity and
/// extraction time; a sample without a surface gets a note instead of a mesh.
pub fn finish_sample(
    stats: SampleStats,
    decoded: &DecodedShape,
    opts: &ExtractOptions,
) -> Result<GeneratedShape> {
    let t = Instant::now();
    let mut stats = stats;
    stats.active_cells = decoded.ponq.cells.len();
    let mut out = GeneratedShape {
        stats,
        mesh: None,
        check: None,
    };
    if decoded.ponq.cells.is_empty() {
        out.stats.note = Some("no active cell: D_occ found no surface".into());
    } else {
        let (mesh, _) = extract(&decoded.ponq, opts);
        if mesh.triangles.is_empty() {
            out.stats.note = Some("the extraction came out empty".into());
        } else {
            let s = crate::ponq::snap::snap_to_f32(&mesh)?;
            let c = &s.check;
            out.stats.vertices = c.vertices;
            out.stats.faces = c.faces;
            out.stats.closed = c.closed;
            out.stats.manifold = c.edge_manifold && c.vertex_manifold;
            out.stats.self_intersecting = c.self_intersecting;
            out.stats.valid = c.is_valid_solid();
            out.mesh = Some(s.mesh);
            out.check = Some(s.check);
        }
    }
    out.stats.ms_extract = t.elapsed().as_secs_f64() * 1e3;
    Ok(out)
}

/// Extract a batch; stops before the next sample once `stop` is set (the main thread
/// failed or was cancelled, so the rest would be thrown away).
fn extract_all(
    batch: Vec<Pending>,
    opts: &ExtractOptions,
    stop: &AtomicBool,
) -> Result<Vec<GeneratedShape>> {
    batch
        .into_iter()
        .map(|p| match stop.load(Ordering::Relaxed) {
            true => Err(Error::Cancelled),
            false => extract_one(p, opts),
        })
        .collect()
}

/// The denoised, de-normalised latents of one batch: `x_t` → sampler → statistics.
/// `noise_ids` key the per-step noise of stochastic samplers (see
/// [`crate::model::diffusion`]).
/// `labels`: the U-Net label of each row (`None`: an unconditional model). `clip_x0`: clip
/// the sampler's x̂_0 to the training latents' range at every step.
#[allow(clippy::too_many_arguments)]
pub fn denoise(
    bundle: &Bundle,
    sampler: &Sampler,
    labels: Option<&[usize]>,
    clip_x0: bool,
    guidance: Option<Guidance>,
    seed: u64,
    x_t: Tensor,
    noise_ids: &[u64],
    on_step: impl FnMut(usize, usize) -> Result<()>,
) -> Result<Tensor> {
    let clip = match clip_x0 {
        true => Some(ClipRange::of_latents(x_t.gpu(), &bundle.stats)?),
        false => None,
    };
    let x = sample_from(
        &bundle.unet,
        sampler,
        x_t,
        labels,
        clip.as_ref(),
        guidance,
        seed,
        noise_ids,
        on_step,
    )?;
    bundle.stats.denormalize(&x)
}

/// [`denoise`] with the cells of `mask` held to `known` (de-normalised latents, one row
/// per batch row) by the masked sampler of [`crate::model::inpaint`].
#[allow(clippy::too_many_arguments)]
pub fn denoise_masked(
    bundle: &Bundle,
    opts: &GenerateOptions,
    labels: Option<&[usize]>,
    known: &Tensor,
    mask: &LatentMask,
    resample: Resample,
    x_t: Tensor,
    noise_ids: &[u64],
    on_step: impl FnMut(usize, usize) -> Result<()>,
) -> Result<Tensor> {
    let gpu = x_t.gpu().clone();
    let clip = match opts.clip_x0 {
        true => Some(ClipRange::of_latents(&gpu, &bundle.stats)?),
        false => None,
    };
    let host = known.to_vec()?;
    let plane = bundle.unet.latent_n.pow(3);
    let normalized = Tensor::from_vec(
        &gpu,
        known.shape(),
        bundle.stats.normalize_host(&host, plane),
    )?;
    let inpaint = Inpaint {
        known: &normalized,
        mask,
        resample,
    };
    let x = sample_inpaint(
        &bundle.unet,
        &opts.sampler,
        x_t,
        &inpaint,
        labels,
        clip.as_ref(),
        opts.guidance,
        opts.seed,
        noise_ids,
        on_step,
    )?;
    bundle.stats.denormalize(&x)
}

/// What a masked batch keeps: the known latents (de-normalised, one row per batch row),
/// the mask and the resampling.
pub(crate) struct BatchInpaint {
    pub known: Tensor,
    pub mask: LatentMask,
    pub resample: Resample,
}

/// One batch to generate: its starting noise, its rows' labels and the stats rows it fills
/// (and what it keeps, for a masked generation).
pub(crate) struct BatchPlan {
    pub x_t: Tensor,
    pub noise_ids: Vec<u64>,
    pub labels: Option<Vec<usize>>,
    pub rows: Vec<SampleStats>,
    pub inpaint: Option<BatchInpaint>,
}

/// Denoise, decode and extract the batches `next_batch` hands out (`None`: done), with
/// `steps` sampler moves per batch (for the progress reports).
pub(crate) fn run_batches(
    bundle: &Bundle,
    opts: &GenerateOptions,
    total: usize,
    steps: usize,
    mut next_batch: impl FnMut(usize) -> Result<Option<BatchPlan>>,
    progress: OnProgress,
) -> Result<Vec<GeneratedShape>> {
    let _g = no_grad();
    let mut report = |stage: Stage, step: usize, finished: usize| {
        progress(Progress {
            stage,
            step,
            steps,
            finished,
            total,
        })
    };
    let mut done: Vec<GeneratedShape> = Vec::with_capacity(total);
    // Set when the main loop stops early, so the extraction thread does not finish a batch
    // nobody will read (the scope waits for it before returning).
    let stop = AtomicBool::new(false);
    std::thread::scope(|scope| -> Result<()> {
        let mut pending = None;
        let mut index = 0usize;
        let outcome = (|| -> Result<()> {
            while let Some(plan) = next_batch(index)? {
                index += 1;
                let b = plan.rows.len();
                let finished = done.len();
                report(Stage::Denoising, 0, finished)?;
                let t = Instant::now();
                let on_step = |k, _| report(Stage::Denoising, k, finished);
                let z = match &plan.inpaint {
                    None => denoise(
                        bundle,
                        &opts.sampler,
                        plan.labels.as_deref(),
                        opts.clip_x0,
                        opts.guidance,
                        opts.seed,
                        plan.x_t,
                        &plan.noise_ids,
                        on_step,
                    )?,
                    Some(p) => denoise_masked(
                        bundle,
                        opts,
                        plan.labels.as_deref(),
                        &p.known,
                        &p.mask,
                        p.resample,
                        plan.x_t,
                        &plan.noise_ids,
                        on_step,
                    )?,
                };
                let ms_denoise = t.elapsed().as_secs_f64() * 1e3 / b as f64;
                report(Stage::Decoding, 0, finished)?;
                let t = Instant::now();
                let decoded = bridge::decode(&bundle.vae, &z)?;
                let ms_decode = t.elapsed().as_secs_f64() * 1e3 / b as f64;
                let batch: Vec<Pending> = plan
                    .rows
                    .into_iter()
                    .zip(decoded)
                    .map(|(mut stats, decoded)| {
                        stats.ms_denoise = ms_denoise;
                        stats.ms_decode = ms_decode;
                        Pending { stats, decoded }
                    })
                    .collect();
                if let Some(h) = pending.take() {
                    done.extend(join(h)?);
                }
                if opts.overlap {
                    let eo = opts.extract.clone();
                    let stop = &stop;
                    pending = Some(scope.spawn(move || extract_all(batch, &eo, stop)));
                } else {
                    report(Stage::Extracting, 0, done.len())?;
                    done.extend(extract_all(batch, &opts.extract, &stop)?);
                }
            }
            if let Some(h) = pending.take() {
                report(Stage::Extracting, 0, done.len())?;
                done.extend(join(h)?);
            }
            // the work is finished: a cancel that arrives now does not throw it away
            let _ = report(Stage::Done, 0, done.len());
            Ok(())
        })();
        if outcome.is_err() {
            stop.store(true, Ordering::Relaxed);
        }
        outcome
    })?;
    Ok(done)
}

fn join(
    h: std::thread::ScopedJoinHandle<'_, Result<Vec<GeneratedShape>>>,
) -> Result<Vec<GeneratedShape>> {
    h.join()
        .map_err(|_| Error::input("the extraction thread panicked"))?
}

pub(crate) fn check_batch(opts: &GenerateOptions) -> Result<()> {
    if opts.batch == 0 {
        return Err(Error::input("the batch size must be at least 1"));
    }
    Ok(())
}

pub(crate) fn empty_stats(
    category: Option<String>,
    seed: u64,
    id: u64,
    weight: Option<f64>,
) -> SampleStats {
    SampleStats {
        seed,
        id,
        weight,
        category,
        active_cells: 0,
        vertices: 0,
        faces: 0,
        closed: false,
        manifold: false,
        self_intersecting: false,
        valid: false,
        ms_denoise: 0.0,
        ms_decode: 0.0,
        ms_extract: 0.0,
        note: None,
    }
}

/// The U-Net label and the category name of sample `id` (see
/// [`GenerateOptions::cycle_categories`]); `fixed` is `bundle.label(opts.category)`.
pub(crate) fn sample_label(
    bundle: &Bundle,
    opts: &GenerateOptions,
    fixed: Option<usize>,
    id: u64,
) -> (Option<usize>, Option<String>) {
    if opts.cycle_categories && !bundle.labels.is_empty() {
        let l = (id % bundle.labels.len() as u64) as usize;
        (Some(l), Some(bundle.labels[l].clone()))
    } else {
        (fixed, opts.category.clone())
    }
}

/// Check `cycle_categories` against the bundle and the fixed category.
pub(crate) fn check_cycle(bundle: &Bundle, opts: &GenerateOptions) -> Result<()> {
    if !opts.cycle_categories {
        return Ok(());
    }
    if let Some(c) = &opts.category {
        return Err(Error::input(format!(
            "cycling the categories and the category {c:?} exclude each other"
        )));
    }
    if bundle.labels.is_empty() {
        return Err(Error::input(format!(
            "{}: the model is unconditional (trained without categories): it has no \
             categories to cycle",
            bundle.path.display()
        )));
    }
    Ok(())
}

/// Generate the samples `ids` of the run with `opts.seed`, in batches of `opts.batch`:
/// sample j starts from its own noise stream, so its mesh does not depend on the batch it
/// was drawn in, and the same seed, weights and adapter give the same mesh.
pub fn generate(
    bundle: &Bundle,
    ids: &[u64],
    opts: &GenerateOptions,
    progress: OnProgress,
) -> Result<Vec<GeneratedShape>> {
    check_batch(opts)?;
    check_cycle(bundle, opts)?;
    let label = bundle.label(opts.category.as_deref())?;
    bundle.sampler_steps(&opts.sampler)?;
    let (c, n) = (bundle.unet.latent_channels, bundle.unet.latent_n);
    let gpu = bundle.unet.store.gpu().clone();
    let chunks: Vec<&[u64]> = ids.chunks(opts.batch).collect();
    let steps = bundle.sampler_steps(&opts.sampler)?;
    run_batches(
        bundle,
        opts,
        ids.len(),
        steps,
        |i| {
            let Some(chunk) = chunks.get(i) else {
                return Ok(None);
            };
            let x_t = sample_noise(&gpu, &[chunk.len(), c, n, n, n], opts.seed, chunk, 0)?;
            let per_row: Vec<_> = chunk
                .iter()
                .map(|&id| sample_label(bundle, opts, label, id))
                .collect();
            Ok(Some(BatchPlan {
                x_t,
                noise_ids: chunk.to_vec(),
                labels: per_row.iter().map(|(l, _)| *l).collect(),
                rows: chunk
                    .iter()
                    .zip(per_row)
                    .map(|(&id, (_, name))| empty_stats(name, opts.seed, id, None))
                    .collect(),
                inpaint: None,
            }))
        },
        progress,
    )
}

/// `frames` samples along the spherical interpolation between the starting noises of
/// sample 0 of seed `seed_a` and sample 0 of seed `seed_b` (weights i / (frames - 1)).
/// Every frame draws the per-step noise of a stochastic sampler from the same stream
/// (`seed_a`, sample 0), so the frames change only through their starting noise; frame 0
/// is sample 0 of `seed_a`. Row i of the result has `id` i and its weight.
pub fn interpolate(
    bundle: &Bundle,
    seed_a: u64,
    seed_b: u64,
    frames: usize,
    opts: &GenerateOptions,
    progress: OnProgress,
) -> Result<Vec<GeneratedShape>> {
    check_batch(opts)?;
    if frames < 2 {
        return Err(Error::input(format!(
            "--frames {frames}: an interpolation needs at least 2 frames"
        )));
    }
    if opts.cycle_categories {
        return Err(Error::input(
            "an interpolation cannot cycle the categories: name one category (or none)",
        ));
    }
    let label = bundle.label(opts.category.as_deref())?;
    let (c, n) = (bundle.unet.latent_channels, bundle.unet.latent_n);
    let gpu = bundle.unet.store.gpu().clone();
    let one = [1, c, n, n, n];
    let a = sample_noise(&gpu, &one, seed_a, &[0], 0)?;
    let b = sample_noise(&gpu, &one, seed_b, &[0], 0)?;
    let weights: Vec<f64> = (0..frames)
        .map(|i| i as f64 / (frames - 1) as f64)
        .collect();
    let chunks: Vec<Vec<usize>> = (0..frames)
        .collect::<Vec<_>>()
        .chunks(opts.batch)
        .map(<[usize]>::to_vec)
        .collect();
    let mut frame_opts = opts.clone();
    frame_opts.seed = seed_a;
    let fo = &frame_opts;
    let steps = bundle.sampler_steps(&fo.sampler)?;
    run_batches(
        bundle,
        fo,
        frames,
        steps,
        |i| {
            let Some(chunk) = chunks.get(i) else {
                return Ok(None);
            };
            let w: Vec<f64> = chunk.iter().map(|&f| weights[f]).collect();
            Ok(Some(BatchPlan {
                x_t: slerp(&a, &b, &w)?,
                noise_ids: vec![0; chunk.len()],
                labels: label.map(|l| vec![l; chunk.len()]),
                rows: chunk
                    .iter()
                    .map(|&f| empty_stats(fo.category.clone(), seed_a, f as u64, Some(weights[f])))
                    .collect(),
                inpaint: None,
            }))
        },
        progress,
    )
}

/// Compile (and cache) the pipelines that generating with `opts` needs at each batch size
/// of `batches`, so that the first real generation does not pay for them: a two-step run
/// of the same kind of sampler (η, guidance and clipping as in `opts`; DDPM warms with
/// DDIM at η = 1, which runs the same kernels) from seed 0, then the decoders on its
/// result. Nothing is extracted (extraction is CPU code) and nothing is kept but the
/// compiled pipelines and the pooled buffers.
pub fn warm_up(bundle: &Bundle, opts: &GenerateOptions, batches: &[usize]) -> Result<()> {
    let _g = no_grad();
    check_batch(opts)?;
    check_cycle(bundle, opts)?;
    let label = bundle.label(opts.category.as_deref())?;
    let sampler = match opts.sampler {
        Sampler::Ddpm => Sampler::Ddim {
            steps: 2,
            eta: 1.0,
            spacing: crate::model::diffusion::Spacing::Leading,
        },
        Sampler::Ddim { eta, spacing, .. } => Sampler::Ddim {
            steps: 2,
            eta,
            spacing,
        },
    };
    let (c, n) = (bundle.unet.latent_channels, bundle.unet.latent_n);
    let gpu = bundle.unet.store.gpu().clone();
    let mut sizes: Vec<usize> = batches.iter().copied().filter(|&b| b > 0).collect();
    sizes.sort_unstable();
    sizes.dedup();
    for b in sizes {
        let ids: Vec<u64> = (0..b as u64).collect();
        let labels: Option<Vec<usize>> = ids
            .iter()
            .map(|&id| sample_label(bundle, opts, label, id).0)
            .collect();
        let x_t = sample_noise(&gpu, &[b, c, n, n, n], 0, &ids, 0)?;
        let z = denoise(
            bundle,
            &sampler,
            labels.as_deref(),
            opts.clip_x0,
            opts.guidance,
            0,
            x_t,
            &ids,
            |_, _| Ok(()),
        )?;
        drop(bridge::decode(&bundle.vae, &z)?);
    }
    gpu.sync()
}
