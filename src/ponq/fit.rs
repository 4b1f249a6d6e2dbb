//! Ground-truth ("direct") PoNQ fit from surface samples (docs/representation.md,
//! "The ground truth from a mesh"): seed K points per active cell, a few Lloyd iterations within the cell, a
//! Voronoi assignment of the cell's samples to its K points (ours: samples avoid points
//! whose normal faces away, see `FitOptions::split_opposite_normals`), then per point the
//! mean normal, the mean quadric and the truncated-SVD optimal vertex.
use super::qem::{optimal_vertex, QuadricSum};
use super::Ponq;
use crate::geometry::sample::SurfaceSamples;
use crate::geometry::{Grid, Rng};
use glam::DVec3;

#[derive(Clone, Debug, PartialEq)]
pub struct FitOptions {
    /// Keep 1/σ_k in the optimal vertex only where σ_k/σ_1 exceeds this (PoNQ: 0.05).
    pub svd_threshold: f64,
    /// Lloyd (k-means) iterations of the K seeds within each cell after farthest-point
    /// seeding; 0 keeps the farthest-point seeds.
    pub lloyd_iterations: usize,
    /// v* is clamped to its cell grown by this many cell sides on each side, so an
    /// ill-conditioned patch cannot throw a point across the grid.
    pub clamp_margin_cells: f64,
    /// Relative size (in cell sides) of the perturbation given to duplicated seeds when a
    /// cell holds fewer than K samples.
    pub duplicate_jitter_cells: f64,
    /// (ours) A sample joins a seed whose normal faces away from its own (cosine below
    /// -0.5) only when every seed of the cell does, so the two sides of a part thinner
    /// than a cell get their own points (plain Voronoi averages them onto the mid-plane,
    /// where no solid can be built).
    pub split_opposite_normals: bool,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            svd_threshold: 0.05,
            lloyd_iterations: 3,
            clamp_margin_cells: 0.5,
            duplicate_jitter_cells: 1e-3,
            split_opposite_normals: true,
        }
    }
}

/// Samples grouped by active cell: `cells` ascending, the samples of `cells[c]` are
/// `order[start[c]..start[c + 1]]`.
pub struct CellBins {
    pub cells: Vec<u32>,
    pub start: Vec<usize>,
    pub order: Vec<u32>,
}

pub fn bin_samples(points: &[DVec3], grid: Grid) -> CellBins {
    let mut keyed: Vec<(u32, u32)> = points
        .iter()
        .enumerate()
        .filter_map(|(i, &p)| grid.cell_of_flat(p).map(|c| (c as u32, i as u32)))
        .collect();
    keyed.sort_unstable();
    let mut cells = Vec::new();
    let mut start = Vec::new();
    for (pos, &(c, _)) in keyed.iter().enumerate() {
        if cells.last() != Some(&c) {
            cells.push(c);
            start.push(pos);
        }
    }
    start.push(keyed.len());
    CellBins {
        cells,
        start,
        order: keyed.into_iter().map(|(_, i)| i).collect(),
    }
}

/// Seeds of one cell: positions, normals, and the penalty added to the squared distance
/// of a sample whose normal faces away from a seed's (0 = plain Voronoi).
struct Seeds {
    pos: Vec<DVec3>,
    normal: Vec<DVec3>,
    penalty: f64,
}

impl Seeds {
    fn cost(&self, j: usize, p: DVec3, n: DVec3) -> f64 {
        let d = self.pos[j].distance_squared(p);
        if self.penalty > 0.0 && n.dot(self.normal[j]) < -0.5 {
            d + self.penalty
        } else {
            d
        }
    }

    fn nearest(&self, p: DVec3, n: DVec3) -> usize {
        let mut best = 0;
        let mut best_d = f64::INFINITY;
        for j in 0..self.pos.len() {
            let d = self.cost(j, p, n);
            if d < best_d {
                best_d = d;
                best = j;
            }
        }
        best
    }
}

/// The random draws of one cell's seeding: the first farthest-point seed (with more
/// samples than `k`), or the offsets of the repeated samples (with `m` <= `k`). Drawn for
/// every cell in cell order before the cells are fitted (in parallel), so the generator
/// is read in the same order as a serial fit that draws as it goes.
enum CellDraws {
    First(usize),
    Jitter(Vec<DVec3>),
}

impl CellDraws {
    fn draw(m: usize, k: usize, rng: &mut Rng) -> CellDraws {
        if m <= k {
            CellDraws::Jitter(
                (m..k)
                    .map(|_| DVec3::new(rng.normal(), rng.normal(), rng.normal()))
                    .collect(),
            )
        } else {
            CellDraws::First(rng.below(m))
        }
    }
}

