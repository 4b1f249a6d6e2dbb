//! Shape completion and region editing on a bundle: a mesh (whole or partial) is put in
//! the training frame, turned into the SDF grid the encoder takes, encoded to μ of its
//! latent grid, and a [`LatentMask`] says which latent cells to keep; the masked sampler
//! ([`crate::model::inpaint`]) regenerates the rest, and every result goes through the same
//! decoders, extraction and exact check as a sample.
use glam::DVec3;

use crate::data::batch::SDF_INPUT_BAND_CELLS;
use crate::geometry::bvh::Bvh;
use crate::geometry::normalize::{Normalization, DEFAULT_MARGIN};
use crate::geometry::sdf::{signed_distance_grid, SdfOptions};
use crate::geometry::{Grid, Mesh, Rng};
use crate::model::bundle::Bundle;
use crate::model::diffusion::sample_noise;
use crate::model::generate::{
    check_batch, empty_stats, run_batches, BatchInpaint, BatchPlan, GenerateOptions,
    GeneratedShape, OnProgress,
};
use crate::model::inpaint::{moves, FrameBox, LatentMask, Resample};
use crate::nn::Ctx;
use crate::tensor::{no_grad, Tensor};
use crate::{Error, Result};

/// Where a mesh sits relative to the training frame (the whole shape's bounding box
/// centred at the origin, its longest side scaled to 2 × 0.9, as `prepare` does).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Frame {
    /// The mesh is in the training frame already.
    Normalized,
    /// The whole shape's bounding box, in the mesh's units (a partial mesh's own box is
    /// smaller than the shape's).
    Bounds { lo: DVec3, hi: DVec3 },
    /// The mesh's own bounding box is taken for the whole shape's (right for a whole
    /// shape; for a partial one it stretches the part over the frame).
    OwnBounds,
}

impl Frame {
    /// The map from the mesh's coordinates into the training frame.
    pub fn normalization(&self, mesh: &Mesh) -> Result<Normalization> {
        match *self {
            Frame::Normalized => Ok(Normalization::identity()),
            Frame::OwnBounds => Ok(Normalization::fit(mesh, DEFAULT_MARGIN)),
            Frame::Bounds { lo, hi } => {
                if !(lo.is_finite() && hi.is_finite()) || (hi - lo).max_element() <= 0.0 {
                    return Err(Error::input(format!(
                        "--bounds {lo} {hi}: a box with a positive extent is needed"
                    )));
                }
                let corners = Mesh::new(vec![lo, hi], Vec::new());
                Ok(Normalization::fit(&corners, DEFAULT_MARGIN))
            }
        }
    }
}

/// The encoder's input for `mesh` (in the training frame): the corner SDF of the VAE's
/// grid clamped to its band and divided by it, `[1, 1, m, m, m]` with m = N + 1.
pub fn sdf_input(bundle: &Bundle, mesh: &Mesh) -> Result<Tensor> {
    let cfg = &bundle.vae.config;
    let grid = Grid::new(cfg.grid_n);
    let (sdf, _) = signed_distance_grid(&Bvh::new(mesh), grid, &SdfOptions::default());
    let band = (SDF_INPUT_BAND_CELLS * grid.h()) as f32;
    let input: Vec<f32> = sdf.iter().map(|v| v.clamp(-band, band) / band).collect();
    let m = cfg.grid_n + 1;
    Tensor::from_vec(bundle.vae.store.gpu(), &[1, 1, m, m, m], input)
}

/// μ of the latent grid of `mesh` (in the training frame), `[1, c, n, n, n]`; an error
/// naming the file when the bundle has no encoder.
pub fn encode_mesh(bundle: &Bundle, mesh: &Mesh) -> Result<Tensor> {
    let _g = no_grad();
    bundle.require_encoder("encoding a mesh")?;
    mesh.validate()?;
    let (mu, _) = bundle.vae.encode(&sdf_input(bundle, mesh)?, &Ctx::eval())?;
    if let Some(v) = mu.to_vec()?.iter().find(|v| !v.is_finite()) {
        return Err(Error::input(format!(
            "the encoder produced {v}: the bundle's encoder weights are broken"
        )));
    }
    Ok(mu)
}

