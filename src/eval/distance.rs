//! CPU point-cloud distances: Chamfer (brute force at the protocol's sizes, the geometry kd-tree beyond), the approxmatch EMD of Fan et al. (the number the
//! field reports; [`super::approxmatch`], re-exported here) and the exact EMD (an assignment problem). These are the path `eval` uses
//! without a GPU and the references the GPU kernels are tested against.
pub use super::approxmatch::{
    approx_emd, approx_emd_using, approx_emd_with, exp_neg, exp_neg_fused, ApproxScratch, Sweeps,
    APPROXMATCH_LEVELS,
};
use super::assignment::min_cost_assignment;
use crate::geometry::kdtree;
use crate::{Error, Result};
use glam::DVec3;

/// A point cloud stored as structure-of-arrays so that the inner nearest-neighbour loops
/// vectorize.
#[derive(Clone, Debug, Default)]
pub struct Cloud {
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    pub z: Vec<f32>,
}

impl Cloud {
    pub fn from_points(points: &[[f32; 3]]) -> Self {
        Cloud {
            x: points.iter().map(|p| p[0]).collect(),
            y: points.iter().map(|p| p[1]).collect(),
            z: points.iter().map(|p| p[2]).collect(),
        }
    }
    pub fn len(&self) -> usize {
        self.x.len()
    }
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }
    pub fn point(&self, i: usize) -> [f32; 3] {
        [self.x[i], self.y[i], self.z[i]]
    }
    /// The points widened (exactly) to f64.
    pub fn to_dvec3(&self) -> Vec<DVec3> {
        (0..self.len())
            .map(|i| DVec3::new(self.x[i] as f64, self.y[i] as f64, self.z[i] as f64))
            .collect()
    }
}

/// CD(X, Y) = mean_x min_y |x-y|² + mean_y min_x |x-y|² (squared, summed, no ½); NaN when a
/// cloud is empty. Exact in f64 on the f32 coordinates, both clouds in Morton order (the sums
/// run in that order). Up to [`BRUTE_FORCE_MAX_PAIRS`] point pairs (32768 points a side) by brute force over all pairs ([`super::nearest`]), beyond that by the
/// crate's kd-tree ([`crate::geometry::kdtree::chamfer`], where the Morton order makes
/// consecutive queries walk the same branches). Both take the same minima of the same f64
/// distances in the same order, so the number does not depend on which one ran (tests check
/// it to the bit); the GPU kernel, which takes its minima in f32, is tested against it to
/// 1e-4 relative.
pub fn chamfer(a: &Cloud, b: &Cloud) -> f64 {
    chamfer_with(a, b, NearestSearch::Auto)
}

/// How [`chamfer_with`] finds nearest points.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NearestSearch {
    /// Brute force up to [`BRUTE_FORCE_MAX_PAIRS`] pairs, else the kd-tree ([`chamfer`]).
    Auto,
    BruteForce,
    KdTree,
}

/// [`chamfer`] with the search chosen: the same number either way (the benches time them
/// side by side).
pub fn chamfer_with(a: &Cloud, b: &Cloud, search: NearestSearch) -> f64 {
    let (pa, pb) = super::approxmatch::morton_sorted_dvec3(a, b);
    if pa.is_empty() || pb.is_empty() {
        return f64::NAN;
    }
    let brute = match search {
        NearestSearch::Auto => pa.len() * pb.len() <= BRUTE_FORCE_MAX_PAIRS,
        NearestSearch::BruteForce => true,
        NearestSearch::KdTree => false,
    };
    if !brute {
        return kdtree::chamfer(&pa, &pb).unwrap_or(f64::NAN);
    }
    let (rows, cols) = super::nearest::nearest_sq_both_ways(&pa, &pb);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    mean(&rows) + mean(&cols)
}

/// Point pairs up to which [`chamfer`] runs by brute force: 32768 × 32768. The brute force
/// costs n·m distances and the trees about (n + m)·log(m) branchy steps, so the trees win
/// for large enough clouds, but not below this: `cargo bench --bench eval`, one core, brute
/// force against the kd-tree, 1.9 against 10.7 ms at 2048 points, 21.7 / 104.5 at 8192,
/// 103.5 / 363 at 16384, 413 / 1476 at 32768 (docs/evaluation.md).
pub const BRUTE_FORCE_MAX_PAIRS: usize = 32768 * 32768;

/// Exact EMD: the minimum-cost perfect matching between equal-size clouds, reported as the
/// mean matched Euclidean distance. O(n³); meant for n up to about a thousand.
pub fn exact_emd(a: &Cloud, b: &Cloud) -> Result<f64> {
    let (n, m) = (a.len(), b.len());
    if n != m {
        return Err(Error::input(format!(
            "exact EMD needs clouds of equal size, got {n} and {m} points"
        )));
    }
    if n == 0 {
        return Ok(f64::NAN);
    }
    let mut cost = vec![0f64; n * n];
    for i in 0..n {
        for j in 0..n {
            let p = a.point(i);
            let q = b.point(j);
            let d: f64 = (0..3).map(|k| (p[k] as f64 - q[k] as f64).powi(2)).sum();
            cost[i * n + j] = d.sqrt();
        }
    }
    let assignment = min_cost_assignment(&cost, n);
    let total: f64 = assignment
        .iter()
        .enumerate()
        .map(|(i, &j)| cost[i * n + j])
        .sum();
    Ok(total / n as f64)
}
