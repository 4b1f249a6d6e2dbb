//! The remesh pipeline shared by `qemesh remesh` and the bench: samples → ground-truth
//! PoNQ → extraction, on a mesh already in the [-1, 1] frame, with timings.
use super::extract::{extract, extract_lite, ExtractOptions, ExtractStats};
use super::fit::{fit_ground_truth, FitOptions};
use super::Ponq;
use crate::geometry::sample::{sample_surface, SurfaceSamples};
use crate::geometry::{Mesh, Rng};
use glam::DVec3;
use std::time::Instant;

#[derive(Clone, Debug, PartialEq)]
pub struct RemeshOptions {
    pub grid_n: usize,
    pub k: usize,
    pub lite: bool,
    /// Surface samples for the fit; None = ponq.md's default 100k·(N/32)².
    pub samples: Option<usize>,
    pub seed: u64,
    /// Keep only samples on the outer surface of the union (winding number < 0.5 at
    /// `CONTACT_GAP` in front of the sample). Inputs made of overlapping closed parts (ShapeNet-like)
    /// otherwise feed the fit with part faces buried inside the solid.
    pub outer_surface_only: bool,
    pub fit: FitOptions,
    pub extract: ExtractOptions,
}

impl Default for RemeshOptions {
    fn default() -> Self {
        RemeshOptions {
            grid_n: 64,
            k: 4,
            lite: false,
            samples: None,
            seed: 0,
            outer_surface_only: true,
            fit: FitOptions::default(),
            extract: ExtractOptions::default(),
        }
    }
}

impl RemeshOptions {
    pub fn sample_count(&self) -> usize {
        self.samples
            .unwrap_or(100_000 * self.grid_n * self.grid_n / (32 * 32))
    }
}

pub struct Remeshed {
    /// The output, in the [-1, 1] frame.
    pub mesh: Mesh,
    pub ponq: Ponq,
    pub samples: SurfaceSamples,
    pub ms_sample: f64,
    /// Time of the outer-surface filter and how many samples it removed.
    pub ms_filter: f64,
    pub removed_inner_samples: usize,
    pub ms_fit: f64,
    pub stats: ExtractStats,
}

impl Remeshed {
    /// Up to `count` of the fit's own (outer-surface) samples, as the reference of the
    /// quality figures; the samples are i.i.d., so a prefix is an unbiased subsample.
    pub fn reference(&self, count: usize) -> SurfaceSamples {
        let n = count.min(self.samples.points.len());
        SurfaceSamples {
            points: self.samples.points[..n].to_vec(),
            normals: self.samples.normals[..n].to_vec(),
            faces: self.samples.faces[..n].to_vec(),
        }
    }
}

pub fn remesh_normalized(mesh: &Mesh, opts: &RemeshOptions) -> Remeshed {
    let mut rng = Rng::new(opts.seed);
    let t = Instant::now();
    let mut samples = sample_surface(mesh, opts.sample_count(), &mut rng);
    let ms_sample = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    let before = samples.points.len();
    if opts.outer_surface_only {
        samples = outer_surface_samples(mesh, samples);
    }
    let removed_inner_samples = before - samples.points.len();
    let ms_filter = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    let ponq = fit_ground_truth(&samples, opts.grid_n, opts.k, &opts.fit, &mut rng);
    let ms_fit = t.elapsed().as_secs_f64() * 1e3;
    let (out, stats) = if opts.lite {
        extract_lite(&ponq, &opts.extract)
    } else {
        extract(&ponq, &opts.extract)
    };
    Remeshed {
        mesh: out,
        ponq,
        samples,
        ms_sample,
        ms_filter,
        removed_inner_samples,
        ms_fit,
        stats,
    }
}

