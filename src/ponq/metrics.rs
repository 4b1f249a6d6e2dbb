//! Surface quality figures of a remeshed shape against its input, in the [-1, 1] frame:
//! Chamfer distance (squared, summed both ways, no ½), normal consistency and F-score.
use crate::geometry::kdtree::{self, KdTree};
use crate::geometry::sample::{sample_surface, SurfaceSamples};
use crate::geometry::{Mesh, Rng};
use glam::DVec3;
use serde::Serialize;

#[derive(Clone, Debug, PartialEq)]
pub struct MetricOptions {
    /// Samples on each surface.
    pub samples: usize,
    /// F-score distance threshold (0.02 = 1 % of the [-1, 1] box's side of 2).
    pub f_threshold: f64,
}

impl Default for MetricOptions {
    fn default() -> Self {
        MetricOptions {
            samples: 100_000,
            f_threshold: 0.02,
        }
    }
}

#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct SurfaceMetrics {
    /// mean_x min_y |x − y|² + mean_y min_x |x − y|².
    pub chamfer: f64,
    /// Mean |n_x · n_nearest| over both directions.
    pub normal_consistency: f64,
    pub precision: f64,
    pub recall: f64,
    pub f_score: f64,
    pub f_threshold: f64,
    pub samples: usize,
}

/// One direction: mean squared distance, mean |cos| of normals (when both sides have
/// them), fraction within the threshold.
fn one_way(from: &SurfaceSamples, to: &SurfaceSamples, tree: &KdTree, tau: f64) -> (f64, f64, f64) {
    let (mut d2, mut nc, mut hit) = (0.0, 0.0, 0usize);
    for (p, n) in from.points.iter().zip(&from.normals) {
        let (j, d) = tree.nearest(*p).expect("non-empty target");
        d2 += d;
        nc += n.dot(to.normals[j]).abs();
        if d <= tau * tau {
            hit += 1;
        }
    }
    let m = from.points.len().max(1) as f64;
    (d2 / m, nc / m, hit as f64 / m)
}

/// Compare two surfaces by area-uniform samples (seeded).
pub fn surface_metrics(
    reference: &Mesh,
    output: &Mesh,
    opts: &MetricOptions,
    seed: u64,
) -> SurfaceMetrics {
    let mut rng = Rng::new(seed);
    let a = sample_surface(reference, opts.samples, &mut rng);
    let b = sample_surface(output, opts.samples, &mut rng);
    samples_metrics(&a, &b, opts)
}

/// Compare an output surface against given reference samples (e.g. the input's outer
/// surface, see `data::remesh::reference_samples`).
pub fn metrics_against(
    reference: &SurfaceSamples,
    output: &Mesh,
    opts: &MetricOptions,
    seed: u64,
) -> SurfaceMetrics {
    let b = sample_surface(output, opts.samples, &mut Rng::new(seed));
    samples_metrics(reference, &b, opts)
}

/// Metrics between two sample sets (reference `a`, output `b`).
pub fn samples_metrics(
    a: &SurfaceSamples,
    b: &SurfaceSamples,
    opts: &MetricOptions,
) -> SurfaceMetrics {
    if a.points.is_empty() || b.points.is_empty() {
        return SurfaceMetrics {
            chamfer: f64::INFINITY,
            f_threshold: opts.f_threshold,
            samples: opts.samples,
            ..Default::default()
        };
    }
    let ta = KdTree::new(&a.points);
    let tb = KdTree::new(&b.points);
    let (d_ab, n_ab, recall) = one_way(a, b, &tb, opts.f_threshold);
    let (d_ba, n_ba, precision) = one_way(b, a, &ta, opts.f_threshold);
    let f = if precision + recall > 0.0 {
        2.0 * precision * recall / (precision + recall)
    } else {
        0.0
    };
    SurfaceMetrics {
        chamfer: d_ab + d_ba,
        normal_consistency: 0.5 * (n_ab + n_ba),
        precision,
        recall,
        f_score: f,
        f_threshold: opts.f_threshold,
        samples: opts.samples,
    }
}

/// Chamfer distance between a point set (e.g. the PoNQ points) and a surface's samples
/// (∞ when either is empty).
pub fn points_chamfer(points: &[DVec3], surface: &SurfaceSamples) -> f64 {
    kdtree::chamfer(&surface.points, points).unwrap_or(f64::INFINITY)
}
