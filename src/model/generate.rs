//! The generation pipeline on a loaded [`Bundle`]: noise → sampler → de-normalise →
//! decoders at every cell → PoNQ → extraction → float32-exact, checked meshes, a batch at
//! a time ([`generate`], [`interpolate`], [`warm_up`]; the masked batches of a completion
//! come from [`crate::model::completion`]). [`finish_sample`] is the one rule that turns a
//! decoded sample into a mesh on every path; [`crate::model::generate_async`] is the same
//! pipeline for one sample without blocking (the web build). [`GenerateOptions`] is the one
//! options type of all of them and of the embedding API, which re-exports it.
use crate::time::Instant;
use std::sync::atomic::{AtomicBool, Ordering};

use serde::Serialize;

use crate::geometry::Mesh;
use crate::model::bridge::{self, DecodedShape};
use crate::model::bundle::Bundle;
use crate::model::diffusion::{sample_from, sample_noise, slerp, ClipRange, Guidance, Sampler};
use crate::model::inpaint::{sample_inpaint, Inpaint, LatentMask, Resample};
use crate::ponq::check::MeshCheck;
use crate::ponq::extract::{extract, ExtractOptions};
use crate::tensor::{no_grad, Tensor};
use crate::{Error, Result};

/// How to generate: the one options type of the pipeline below, of the commands and of the
/// embedding API (`qemesh::GenerateOptions` is this type). Start from
/// `GenerateOptions::default()` and change what you need with the `with_*` methods (or
/// the public fields); new fields may come in minor versions (`#[non_exhaustive]`).
///
/// ```
/// use qemesh::{GenerateOptions, Sampler, Spacing};
/// let options = GenerateOptions::default()
///     .with_category("chair")
///     .with_sampler(Sampler::Ddim { steps: 25, eta: 0.0, spacing: Spacing::Leading });
/// assert_eq!(options.category.as_deref(), Some("chair"));
/// ```
#[derive(Clone, Debug)]
#[non_exhaustive]
pub struct GenerateOptions {
    /// The sampler: DDIM with 50 steps and η = 0 by default (fewer steps are faster and
    /// coarser; η > 0 adds noise per step).
    pub sampler: Sampler,
    /// The seed of the noise (0 by default): sample j of a seed starts from its own noise
    /// stream. The [`crate::Generator`] methods take the seed as an argument, which
    /// replaces this one.
    pub seed: u64,
    /// A category of a conditional bundle, one of [`Bundle::labels`]
    /// ([`crate::Generator::categories`]); `None`: no category (the unconditional or "any
    /// category" model).
    pub category: Option<String>,
    /// Cycle a conditional model's categories over the samples: sample id `i` gets label
    /// `i mod L` (so a sample's category does not depend on its batch). Needs `category`
    /// `None` and a conditional model; [`interpolate`] and completions refuse it. Off by
    /// default.
    pub cycle_categories: bool,
    /// Samples denoised together (4 by default; more use more memory).
    /// [`crate::Generator::generate`] denoises its one sample alone.
    pub batch: usize,
    /// Options of the mesh extraction (the defaults give watertight manifold meshes).
    pub extract: ExtractOptions,
    /// Extract a batch on a second thread while the next batch is denoised and decoded (on
    /// by default; [`crate::Generator::generate`], one sample, has nothing to overlap).
    pub overlap: bool,
    /// Clip the sampler's estimate of the clean latent x_0 to the training latents' range
    /// at every step ([`crate::model::diffusion::ClipRange`]; on by default: without it a
    /// weakly trained model drifts far outside what the decoders know).
    pub clip_x0: bool,
    /// Classifier-free guidance of a conditional bundle with a category (`None`: off, the
    /// plain model).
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

impl GenerateOptions {
    /// Generate shapes of `category` (one of [`crate::Generator::categories`]).
    pub fn with_category(mut self, category: impl Into<String>) -> Self {
        self.category = Some(category.into());
        self
    }
    /// Use `sampler`.
    pub fn with_sampler(mut self, sampler: Sampler) -> Self {
        self.sampler = sampler;
        self
    }
    /// Start from the noise of `seed`.
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }
    /// Denoise `batch` samples together.
    pub fn with_batch(mut self, batch: usize) -> Self {
        self.batch = batch;
        self
    }
    /// Classifier-free guidance of weight `weight` (1: none; needs a category).
    pub fn with_guidance(mut self, weight: f64) -> Self {
        self.guidance = Some(Guidance { weight });
        self
    }
    /// Clip the sampler's x̂_0 to the training latents' range, or not.
    pub fn with_clip_x0(mut self, clip: bool) -> Self {
        self.clip_x0 = clip;
        self
    }
    /// Use these extraction options.
    pub fn with_extract(mut self, extract: ExtractOptions) -> Self {
        self.extract = extract;
        self
    }
    /// Cycle the categories over the samples, or not.
    pub fn with_cycle_categories(mut self, cycle: bool) -> Self {
        self.cycle_categories = cycle;
        self
    }
    /// Extract on a second thread while the next batch is denoised, or not.
    pub fn with_overlap(mut self, overlap: bool) -> Self {
        self.overlap = overlap;
        self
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