/// Contact tolerance of the outer-surface filter, in the [-1, 1] frame: a sample is not on
/// the outer surface when the solid lies within this distance in front of it. Parts of
/// ShapeNet-like unions often face each other across slits far below a cell (measured:
/// 1e-4 to 3e-4 between convex parts of the shared meshes, a wedge opening to 3.3e-3
/// under a synthetic car's cabin; a 64³ cell is 3.1e-2). No solid at these resolutions
/// separates such walls and the fit sees two sheets with opposite normals in one cell, so
/// the slit counts as closed, like parts that touch; the filter then only loses strips
/// of this width at concave contacts. Also far above the winding number's rounding.
pub const CONTACT_GAP: f64 = 4e-3;
/// The near probe, just in front of the sample: catches the faces buried under a part
/// thinner than the gap, which the far probe alone would pass through.
const NEAR_PROBE: f64 = 1e-4;
/// The probes' winding numbers use a coarse far field (beta 1: a third of the cost of
/// beta 2), whose error reaches 0.74 next to large faces (synthetic tables); a value that
/// far from 0 and 1 is recomputed with a fine one (beta 4, error below 0.01).
const PROBE_BETA: f64 = 1.0;
const REFINE_BETA: f64 = 4.0;
const AMBIGUOUS: std::ops::Range<f64> = 0.05..0.95;

/// Whether `q` is inside the solid (winding number above 0.5).
fn probe_inside(bvh: &crate::geometry::bvh::Bvh, q: DVec3) -> bool {
    use crate::geometry::winding::winding_fast;
    let w = winding_fast(bvh, q, PROBE_BETA);
    if AMBIGUOUS.contains(&w) {
        winding_fast(bvh, q, REFINE_BETA) > 0.5
    } else {
        w > 0.5
    }
}

/// The samples whose front side is outside the solid (generalized winding number of the
/// whole mesh < 0.5 both just in front of the sample and at s + CONTACT_GAP · n): drops
/// faces of one part buried inside another and the walls where parts touch or nearly
/// touch (see [`CONTACT_GAP`]).
pub fn outer_surface_samples(mesh: &Mesh, samples: SurfaceSamples) -> SurfaceSamples {
    outer_surface_samples_within(mesh, samples, CONTACT_GAP)
}

/// [`outer_surface_samples`] with a given contact tolerance `gap` (> 0).
pub fn outer_surface_samples_within(
    mesh: &Mesh,
    samples: SurfaceSamples,
    gap: f64,
) -> SurfaceSamples {
    use crate::geometry::bvh::Bvh;
    let bvh = Bvh::new(mesh);
    let n = samples.points.len();
    let keep_of = |range: std::ops::Range<usize>| -> Vec<bool> {
        range
            .map(|i| {
                let (p, n) = (samples.points[i], samples.normals[i]);
                if probe_inside(&bvh, p + n * gap) {
                    return false;
                }
                // the winding number only jumps across the surface: when none comes near
                // the segment between the probes, the near one reads like the far one
                let near = NEAR_PROBE.min(gap);
                let r = 0.5 * (gap - near);
                let mid = p + n * (0.5 * (gap + near));
                bvh.distance(mid, r) >= r || !probe_inside(&bvh, p + n * near)
            })
            .collect()
    };
    let threads = std::thread::available_parallelism()
        .map_or(1, |t| t.get())
        .clamp(1, 16);
    let chunk = n.div_ceil(threads).max(1);
    let keep: Vec<bool> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..n)
            .step_by(chunk)
            .map(|a| s.spawn(move || keep_of(a..(a + chunk).min(n))))
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("winding worker panicked"))
            .collect()
    });
    let mut out = SurfaceSamples::default();
    for (i, k) in keep.into_iter().enumerate() {
        if k {
            out.points.push(samples.points[i]);
            out.normals.push(samples.normals[i]);
            out.faces.push(samples.faces[i]);
        }
    }
    out
}

/// Reference samples for the quality figures: `count` samples of the input, restricted to
/// its outer surface when `outer_surface_only` (the surface a solid remesh can reproduce).
pub fn reference_samples(
    mesh: &Mesh,
    count: usize,
    outer_surface_only: bool,
    seed: u64,
) -> SurfaceSamples {
    let mut rng = Rng::new(seed);
    let s = sample_surface(mesh, count, &mut rng);
    if outer_surface_only {
        outer_surface_samples(mesh, s)
    } else {
        s
    }
}
