//! Signed distance at the (N+1)^3 grid corners of a normalized mesh.
//!
//! - Magnitude: unsigned distance to the triangles through the BVH, capped at the
//!   truncation band (far corners stop searching as soon as no box is within the band).
//! - Sign (negative inside): from the generalized winding number (w > 0.5 = inside), which
//!   is right for unions of overlapping closed parts and tolerant of small holes.
//!   Winding numbers are only evaluated where needed: at every corner closer to the surface
//!   than `SIGN_BAND_CELLS` cells (hierarchically, exact near the query), and at a few
//!   corners of each 6-connected component of the remaining far corners. Two adjacent far
//!   corners are both at least 0.75 h from the surface and every point of the edge between
//!   them is within h/2 of one of them, so no surface crosses a far edge: a component has
//!   one sign, which the mean winding number of a few of its corners decides.
//!
//! Output order is the grid's: [x][y][z], z fastest (see [`super::grid`]).
use super::bvh::Bvh;
use super::winding::{winding_fast, DEFAULT_BETA};
use super::Grid;
use std::time::{Duration, Instant};

/// Corners nearer than this many cells get their own winding number.
pub const SIGN_BAND_CELLS: f64 = 0.75;
/// Winding numbers evaluated per far component (spread over its flood-fill order).
const SAMPLES_PER_COMPONENT: usize = 7;

#[derive(Clone, Copy, Debug)]
pub struct SdfOptions {
    /// Distances are clamped to +-truncation (in cells of the grid); infinity = none.
    pub truncation_cells: f64,
    /// Far-field accuracy of the winding number (Barill et al.'s beta).
    pub beta: f64,
}

impl Default for SdfOptions {
    fn default() -> Self {
        SdfOptions {
            truncation_cells: 4.0,
            beta: DEFAULT_BETA,
        }
    }
}

#[derive(Clone, Debug, Default)]
pub struct SdfStats {
    /// Time spent in unsigned distance queries.
    pub distance_time: Duration,
    /// Time spent in winding numbers and the far-corner flood fill.
    pub winding_time: Duration,
    /// Corners that got their own winding number.
    pub near_corners: usize,
    /// Far components and the winding numbers evaluated for them.
    pub far_components: usize,
    pub far_evaluations: usize,
    /// Corner blocks found entirely beyond the truncation by one query at their centre.
    pub skipped_blocks: usize,
}

/// Signed distance at every corner of `grid`, negative inside, clamped to the truncation.
pub fn signed_distance_grid(bvh: &Bvh, grid: Grid, opts: &SdfOptions) -> (Vec<f32>, SdfStats) {
    let mut stats = SdfStats::default();
    let h = grid.h();
    let m = grid.n + 1;
    let sign_band = SIGN_BAND_CELLS * h;
    let cap = (opts.truncation_cells * h).max(sign_band);
    let t0 = Instant::now();
    // Blocks of BLOCK^3 corners: distance is 1-Lipschitz, so if the block's centre is at
    // least cap + (half diagonal) from the surface, every corner of it is at least cap away
    // and needs no query of its own.
    const BLOCK: usize = 4;
    let mut dist = vec![cap; grid.num_corners()];
    for bi in (0..m).step_by(BLOCK) {
        for bj in (0..m).step_by(BLOCK) {
            for bk in (0..m).step_by(BLOCK) {
                let (ei, ej, ek) = (
                    (bi + BLOCK).min(m),
                    (bj + BLOCK).min(m),
                    (bk + BLOCK).min(m),
                );
                let lo = grid.corner_pos(bi, bj, bk);
                let hi = grid.corner_pos(ei - 1, ej - 1, ek - 1);
                let reach = cap + (hi - lo).length() * 0.5;
                if bvh.distance((lo + hi) * 0.5, reach) >= reach {
                    stats.skipped_blocks += 1;
                    continue;
                }
                for i in bi..ei {
                    for j in bj..ej {
                        for k in bk..ek {
                            dist[grid.corner_index(i, j, k)] =
                                bvh.distance(grid.corner_pos(i, j, k), cap);
                        }
                    }
                }
            }
        }
    }
    stats.distance_time = t0.elapsed();

    let t1 = Instant::now();
    let mut inside = vec![false; dist.len()];
    let mut visited = vec![false; dist.len()];
    for i in 0..m {
        for j in 0..m {
            for k in 0..m {
                let c = grid.corner_index(i, j, k);
                if dist[c] < sign_band {
                    inside[c] = winding_fast(bvh, grid.corner_pos(i, j, k), opts.beta) > 0.5;
                    visited[c] = true;
                    stats.near_corners += 1;
                }
            }
        }
    }
    // flood fill the far corners
    let mut queue: Vec<usize> = Vec::new();
    let coords = |c: usize| [c / (m * m), (c / m) % m, c % m];
    for start in 0..dist.len() {
        if visited[start] {
            continue;
        }
        visited[start] = true;
        queue.clear();
        queue.push(start);
        let mut head = 0;
        while head < queue.len() {
            let [i, j, k] = coords(queue[head]);
            head += 1;
            let mut visit = |ni: usize, nj: usize, nk: usize| {
                let nc = grid.corner_index(ni, nj, nk);
                if !visited[nc] {
                    visited[nc] = true;
                    queue.push(nc);
                }
            };
            if i > 0 {
                visit(i - 1, j, k);
            }
            if i + 1 < m {
                visit(i + 1, j, k);
            }
            if j > 0 {
                visit(i, j - 1, k);
            }
            if j + 1 < m {
                visit(i, j + 1, k);
            }
            if k > 0 {
                visit(i, j, k - 1);
            }
            if k + 1 < m {
                visit(i, j, k + 1);
            }
        }
        let picks = SAMPLES_PER_COMPONENT.min(queue.len());
        let mean_w = (0..picks)
            .map(|s| {
                let [i, j, k] = coords(queue[s * queue.len() / picks]);
                winding_fast(bvh, grid.corner_pos(i, j, k), opts.beta)
            })
            .sum::<f64>()
            / picks as f64;
        stats.far_components += 1;
        stats.far_evaluations += picks;
        if mean_w > 0.5 {
            for &c in &queue {
                inside[c] = true;
            }
        }
    }
    stats.winding_time = t1.elapsed();
    let clamp = opts.truncation_cells * h;
    let sdf = dist
        .iter()
        .zip(&inside)
        .map(|(&d, &ins)| {
            let d = d.min(clamp);
            (if ins { -d } else { d }) as f32
        })
        .collect();
    (sdf, stats)
}
