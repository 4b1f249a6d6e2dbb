//! `qemesh eval-completion`: the shape-completion protocol (docs/evaluation.md). The first
//! `--shapes` shapes of each category in a prepared split are normalised as `prepare` does
//! (their own bounding box: they are whole), cut (by the plane y = HEIGHT, the part above
//! kept; or with the octant of a seeded random sign triple removed), encoded and completed
//! `--count` times with the mask of the cut (the cells wholly above the plane; every cell
//! outside the octant); the completions are scored by UHD, TMD, MMD-CD against the
//! category's split and validity ([`crate::eval::completion`]).
use std::path::PathBuf;
use std::time::Instant;

use glam::DVec3;

use super::sample::{sampler_from, SamplerKind, SpacingKind};
use crate::eval::completion::{cloud, mmd_to_references, sample_points, tmd, uhd, POINTS};
use crate::eval::distance::Cloud;
use crate::geometry::cut::{clip_by_plane, remove_octant};
use crate::geometry::io::load_mesh;
use crate::geometry::normalize::{Normalization, DEFAULT_MARGIN};
use crate::geometry::rng::fnv1a64;
use crate::geometry::{Mesh, Rng};
use crate::gpu::Gpu;
use crate::model::bundle::Bundle;
use crate::model::completion::{complete, encode_mesh, CompletionOptions, Keep};
use crate::model::generate::GenerateOptions;
use crate::model::inpaint::{FrameBox, Resample};
use crate::{Error, Result};

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq)]
pub enum CutProtocol {
    /// Cut by the plane y = HEIGHT, keep the part above it.
    Plane,
    /// Remove one octant (around the origin), its signs drawn per shape from the seed.
    Octant,
}

