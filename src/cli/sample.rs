//! `qemesh sample`: generate meshes with a bundle (see `model::generate`): one float32-exact,
//! checked OBJ per sample, DIR/samples.json with each sample's figures and timings, and
//! DIR/contact_sheet.png. Without `--weights` it samples the shipped bundle built into
//! the binary ([`crate::generator::default_bundle_bytes`]).
use std::path::PathBuf;
use std::time::Instant;

use crate::gpu::Gpu;
use crate::model::bundle::Bundle;
use crate::model::diffusion::{Guidance, Sampler, Spacing};
use crate::model::generate::{
    generate, interpolate, GenerateOptions, GeneratedShape, Progress, Stage,
};
use crate::{Error, Result};

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq)]
pub enum SamplerKind {
    Ddpm,
    Ddim,
}

/// The mesh file format of `sample`'s outputs.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq)]
pub enum MeshFormat {
    /// Wavefront OBJ text (shortest round-trip decimals).
    Obj,
    /// Binary little-endian PLY.
    Ply,
    /// Binary glTF 2.0: positions, area-weighted normals, indices.
    Glb,
    /// glTF 2.0 JSON with the buffer embedded as base64.
    Gltf,
    /// Binary STL.
    Stl,
}

impl MeshFormat {
    pub fn extension(self) -> &'static str {
        match self {
            MeshFormat::Obj => "obj",
            MeshFormat::Ply => "ply",
            MeshFormat::Glb => "glb",
            MeshFormat::Gltf => "gltf",
            MeshFormat::Stl => "stl",
        }
    }
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq)]
pub enum SpacingKind {
    Leading,
    Trailing,
}

/// The sampling flags of every command that samples (`sample`, `complete`, `edit`),
/// declared once so that their names, defaults and parsing cannot drift apart. The help
/// texts are `sample`'s; the completion commands reword some of them for their own terms
/// (`CompletionArgs`).
#[derive(clap::Args, Debug)]
pub struct SamplingArgs {
    #[arg(long, value_enum, default_value_t = SamplerKind::Ddim)]
    pub sampler: SamplerKind,
    /// DDIM steps (DDPM runs all of the schedule's steps).
    #[arg(long)]
    pub steps: Option<usize>,
    /// DDIM stochasticity η (0: deterministic; 1 with all steps: DDPM).
    #[arg(long)]
    pub eta: Option<f64>,
    /// Classifier-free guidance weight W of a conditional bundle: the U-Net's output is
    /// out(none) + W·(out(category) − out(none)) at every step, at twice the U-Net's cost.
    /// 1 is the plain conditional model (no guidance, the default); larger pushes samples
    /// towards their category, at some cost in variety.
    #[arg(long, value_name = "W")]
    pub guidance: Option<f64>,
    /// Samples per denoising batch.
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    /// Do not clip the sampler's estimate of the clean latent to the training latents'
    /// range at each step (the plain DDPM / DDIM update).
    #[arg(long)]
    pub no_clip: bool,
}

impl SamplingArgs {
    /// The sampler of `--sampler`, `--steps` and `--eta` with DDIM's steps at `spacing`.
    pub fn sampler(&self, spacing: SpacingKind) -> Result<Sampler> {
        sampler_from(self.sampler, self.steps, self.eta, spacing)
    }
}

