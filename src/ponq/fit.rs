//! Ground-truth ("direct") PoNQ fit from surface samples (ponq.md, "Ground truth from a
//! mesh"): seed K points per active cell, a few Lloyd iterations within the cell, a
//! Voronoi assignment of the cell's samples to its K points, then per point the mean
//! normal, the mean quadric and the truncated-SVD optimal vertex.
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
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            svd_threshold: 0.05,
            lloyd_iterations: 3,
            clamp_margin_cells: 0.5,
            duplicate_jitter_cells: 1e-3,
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

fn nearest(seeds: &[DVec3], p: DVec3) -> usize {
    let mut best = 0;
    let mut best_d = f64::INFINITY;
    for (j, s) in seeds.iter().enumerate() {
        let d = s.distance_squared(p);
        if d < best_d {
            best_d = d;
            best = j;
        }
    }
    best
}

/// Farthest-point seeds from a random first sample, then Lloyd iterations. With fewer
/// samples than `k`, the samples are repeated with a tiny random offset.
fn seed_cell(pts: &[DVec3], k: usize, h: f64, opts: &FitOptions, rng: &mut Rng) -> Vec<DVec3> {
    let m = pts.len();
    let mut seeds = Vec::with_capacity(k);
    if m <= k {
        for j in 0..k {
            let mut p = pts[j % m];
            if j >= m {
                let jitter = DVec3::new(rng.normal(), rng.normal(), rng.normal());
                p += jitter * (opts.duplicate_jitter_cells * h);
            }
            seeds.push(p);
        }
        return seeds;
    }
    seeds.push(pts[rng.below(m)]);
    let mut dist: Vec<f64> = pts.iter().map(|p| p.distance_squared(seeds[0])).collect();
    while seeds.len() < k {
        let (far, _) =
            dist.iter().enumerate().fold(
                (0, -1.0),
                |best, (i, &d)| if d > best.1 { (i, d) } else { best },
            );
        let s = pts[far];
        seeds.push(s);
        for (d, p) in dist.iter_mut().zip(pts) {
            *d = d.min(p.distance_squared(s));
        }
    }
    let mut sum = vec![DVec3::ZERO; k];
    let mut cnt = vec![0usize; k];
    for _ in 0..opts.lloyd_iterations {
        sum.iter_mut().for_each(|s| *s = DVec3::ZERO);
        cnt.iter_mut().for_each(|c| *c = 0);
        for &p in pts {
            let j = nearest(&seeds, p);
            sum[j] += p;
            cnt[j] += 1;
        }
        for j in 0..k {
            if cnt[j] > 0 {
                seeds[j] = sum[j] / cnt[j] as f64;
            }
        }
    }
    seeds
}

/// The ground-truth PoNQ of a sampled surface on a `grid_n`^3 grid with `k` points per
/// active cell (a cell holding at least one sample). Samples must be in the [-1, 1]
/// frame; non-finite samples are ignored. Deterministic for a given `rng` state.
pub fn fit_ground_truth(
    samples: &SurfaceSamples,
    grid_n: usize,
    k: usize,
    opts: &FitOptions,
    rng: &mut Rng,
) -> Ponq {
    assert!(
        grid_n > 0 && k > 0,
        "fit_ground_truth needs grid_n > 0 and k > 0"
    );
    let grid = Grid::new(grid_n);
    let h = grid.h();
    let bins = bin_samples(&samples.points, grid);
    let nc = bins.cells.len();
    let mut ponq = Ponq {
        grid_n,
        k,
        cells: bins.cells.clone(),
        points: Vec::with_capacity(nc * k),
        normals: Vec::with_capacity(nc * k),
        quadric_a: Vec::with_capacity(nc * k),
    };
    let mut pts = Vec::new();
    let mut nrm = Vec::new();
    for c in 0..nc {
        pts.clear();
        nrm.clear();
        for &i in &bins.order[bins.start[c]..bins.start[c + 1]] {
            pts.push(samples.points[i as usize]);
            nrm.push(samples.normals[i as usize]);
        }
        let seeds = seed_cell(&pts, k, h, opts, rng);
        let mut quad = vec![QuadricSum::default(); k];
        let mut nsum = vec![DVec3::ZERO; k];
        let mut cell_quad = QuadricSum::default();
        let mut cell_n = DVec3::ZERO;
        for (&p, &n) in pts.iter().zip(&nrm) {
            let j = nearest(&seeds, p);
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
            let v = optimal_vertex(&a, b, seeds[j], opts.svd_threshold).clamp(lo, hi);
            let len = n.length();
            // normals that cancel out (two sheets back to back) are stored as zero
            ponq.normals.push(if len > 1e-9 * q.count as f64 {
                n / len
            } else {
                DVec3::ZERO
            });
            ponq.points.push(v);
            ponq.quadric_a.push(a);
        }
    }
    ponq
}

#[cfg(test)]
mod tests {
    use super::*;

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