#[derive(clap::Args, Debug)]
pub struct EvalCompletionArgs {
    /// A folder made by `qemesh prepare` (its split lists and source meshes).
    #[arg(long)]
    pub data: PathBuf,
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Comma-separated categories.
    #[arg(long, default_value = "chair,table")]
    pub categories: String,
    /// Shapes per category (the first of the split list).
    #[arg(long, default_value_t = 8)]
    pub shapes: usize,
    /// Completions per shape.
    #[arg(long, default_value_t = 4)]
    pub count: usize,
    #[arg(long, value_enum, default_value_t = CutProtocol::Plane)]
    pub protocol: CutProtocol,
    /// The plane's height in the normalised frame (--protocol plane).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub height: f64,
    /// Complete only shapes whose id ends in a number of at least N (for procedural
    /// shapes, the synth seed: the shipped weights' data used seeds below 600, so 600
    /// leaves out every shape any shipped network's training could have seen). The MMD
    /// references are the whole split's shapes of the category either way.
    #[arg(long, default_value_t = 0)]
    pub min_seed: u64,
    /// Reference shapes per category for MMD (the first of the split; 0: all).
    #[arg(long, default_value_t = 0)]
    pub references: usize,
    /// A bundle with the encoder (default: the shipped weights).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// DDIM steps.
    #[arg(long)]
    pub steps: Option<usize>,
    #[arg(long, default_value_t = 1)]
    pub resample: usize,
    #[arg(long, default_value_t = 5)]
    pub jump: usize,
    /// Complete with each shape's category label (default: the null label, as `complete`).
    #[arg(long)]
    pub with_category: bool,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write the cut inputs (training frame) and the completions here, for a look or an
    /// outside check.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Write every figure as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// One category's figures.
#[derive(Clone, Debug, serde::Serialize)]
pub struct CategoryScores {
    pub category: String,
    pub shapes: usize,
    pub completions: usize,
    pub valid: usize,
    /// Mean over completions of the UHD from the cut input.
    pub uhd: f64,
    /// Mean over inputs of the UHD from the cut input to the VAE's reconstruction of the
    /// whole shape (encoder, decoders, extraction; no diffusion): the floor the VAE sets
    /// for UHD.
    pub uhd_reconstruction: f64,
    /// Mean over inputs of the TMD of their completions.
    pub tmd: f64,
    /// Completion-side MMD-CD against the split's shapes of the category.
    pub mmd_cd: f64,
    /// The same MMD for the cut inputs themselves (what completing adds or loses).
    pub mmd_cd_inputs: f64,
    pub references: usize,
    pub seconds: f64,
}

/// The cut of one normalised whole shape and its keep rule.
fn cut(mesh: &Mesh, a: &EvalCompletionArgs, id: &str) -> Result<(Mesh, Keep)> {
    match a.protocol {
        CutProtocol::Plane => {
            let part = clip_by_plane(mesh, 1, a.height, true);
            let rule = Keep::Side {
                axis: 1,
                above: true,
                value: a.height,
            };
            Ok((part, rule))
        }
        CutProtocol::Octant => {
            let bits = Rng::derive(a.seed, fnv1a64(id)).next_u64();
            let signs = [bits & 1 != 0, bits & 2 != 0, bits & 4 != 0];
            let part = remove_octant(mesh, DVec3::ZERO, signs);
            let side = |s: bool| if s { (0.0, 1.0) } else { (-1.0, 0.0) };
            let (x, y, z) = (side(signs[0]), side(signs[1]), side(signs[2]));
            let b = FrameBox::new(&[x.0, y.0, z.0, x.1, y.1, z.1])?;
            Ok((part, Keep::AllBut(b)))
        }
    }
}

/// The ids and source meshes of `category` in the split, in list order.
fn category_sources(a: &EvalCompletionArgs, category: &str) -> Result<Vec<(String, PathBuf)>> {
    let list = a.data.join(format!("{}.txt", a.split));
    let text = std::fs::read_to_string(&list).map_err(|e| Error::io(&list, e))?;
    let ids: Vec<&str> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect();
    let sources = crate::eval::prepared::split_sources(&a.data, &a.split)?;
    let picked: Vec<(String, PathBuf)> = ids
        .iter()
        .zip(sources)
        .filter(|(id, _)| id.split('/').next() == Some(category))
        .filter_map(|(id, s)| s.ok().map(|p| (id.to_string(), p)))
        .collect();
    if picked.is_empty() {
        return Err(Error::bad_file(
            &list,
            format!("no shape of category {category} with a readable source mesh"),
        ));
    }
    Ok(picked)
}

fn load_normalized(path: &std::path::Path) -> Result<Mesh> {
    let mut m = load_mesh(path)?;
    m.validate().map_err(|e| e.in_file(path))?;
    Normalization::fit(&m, DEFAULT_MARGIN).apply_mesh(&mut m);
    Ok(m)
}

/// The VAE's reconstruction of a whole shape (training frame); `None` without a surface.
fn reconstruction(bundle: &Bundle, whole: &Mesh) -> Result<Option<Mesh>> {
    let z = encode_mesh(bundle, whole)?;
    let decoded = crate::model::bridge::decode(&bundle.vae, &z)?.remove(0);
    if decoded.ponq.cells.is_empty() {
        return Ok(None);
    }
    let (mesh, _) = crate::ponq::extract::extract(&decoded.ponq, &Default::default());
    Ok((!mesh.triangles.is_empty()).then_some(mesh))
}

/// Evaluate one category.
fn score_category(
    bundle: &Bundle,
    a: &EvalCompletionArgs,
    opts: &CompletionOptions,
    category: &str,
) -> Result<CategoryScores> {
    let t = Instant::now();
    let sources = category_sources(a, category)?;
    let n_ref = if a.references == 0 {
        sources.len()
    } else {
        a.references.min(sources.len())
    };
    let references: Vec<Cloud> = sources[..n_ref]
        .iter()
        .map(|(id, p)| {
            Ok(cloud(&sample_points(
                &load_normalized(p)?,
                POINTS,
                a.seed,
                fnv1a64(id),
            )))
        })
        .collect::<Result<_>>()?;
    let trailing_number = |id: &str| -> Option<u64> {
        let digits: String = id.chars().rev().take_while(char::is_ascii_digit).collect();
        digits.chars().rev().collect::<String>().parse().ok()
    };
    let inputs_from: Vec<&(String, PathBuf)> = sources
        .iter()
        .filter(|(id, _)| a.min_seed == 0 || trailing_number(id).is_some_and(|n| n >= a.min_seed))
        .take(a.shapes)
        .collect();
    if inputs_from.is_empty() {
        return Err(Error::input(format!(
            "no {category} shape of the split has an id number of at least {}",
            a.min_seed
        )));
    }
    let mut opts = opts.clone();
    if a.with_category {
        opts.generate.category = Some(category.to_string());
    }
    let (mut all, mut inputs, mut uhds, mut tmds, mut valid) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), 0);
    let mut uhd_recon = Vec::new();
    let ids: Vec<u64> = (0..a.count as u64).collect();
    for (id, path) in inputs_from {
        let whole = load_normalized(path)?;
        let (part, rule) = cut(&whole, a, id)?;
        part.validate().map_err(|e| e.in_file(path))?;
        let mask = rule.mask(&part, bundle.unet.latent_n, a.seed)?;
        let known = encode_mesh(bundle, &part)?;
        let results = complete(bundle, &known, &mask, &ids, &opts, &mut |_| Ok(()))?;
        let partial = sample_points(&part, POINTS, a.seed, fnv1a64(id) ^ 1);
        if let Some(recon) = reconstruction(bundle, &whole)? {
            let pts = sample_points(&recon, POINTS, a.seed, fnv1a64(id) ^ 2);
            uhd_recon.push(uhd(&partial, &pts));
        }
        inputs.push(cloud(&partial));
        let mut clouds = Vec::new();
        for (i, r) in results.iter().enumerate() {
            valid += r.stats.valid as usize;
            let Some(mesh) = &r.mesh else { continue };
            let pts = sample_points(mesh, POINTS, a.seed, fnv1a64(id) ^ (2 + i as u64));
            uhds.push(uhd(&partial, &pts));
            clouds.push(cloud(&pts));
            if let Some(dir) = &a.out {
                let name = format!("{}_{i}.obj", id.replace('/', "__"));
                crate::ponq::snap::write_solid(&dir.join("completions").join(name), mesh)?;
            }
        }
        if let Some(dir) = &a.out {
            let p = dir
                .join("inputs")
                .join(format!("{}.obj", id.replace('/', "__")));
            crate::geometry::io::save_mesh(&p, &part)?;
        }
        tmds.push(tmd(&clouds));
        all.extend(clouds);
    }
    let mean = |v: &[f64]| {
        let f: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
        f.iter().sum::<f64>() / f.len().max(1) as f64
    };
    Ok(CategoryScores {
        category: category.to_string(),
        shapes: inputs.len(),
        completions: inputs.len() * a.count,
        valid,
        uhd: mean(&uhds),
        uhd_reconstruction: mean(&uhd_recon),
        tmd: mean(&tmds),
        mmd_cd: mmd_to_references(&all, &references)?,
        mmd_cd_inputs: mmd_to_references(&inputs, &references)?,
        references: n_ref,
        seconds: t.elapsed().as_secs_f64(),
    })
}