#[derive(clap::Args, Debug)]
pub struct SampleArgs {
    /// A generation bundle from `qemesh bundle` (default: the shipped weights,
    /// weights/default.safetensors, built into qemesh).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Samples to generate (ids 0..N of the seed).
    #[arg(long, default_value_t = 8, conflicts_with = "interpolate")]
    pub count: usize,
    /// Seed of the noise: the same seed, weights and adapter give the same meshes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Category of a conditional model; `all`: cycle the model's categories over the
    /// samples (sample i gets category i mod L, recorded in samples.json); `none`: no
    /// category (the model's "any category" label). Default: `all` for a conditional
    /// model (`none` for an interpolation); an unconditional model takes no category.
    #[arg(long, value_name = "NAME|all|none")]
    pub category: Option<String>,
    #[command(flatten)]
    pub sampling: SamplingArgs,
    /// Where DDIM's S steps sit among the schedule's T: leading (i·T/S, the DDIM paper's;
    /// its first step is at T − T/S, not at the pure noise it starts from) or trailing
    /// (T − 1 − i·T/S: the first step is at T − 1).
    #[arg(long, value_enum, default_value_t = SpacingKind::Leading)]
    pub spacing: SpacingKind,
    /// Output folder (created): the meshes, samples.json, contact_sheet.png.
    #[arg(long)]
    pub out: PathBuf,
    /// Mesh file format. Every format holds the same float32 coordinates, the ones the
    /// validity check judged.
    #[arg(long, value_enum, default_value_t = MeshFormat::Obj)]
    pub format: MeshFormat,
    /// Interpolate between sample 0 of two seeds (spherical interpolation of their noise).
    #[arg(long, num_args = 2, value_names = ["SEED_A", "SEED_B"])]
    pub interpolate: Option<Vec<u64>>,
    /// Frames of an interpolation, both ends included.
    #[arg(long, default_value_t = 8, requires = "interpolate")]
    pub frames: usize,
    /// Tile size of the contact sheet in pixels.
    #[arg(long, default_value_t = 192)]
    pub sheet_cell: u32,
    /// Do not render DIR/contact_sheet.png.
    #[arg(long)]
    pub no_contact_sheet: bool,
    /// No progress bar.
    #[arg(long)]
    pub no_progress: bool,
    /// Generate only the ids i ≡ I (mod N) of the `--count` run, under the same file names
    /// (one job of an array: the N shards' meshes together are the unsharded run's, byte
    /// for byte). The shard's summary is DIR/samples.shard-I-of-N.json and its contact
    /// sheet DIR/contact_sheet.shard-I-of-N.png.
    #[arg(long, value_name = "I/N", value_parser = super::prepare::parse_shard,
          conflicts_with = "interpolate")]
    pub shard: Option<(usize, usize)>,
}

/// DDIM's default step count.
const DEFAULT_DDIM_STEPS: usize = 50;

/// The sampler the arguments ask for.
pub fn sampler_of(args: &SampleArgs) -> Result<Sampler> {
    args.sampling.sampler(args.spacing)
}

/// The sampler of `--sampler`, `--steps`, `--eta` and `--spacing` (shared by the commands
/// that sample).
pub fn sampler_from(
    kind: SamplerKind,
    steps: Option<usize>,
    eta: Option<f64>,
    spacing: SpacingKind,
) -> Result<Sampler> {
    match kind {
        SamplerKind::Ddim => Ok(Sampler::Ddim {
            spacing: match spacing {
                SpacingKind::Leading => Spacing::Leading,
                SpacingKind::Trailing => Spacing::Trailing,
            },
            steps: steps.unwrap_or(DEFAULT_DDIM_STEPS),
            eta: eta.unwrap_or(0.0),
        }),
        SamplerKind::Ddpm => {
            if steps.is_some() || eta.is_some() || spacing != SpacingKind::Leading {
                return Err(Error::input(
                    "--steps, --eta and --spacing are DDIM's: DDPM runs every step of the schedule",
                ));
            }
            Ok(Sampler::Ddpm)
        }
    }
}

/// `--guidance W` checked against the bundle (`None` for W = 1 or no flag).
fn guidance_of(args: &SampleArgs, bundle: &Bundle) -> Result<Option<Guidance>> {
    let Some(w) = args.sampling.guidance else {
        return Ok(None);
    };
    if !(w.is_finite() && w >= 0.0) {
        return Err(Error::input(format!(
            "--guidance {w}: the weight must be finite and >= 0 (1: no guidance)"
        )));
    }
    if bundle.labels.is_empty() {
        return Err(Error::input(
            "--guidance needs a conditional bundle (this one has no category labels)",
        ));
    }
    if args.category.as_deref() == Some("none") {
        return Err(Error::input(
            "--guidance with --category none: the null label is what guidance steers away from; \
             give a category or all",
        ));
    }
    Ok((w != 1.0).then_some(Guidance { weight: w }))
}

