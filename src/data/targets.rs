//! Training targets of one normalized shape (docs/model.md, docs/representation.md): surface samples bucketed
//! by cell, the cell occupancy mask, and occupancy query points with their
//! cell-occupancy labels, all beside the ground-truth PoNQ of `data::ground_truth`.
use crate::geometry::sample::SurfaceSamples;
use crate::geometry::{Grid, Rng};
use crate::ponq::fit::{bin_samples, FitOptions};
use crate::ponq::Ponq;
use glam::DVec3;

#[derive(Clone, Debug)]
pub struct TargetOptions {
    /// PoNQ points per active cell (of the ground truth).
    pub k: usize,
    /// Occupancy query points: near the surface at sigma = h, at sigma = 4h, and uniform
    /// in the cube, in the ratio 3 : 3 : 2.
    pub occupancy_points: usize,
    /// The ground truth's fit.
    pub fit: FitOptions,
}

impl Default for TargetOptions {
    fn default() -> Self {
        TargetOptions {
            k: 4,
            occupancy_points: 16384,
            fit: FitOptions::default(),
        }
    }
}

/// Samples sorted by cell, with the bucket of each active cell.
#[derive(Clone, Debug, Default)]
pub struct Buckets {
    /// Flat indices of the cells that hold samples, ascending.
    pub cells: Vec<u32>,
    /// Samples of `cells[c]` are `points[offsets[c]..offsets[c + 1]]` (len cells + 1).
    pub offsets: Vec<u32>,
    pub points: Vec<DVec3>,
    pub normals: Vec<DVec3>,
}

#[derive(Clone, Debug, Default)]
pub struct Targets {
    pub buckets: Buckets,
    /// 1 where a cell holds samples, [x][y][z] z fastest (N^3).
    pub occupancy: Vec<u8>,
    pub ponq: Ponq,
    pub occ_points: Vec<DVec3>,
    /// Occupancy of the cell containing each query point.
    pub occ_labels: Vec<u8>,
}

pub fn bucket_samples(samples: &SurfaceSamples, grid: Grid) -> Buckets {
    let bins = bin_samples(&samples.points, grid);
    Buckets {
        cells: bins.cells,
        offsets: bins.start.iter().map(|&s| s as u32).collect(),
        points: bins
            .order
            .iter()
            .map(|&i| samples.points[i as usize])
            .collect(),
        normals: bins
            .order
            .iter()
            .map(|&i| samples.normals[i as usize])
            .collect(),
    }
}

pub fn occupancy_mask(buckets: &Buckets, grid: Grid) -> Vec<u8> {
    let mut mask = vec![0u8; grid.num_cells()];
    for &c in &buckets.cells {
        mask[c as usize] = 1;
    }
    mask
}

/// Occupancy query points and labels. Points are clamped into the cube.
pub fn occupancy_points(
    samples: &SurfaceSamples,
    mask: &[u8],
    grid: Grid,
    count: usize,
    rng: &mut Rng,
) -> (Vec<DVec3>, Vec<u8>) {
    let h = grid.h();
    let near = count * 3 / 8;
    let mid = count * 3 / 8;
    let mut points = Vec::with_capacity(count);
    for i in 0..count {
        let p = if i < near + mid && !samples.points.is_empty() {
            let sigma = if i < near { h } else { 4.0 * h };
            let s = samples.points[rng.below(samples.points.len())];
            s + DVec3::new(rng.normal(), rng.normal(), rng.normal()) * sigma
        } else {
            DVec3::new(
                rng.range(-1.0, 1.0),
                rng.range(-1.0, 1.0),
                rng.range(-1.0, 1.0),
            )
        };
        points.push(p.clamp(DVec3::splat(-1.0), DVec3::splat(1.0)));
    }
    let labels = points
        .iter()
        .map(|&p| grid.cell_of_flat(p).map_or(0, |c| mask[c]))
        .collect();
    (points, labels)
}

/// All targets from the surface samples of a normalized shape and its ground-truth PoNQ
/// (both from `data::ground_truth`, which consumed `rng` before).
pub fn compute_targets(
    samples: &SurfaceSamples,
    ponq: Ponq,
    grid: Grid,
    occupancy_points_count: usize,
    rng: &mut Rng,
) -> Targets {
    let buckets = bucket_samples(samples, grid);
    let occupancy = occupancy_mask(&buckets, grid);
    let (occ_points, occ_labels) =
        occupancy_points(samples, &occupancy, grid, occupancy_points_count, rng);
    Targets {
        buckets,
        occupancy,
        ponq,
        occ_points,
        occ_labels,
    }
}