pub fn run(a: &EvalCompletionArgs) -> Result<()> {
    let gpu = Gpu::new()?;
    let bundle = match &a.weights {
        Some(p) => Bundle::load(&gpu, p)?,
        None => Bundle::from_bytes(
            &gpu,
            crate::generator::DEFAULT_BUNDLE_NAME,
            crate::generator::default_bundle_bytes(),
        )?,
    };
    bundle.require_encoder("`eval-completion`")?;
    if a.shapes == 0 || a.count == 0 {
        return Err(Error::input("--shapes and --count must be at least 1"));
    }
    let opts = CompletionOptions {
        generate: GenerateOptions {
            sampler: sampler_from(SamplerKind::Ddim, a.steps, None, SpacingKind::Leading)?,
            seed: a.seed,
            ..Default::default()
        },
        resample: Resample {
            resample: a.resample,
            jump: a.jump,
        },
    };
    if let Some(dir) = &a.out {
        for sub in ["inputs", "completions"] {
            std::fs::create_dir_all(dir.join(sub)).map_err(|e| Error::io(dir, e))?;
        }
    }
    let mut rows = Vec::new();
    println!("category  shapes  completions  valid  UHD      UHD(recon)  TMD      MMD-CD   MMD-CD(inputs)  refs  s");
    for c in a
        .categories
        .split(',')
        .map(str::trim)
        .filter(|c| !c.is_empty())
    {
        let s = score_category(&bundle, a, &opts, c)?;
        println!(
            "{:<9} {:>6}  {:>11}  {:>5}  {:.4}  {:.4}      {:.5}  {:.5}  {:.5}         {:>4}  {:.0}",
            s.category, s.shapes, s.completions, s.valid, s.uhd, s.uhd_reconstruction, s.tmd, s.mmd_cd, s.mmd_cd_inputs, s.references, s.seconds
        );
        rows.push(s);
    }
    if let Some(path) = &a.json {
        let json = serde_json::json!({
            "protocol": format!("{:?}", a.protocol).to_lowercase(),
            "height": a.height,
            "split": a.split,
            "sampler": opts.generate.sampler.name(),
            "resample": a.resample,
            "jump": a.jump,
            "seed": a.seed,
            "points": POINTS,
            "weights": a.weights.as_ref().map_or(crate::generator::DEFAULT_BUNDLE_NAME.to_string(), |w| w.display().to_string()),
            "adapter": gpu.info().name,
            "categories": rows,
        });
        crate::error::write_atomic(
            path,
            serde_json::to_string_pretty(&json)
                .expect("plain JSON")
                .as_bytes(),
        )?;
    }
    Ok(())
}