/// The fixed category and whether to cycle the categories, from `--category` (see its
/// help) and the bundle.
fn categories_of(args: &SampleArgs, bundle: &Bundle) -> Result<(Option<String>, bool)> {
    let conditional = !bundle.labels.is_empty();
    match args.category.as_deref() {
        Some("all") => {
            if args.interpolate.is_some() {
                return Err(Error::input(
                    "--category all cycles the categories over samples; an interpolation \
                     takes one category (or none)",
                ));
            }
            if !conditional {
                return Err(Error::input(format!(
                    "{}: the model is unconditional (trained without categories); leave out \
                     --category all",
                    bundle.path.display()
                )));
            }
            Ok((None, true))
        }
        Some("none") => Ok((None, false)),
        Some(c) => {
            bundle.label(Some(c)).map_err(|e| match e {
                Error::BadInput(m) if conditional => {
                    Error::BadInput(format!("{m} (or `all`, `none`)"))
                }
                other => other,
            })?;
            Ok((Some(c.to_string()), false))
        }
        None => Ok((None, conditional && args.interpolate.is_none())),
    }
}

/// The weights as samples.json names them.
fn weights_name(args: &SampleArgs) -> String {
    match &args.weights {
        Some(p) => p.display().to_string(),
        None => crate::generator::DEFAULT_BUNDLE_NAME.to_string(),
    }
}

/// What a run wrote.
#[derive(Debug)]
pub struct SampleRun {
    pub samples: Vec<GeneratedShape>,
    /// OBJ per sample (`None` where there is no surface), in `samples` order.
    pub objs: Vec<Option<PathBuf>>,
    pub json: PathBuf,
    pub contact_sheet: Option<PathBuf>,
}

fn obj_name(args: &SampleArgs, s: &GeneratedShape) -> String {
    match &args.interpolate {
        Some(ab) => format!(
            "interp_{}_{}_{:03}.{}",
            ab[0],
            ab[1],
            s.stats.id,
            args.format.extension()
        ),
        None => format!(
            "sample_s{}_{:04}.{}",
            s.stats.seed,
            s.stats.id,
            args.format.extension()
        ),
    }
}

/// The sample ids of a `--count` run that `--shard I/N` generates (all without a shard).
pub fn shard_ids(count: usize, shard: Option<(usize, usize)>) -> Result<Vec<u64>> {
    let (i, n) = shard.unwrap_or((0, 1));
    if n == 0 || i >= n {
        return Err(Error::input(format!("--shard {i}/{n}: need 0 <= I < N")));
    }
    let ids: Vec<u64> = (0..count as u64)
        .filter(|id| id % n as u64 == i as u64)
        .collect();
    if ids.is_empty() {
        return Err(Error::input(format!(
            "--shard {i}/{n} of --count {count} holds no sample (ids i with i mod {n} = {i}); \
             use at most {count} shards"
        )));
    }
    Ok(ids)
}

/// `name.ext`, or `name.shard-I-of-N.ext` for a shard (prepare's manifests are named so).
fn shard_file(args: &SampleArgs, name: &str, ext: &str) -> PathBuf {
    args.out.join(match args.shard {
        Some((i, n)) => format!("{name}.shard-{i}-of-{n}.{ext}"),
        None => format!("{name}.{ext}"),
    })
}