/// Farthest-point seeds from a random first sample, then Lloyd iterations, both under the
/// seeds' cost (distance plus the opposite-normal penalty). With fewer samples than `k`,
/// the samples are repeated with a tiny random offset.
fn seed_cell(
    pts: &[DVec3],
    nrm: &[DVec3],
    k: usize,
    h: f64,
    opts: &FitOptions,
    draws: &CellDraws,
) -> Seeds {
    let m = pts.len();
    // above any squared distance within a cell (3 h²): a same-side seed always wins
    let penalty = if opts.split_opposite_normals {
        4.0 * h * h
    } else {
        0.0
    };
    let mut seeds = Seeds {
        pos: Vec::with_capacity(k),
        normal: Vec::with_capacity(k),
        penalty,
    };
    let first = match draws {
        CellDraws::Jitter(jitter) => {
            for j in 0..k {
                let mut p = pts[j % m];
                if j >= m {
                    p += jitter[j - m] * (opts.duplicate_jitter_cells * h);
                }
                seeds.pos.push(p);
                seeds.normal.push(nrm[j % m]);
            }
            return seeds;
        }
        &CellDraws::First(first) => first,
    };
    seeds.pos.push(pts[first]);
    seeds.normal.push(nrm[first]);
    let mut dist: Vec<f64> = (0..m).map(|i| seeds.cost(0, pts[i], nrm[i])).collect();
    while seeds.pos.len() < k {
        let (far, _) =
            dist.iter().enumerate().fold(
                (0, -1.0),
                |best, (i, &d)| if d > best.1 { (i, d) } else { best },
            );
        seeds.pos.push(pts[far]);
        seeds.normal.push(nrm[far]);
        let j = seeds.pos.len() - 1;
        for (i, d) in dist.iter_mut().enumerate() {
            *d = d.min(seeds.cost(j, pts[i], nrm[i]));
        }
    }
    let mut sum = vec![DVec3::ZERO; k];
    let mut nsum = vec![DVec3::ZERO; k];
    let mut cnt = vec![0usize; k];
    for _ in 0..opts.lloyd_iterations {
        sum.iter_mut().for_each(|s| *s = DVec3::ZERO);
        nsum.iter_mut().for_each(|s| *s = DVec3::ZERO);
        cnt.iter_mut().for_each(|c| *c = 0);
        for (&p, &n) in pts.iter().zip(nrm) {
            let j = seeds.nearest(p, n);
            sum[j] += p;
            nsum[j] += n;
            cnt[j] += 1;
        }
        for j in 0..k {
            if cnt[j] > 0 {
                seeds.pos[j] = sum[j] / cnt[j] as f64;
                // a cancelled mean keeps the previous side
                let n = nsum[j].normalize_or_zero();
                if n != DVec3::ZERO {
                    seeds.normal[j] = n;
                }
            }
        }
    }
    seeds
}

/// The ground-truth PoNQ of a sampled surface on a `grid_n`^3 grid with `k` points per
/// active cell (a cell holding at least one sample). Samples must be in the [-1, 1]
/// frame; non-finite samples are ignored. Deterministic for a given `rng` state; the cells
/// are fitted on every core (see [`fit_ground_truth_on`]).
pub fn fit_ground_truth(
    samples: &SurfaceSamples,
    grid_n: usize,
    k: usize,
    opts: &FitOptions,
    rng: &mut Rng,
) -> Ponq {
    let threads = std::thread::available_parallelism().map_or(1, |t| t.get());
    fit_ground_truth_on(samples, grid_n, k, opts, rng, threads)
}

/// Active cells per thread below which [`fit_ground_truth_on`] fits on one thread.
const FIT_CELLS_PER_THREAD: usize = 512;

/// [`fit_ground_truth`] on up to `threads` threads. The random draws of every cell are
/// made first, in cell order ([`CellDraws`]), then contiguous ranges of cells are fitted
/// on scoped threads, each into its own range of the output: the result and the
/// generator's final state do not depend on the thread count.
pub fn fit_ground_truth_on(
    samples: &SurfaceSamples,
    grid_n: usize,
    k: usize,
    opts: &FitOptions,
    rng: &mut Rng,
    threads: usize,
) -> Ponq {
    assert!(
        grid_n > 0 && k > 0,
        "fit_ground_truth needs grid_n > 0 and k > 0"
    );
    let grid = Grid::new(grid_n);
    let bins = bin_samples(&samples.points, grid);
    let nc = bins.cells.len();
    let draws: Vec<CellDraws> = (0..nc)
        .map(|c| CellDraws::draw(bins.start[c + 1] - bins.start[c], k, rng))
        .collect();
    let threads = threads.clamp(1, nc.div_ceil(FIT_CELLS_PER_THREAD).max(1));
    let chunk = nc.div_ceil(threads).max(1);
    // every thread fills its own range of cells' outputs (no per-thread buffers to join)
    let mut ponq = Ponq {
        grid_n,
        k,
        cells: bins.cells.clone(),
        points: vec![DVec3::ZERO; nc * k],
        normals: vec![DVec3::ZERO; nc * k],
        quadric_a: vec![[0.0; 6]; nc * k],
    };
    let fit =
        |c0: usize, out: FittedCells| fit_cells(samples, grid, k, opts, &bins, &draws, c0, out);
    std::thread::scope(|scope| {
        let fit = &fit;
        let mut parts = ponq
            .points
            .chunks_mut(chunk * k)
            .zip(ponq.normals.chunks_mut(chunk * k))
            .zip(ponq.quadric_a.chunks_mut(chunk * k))
            .enumerate()
            .map(|(t, ((points, normals), quadric_a))| {
                (
                    t * chunk,
                    FittedCells {
                        points,
                        normals,
                        quadric_a,
                    },
                )
            });
        let first = parts.next();
        for (c0, out) in parts {
            scope.spawn(move || fit(c0, out));
        }
        if let Some((c0, out)) = first {
            fit(c0, out);
        }
    });
    ponq
}