/// Surface samples drawn to find the latent cells a mesh covers.
const COVER_SAMPLES: usize = 40_000;

/// The latent cell of a point of the frame (`None` outside [-1, 1]³).
fn cell_of(p: DVec3, n: usize) -> Option<[usize; 3]> {
    let f = |v: f64| {
        let i = ((v + 1.0) * 0.5 * n as f64).floor();
        (i >= 0.0 && i < n as f64).then_some(i as usize)
    };
    Some([f(p.x)?, f(p.y)?, f(p.z)?])
}

/// `--keep-from-input`: keep the latent cells that the surface of `mesh` (training frame)
/// passes through, except those within `margin` cells (Chebyshev distance) of a cell its
/// open boundary passes through: the encoding next to a cut describes the cut, not the
/// shape, so those cells are regenerated with the rest.
pub fn mask_from_input(mesh: &Mesh, n: usize, margin: usize, seed: u64) -> LatentMask {
    let idx = |c: [usize; 3]| (c[0] * n + c[1]) * n + c[2];
    let mut covered = vec![false; n * n * n];
    let samples = crate::geometry::sample::sample_surface(mesh, COVER_SAMPLES, &mut Rng::new(seed));
    for p in &samples.points {
        if let Some(c) = cell_of(*p, n) {
            covered[idx(c)] = true;
        }
    }
    let mut near_cut = vec![false; n * n * n];
    let step = 0.25 * 2.0 / n as f64;
    for [a, b] in crate::geometry::cut::boundary_edges(mesh) {
        let (pa, pb) = (mesh.positions[a as usize], mesh.positions[b as usize]);
        let parts = ((pb - pa).length() / step).ceil().max(1.0) as usize;
        for s in 0..=parts {
            let Some(c) = cell_of(pa.lerp(pb, s as f64 / parts as f64), n) else {
                continue;
            };
            let r = margin as isize;
            for dx in -r..=r {
                for dy in -r..=r {
                    for dz in -r..=r {
                        let q = [c[0] as isize + dx, c[1] as isize + dy, c[2] as isize + dz];
                        if q.iter().all(|&v| v >= 0 && v < n as isize) {
                            near_cut[idx(q.map(|v| v as usize))] = true;
                        }
                    }
                }
            }
        }
    }
    let keep = covered
        .iter()
        .zip(&near_cut)
        .map(|(&c, &x)| c && !x)
        .collect();
    LatentMask::new(n, keep).expect("one flag per cell")
}

/// Which latent cells to keep, in the normalised frame (see [`LatentMask`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Keep {
    /// The cells wholly inside a box (`complete --keep`).
    Box(FrameBox),
    /// The cells wholly on one side of the plane `p[axis] = value` (`--keep-side y>0`).
    Side {
        axis: usize,
        above: bool,
        value: f64,
    },
    /// The cells the input's surface passes through, less those within `margin` cells
    /// of its open boundary ([`mask_from_input`]).
    FromInput { margin: usize },
    /// Every cell that does not overlap the box (`edit --region`: the box is redone).
    AllBut(FrameBox),
}

impl Keep {
    /// `AXIS>VALUE` or `AXIS<VALUE` (AXIS x, y or z), the value inside (-1, 1).
    pub fn parse_side(text: &str) -> Result<Keep> {
        let bad = || {
            Error::input(format!(
                "--keep-side {text:?}: expected AXIS>VALUE or AXIS<VALUE, AXIS x, y or z, \
                 VALUE in the normalised frame's (-1, 1), e.g. y>0"
            ))
        };
        let t = text.trim();
        let (axis, rest) = t.split_at(t.char_indices().nth(1).map_or(t.len(), |(i, _)| i));
        let axis = match axis {
            "x" | "X" => 0,
            "y" | "Y" => 1,
            "z" | "Z" => 2,
            _ => return Err(bad()),
        };
        let above = match rest.chars().next() {
            Some('>') => true,
            Some('<') => false,
            _ => return Err(bad()),
        };
        let value: f64 = rest[1..].trim().parse().map_err(|_| bad())?;
        if !(value > -1.0 && value < 1.0) {
            return Err(Error::input(format!(
                "--keep-side {text}: {value} lies outside the normalised frame (-1, 1)"
            )));
        }
        Ok(Keep::Side { axis, above, value })
    }

