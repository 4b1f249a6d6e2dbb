//! The remesh pipeline shared by `qemesh remesh`, the tests and the extract bench: the
//! shape's ground truth ([`super::ground_truth`], the same path as the training targets)
//! → watertight extraction (`ponq::extract`), on a mesh already in the [-1, 1] frame, with
//! timings.
use super::ground_truth::{ground_truth, outer_surface_samples, GroundTruthOptions};
use crate::geometry::sample::{sample_surface, SurfaceSamples};
use crate::geometry::{Mesh, Rng};
use crate::ponq::extract::{extract, extract_lite, ExtractOptions, ExtractStats};
use crate::ponq::fit::FitOptions;
use crate::ponq::Ponq;

#[derive(Clone, Debug, PartialEq)]
pub struct RemeshOptions {
    pub grid_n: usize,
    pub k: usize,
    pub lite: bool,
    /// Surface samples for the fit; None = the default 100k·(N/32)² (docs/representation.md).
    pub samples: Option<usize>,
    pub seed: u64,
    /// Keep only samples on the outer surface of the union (see `data::ground_truth`).
    /// Inputs made of overlapping closed parts (ShapeNet-like) otherwise feed the fit with
    /// part faces buried inside the solid.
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
    pub fn ground_truth_options(&self) -> GroundTruthOptions {
        GroundTruthOptions {
            grid_n: self.grid_n,
            k: self.k,
            samples: self.samples,
            outer_surface_only: self.outer_surface_only,
            fit: self.fit.clone(),
            threads: 0,
        }
    }
    pub fn sample_count(&self) -> usize {
        self.ground_truth_options().sample_count()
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
    let gt = ground_truth(mesh, &opts.ground_truth_options(), &mut rng);
    let (out, stats) = if opts.lite {
        extract_lite(&gt.ponq, &opts.extract)
    } else {
        extract(&gt.ponq, &opts.extract)
    };
    let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
    Remeshed {
        mesh: out,
        ponq: gt.ponq,
        samples: gt.samples,
        ms_sample: ms(gt.times.sample),
        ms_filter: ms(gt.times.filter),
        removed_inner_samples: gt.removed,
        ms_fit: ms(gt.times.fit),
        stats,
    }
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