/// The K points, normals and quadrics of a range of cells, in cell order.
struct FittedCells<'a> {
    points: &'a mut [DVec3],
    normals: &'a mut [DVec3],
    quadric_a: &'a mut [[f64; 6]],
}

/// Fit the cells from `c0` on, as many as `out` holds (K outputs each).
#[allow(clippy::too_many_arguments)]
fn fit_cells(
    samples: &SurfaceSamples,
    grid: Grid,
    k: usize,
    opts: &FitOptions,
    bins: &CellBins,
    draws: &[CellDraws],
    c0: usize,
    out: FittedCells,
) {
    let h = grid.h();
    let mut pts = Vec::new();
    let mut nrm = Vec::new();
    let mut quad = vec![QuadricSum::default(); k];
    let mut nsum = vec![DVec3::ZERO; k];
    for (c, ((points, normals), quadric_a)) in (c0..).zip(
        out.points
            .chunks_mut(k)
            .zip(out.normals.chunks_mut(k))
            .zip(out.quadric_a.chunks_mut(k)),
    ) {
        pts.clear();
        nrm.clear();
        for &i in &bins.order[bins.start[c]..bins.start[c + 1]] {
            pts.push(samples.points[i as usize]);
            nrm.push(samples.normals[i as usize]);
        }
        let seeds = seed_cell(&pts, &nrm, k, h, opts, &draws[c]);
        quad.iter_mut().for_each(|q| *q = QuadricSum::default());
        nsum.iter_mut().for_each(|n| *n = DVec3::ZERO);
        let mut cell_quad = QuadricSum::default();
        let mut cell_n = DVec3::ZERO;
        for (&p, &n) in pts.iter().zip(&nrm) {
            let j = seeds.nearest(p, n);
            quad[j].add_plane(p, n);
            nsum[j] += n;
            cell_quad.add_plane(p, n);
            cell_n += n;
        }
        let [ci, cj, ck] = grid.cell_coords(bins.cells[c] as usize);
        let lo = grid.corner_pos(ci, cj, ck) - DVec3::splat(opts.clamp_margin_cells * h);
        let hi = lo + DVec3::splat((1.0 + 2.0 * opts.clamp_margin_cells) * h);
        for j in 0..k {
            // a seed that won no sample (duplicated seeds) takes the whole cell's patch
            let (q, n) = if quad[j].count > 0 {
                (&quad[j], nsum[j])
            } else {
                (&cell_quad, cell_n)
            };
            let (a, b, _) = q.mean();
            let v = optimal_vertex(&a, b, seeds.pos[j], opts.svd_threshold).clamp(lo, hi);
            let len = n.length();
            // normals that cancel out (two sheets back to back) are stored as zero
            normals[j] = if len > 1e-9 * q.count as f64 {
                n / len
            } else {
                DVec3::ZERO
            };
            points[j] = v;
            quadric_a[j] = a;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fit on several threads is the serial one, and leaves the generator in the same
    /// state: on a sphere at 32³ (thousands of active cells, enough to split), with sparse
    /// cells that take the duplication path.
    #[test]
    fn the_fit_is_the_same_on_any_thread_count() {
        let mut rng = Rng::new(5);
        let mut s = SurfaceSamples::default();
        for i in 0..40_000 {
            let n = DVec3::new(rng.normal(), rng.normal(), rng.normal()).normalize();
            // every 7th sample on a far, sparse shell
            let r = if i % 7 == 0 { 0.95 } else { 0.6 };
            s.points.push(n * r);
            s.normals.push(n);
            s.faces.push(i);
        }
        let fit = |threads| {
            let mut rng = Rng::new(9);
            let p = fit_ground_truth_on(&s, 32, 4, &FitOptions::default(), &mut rng, threads);
            (p, rng.next_u64())
        };
        let serial = fit(1);
        assert!(
            serial.0.cells.len() > 3 * FIT_CELLS_PER_THREAD,
            "{}",
            serial.0.cells.len()
        );
        let bins = bin_samples(&s.points, Grid::new(32));
        let sparse = (0..bins.cells.len()).filter(|&c| bins.start[c + 1] - bins.start[c] <= 4);
        assert!(sparse.count() > 50);
        for threads in [2, 3, 5] {
            assert!(fit(threads) == serial, "{threads} threads");
        }
    }

    #[test]
    fn every_active_cell_gets_k_points_on_a_plane() {
        // samples on the plane z = 0.13 over a patch; the fit must put every point on it
        let mut rng = Rng::new(3);
        let mut s = SurfaceSamples::default();
        for i in 0..2000 {
            s.points
                .push(DVec3::new(rng.range(-0.5, 0.5), rng.range(-0.3, 0.4), 0.13));
            s.normals.push(DVec3::Z);
            s.faces.push(i);
        }
        // a cell with a single sample (duplication path)
        s.points.push(DVec3::new(0.9, 0.9, 0.9));
        s.normals.push(DVec3::X);
        s.faces.push(0);
        let p = fit_ground_truth(&s, 8, 4, &FitOptions::default(), &mut Rng::new(1));
        assert_eq!(p.points.len(), p.cells.len() * 4);
        assert!(p.cells.windows(2).all(|w| w[0] < w[1]));
        let grid = Grid::new(8);
        for (c, &cell) in p.cells.iter().enumerate() {
            for j in 0..4 {
                let v = p.points[c * 4 + j];
                let n = p.normals[c * 4 + j];
                if cell as usize == grid.cell_of_flat(DVec3::splat(0.9)).unwrap() {
                    assert_eq!(n, DVec3::X);
                    assert!((v.x - 0.9).abs() < 1e-12);
                } else {
                    assert!((v.z - 0.13).abs() < 1e-12, "{v}");
                    assert!((n - DVec3::Z).length() < 1e-12);
                    assert!((p.quadric_a[c * 4 + j][5] - 1.0).abs() < 1e-12);
                }
            }
        }
        let again = fit_ground_truth(&s, 8, 4, &FitOptions::default(), &mut Rng::new(1));
        assert_eq!(p, again);
    }

    #[test]
    fn both_sides_of_a_thin_plate_get_their_own_points() {
        // a plate 0.15 cells thick inside one layer of cells at 8³ (h = 0.25)
        let (z0, z1) = (0.05, 0.05 + 0.15 * 0.25);
        let mut rng = Rng::new(8);
        let mut s = SurfaceSamples::default();
        for i in 0..4000 {
            let top = i % 2 == 0;
            let (x, y) = (rng.range(0.01, 0.49), rng.range(0.01, 0.49));
            s.points.push(DVec3::new(x, y, if top { z1 } else { z0 }));
            s.normals.push(if top { DVec3::Z } else { -DVec3::Z });
            s.faces.push(i);
        }
        for split in [true, false] {
            let opts = FitOptions {
                split_opposite_normals: split,
                ..Default::default()
            };
            let p = fit_ground_truth(&s, 8, 4, &opts, &mut Rng::new(1));
            assert_eq!(p.cells.len(), 4);
            let on_a_side = |j: usize| {
                let (v, n) = (p.points[j], p.normals[j]);
                ((v.z - z1).abs() < 1e-9 && n == DVec3::Z)
                    || ((v.z - z0).abs() < 1e-9 && n == -DVec3::Z)
            };
            for c in 0..4 {
                let both = (c * 4..c * 4 + 4).any(|j| p.normals[j] == DVec3::Z)
                    && (c * 4..c * 4 + 4).any(|j| p.normals[j] == -DVec3::Z);
                let sided = (c * 4..c * 4 + 4).all(on_a_side);
                // plain Voronoi mixes the sides: points between the planes
                assert_eq!(both && sided, split, "cell {c}, split {split}");
            }
        }
    }

    #[test]
    fn back_to_back_sheets_give_zero_normals() {
        let mut s = SurfaceSamples::default();
        let mut rng = Rng::new(5);
        for i in 0..400 {
            let p = DVec3::new(rng.range(0.01, 0.24), rng.range(0.01, 0.24), 0.1);
            s.points.push(p);
            s.normals
                .push(if i % 2 == 0 { DVec3::Z } else { -DVec3::Z });
            s.faces.push(i);
        }
        let p = fit_ground_truth(&s, 8, 1, &FitOptions::default(), &mut Rng::new(2));
        assert_eq!(p.cells.len(), 1);
        assert_eq!(p.normals[0], DVec3::ZERO);
        assert!((p.points[0].z - 0.1).abs() < 1e-12);
    }
}
