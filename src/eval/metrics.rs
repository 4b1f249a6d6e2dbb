//! Set metrics from distance matrices (rows = generated, columns = reference), computed the
//! way PointFlow's evaluation code does.
use super::matrix::DistMatrix;
use crate::{Error, Result};

/// MMD and COV from the generated × reference matrix.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MmdCov {
    /// Mean over references of the distance to the closest generated shape.
    pub mmd: f64,
    /// Fraction of references that are the nearest reference of at least one generated shape.
    pub cov: f64,
}

pub fn mmd_cov(gen_ref: &DistMatrix) -> Result<MmdCov> {
    let (g, r) = (gen_ref.rows, gen_ref.cols);
    if g == 0 || r == 0 {
        return Err(Error::input(
            "MMD/COV need at least one generated and one reference shape",
        ));
    }
    let mut mmd = 0.0;
    for c in 0..r {
        mmd += (0..g)
            .map(|row| gen_ref.get(row, c))
            .fold(f64::INFINITY, f64::min);
    }
    let mut covered = vec![false; r];
    for row in 0..g {
        // first minimum on ties, like torch.min
        let mut best = 0;
        for c in 1..r {
            if gen_ref.get(row, c) < gen_ref.get(row, best) {
                best = c;
            }
        }
        covered[best] = true;
    }
    Ok(MmdCov {
        mmd: mmd / r as f64,
        cov: covered.iter().filter(|&&c| c).count() as f64 / r as f64,
    })
}

/// The 1-NNA a perfect generator scores on average with `g` generated and `r` reference
/// shapes: when both sets come from one distribution, a shape's nearest neighbour in the
/// pooled set (itself left out) is one of its own set with probability (own - 1) /
/// (g + r - 1), so the expected accuracy is (g(g-1) + r(r-1)) / ((g+r)(g+r-1)). It is
/// 0.5 - 1/(2(2n-1)), just under 0.5, for equal sets of n, and above 0.5 for unequal ones
/// (100 vs 40: 58.9 %).
pub fn nna_ideal(g: usize, r: usize) -> Option<f64> {
    let n = g + r;
    (n >= 2).then(|| {
        let same = g * g.saturating_sub(1) + r * r.saturating_sub(1);
        same as f64 / (n * (n - 1)) as f64
    })
}

/// 1-NNA: leave-one-out 1-nearest-neighbour accuracy of telling generated from reference on
/// the pooled set. 0.5 is ideal; 1.0 means the two sets are perfectly separable.
pub fn one_nna(gen_gen: &DistMatrix, ref_ref: &DistMatrix, gen_ref: &DistMatrix) -> Result<f64> {
    let (g, r) = (gen_gen.rows, ref_ref.rows);
    if gen_gen.cols != g || ref_ref.cols != r || gen_ref.rows != g || gen_ref.cols != r {
        return Err(Error::shape(format!(
            "1-NNA matrices disagree: gen×gen {}×{}, ref×ref {}×{}, gen×ref {}×{}",
            gen_gen.rows, gen_gen.cols, ref_ref.rows, ref_ref.cols, gen_ref.rows, gen_ref.cols
        )));
    }
    if g + r < 2 {
        return Err(Error::input("1-NNA needs at least two shapes"));
    }
    // pooled distance between pooled indices p, q (generated first)
    let pooled = |p: usize, q: usize| -> f64 {
        match (p < g, q < g) {
            (true, true) => gen_gen.get(p, q),
            (false, false) => ref_ref.get(p - g, q - g),
            (true, false) => gen_ref.get(p, q - g),
            (false, true) => gen_ref.get(q, p - g),
        }
    };
    let mut correct = 0usize;
    for p in 0..g + r {
        let mut best = usize::MAX;
        let mut best_d = f64::INFINITY;
        for q in 0..g + r {
            if q != p && (best == usize::MAX || pooled(p, q) < best_d) {
                best = q;
                best_d = pooled(p, q);
            }
        }
        if (best < g) == (p < g) {
            correct += 1;
        }
    }
    Ok(correct as f64 / (g + r) as f64)
}

