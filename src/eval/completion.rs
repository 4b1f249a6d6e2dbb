//! The shape-completion literature's metrics (Wu et al. 2020, "Multimodal shape
//! completion via conditional GANs", and the papers after it), on point clouds sampled
//! from the meshes in the training frame, built on this module's Chamfer and nearest
//! distances:
//! - **UHD**, the unidirectional Hausdorff distance from the partial input to a completion:
//!   the largest distance from an input point to its nearest completion point (fidelity:
//!   the completion keeps what was given);
//! - **TMD**, the total mutual difference: the mean Chamfer distance over the pairs of the
//!   N completions of one input (diversity);
//! - **MMD-CD** of a set of completions against reference shapes, the completion-side
//!   mean: each completion's Chamfer to its nearest reference, averaged (plausibility).
use glam::DVec3;

use super::distance::{chamfer, Cloud};
use super::matrix::{cloud_matrix, DistanceBackend, PointDistance};
use super::metrics::mmd_cov;
use super::nearest::nearest_sq_both_ways;
use crate::geometry::{Mesh, Rng};
use crate::{Error, Result};

/// Points per cloud: the generation protocol's 2048.
pub const POINTS: usize = 2048;

/// `count` area-weighted samples of `mesh` from the stream `(seed, stream)`.
pub fn sample_points(mesh: &Mesh, count: usize, seed: u64, stream: u64) -> Vec<DVec3> {
    crate::geometry::sample::sample_surface(mesh, count, &mut Rng::derive(seed, stream)).points
}

/// The points as an evaluation cloud (f32).
pub fn cloud(points: &[DVec3]) -> Cloud {
    let p: Vec<[f32; 3]> = points
        .iter()
        .map(|p| [p.x as f32, p.y as f32, p.z as f32])
        .collect();
    Cloud::from_points(&p)
}

/// UHD from `partial` to `completion`: max over partial points of the distance to the
/// nearest completion point (NaN when either is empty).
pub fn uhd(partial: &[DVec3], completion: &[DVec3]) -> f64 {
    if partial.is_empty() || completion.is_empty() {
        return f64::NAN;
    }
    let (rows, _) = nearest_sq_both_ways(partial, completion);
    rows.iter().fold(0f64, |m, &d| m.max(d)).sqrt()
}

/// TMD of one input's completions: the mean Chamfer over their pairs (NaN with fewer
/// than two).
pub fn tmd(completions: &[Cloud]) -> f64 {
    let mut sum = 0.0;
    let mut pairs = 0usize;
    for i in 0..completions.len() {
        for j in i + 1..completions.len() {
            sum += chamfer(&completions[i], &completions[j]);
            pairs += 1;
        }
    }
    match pairs {
        0 => f64::NAN,
        _ => sum / pairs as f64,
    }
}

/// MMD-CD of `completions` against `references`: each completion's Chamfer to its nearest
/// reference, averaged over the completions.
pub fn mmd_to_references(completions: &[Cloud], references: &[Cloud]) -> Result<f64> {
    if completions.is_empty() || references.is_empty() {
        return Err(Error::input(
            "MMD of completions needs at least one completion and one reference",
        ));
    }
    let m = cloud_matrix(
        completions,
        references,
        false,
        PointDistance::Chamfer,
        DistanceBackend::Cpu,
        &|_| {},
    )?;
    // mmd_cov averages over its columns: the completions, once transposed
    Ok(mmd_cov(&m.transpose())?.mmd)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uhd_is_one_sided_and_tmd_is_zero_for_copies() {
        let a = vec![DVec3::ZERO, DVec3::X];
        let b = vec![DVec3::ZERO, DVec3::X, DVec3::new(5.0, 0.0, 0.0)];
        // every point of a is in b; the far point of b does not count
        assert_eq!(uhd(&a, &b), 0.0);
        assert_eq!(uhd(&b, &a), 4.0);
        let c = cloud(&b);
        assert_eq!(tmd(&[c.clone(), c.clone()]), 0.0);
        assert!(tmd(&[c.clone()]).is_nan());
        let far = cloud(&[DVec3::new(0.0, 3.0, 0.0)]);
        // each completion's nearest reference: itself (0) for c, c for far
        let m = mmd_to_references(&[c.clone(), far.clone()], &[c.clone()]).unwrap();
        assert!((m - 0.5 * chamfer(&far, &c)).abs() < 1e-12, "{m}");
    }
}