/// Generate and write everything on `gpu` (`run` makes its own device).
pub fn run_with(gpu: &Gpu, args: &SampleArgs) -> Result<SampleRun> {
    let sampler = sampler_of(args)?;
    if args.interpolate.is_none() && args.count == 0 {
        return Err(Error::input("--count must be at least 1"));
    }
    let ids = match args.interpolate {
        Some(_) => Vec::new(),
        None => shard_ids(args.count, args.shard)?,
    };
    let bundle = match &args.weights {
        Some(path) => Bundle::load(gpu, path)?,
        None => Bundle::from_bytes(
            gpu,
            crate::generator::DEFAULT_BUNDLE_NAME,
            crate::generator::default_bundle_bytes(),
        )?,
    };
    // checked before any work: a wrong category or step count fails at once
    let (category, cycle_categories) = categories_of(args, &bundle)?;
    bundle.label(category.as_deref())?;
    sampler.plan(&crate::model::diffusion::Schedule::from_config(
        &bundle.unet.config.diffusion,
    ))?;
    std::fs::create_dir_all(&args.out).map_err(|e| Error::io(&args.out, e))?;
    let opts = GenerateOptions {
        sampler,
        seed: args.seed,
        category,
        cycle_categories,
        batch: args.sampling.batch,
        clip_x0: !args.sampling.no_clip,
        guidance: guidance_of(args, &bundle)?,
        ..Default::default()
    };
    let total = args.interpolate.as_ref().map_or(ids.len(), |_| args.frames);
    let bar = progress_bar(total, "samples", args.no_progress);
    let mut progress = |p: Progress| {
        show_progress(&bar, p);
        Ok(())
    };
    let t = Instant::now();
    let samples = match &args.interpolate {
        Some(ab) => interpolate(&bundle, ab[0], ab[1], args.frames, &opts, &mut progress)?,
        None => generate(&bundle, &ids, &opts, &mut progress)?,
    };
    let wall_s = t.elapsed().as_secs_f64();
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    let mut objs = Vec::with_capacity(samples.len());
    let mut rows = Vec::with_capacity(samples.len());
    let mut sheet = Vec::new();
    for s in &samples {
        let path = match &s.mesh {
            Some(mesh) => {
                let path = args.out.join(obj_name(args, s));
                let written = crate::ponq::snap::write_solid(&path, mesh)?;
                // the generator's check was of these float32 coordinates already
                if written.check.is_valid_solid() != s.stats.valid {
                    return Err(Error::input(format!(
                        "{}: the written mesh's check differs from the generator's",
                        path.display()
                    )));
                }
                sheet.push((
                    path.file_stem()
                        .map_or(String::new(), |n| n.to_string_lossy().into_owned()),
                    mesh.clone(),
                ));
                Some(path)
            }
            None => None,
        };
        let mut row = serde_json::to_value(&s.stats).expect("plain JSON");
        row["obj"] = match &path {
            Some(p) => serde_json::json!(p.file_name().map(|n| n.to_string_lossy())),
            None => serde_json::Value::Null,
        };
        rows.push(row);
        objs.push(path);
    }
    let n = samples.len().max(1) as f64;
    let mean = |f: &dyn Fn(&GeneratedShape) -> f64| samples.iter().map(f).sum::<f64>() / n;
    let valid = samples.iter().filter(|s| s.stats.valid).count();
    let json = serde_json::json!({
        "weights": weights_name(args),
        "adapter": gpu.info().name,
        "sampler": opts.sampler.name(),
        "clip_x0": opts.clip_x0,
        "guidance": opts.guidance.map_or(1.0, |g| g.weight),
        "seed": args.seed,
        "category": opts.category,
        "cycle_categories": opts.cycle_categories,
        "batch": args.sampling.batch,
        "interpolate": args.interpolate.as_ref().map(|ab| serde_json::json!({
            "seed_a": ab[0], "seed_b": ab[1], "frames": args.frames
        })),
        "count": samples.len(),
        "shard": args.shard.map(|(i, n)| serde_json::json!({
            "index": i, "of": n, "of_count": args.count
        })),
        "valid": valid,
        "wall_seconds": wall_s,
        "mean_ms": {
            "denoise": mean(&|s| s.stats.ms_denoise),
            "decode": mean(&|s| s.stats.ms_decode),
            "extract": mean(&|s| s.stats.ms_extract),
        },
        "samples": rows,
    });
    let json_path = shard_file(args, "samples", "json");
    crate::error::write_atomic(
        &json_path,
        serde_json::to_string_pretty(&json)
            .expect("plain JSON")
            .as_bytes(),
    )?;
    let contact_sheet = if args.no_contact_sheet || sheet.is_empty() {
        None
    } else {
        let p = shard_file(args, "contact_sheet", "png");
        crate::render::mesh::contact_sheet(gpu, &sheet, args.sheet_cell, &p)?;
        Some(p)
    };
    Ok(SampleRun {
        samples,
        objs,
        json: json_path,
        contact_sheet,
    })
}