/// PointFlow's JSD grid: 28 points per axis from -0.5 to 0.5 (spacing 1/27), kept where the
/// point lies in the ball of radius 0.5.
pub const JSD_RESOLUTION: usize = 28;

struct JsdGrid {
    /// flat index (i*R + j)*R + k of the full grid -> index among kept points, or u32::MAX
    kept_of: Vec<u32>,
    kept: Vec<[f32; 3]>,
}

fn jsd_grid() -> JsdGrid {
    let res = JSD_RESOLUTION;
    let spacing = 1.0 / (res - 1) as f64;
    let mut kept_of = vec![u32::MAX; res * res * res];
    let mut kept = Vec::new();
    for i in 0..res {
        for j in 0..res {
            for k in 0..res {
                let p = [
                    i as f64 * spacing - 0.5,
                    j as f64 * spacing - 0.5,
                    k as f64 * spacing - 0.5,
                ];
                if (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() <= 0.5 {
                    kept_of[(i * res + j) * res + k] = kept.len() as u32;
                    kept.push([p[0] as f32, p[1] as f32, p[2] as f32]);
                }
            }
        }
    }
    JsdGrid { kept_of, kept }
}

/// Histogram over the kept grid points of the nearest kept point of every point of every cloud.
fn occupancy(grid: &JsdGrid, clouds: &[&[[f32; 3]]]) -> Vec<f64> {
    let res = JSD_RESOLUTION;
    let spacing = 1.0 / (res - 1) as f32;
    let mut counts = vec![0f64; grid.kept.len()];
    for cloud in clouds {
        for p in cloud.iter() {
            // The nearest point of a product grid is the per-axis nearest; if it is kept, it is
            // also the nearest kept point. Otherwise scan the kept points.
            let idx: Vec<usize> = p
                .iter()
                .map(|&v| (((v + 0.5) / spacing).round().max(0.0) as usize).min(res - 1))
                .collect();
            let flat = (idx[0] * res + idx[1]) * res + idx[2];
            let kept = grid.kept_of[flat];
            let nearest = if kept != u32::MAX {
                kept as usize
            } else {
                let mut best = 0;
                let mut best_d = f32::INFINITY;
                for (q, g) in grid.kept.iter().enumerate() {
                    let d = (p[0] - g[0]).powi(2) + (p[1] - g[1]).powi(2) + (p[2] - g[2]).powi(2);
                    if d < best_d {
                        best_d = d;
                        best = q;
                    }
                }
                best
            };
            counts[nearest] += 1.0;
        }
    }
    counts
}

/// Jensen–Shannon divergence (log base 2) of two histograms (normalized here).
pub fn jsd_histograms(p: &[f64], q: &[f64]) -> Result<f64> {
    let (sp, sq): (f64, f64) = (p.iter().sum(), q.iter().sum());
    if p.len() != q.len() || !(sp > 0.0) || !(sq > 0.0) {
        return Err(Error::input(
            "JSD needs two non-empty histograms of equal length",
        ));
    }
    let kl = |a: &[f64], sa: f64| -> f64 {
        let mut s = 0.0;
        for i in 0..a.len() {
            let ai = a[i] / sa;
            let mi = 0.5 * (p[i] / sp + q[i] / sq);
            if ai > 0.0 {
                s += ai * (ai / mi).log2();
            }
        }
        s
    };
    Ok(0.5 * (kl(p, sp) + kl(q, sq)))
}

/// JSD between the point distributions of two sets of clouds (PointFlow's definition).
pub fn jsd_sets(generated: &[&[[f32; 3]]], reference: &[&[[f32; 3]]]) -> Result<f64> {
    let grid = jsd_grid();
    jsd_histograms(&occupancy(&grid, generated), &occupancy(&grid, reference))
}
