//! Signed distance at the (N+1)^3 grid corners of a normalized mesh.
//!
//! - Magnitude: unsigned distance to the triangles through the BVH, capped at the
//!   truncation band (blocks of corners whose centre is far beyond the band are skipped
//!   whole, since distance is 1-Lipschitz).
//! - Sign (negative inside): from the generalized winding number w (inside = w > 0.5),
//!   which is right for unions of overlapping closed parts and tolerant of holes.
//!
//! Winding numbers are evaluated only where needed. A grid edge between corners p and q
//! with d(p) + d(q) > h cannot meet the surface: every point x of it has
//! d(x) >= max(d(p) - |x - p|, d(q) - |x - q|) >= (d(p) + d(q) - h) / 2 > 0. Corners joined by such "certified" edges form components that no
//! surface crosses, on which w of a closed mesh is constant. Each component is signed by
//! the winding numbers of a few of its corners (spread over it; more for big components);
//! if those disagree or any lies in the ambiguous range (0.5 +- `AMBIGUOUS`), as happens
//! where a large hole connects inside and outside, every corner of the component gets its
//! own winding number instead. Corners with no certified edge get their own as well.
//! The result equals a per-corner winding-number sign on closed meshes and is checked
//! against one on meshes with holes (tests/geometry_sdf_sign.rs).
//!
//! Output order is the grid's: [x][y][z], z fastest (see [`super::grid`]).
use super::bvh::Bvh;
use super::winding::{winding_fast, DEFAULT_BETA};
use super::Grid;
use std::time::{Duration, Instant};

/// A component whose sampled winding numbers fall within this of 0.5 is evaluated corner
/// by corner (closed meshes give values within ~0.05 of an integer).
const AMBIGUOUS: f64 = 0.3;
/// Winding numbers sampled per component: this many, plus one per `CORNERS_PER_SAMPLE`.
const MIN_SAMPLES: usize = 7;
const CORNERS_PER_SAMPLE: usize = 2048;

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
    /// Time spent in winding numbers and the flood fill.
    pub winding_time: Duration,
    /// Certified components (see the module doc) and the winding numbers sampled in them.
    pub components: usize,
    pub component_samples: usize,
    /// Components whose samples were ambiguous or disagreed (evaluated corner by corner).
    pub ambiguous_components: usize,
    /// Corners that got their own winding number (isolated or in ambiguous components).
    pub individual_corners: usize,
    /// Corner blocks found entirely beyond the truncation by one query at their centre.
    pub skipped_blocks: usize,
}

/// Signed distance at every corner of `grid`, negative inside, clamped to the truncation.
pub fn signed_distance_grid(bvh: &Bvh, grid: Grid, opts: &SdfOptions) -> (Vec<f32>, SdfStats) {
    let mut stats = SdfStats::default();
    let h = grid.h();
    let m = grid.n + 1;
    // the cap must exceed h / 2 for far corners to certify their edges
    let cap = (opts.truncation_cells * h).max(h);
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
    let corner_pos = |c: usize| grid.corner_pos(c / (m * m), (c / m) % m, c % m);
    let winding = |c: usize| winding_fast(bvh, corner_pos(c), opts.beta);
    let mut inside = vec![false; dist.len()];
    let mut visited = vec![false; dist.len()];
    let mut queue: Vec<usize> = Vec::new();
    let certified = |a: usize, b: usize| dist[a] + dist[b] > h;
    for start in 0..dist.len() {
        if visited[start] {
            continue;
        }
        visited[start] = true;
        queue.clear();
        queue.push(start);
        let mut head = 0;
        while head < queue.len() {
            let c = queue[head];
            head += 1;
            let (i, j, k) = (c / (m * m), (c / m) % m, c % m);
            let mut visit = |nc: usize| {
                if !visited[nc] && certified(c, nc) {
                    visited[nc] = true;
                    queue.push(nc);
                }
            };
            if i > 0 {
                visit(c - m * m);
            }
            if i + 1 < m {
                visit(c + m * m);
            }
            if j > 0 {
                visit(c - m);
            }
            if j + 1 < m {
                visit(c + m);
            }
            if k > 0 {
                visit(c - 1);
            }
            if k + 1 < m {
                visit(c + 1);
            }
        }
        stats.components += 1;
        if queue.len() <= MIN_SAMPLES {
            // as cheap to evaluate every corner as to sample
            stats.individual_corners += queue.len();
            for &c in &queue {
                inside[c] = winding(c) > 0.5;
            }
            continue;
        }
        let picks = MIN_SAMPLES + queue.len() / CORNERS_PER_SAMPLE;
        let (mut n_in, mut n_out) = (0usize, 0usize);
        for s in 0..picks {
            let w = winding(queue[s * queue.len() / picks]);
            if w > 0.5 + AMBIGUOUS {
                n_in += 1;
            } else if w < 0.5 - AMBIGUOUS {
                n_out += 1;
            }
        }
        stats.component_samples += picks;
        if n_in == picks || n_out == picks {
            if n_in == picks {
                for &c in &queue {
                    inside[c] = true;
                }
            }
        } else {
            stats.ambiguous_components += 1;
            stats.individual_corners += queue.len();
            for &c in &queue {
                inside[c] = winding(c) > 0.5;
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