/// A progress bar over `total` `unit`s (`None` when `hidden`).
pub fn progress_bar(total: usize, unit: &str, hidden: bool) -> Option<indicatif::ProgressBar> {
    (!hidden).then(|| {
        let b = indicatif::ProgressBar::new(total as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template(&format!(
                "{{elapsed_precise}} [{{bar:30}}] {{pos}}/{{len}} {unit} {{msg}} ETA {{eta}}"
            ))
            .expect("valid template")
            .progress_chars("=> "),
        );
        b
    })
}

/// Show a generation's progress on `bar`.
pub fn show_progress(bar: &Option<indicatif::ProgressBar>, p: Progress) {
    if let Some(b) = bar {
        b.set_position(p.finished as u64);
        b.set_message(match p.stage {
            Stage::Denoising => format!("(denoising step {}/{})", p.step, p.steps),
            Stage::Decoding => "(decoding)".into(),
            Stage::Extracting => "(extracting)".into(),
            _ => String::new(),
        });
    }
}

fn summary(args: &SampleArgs, r: &SampleRun) -> Vec<String> {
    let n = r.samples.len();
    let valid = r.samples.iter().filter(|s| s.stats.valid).count();
    let empty = r.samples.iter().filter(|s| s.mesh.is_none()).count();
    let mean =
        |f: &dyn Fn(&GeneratedShape) -> f64| r.samples.iter().map(f).sum::<f64>() / n.max(1) as f64;
    let mut lines = vec![format!(
        "{n} samples in {}: {valid} valid solids, {} meshes not valid, {empty} without a surface",
        args.out.display(),
        n - valid - empty
    )];
    for s in r.samples.iter().filter(|s| !s.stats.valid) {
        lines.push(format!(
            "  sample {}: {}",
            s.stats.id,
            s.stats.note.clone().unwrap_or_else(|| format!(
                "closed {}, manifold {}, self-intersecting {}",
                s.stats.closed, s.stats.manifold, s.stats.self_intersecting
            ))
        ));
    }
    lines.push(format!(
        "mean ms per sample: denoise {:.0}, decode {:.0}, extract {:.0}",
        mean(&|s| s.stats.ms_denoise),
        mean(&|s| s.stats.ms_decode),
        mean(&|s| s.stats.ms_extract)
    ));
    let mut wrote = vec![r.json.display().to_string()];
    if let Some(p) = &r.contact_sheet {
        wrote.push(p.display().to_string());
    }
    lines.push(format!("wrote {}", wrote.join(", ")));
    lines
}

/// Sample, write and print the summary; returns whether every sample is a valid solid (the
/// caller turns `false` into exit status [`super::check::EXIT_NOT_A_VALID_SOLID`], after
/// everything was written, so a script notices an empty or broken sample).
pub fn run(args: &SampleArgs) -> Result<bool> {
    let gpu = Gpu::new()?;
    let r = run_with(&gpu, args)?;
    super::remesh::print_lines(&summary(args, &r))?;
    let bad = r.samples.iter().filter(|s| !s.stats.valid).count();
    if bad > 0 {
        eprintln!(
            "qemesh sample: {bad} of {} samples are not valid solids or have no surface \
             (listed above; the others are written); exit status {}",
            r.samples.len(),
            super::check::EXIT_NOT_A_VALID_SOLID
        );
    }
    Ok(bad == 0)
}