    /// The mask on an `n³` latent grid for `mesh` (in the training frame), checked to
    /// keep some cells and not all of them.
    pub fn mask(&self, mesh: &Mesh, n: usize, seed: u64) -> Result<LatentMask> {
        let mask = match *self {
            Keep::Box(b) => LatentMask::inside(n, &b),
            Keep::AllBut(b) => LatentMask::outside(n, &b),
            Keep::Side { axis, above, value } => LatentMask::from_cells(n, |lo, hi| match above {
                true => lo[axis] >= value,
                false => hi[axis] <= value,
            }),
            Keep::FromInput { margin } => mask_from_input(mesh, n, margin, seed),
        };
        mask.check_useful(&self.describe())?;
        Ok(mask)
    }

    /// The rule as the command line gives it.
    pub fn describe(&self) -> String {
        let b = |b: &FrameBox| format!("{:?} {:?}", b.lo, b.hi);
        match self {
            Keep::Box(x) => format!("--keep {}", b(x)),
            Keep::AllBut(x) => format!("--region {}", b(x)),
            Keep::Side { axis, above, value } => format!(
                "--keep-side {}{}{value}",
                ["x", "y", "z"][*axis],
                if *above { ">" } else { "<" }
            ),
            Keep::FromInput { margin } => format!("--keep-from-input (margin {margin})"),
        }
    }
}

/// How to complete: the generation options (sampler, seed, category, batch, guidance,
/// clipping, extraction) and RePaint's resampling.
#[derive(Clone, Debug, Default)]
pub struct CompletionOptions {
    pub generate: GenerateOptions,
    pub resample: Resample,
}

/// The sampler moves per completion (the denoising progress counts them).
pub fn completion_steps(bundle: &Bundle, opts: &CompletionOptions) -> Result<usize> {
    let steps = bundle.sampler_steps(&opts.generate.sampler)?;
    Ok(moves(steps, opts.resample)?.len())
}

/// Complete the latent `known` (`[1, c, n, n, n]`, raw μ as [`encode_mesh`] gives it)
/// outside `mask`: completions `ids` of the run with `opts.generate.seed`, each from its
/// own noise stream (so a completion does not depend on its batch), with the category of
/// `opts.generate.category` (`None`: the null label of a conditional bundle).
pub fn complete(
    bundle: &Bundle,
    known: &Tensor,
    mask: &LatentMask,
    ids: &[u64],
    opts: &CompletionOptions,
    progress: OnProgress,
) -> Result<Vec<GeneratedShape>> {
    let g = &opts.generate;
    check_batch(g)?;
    if g.cycle_categories {
        return Err(Error::input(
            "a completion takes one category (or none), not a cycle of them",
        ));
    }
    let (c, n) = (bundle.unet.latent_channels, bundle.unet.latent_n);
    if known.shape() != [1, c, n, n, n] || mask.side() != n {
        return Err(Error::shape(format!(
            "completion: a known latent {:?} and a {}³ mask for the bundle's {c}×{n}³",
            known.shape(),
            mask.side()
        )));
    }
    mask.check_useful("the mask")?;
    let label = bundle.label(g.category.as_deref())?;
    let steps = completion_steps(bundle, opts)?;
    let gpu = bundle.unet.store.gpu().clone();
    let chunks: Vec<&[u64]> = ids.chunks(g.batch).collect();
    run_batches(
        bundle,
        g,
        ids.len(),
        steps,
        |i| {
            let Some(chunk) = chunks.get(i) else {
                return Ok(None);
            };
            let rows: Vec<&Tensor> = vec![known; chunk.len()];
            Ok(Some(BatchPlan {
                x_t: sample_noise(&gpu, &[chunk.len(), c, n, n, n], g.seed, chunk, 0)?,
                noise_ids: chunk.to_vec(),
                labels: label.map(|l| vec![l; chunk.len()]),
                rows: chunk
                    .iter()
                    .map(|&id| empty_stats(g.category.clone(), g.seed, id, None))
                    .collect(),
                inpaint: Some(BatchInpaint {
                    known: crate::ops::concat(&rows, 0)?,
                    mask: mask.clone(),
                    resample: opts.resample,
                }),
            }))
        },
        progress,
    )
}
